"""Repeats of a trial: every metric as mean and 95 % confidence interval over repeats, and the
paired scheme B - scheme A difference with its interval (pure; from a :class:`exo_analysis.report.Report`).

A repeat is a block whose subject label carries ``#rK`` (``exo trial --repeats K``: repeat k of
subject S1 is ``S1#rk``, both schemes with the same ``sim.seed``, so B - A is paired per repeat).
Intervals are Student-t: mean +- t(0.975, n-1) s / sqrt(n); with n = 1 there is no interval.

The paper's Tables II and III (:data:`PAPER_TABLE_II_M`, :data:`PAPER_TABLE_III_MW`) are kept here to be
printed beside the simulated ones.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.special import stdtrit

from exo_ul8 import SENSORS

#: paper Table II (m): subject -> {scheme: error}
PAPER_TABLE_II_M = {"S1": {"A": 0.0610, "B": 0.0634}, "S2": {"A": 0.0777, "B": 0.0778},
                    "S3": {"A": 0.1219, "B": 0.1091}}
#: paper Table III (mW): subject -> scheme -> [upper, lower (forearm), handle]
PAPER_TABLE_III_MW = {"S1": {"A": (89, 176, 345), "B": (155, 544, 507)},
                      "S2": {"A": (74, 185, 248), "B": (89, 208, 200)},
                      "S3": {"A": (123, 210, 91), "B": (69, 203, 182)}}


#: the honest sentence printed under the side-by-side table (docs/report.md and docs/tuning.md have the details)
PAPER_NOTE = (
    "Where the simulation differs from the paper, and why: Table II is compared in the paper's own metric, "
    "sqrt(Σ over segments of the segment's mean square) (the true RMS is 4x smaller with 16 segments and is not "
    "the paper's number); it comes to the paper's range through the path curvature of a reach (exo_sim/person.py, "
    "via_sd_m), the one variability parameter set to the paper. Table III is the work the person does to move the "
    "exoskeleton's admittance (dq = kp Γ̂, so a move costs about Σ_j dq_j² / kp_j): it is set by how fast the person "
    "moves and how hard they lead, so the subjects move at their own pace (0.7-1.8 s per reach within the 3 s "
    "beat), co-contract while leading (impedance 1.5-3x the relaxed one), with a comfortable effort, and wear "
    "cuffs fitted tighter or looser, "
    "each in its literature range and chosen to bring Table III to the paper (docs/tuning.md); no metric is "
    "scaled. What the simulated person does not reproduce is a scheme effect: the paper's subject 1 exchanged "
    "about twice the power under scheme B (155 / 544 / 507 mW) as under A (89 / 176 / 345); the simulated schemes "
    "share one admittance (B's first-order DC gain is A's kp) and differ by tens of per cent, not by 2x.")

#: one honest sentence per finding, printed when the simulation does not reproduce it
WHY_NOT = {
    "error": "The two schemes of a repeat start from the same drawn person, but the closed loops drift apart "
             "within a reach (visual correction, motor noise), so one repeat's B / A ratio swings from run to run "
             "(0.77-1.31 over three main-job runs of this round) beyond the paper's 0.89-1.04; only repeats "
             "(exo trial --repeats K) give its interval, and a systematic gap is not shown by one run.",
    "jerk": "Scheme A's torque estimate is low-passed at 3 Hz (reference.pd.filter_hz) and drives eq. 18 "
            "directly, plus a derivative term, while scheme B's Kalman estimate passes through the first-order lag "
            "of eq. 19-20 as well; with A's filter at 1.5 Hz and kd 0 the simulated jerk equals B's (S1: 5.5 "
            "against 5.6 rad/s³, docs/tuning.md), so the gap is the shipped filter setting, and the paper's "
            "encoders and drives add jerk common to both schemes that the ideal simulated servo lacks.",
    "even": "Both simulated schemes drive the same admittance, so the split of the power between forearm and handle "
            "is set by how the person's torque is shared between the cuffs (the cuffs' fit on the person), "
            "which neither estimator changes.",
    "usage": "The simulated person is strapped at three cuffs and chooses the joint posture themself (inverse "
             "kinematics with a posture preference); the exoskeleton follows that arm under either scheme, so "
             "j3 and j5 are used as the person uses them; the paper's difference needs a person who adapts their "
             "redundancy resolution to the resistance they feel about j3 and j5, which is not modelled.",
}


def base_subject(label: str) -> str:
    return label.split("#", 1)[0]


def repeat_index(label: str) -> int:
    _, _, r = label.partition("#r")
    return int(r) if r.isdigit() else 1


@dataclass(frozen=True)
class Stat:
    """Mean and 95 % CI (lo, hi) over ``n`` values (CI NaN for n < 2)."""

    mean: float
    lo: float
    hi: float
    n: int

    @property
    def half_width(self) -> float:
        return (self.hi - self.lo) / 2.0

    def fmt(self, spec: str, scale: float = 1.0) -> str:
        if not math.isfinite(self.mean):
            return "n/a"
        if self.n < 2 or not math.isfinite(self.lo):
            return format(self.mean * scale, spec)
        return f"{format(self.mean * scale, spec)} [{format(self.lo * scale, spec)}, {format(self.hi * scale, spec)}]"

    def to_dict(self) -> dict[str, Any]:
        def f(x: float) -> float | None:
            return x if math.isfinite(x) else None

        return {"mean": f(self.mean), "ci95": [f(self.lo), f(self.hi)], "n": self.n}


def mean_ci(values: Sequence[float]) -> Stat:
    v = np.array([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    n = int(v.size)
    if n == 0:
        return Stat(math.nan, math.nan, math.nan, 0)
    m = float(v.mean())
    if n < 2:
        return Stat(m, math.nan, math.nan, n)
    h = float(stdtrit(n - 1, 0.975) * v.std(ddof=1) / math.sqrt(n))
    return Stat(m, m - h, m + h, n)


def _reached(b: Any) -> float:
    reach = [t for t in b.targets if t.phase == "reach"]
    return sum(t.reached for t in reach) / len(reach) if reach else math.nan


def _power_of(sensor: str) -> Callable[[Any], float]:
    def get(b: Any) -> float:
        return b.power_mw[sensor]

    return get


def _truth_of(j: int) -> Callable[[Any], float]:
    def get(b: Any) -> float:
        e = getattr(b, "torque_rms_error_nm", None)
        return float(e[j]) if e is not None else math.nan

    return get


#: metric name -> (unit, display scale, format, getter(block))
METRICS: dict[str, tuple[str, float, str, Callable[[Any], float]]] = {
    "task_error_rms": ("mm", 1e3, ".1f", lambda b: b.task_error.rms_m),
    "task_error_sum_of_segment_ms": ("mm", 1e3, ".1f", lambda b: b.task_error.sum_of_segment_ms_m),
    **{f"power_{s}": ("mW", 1.0, ".1f", _power_of(s)) for s in SENSORS},
    "jerk_median_mean_over_joints": ("rad/s³", 1.0, ".2f",
                                     lambda b: float(np.nanmean(b.jerk_summary()["median"]))),
    "targets_reached": ("fraction", 1.0, ".3f", _reached),
    "movement_time": ("s", 1.0, ".1f", lambda b: b.movement_time_s),
    **{f"torque_rms_error_j{j + 1}": ("N·m", 1.0, ".3f", _truth_of(j)) for j in range(7)},
}


def _joint_sd_deg(j: int) -> Callable[[Any], float]:
    def get(b: Any) -> float:
        q = getattr(b, "q_movement_rad", None)
        return float(np.degrees(np.std(q[:, j]))) if q is not None and len(q) > 1 else math.nan

    return get


METRICS["joint_sd_j3"] = ("deg", 1.0, ".2f", _joint_sd_deg(2))
METRICS["joint_sd_j5"] = ("deg", 1.0, ".2f", _joint_sd_deg(4))


def add_metric(name: str, unit: str, scale: float, fmt: str, getter: Callable[[Any], float]) -> None:
    """Register another per-block metric (e.g. the torque error against ground truth)."""
    METRICS[name] = (unit, scale, fmt, getter)


@dataclass
class RepeatSummary:
    """``stats[(subject, arm)][scheme][metric]`` and ``paired[(subject, arm)][metric]`` (B - A);
    ``values[(subject, arm)][scheme][repeat][metric]`` the per-repeat values behind them."""

    stats: dict[tuple[str, str], dict[str, dict[str, Stat]]]
    paired: dict[tuple[str, str], dict[str, Stat]]
    repeats: dict[tuple[str, str], int]
    values: dict[tuple[str, str], dict[str, dict[int, dict[str, float]]]] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"groups": [{"subject": s, "arm": a, "repeats": self.repeats[(s, a)],
                            "schemes": {sc: {m: st.to_dict() for m, st in d.items()}
                                        for sc, d in self.stats[(s, a)].items()},
                            "paired_B_minus_A": {m: st.to_dict() for m, st in self.paired.get((s, a), {}).items()}}
                           for (s, a) in self.stats]}


def summarize(blocks: Sequence[Any]) -> RepeatSummary:
    """Group blocks by (base subject, arm) and scheme; mean/CI per metric; paired B - A per repeat."""
    values: dict[tuple[str, str], dict[str, dict[int, Any]]] = {}
    for b in blocks:
        g = (base_subject(b.subject), b.arm)
        values.setdefault(g, {}).setdefault(b.scheme, {})[repeat_index(b.subject)] = b
    stats, paired, reps, per_rep = {}, {}, {}, {}
    for g, by_scheme in values.items():
        v = per_rep[g] = {sc: {r: {m: spec[3](b) for m, spec in METRICS.items()} for r, b in sorted(by_rep.items())}
                          for sc, by_rep in sorted(by_scheme.items())}
        stats[g] = {sc: {m: mean_ci([x[m] for x in by_rep.values()]) for m in METRICS} for sc, by_rep in v.items()}
        reps[g] = max(len(x) for x in by_scheme.values())
        if "A" in v and "B" in v:
            common = sorted(set(v["A"]) & set(v["B"]))
            paired[g] = {m: mean_ci([v["B"][r][m] - v["A"][r][m] for r in common]) for m in METRICS}
    return RepeatSummary(stats, paired, reps, per_rep)


#: "comparable" for the paper's qualitative statements: B / A within this factor (the paper's own Table II
#: B / A ratios are 0.90-1.04)
COMPARABLE = 1.25


#: "used more": the joint angle's SD at least this factor larger
MORE_USE = 1.05


def _verdict(per_subject: list[bool]) -> bool | str | None:
    """True if every subject shows it, False if none, "partly" otherwise (None: nothing to judge)."""
    if not per_subject:
        return None
    return True if all(per_subject) else (False if not any(per_subject) else "partly")


def _abs_log_ratio(x: float, y: float) -> float:
    return abs(math.log(x / y)) if x > 0 and y > 0 and math.isfinite(x) and math.isfinite(y) else math.nan


def within_factor_two(sim: float, paper: float) -> bool:
    return math.isfinite(sim) and paper > 0 and 0.5 <= sim / paper <= 2.0


def _ratio(x: float, y: float) -> float:
    """x / y, or NaN where y is not a positive finite number (a block without movement)."""
    return x / y if math.isfinite(x) and math.isfinite(y) and y > 0.0 else math.nan


def paper_comparison(summary: RepeatSummary) -> dict[str, Any]:
    """How the simulated means compare with the paper: Table II / III cells within a factor of two, and
    the paper's four qualitative findings, each reproduced or not (``None``: not computable here), with
    the per-subject figures as means and 95 % intervals over the paired repeats, and for a finding not
    reproduced one sentence on why (``why``).

    Table II is compared in the paper's own metric, sqrt(Σ over segments of the segment's mean squared
    distance) (``table2``); the true RMS over all samples (``table2_rms``, 4x smaller with 16 segments)
    is another quantity, counted for information only. Findings (paper section V): (1) task-space error
    comparable between the schemes (Table II): B / A of the RMS error; (2) joint jerk comparable (Fig.
    7b): B / A of the mean over joints of the median abs jerk; (3) scheme B evens out the forearm
    ("lower") and handle power exchange (Table III): abs(ln(handle / forearm)) smaller under B than
    under A; (4) joints 3 and 5 are used less under A than under B (Fig. 6, 7a): B / A of the SD of
    the j3 and of the j5 angle during the movements, both at least :data:`MORE_USE`. Per subject the
    statistic is computed per repeat (paired: both schemes of a repeat share the person's seed) and
    given as mean [95 % CI]; "comparable" is a mean B / A within 1 / :data:`COMPARABLE` ..
    :data:`COMPARABLE` for every subject; (3) and (4) are True for every subject, "partly" for some,
    False for none."""
    cells: dict[str, list[bool]] = {"table2": [], "table2_rms": [], **{f"table3_{s}": [] for s in SENSORS}}
    for (subj, _arm), by_scheme in summary.stats.items():
        for sc, st in by_scheme.items():
            p2 = PAPER_TABLE_II_M.get(subj, {}).get(sc)
            p3 = PAPER_TABLE_III_MW.get(subj, {}).get(sc)
            if p2:
                cells["table2"].append(within_factor_two(st["task_error_sum_of_segment_ms"].mean, p2))
                cells["table2_rms"].append(within_factor_two(st["task_error_rms"].mean, p2))
            if p3:
                for s, pv in zip(SENSORS, p3, strict=True):
                    cells[f"table3_{s}"].append(within_factor_two(st[f"power_{s}"].mean, float(pv)))

    def paired(g: tuple[str, str], fn: Callable[[dict[str, float], dict[str, float]], float]) -> Stat:
        """``fn(A values, B values)`` per repeat present under both schemes, as mean [95 % CI]."""
        v = summary.values.get(g, {})
        if "A" not in v or "B" not in v:
            return Stat(math.nan, math.nan, math.nan, 0)
        reps = sorted(set(v["A"]) & set(v["B"]))
        return mean_ci([fn(v["A"][r], v["B"][r]) for r in reps])

    def even(a: dict[str, float], b: dict[str, float]) -> float:
        """How much more even B is than A: abs(ln(handle / forearm)) under A minus under B."""
        return _abs_log_ratio(a["power_handle"], a["power_forearm"]) - \
            _abs_log_ratio(b["power_handle"], b["power_forearm"])

    per: dict[str, list[tuple[str, Stat]]] = {"error": [], "jerk": [], "even": [], "j3": [], "j5": []}
    even_ab: list[tuple[str, float, float]] = []
    jerk = "jerk_median_mean_over_joints"
    for g in summary.stats:
        subj = g[0]
        if g not in summary.paired:
            continue
        per["error"].append((subj, paired(g, lambda a, b: _ratio(b["task_error_rms"], a["task_error_rms"]))))
        per["jerk"].append((subj, paired(g, lambda a, b: _ratio(b[jerk], a[jerk]))))
        per["even"].append((subj, paired(g, even)))
        per["j3"].append((subj, paired(g, lambda a, b: _ratio(b["joint_sd_j3"], a["joint_sd_j3"]))))
        per["j5"].append((subj, paired(g, lambda a, b: _ratio(b["joint_sd_j5"], a["joint_sd_j5"]))))
        a, b = summary.stats[g]["A"], summary.stats[g]["B"]
        even_ab.append((subj, _abs_log_ratio(a["power_handle"].mean, a["power_forearm"].mean),
                        _abs_log_ratio(b["power_handle"].mean, b["power_forearm"].mean)))

    def ok(xs: list[tuple[str, Stat]]) -> list[tuple[str, Stat]]:
        return [(s, x) for s, x in xs if math.isfinite(x.mean)]

    def comparable(xs: list[tuple[str, Stat]]) -> bool | None:
        xs = ok(xs)  # a block held throughout has no error or jerk: its ratio is NaN and left out
        return None if not xs else all(1.0 / COMPARABLE <= x.mean <= COMPARABLE for _, x in xs)

    def show(xs: list[tuple[str, Stat]], spec: str = ".2f") -> str:
        return "; ".join(f"{s} {x.fmt(spec)}" for s, x in ok(xs)) or "-"

    p_even = [(_abs_log_ratio(p["A"][2], p["A"][1]), _abs_log_ratio(p["B"][2], p["B"][1]))
              for p in PAPER_TABLE_III_MW.values()]
    p_err = [PAPER_TABLE_II_M[s]["B"] / PAPER_TABLE_II_M[s]["A"] for s in PAPER_TABLE_II_M]
    even_ok = _verdict([x.mean > 0.0 for _, x in ok(per["even"])])
    use = [(s, x3, x5) for (s, x3), (_, x5) in zip(per["j3"], per["j5"], strict=True)
           if math.isfinite(x3.mean) and math.isfinite(x5.mean)]
    use_ok = _verdict([x3.mean >= MORE_USE and x5.mean >= MORE_USE for _, x3, x5 in use])
    findings = [
        {"finding": "task-space error comparable between schemes (Table II)",
         "paper": "B / A " + ", ".join(f"{r:.2f}" for r in p_err),
         "simulation": "B / A of the RMS error, mean [95 % CI] over repeats: " + show(per["error"]),
         "reproduced": comparable(per["error"]), "why": WHY_NOT["error"]},
        {"finding": "joint jerk comparable between schemes (Fig. 7b)", "paper": "comparable distributions",
         "simulation": "B / A of the median abs jerk (mean over joints): " + show(per["jerk"]),
         "reproduced": comparable(per["jerk"]), "why": WHY_NOT["jerk"]},
        {"finding": "scheme B evens out forearm and handle power exchange (Table III)",
         "paper": "abs(ln(handle / forearm)) A " + ", ".join(f"{a:.2f}" for a, _ in p_even) + "; B "
         + ", ".join(f"{b:.2f}" for _, b in p_even),
         "simulation": ("abs(ln(handle / forearm)) A " + ", ".join(f"{a:.2f}" for _, a, _ in even_ab) + "; B "
                        + ", ".join(f"{b:.2f}" for _, _, b in even_ab)
                        + "; A minus B (> 0: B more even): " + show(per["even"])) if even_ab else "-",
         "reproduced": even_ok, "why": WHY_NOT["even"]},
        {"finding": "joints 3 and 5 used less under A than under B (Fig. 6, 7a)", "paper": "yes (subject 1 shown)",
         "simulation": "B / A of the angle SD during the movements: j3 " + show(per["j3"]) + "; j5 "
         + show(per["j5"]), "reproduced": use_ok, "why": WHY_NOT["usage"]},
    ]
    for f in findings:
        if f["reproduced"] is True or f["reproduced"] is None:
            f["why"] = ""
    stats = {k: [{"subject": s, **x.to_dict()} for s, x in v] for k, v in per.items()}
    return {"within_factor_two": {k: [sum(v), len(v)] for k, v in cells.items()}, "findings": findings,
            "per_subject": stats}


def render_markdown(summary: RepeatSummary) -> list[str]:
    """Markdown lines: per subject the metrics of each scheme (mean [95 % CI]) and B - A, then the
    paper's Tables II and III beside the simulated means."""
    lines = ["## Repeats: mean [95 % CI] per subject and scheme, paired B - A", ""]
    for (subj, arm), by_scheme in summary.stats.items():
        n = summary.repeats[(subj, arm)]
        schemes = list(by_scheme)
        head = ["metric", "unit", *[f"scheme {s}" for s in schemes]]
        if (subj, arm) in summary.paired:
            head.append("B - A (paired)")
        lines += [f"### {subj}, {arm} arm ({n} repeat{'s' if n != 1 else ''})", "",
                  "| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
        for m, (unit, scale, fmt, _g) in METRICS.items():
            row = [m, unit, *[by_scheme[s][m].fmt(fmt, scale) for s in schemes]]
            if (subj, arm) in summary.paired:
                row.append(summary.paired[(subj, arm)][m].fmt(fmt, scale))
            lines.append("| " + " | ".join(row) + " |")
        lines.append("")
    lines += ["## The paper's Tables II and III beside the simulation", "",
              "Table II in the paper's metric, sqrt(Σ over segments of the segment's mean squared distance); "
              "the true RMS beside it is another quantity (4x smaller with 16 segments), not compared.", "",
              "| subject | scheme | Table II paper (mm) | sim, paper's metric (mm) | sim true RMS (mm) | "
              "Table III paper upper/lower/handle (mW) | sim upper/forearm/handle (mW) |",
              "|---|---|---|---|---|---|---|"]
    for (subj, _arm), by_scheme in summary.stats.items():
        for sc, st in by_scheme.items():
            p2 = PAPER_TABLE_II_M.get(subj, {}).get(sc)
            p3 = PAPER_TABLE_III_MW.get(subj, {}).get(sc)
            lines.append("| " + " | ".join([
                subj, sc, f"{p2 * 1e3:.1f}" if p2 else "-", st["task_error_sum_of_segment_ms"].fmt(".1f", 1e3),
                st["task_error_rms"].fmt(".1f", 1e3),
                "/".join(str(x) for x in p3) if p3 else "-",
                "/".join(st[f"power_{s}"].fmt(".0f") for s in SENSORS)]) + " |")
    lines.append("")
    cmp = paper_comparison(summary)
    w = cmp["within_factor_two"]

    def frac(k: str) -> str:
        return "{}/{}".format(*w[k])

    t3 = [w[f"table3_{s}"] for s in SENSORS]
    lines += [f"Cells within a factor of two of the paper (0.5 <= simulated / paper <= 2): Table II {frac('table2')} "
              f"(the paper's metric; as a true RMS {frac('table2_rms')}, not the paper's quantity); Table III "
              f"{sum(x[0] for x in t3)}/{sum(x[1] for x in t3)}: upper {frac('table3_upper')}, forearm "
              f"{frac('table3_forearm')}, handle {frac('table3_handle')}.", "",
              "### The paper's qualitative findings", "",
              "Each statistic per subject is a mean over the paired repeats with its 95 % interval (none with one "
              "repeat).", "",
              "| finding | paper | simulation | reproduced | why not |", "|---|---|---|---|---|"]
    for f in cmp["findings"]:
        verdict = {True: "yes", False: "**no**", None: "n/a", "partly": "partly"}[f["reproduced"]]
        lines.append(f"| {f['finding']} | {f['paper']} | {f['simulation']} | {verdict} | {f['why'] or '-'} |")
    lines.append("")
    return lines
