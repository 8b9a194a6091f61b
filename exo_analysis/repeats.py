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
from dataclasses import dataclass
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


#: the honest sentence printed under the side-by-side table (docs/report.md has the details)
PAPER_NOTE = (
    "Where the simulation differs from the paper, and why: Table II comes to the paper's range only in the "
    "sqrt(Σ over segments of the segment's mean square) reading, the paper's formula read literally, and only "
    "because one subject parameter, the path curvature of a reach (exo_sim/person.py, via_sd_m), was set to the "
    "paper; every other variability parameter is from the motor-control literature (docs/tuning.md). Table III "
    "is set by the admittance and the task, not by the person: dq = kp Γ̂ makes the power of a move about "
    "Σ_j dq_j² / kp_j, so the shipped kp (chosen on the simulated arm) and the 8 cm target spacing at 3 s per "
    "move fix it; literature-range changes of the subjects (misalignment 5x, co-contraction 2.5x, cuff "
    "stiffness 0.3-3x) move it by 15 % at most, and were not made. The upper-arm cuff, close to the shoulder, "
    "moves least and stays below the paper's values. The paper's subjects also had 5 min of familiarisation "
    "with a real, imperfectly compensated machine, which the simulation does not model.")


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
    """``stats[(subject, arm)][scheme][metric]`` and ``paired[(subject, arm)][metric]`` (B - A)."""

    stats: dict[tuple[str, str], dict[str, dict[str, Stat]]]
    paired: dict[tuple[str, str], dict[str, Stat]]
    repeats: dict[tuple[str, str], int]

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
    stats, paired, reps = {}, {}, {}
    for g, by_scheme in values.items():
        stats[g] = {sc: {m: mean_ci([spec[3](b) for b in by_rep.values()]) for m, spec in METRICS.items()}
                    for sc, by_rep in sorted(by_scheme.items())}
        reps[g] = max(len(v) for v in by_scheme.values())
        if "A" in by_scheme and "B" in by_scheme:
            common = sorted(set(by_scheme["A"]) & set(by_scheme["B"]))
            paired[g] = {m: mean_ci([spec[3](by_scheme["B"][r]) - spec[3](by_scheme["A"][r]) for r in common])
                         for m, spec in METRICS.items()}
    return RepeatSummary(stats, paired, reps)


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
    the paper's four qualitative findings, each reproduced or not (``None``: not computable here).

    Findings (paper section V): (1) task-space error comparable between the schemes (Table II); (2) joint
    jerk comparable (Fig. 7b); (3) scheme B evens out the forearm ("lower") and handle power exchange
    (Table III): abs(ln(handle / forearm)) smaller under B than under A; (4) joints 3 and 5 are used less
    under A than under B (Fig. 6, 7a): the SD of both angles during the movements at least
    :data:`MORE_USE` times larger under B. "Comparable" is a B / A ratio within 1 / :data:`COMPARABLE` ..
    :data:`COMPARABLE` for every subject; (3) and (4) are True for every subject, "partly" for some,
    False for none."""
    cells: dict[str, list[bool]] = {"table2_sum_of_segment_ms": [], "table2_rms": [],
                                    **{f"table3_{s}": [] for s in SENSORS}}
    ratios: dict[str, list[float]] = {"error": [], "jerk": []}
    even: list[tuple[float, float]] = []
    usage: list[tuple[str, float, float, float, float]] = []
    for (subj, _arm), by_scheme in summary.stats.items():
        for sc, st in by_scheme.items():
            p2 = PAPER_TABLE_II_M.get(subj, {}).get(sc)
            p3 = PAPER_TABLE_III_MW.get(subj, {}).get(sc)
            if p2:
                cells["table2_sum_of_segment_ms"].append(within_factor_two(st["task_error_sum_of_segment_ms"].mean, p2))
                cells["table2_rms"].append(within_factor_two(st["task_error_rms"].mean, p2))
            if p3:
                for s, pv in zip(SENSORS, p3, strict=True):
                    cells[f"table3_{s}"].append(within_factor_two(st[f"power_{s}"].mean, float(pv)))
        if "A" in by_scheme and "B" in by_scheme:
            a, b = by_scheme["A"], by_scheme["B"]
            # a block held throughout has no error or jerk: its ratio is NaN and left out (not a crash)
            ratios["error"].append(_ratio(b["task_error_rms"].mean, a["task_error_rms"].mean))
            jerk = "jerk_median_mean_over_joints"
            ratios["jerk"].append(_ratio(b[jerk].mean, a[jerk].mean))
            even.append((_abs_log_ratio(a["power_handle"].mean, a["power_forearm"].mean),
                         _abs_log_ratio(b["power_handle"].mean, b["power_forearm"].mean)))
            usage.append((subj, a["joint_sd_j3"].mean, b["joint_sd_j3"].mean, a["joint_sd_j5"].mean,
                          b["joint_sd_j5"].mean))

    def comparable(r: list[float]) -> bool | None:
        r = [x for x in r if math.isfinite(x)]
        return None if not r else all(1.0 / COMPARABLE <= x <= COMPARABLE for x in r)

    def rng(r: list[float]) -> str:
        r = [x for x in r if math.isfinite(x)]
        return f"B / A {min(r):.2f}-{max(r):.2f}" if r else "-"

    p_even = [(_abs_log_ratio(p["A"][2], p["A"][1]), _abs_log_ratio(p["B"][2], p["B"][1]))
              for p in PAPER_TABLE_III_MW.values()]
    even = [(a, b) for a, b in even if math.isfinite(a) and math.isfinite(b)]
    even_ok = _verdict([b < a for a, b in even])
    use_ok = None
    if usage and all(math.isfinite(x) for u in usage for x in u[1:]):
        use_ok = _verdict([b3 > MORE_USE * a3 and b5 > MORE_USE * a5 for _s, a3, b3, a5, b5 in usage])
    findings = [
        {"finding": "task-space error comparable between schemes (Table II)",
         "paper": "B / A 0.90-1.04", "simulation": rng(ratios["error"]), "reproduced": comparable(ratios["error"])},
        {"finding": "joint jerk comparable between schemes (Fig. 7b)", "paper": "comparable distributions",
         "simulation": rng(ratios["jerk"]) + " (median abs jerk, mean over joints)",
         "reproduced": comparable(ratios["jerk"])},
        {"finding": "scheme B evens out forearm and handle power exchange (Table III)",
         "paper": "abs(ln(handle / forearm)) A " + ", ".join(f"{a:.2f}" for a, _ in p_even) + "; B "
         + ", ".join(f"{b:.2f}" for _, b in p_even),
         "simulation": ("abs(ln(handle / forearm)) A " + ", ".join(f"{a:.2f}" for a, _ in even) + "; B "
                        + ", ".join(f"{b:.2f}" for _, b in even)) if even else "-",
         "reproduced": even_ok},
        {"finding": "joints 3 and 5 used less under A than under B (Fig. 6, 7a)", "paper": "yes (subject 1 shown)",
         "simulation": "; ".join(f"{s}: j3 SD {a3:.1f} / {b3:.1f} deg, j5 {a5:.1f} / {b5:.1f} deg (A / B)"
                                 for s, a3, b3, a5, b5 in usage) or "-",
         "reproduced": use_ok},
    ]
    return {"within_factor_two": {k: [sum(v), len(v)] for k, v in cells.items()}, "findings": findings}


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
              "| subject | scheme | Table II paper (mm) | sim RMS (mm) | sim sqrt(Σ seg. MS) (mm) | "
              "Table III paper upper/lower/handle (mW) | sim upper/forearm/handle (mW) |",
              "|---|---|---|---|---|---|---|"]
    for (subj, _arm), by_scheme in summary.stats.items():
        for sc, st in by_scheme.items():
            p2 = PAPER_TABLE_II_M.get(subj, {}).get(sc)
            p3 = PAPER_TABLE_III_MW.get(subj, {}).get(sc)
            lines.append("| " + " | ".join([
                subj, sc, f"{p2 * 1e3:.1f}" if p2 else "-", st["task_error_rms"].fmt(".1f", 1e3),
                st["task_error_sum_of_segment_ms"].fmt(".1f", 1e3),
                "/".join(str(x) for x in p3) if p3 else "-",
                "/".join(st[f"power_{s}"].fmt(".0f") for s in SENSORS)]) + " |")
    lines.append("")
    cmp = paper_comparison(summary)
    w = cmp["within_factor_two"]

    def frac(k: str) -> str:
        return "{}/{}".format(*w[k])

    lines += [f"Cells within a factor of two of the paper: Table II {frac('table2_sum_of_segment_ms')} in the "
              f"sqrt(Σ segment MS) reading, {frac('table2_rms')} as a true RMS; Table III upper "
              f"{frac('table3_upper')}, forearm {frac('table3_forearm')}, handle {frac('table3_handle')}.", "",
              "### The paper's qualitative findings", "",
              "| finding | paper | simulation | reproduced |", "|---|---|---|---|"]
    for f in cmp["findings"]:
        verdict = {True: "yes", False: "**no**", None: "n/a", "partly": "partly"}[f["reproduced"]]
        lines.append(f"| {f['finding']} | {f['paper']} | {f['simulation']} | {verdict} |")
    lines.append("")
    return lines
