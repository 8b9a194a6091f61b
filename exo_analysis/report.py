"""The paper's report from a trial: Table II (task-space error), Table III (power exchange), the
distributions and trajectories of Fig. 6-9, comfort levels and targets reached.

    trial = load_trial("trial.mcap")
    report = compute_report(trial)            # numbers only
    md = write_report(trial, "out/")          # PNGs + report.md + report.json, returns report.md's path
    print_tables(report)                      # or print_tables(md): reads report.json beside it

Definitions (docs/report.md has the long form):

* Samples are assigned to protocol phases by their ``t_ns`` (the cue beats are on the sample clock).
  "Movement" samples are those of the reach and return phases.
* Tip positions: forward kinematics of the *measured* q with the URDF recorded in the trial (falls
  back to the built-in model).
* Task-space error (Table II): d = minimum distance of each movement sample to its cued straight
  segment (#0 -> #i while reaching, #i -> #0 while returning); the table shows the paper's metric,
  sqrt(Σ_γ mean_i d²_γ,i) (its formula "summed over all segments"; what the paper's Table II is and
  what it is compared with), and beside it the RMS over all movement samples, sqrt(Σ_γ Σ_i d²_γ,i / N)
  (about a quarter of it with 16 segments).
* Power exchange (Table III): P_s = F_s · (J_s(q) dq), F_s the measured wrench [f; τ] and J_s the
  LOCAL Jacobian of sensor s; the table shows mean |P_s| over the movement samples in mW (the paper's
  values are all positive; a signed mean would let pushing and braking cancel). The signed mean is
  reported too.
* Jerk (Fig. 7b): third finite difference of q at the sample rate, per movement phase.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from exo_analysis import metrics
from exo_analysis.segments import Block, Phase, indices_in, segment
from exo_analysis.trial import SensorSeries, Trial
from exo_ul8 import JOINT_NAMES, N_JOINTS, SAGITTAL_M, SENSORS
from exo_ul8.errors import ExoError, RecordingError

log = logging.getLogger(__name__)

#: the trial runner's touch radius (services.trial.protocol.ProtocolTiming.touch_radius_m), used when
#: the recording's trial metadata does not say
DEFAULT_REACH_TOLERANCE_M = 0.02
SENSOR_TITLES = {"upper": "upper", "forearm": "lower (forearm)", "handle": "handle"}


class Kinematics(Protocol):
    """What the report needs of an arm model (:class:`exo_ul8.model.ArmModel` fits)."""

    def tip_position(self, q: np.ndarray) -> np.ndarray: ...

    def sensor_jacobians(self, q: np.ndarray) -> dict[str, np.ndarray]: ...


@dataclass
class TargetResult:
    """One reach (or return) phase: the tip's closest approach to the cued target."""

    target: int
    min_distance_m: float
    reached: bool
    time_to_reach_s: float | None
    phase_duration_s: float
    phase: str = "reach"
    from_target: int = 0
    #: fraction of the phase's joint references in mode "hold" (the arm could not move); NaN: none recorded
    hold_fraction: float = float("nan")


@dataclass
class BlockResult:
    """Every metric of one (subject, scheme, arm), and the series the figures draw."""

    subject: str
    scheme: str
    arm: str
    n_samples: int
    n_movement_samples: int
    movement_time_s: float
    task_error: metrics.TaskSpaceError
    segments: list[tuple[int, int]]
    segment_ends: list[tuple[np.ndarray, np.ndarray]]
    power_mw: dict[str, float]
    power_signed_mw: dict[str, float]
    jerk_rad_s3: np.ndarray
    q_movement_rad: np.ndarray
    comfort: dict[str, np.ndarray]
    n_torque: int
    torque_scheme_mismatch: float
    targets: list[TargetResult]
    t_s: np.ndarray
    q_rad: np.ndarray
    tip_m: np.ndarray
    movement_mask: np.ndarray
    target_positions_m: dict[int, np.ndarray]
    plane: tuple[np.ndarray, np.ndarray, np.ndarray] | None
    #: RMS (7,) N·m of the published Γ̂ against the simulation's ground truth over the movement samples
    #: (exo_analysis.truth); None without ground truth in the recording
    torque_rms_error_nm: np.ndarray | None = None
    #: scheme B's measurement model (``estimator.kalman.model`` of the config recorded at the start:
    #: "paper" or "per_cuff"); None for scheme A or a recording without its config
    kalman_model: str | None = None

    @property
    def key(self) -> tuple[str, str, str]:
        return (self.subject, self.scheme, self.arm)

    def jerk_summary(self) -> dict[str, np.ndarray]:
        return metrics.distribution_summary(np.abs(self.jerk_rad_s3))

    def to_dict(self) -> dict[str, Any]:
        js = self.jerk_summary()
        return {
            "subject": self.subject, "scheme": self.scheme, "arm": self.arm,
            "n_samples": self.n_samples, "n_movement_samples": self.n_movement_samples,
            "movement_time_s": self.movement_time_s,
            "task_space_error_m": _num(self.task_error.rms_m),
            "task_space_error_sum_of_segment_ms_m": _num(self.task_error.sum_of_segment_ms_m),
            "segments": [{"from": a, "to": b, "rms_m": _num(r)}
                         for (a, b), r in zip(self.segments, self.task_error.per_segment_rms_m, strict=True)],
            "power_mean_abs_mw": {s: _num(v) for s, v in self.power_mw.items()},
            "power_mean_signed_mw": {s: _num(v) for s, v in self.power_signed_mw.items()},
            "jerk_abs_median_rad_s3": [_num(x) for x in js["median"]],
            "jerk_abs_p95_rad_s3": [_num(x) for x in js["p95"]],
            "comfort": {k: [_num(x) for x in v] for k, v in self.comfort.items()},
            "n_torque": self.n_torque, "torque_scheme_mismatch": _num(self.torque_scheme_mismatch),
            "targets": [{"phase": t.phase, "from_target": t.from_target, "target": t.target,
                         "min_distance_m": _num(t.min_distance_m), "reached": t.reached,
                         "time_to_reach_s": t.time_to_reach_s, "phase_duration_s": t.phase_duration_s,
                         "hold_fraction": _num(t.hold_fraction)}
                        for t in self.targets],
            "torque_rms_error_vs_truth_nm": (None if self.torque_rms_error_nm is None
                                             else [_num(x) for x in self.torque_rms_error_nm]),
            "kalman_model": self.kalman_model,
        }


@dataclass
class Report:
    source: str
    blocks: list[BlockResult]
    reach_tolerance_m: float
    warnings: list[str] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    figures: dict[tuple[str, str], dict[str, str]] = field(default_factory=dict)

    def groups(self) -> list[tuple[str, str]]:
        """(subject, arm) in order of appearance."""
        out: list[tuple[str, str]] = []
        for b in self.blocks:
            if (b.subject, b.arm) not in out:
                out.append((b.subject, b.arm))
        return out

    def schemes(self) -> list[str]:
        return sorted({b.scheme for b in self.blocks})

    def block(self, subject: str, scheme: str, arm: str) -> BlockResult | None:
        for b in self.blocks:
            if b.key == (subject, scheme, arm):
                return b
        return None

    def to_dict(self) -> dict[str, Any]:
        from exo_analysis.repeats import paper_comparison, summarize

        summary = summarize(self.blocks)
        return {"source": self.source, "reach_tolerance_m": self.reach_tolerance_m, "warnings": self.warnings,
                "repeats": summary.to_dict(), "paper_comparison": paper_comparison(summary),
                "blocks": [b.to_dict() for b in self.blocks],
                "tables": [{"key": k, "title": title, "head": head, "rows": rows}
                           for k, (title, fn) in TABLES.items() for head, rows in [fn(self)]],
                "figures": [{"subject": s, "arm": a, **f} for (s, a), f in self.figures.items()]}


def _num(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


# --------------------------------------------------------------------------------------- compute
def _kinematics(trial: Trial, arm: str, given: Mapping[str, Kinematics] | None, warnings: list[str]) -> Kinematics:
    if given and arm in given:
        return given[arm]
    from exo_ul8.model import ArmModel

    urdf = trial.urdf(arm)
    if urdf:
        try:
            return ArmModel(arm, urdf)
        except ExoError as e:
            warnings.append(f"the recorded {arm}.urdf does not build ({e}); using the built-in model")
    else:
        warnings.append(f"no {arm}.urdf attached to the recording; using the built-in model")
    return ArmModel.load(arm)


def _reach_tolerance(trial: Trial, given: float | None) -> float:
    if given is not None:
        return float(given)
    timing = trial.metadata.get("trial", {}).get("timing")
    if timing:
        try:
            r = float(json.loads(timing)["touch_radius_m"])
            if r > 0:
                return r
        except (ValueError, KeyError, TypeError):
            pass
    return DEFAULT_REACH_TOLERANCE_M


def _sorted(s: SensorSeries) -> SensorSeries:
    order = np.argsort(s.t_ns, kind="stable")
    return s if np.all(order == np.arange(order.size)) else s.select(order)


def _in_arm_frame(p: np.ndarray | None, cue_arm: str, arm: str) -> np.ndarray | None:
    # cues addressed to "both" arms give positions in the right arm's base frame; the left arm's
    # target is the sagittal mirror image (p_L = M p_R, exo_ul8.SAGITTAL_M)
    if p is None or cue_arm == arm or arm == "right":
        return p
    return SAGITTAL_M @ p


def compute_report(trial: Trial, *, kinematics: Mapping[str, Kinematics] | None = None,
                   reach_tolerance_m: float | None = None) -> Report:
    """All metrics of every (subject, scheme, arm) block of ``trial`` (pure given the kinematics)."""
    warnings: list[str] = []
    tol = _reach_tolerance(trial, reach_tolerance_m)
    sensors = {a: _sorted(s) for a, s in trial.sensors.items()}
    end_ns = {a: int(s.t_ns[-1]) for a, s in sensors.items()}
    blocks = segment([e.cue for e in trial.cues], end_ns=end_ns, holds_ns=trial.holds_ns())
    if trial.rejected:
        warnings.append(f"payloads that did not decode were left out: {trial.rejected}")
    if not blocks:
        warnings.append("no protocol cues (exo/trial/cue) in the recording: one block per arm over all samples; "
                        "no task-space error or targets")
        subject = trial.metadata.get("trial", {}).get("subjects") or trial.metadata.get("trial", {}).get("subject")
        for a in sensors:
            tq = trial.torque.get(a)
            scheme = "?"
            if tq is not None and len(tq):
                vals, cnt = np.unique(tq.scheme, return_counts=True)
                scheme = str(vals[np.argmax(cnt)])
            blocks.append(Block(subject or "-", scheme, a, []))
    kin: dict[str, Kinematics] = {}
    results: list[BlockResult] = []
    for blk in blocks:
        arms = [blk.arm] if blk.arm in sensors else (list(sensors) if blk.arm == "both" else [])
        if not arms:
            warnings.append(f"cues for the {blk.arm} arm (subject {blk.subject}, scheme {blk.scheme}) "
                            "but no sensor samples of that arm")
            continue
        for arm in arms:
            if arm not in kin:
                kin[arm] = _kinematics(trial, arm, kinematics, warnings)
            results.append(_block_result(blk, arm, sensors[arm], trial, kin[arm], tol, warnings))
    return Report(str(trial.path), results, tol, warnings, dict(trial.metadata))


def _hold_fraction(trial: Trial, arm: str, start_ns: int, end_ns: int) -> float:
    ref = trial.reference.get(arm)
    if ref is None or not len(ref):
        return float("nan")
    sel = (ref.t_ns >= start_ns) & (ref.t_ns < end_ns)
    return float(np.mean(ref.mode[sel] == "hold")) if sel.any() else float("nan")


def _block_result(blk: Block, arm: str, S: SensorSeries, trial: Trial, kin: Kinematics, tol: float,
                  warnings: list[str]) -> BlockResult:
    movements = blk.movements
    span = blk.span_ns(movements_only=True) or blk.span_ns(movements_only=False)
    sub = S.select(indices_in(S.t_ns, *span)) if span else S
    if not len(sub):
        warnings.append(f"{blk.subject}/{blk.scheme}/{arm}: no sensor samples in the cued phases "
                        "(cues and samples on different clocks, or the recording ends before the block)")
    if span is None:  # no cues at all: every sample counts as movement
        phases: list[tuple[Phase | None, slice]] = [(None, slice(0, len(sub)))]
    else:
        phases = [(p, indices_in(sub.t_ns, p.start_ns, p.end_ns)) for p in movements]
    tip = np.array([kin.tip_position(q) for q in sub.q]).reshape(-1, 3)
    mask = np.zeros(len(sub), dtype=bool)
    for _, sl in phases:
        mask[sl] = True
    tracks: list[metrics.SegmentTrack] = []
    seg_ends: list[tuple[np.ndarray, np.ndarray]] = []
    targets: list[TargetResult] = []
    jerks: list[np.ndarray] = []
    positions: dict[int, np.ndarray] = {}
    for p, sl in phases:
        jerks.append(metrics.joint_jerk(sub.t_ns[sl], sub.q[sl]))
        if p is None:
            continue
        pos = _in_arm_frame(p.position_m, p.arm, arm)
        frm = _in_arm_frame(p.from_position_m, p.arm, arm)
        positions.setdefault(p.target, pos)
        if frm is not None:
            positions.setdefault(p.from_target, frm)
            tracks.append(metrics.SegmentTrack(p.from_target, p.target, frm, pos, tip[sl]))
            seg_ends.append((frm, pos))
        else:
            warnings.append(f"{blk.subject}/{blk.scheme}/{arm}: no position known for target #{p.from_target}; "
                            f"segment #{p.from_target}->#{p.target} left out of the task-space error")
        d, _ = metrics.min_distance_m(tip[sl], pos)
        k = metrics.first_within(tip[sl], pos, tol)
        ttr = float((sub.t_ns[sl][k] - p.start_ns) / 1e9) if k >= 0 else None
        hold = _hold_fraction(trial, arm, p.start_ns, p.end_ns)
        if hold > 0.0:
            warnings.append(f"{blk.subject}/{blk.scheme}/{arm}: the reference was in hold during {hold:.0%} of "
                            f"{p.phase} #{p.from_target}->#{p.target} (see exo/{arm}/status/reference)")
        targets.append(TargetResult(p.target, d, bool(d <= tol), ttr, (p.end_ns - p.start_ns) / 1e9, p.phase,
                                    p.from_target, hold))
    err = metrics.task_space_error(tracks)
    # power exchange through each cuff
    idx = np.nonzero(mask)[0]
    jac = {s: np.zeros((idx.size, 6, N_JOINTS)) for s in SENSORS}
    for n, i in enumerate(idx):
        for s, J in kin.sensor_jacobians(sub.q[i]).items():
            if s in jac:
                jac[s][n] = J
    power = {s: metrics.sensor_power_w(sub.wrench[s][idx], jac[s], sub.dq[idx]) for s in SENSORS}
    power_mw = {s: metrics.mean_abs_power_mw(p) for s, p in power.items()}
    power_signed = {s: float(np.mean(p) * 1e3) if p.size else float("nan") for s, p in power.items()}
    # comfort level (eq. 6) from the torque estimates in the movement phases
    comfort_rows = np.zeros((0, N_JOINTS))
    mismatch = float("nan")
    tq = trial.torque.get(arm)
    if tq is not None and len(tq):
        order = np.argsort(tq.t_ns, kind="stable")
        t_sorted = tq.t_ns[order]
        if span is None:
            sel = order
        else:
            sel = np.concatenate([order[indices_in(t_sorted, p.start_ns, p.end_ns)] for p in movements] or
                                 [np.zeros(0, dtype=np.int64)])
        comfort_rows = tq.comfort[sel]
        if sel.size and blk.scheme in ("A", "B"):
            mismatch = float(np.mean(tq.scheme[sel] != blk.scheme))
            if mismatch > 0.01:
                warnings.append(f"{blk.subject}/{blk.scheme}/{arm}: {mismatch:.0%} of the torque estimates in this "
                                f"block carry another scheme (was the estimator switched?)")
    elif span is not None:
        warnings.append(f"{blk.subject}/{blk.scheme}/{arm}: no torque estimates: no comfort levels")
    plane = None
    pts = np.array(list(positions.values())) if positions else np.zeros((0, 3))
    if pts.shape[0] >= 3:
        try:
            plane = metrics.plane_axes(pts)
        except metrics.MetricError:
            plane = None
    t0 = int(sub.t_ns[0]) if len(sub) else 0
    dt = metrics.uniform_runs(sub.t_ns)[1]
    move_time = float(sum((p.end_ns - p.start_ns) / 1e9 for p in movements)) if movements else (
        float((sub.t_ns[-1] - sub.t_ns[0]) / 1e9) if len(sub) > 1 else 0.0)
    if len(sub) and not math.isnan(dt) and dt > 0.05:
        warnings.append(f"{blk.subject}/{blk.scheme}/{arm}: sample period {dt * 1e3:.0f} ms: jerk is coarse")
    return BlockResult(
        subject=blk.subject, scheme=blk.scheme, arm=arm, n_samples=len(sub), n_movement_samples=int(idx.size),
        movement_time_s=move_time, task_error=err, segments=[(t.from_target, t.to_target) for t in tracks],
        segment_ends=seg_ends, power_mw=power_mw, power_signed_mw=power_signed,
        jerk_rad_s3=np.concatenate(jerks) if jerks else np.zeros((0, N_JOINTS)),
        q_movement_rad=sub.q[mask], comfort=metrics.distribution_summary(comfort_rows),
        n_torque=int(comfort_rows.shape[0]), torque_scheme_mismatch=mismatch, targets=targets,
        t_s=(sub.t_ns - t0) / 1e9, q_rad=sub.q, tip_m=tip, movement_mask=mask, target_positions_m=positions,
        plane=plane, torque_rms_error_nm=_truth_error(trial, arm, sub.t_ns[mask]),
        kalman_model=_kalman_model(trial, arm) if blk.scheme == "B" else None)


def _kalman_model(trial: Trial, arm: str) -> str | None:
    """Scheme B's measurement model in the config recorded at the start (a live change is not seen)."""
    cfg = trial.config(arm) or {}
    kal = cfg.get("estimator", {}).get("kalman", {})
    model = kal.get("model")
    if model is None:
        return None
    if model == "wrench":  # which of the wrench model's variants (docs/tuning.md)
        if int(kal.get("imm_modes", 0) or 0) > 0:
            rate = ", rate" if float(kal.get("imm_rate_tau_s", 0.0) or 0.0) > 0.0 else ""
            return f"wrench (IMM {int(kal['imm_modes'])} modes{rate})"
        if float(kal.get("q_adapt_tau_s", 0.0) or 0.0) > 0.0:
            return "wrench (adaptive Q)"
        if int(kal.get("wrench_order", 1) or 1) == 2:
            return "wrench (order 2)"
    return str(model)


def _truth_error(trial: Trial, arm: str, at_t_ns: np.ndarray) -> np.ndarray | None:
    tr, tq = trial.truth.get(arm), trial.torque.get(arm)
    if tr is None or tq is None or not len(tr) or not len(tq):
        return None
    from exo_analysis.truth import torque_rms_error

    err, n = torque_rms_error(tr.t_ns, tr.gamma, tq.t_ns, tq.gamma, at_t_ns)
    return err if n else None


# --------------------------------------------------------------------------------------- tables
def _f(x: float | None, fmt: str) -> str:
    return "n/a" if x is None or not math.isfinite(x) else format(x, fmt)


def table_ii(report: Report) -> tuple[list[str], list[list[str]]]:
    """Table II: task-space error (m) per subject (and arm) and scheme, in the paper's metric
    (sqrt of the sum over segments of each segment's mean squared distance) and as a true RMS."""
    schemes = report.schemes()
    head = ["subject", "arm", *[f"scheme {s} {k} (m)" for s in schemes for k in ("paper's metric", "RMS")]]
    rows = []
    for subj, arm in report.groups():
        row = [subj, arm]
        for sc in schemes:
            b = report.block(subj, sc, arm)
            row += [_f(b.task_error.sum_of_segment_ms_m, ".4f"), _f(b.task_error.rms_m, ".4f")] if b else ["", ""]
        rows.append(row)
    return head, rows


def table_iii(report: Report) -> tuple[list[str], list[list[str]]]:
    """Table III: mean |power| (mW) per sensor, per subject (and arm) and scheme."""
    schemes = report.schemes()
    head = ["subject", "arm", *[f"{sc}: {SENSOR_TITLES[s]} (mW)" for sc in schemes for s in SENSORS]]
    rows = []
    for subj, arm in report.groups():
        row = [subj, arm]
        for sc in schemes:
            b = report.block(subj, sc, arm)
            row += [_f(b.power_mw[s], ".0f") if b else "" for s in SENSORS]
        rows.append(row)
    return head, rows


def table_targets(report: Report) -> tuple[list[str], list[list[str]]]:
    head = ["subject", "arm", "scheme", "targets reached", "back at #0", "mean min. distance (m)",
            "mean time to reach (s)", "movement time (s)", "missed"]
    rows = []
    for b in report.blocks:
        reach = [t for t in b.targets if t.phase == "reach"]
        back = [t for t in b.targets if t.phase == "return"]
        dmin = float(np.mean([t.min_distance_m for t in reach])) if reach else float("nan")
        ttr = [t.time_to_reach_s for t in reach if t.time_to_reach_s is not None]
        missed = ", ".join(f"#{t.from_target}->#{t.target} ({t.min_distance_m * 100:.1f} cm"
                           + (f", {t.hold_fraction:.0%} in hold)" if t.hold_fraction > 0 else ")")
                           for t in b.targets if not t.reached)
        rows.append([b.subject, b.arm, b.scheme, f"{sum(t.reached for t in reach)}/{len(reach)}",
                     f"{sum(t.reached for t in back)}/{len(back)}", _f(dmin, ".4f"),
                     _f(float(np.mean(ttr)) if ttr else float("nan"), ".2f"), _f(b.movement_time_s, ".1f"),
                     missed or "-"])
    return head, rows


def table_comfort(report: Report) -> tuple[list[str], list[list[str]]]:
    head = ["subject", "arm", "scheme", "stat", *JOINT_NAMES]
    rows = []
    for b in report.blocks:
        for stat in ("mean", "p5", "min"):
            rows.append([b.subject, b.arm, b.scheme, stat, *[_f(x, ".3f") for x in b.comfort[stat]]])
    return head, rows


def table_jerk(report: Report) -> tuple[list[str], list[list[str]]]:
    head = ["subject", "arm", "scheme", "stat", *JOINT_NAMES]
    rows = []
    for b in report.blocks:
        js = b.jerk_summary()
        for stat in ("median", "p95"):
            rows.append([b.subject, b.arm, b.scheme, stat, *[_f(x, ".2f") for x in js[stat]]])
    return head, rows


def table_segment_error(report: Report) -> tuple[list[str], list[list[str]]]:
    head = ["subject", "arm", "scheme", "RMS (m)", "sqrt(Σ segment MS) (m)", "samples", "worst segment"]
    rows = []
    for b in report.blocks:
        e = b.task_error
        worst = ""
        if e.per_segment_rms_m and any(math.isfinite(x) for x in e.per_segment_rms_m):
            k = int(np.nanargmax(np.array(e.per_segment_rms_m)))
            worst = f"#{b.segments[k][0]}->#{b.segments[k][1]} {e.per_segment_rms_m[k]:.4f} m"
        rows.append([b.subject, b.arm, b.scheme, _f(e.rms_m, ".4f"), _f(e.sum_of_segment_ms_m, ".4f"),
                     str(e.n_samples), worst])
    return head, rows


def table_truth(report: Report) -> tuple[list[str], list[list[str]]]:
    """RMS error of the published torque estimate against the simulation's ground truth, per joint."""
    head = ["subject", "arm", "scheme", "B model", *[f"j{j + 1} (N·m)" for j in range(N_JOINTS)]]
    rows = []
    for b in report.blocks:
        e = b.torque_rms_error_nm
        rows.append([b.subject, b.arm, b.scheme, b.kalman_model or "-",
                     *(["n/a"] * N_JOINTS if e is None else [_f(x, ".3f") for x in e])])
    return head, rows


TABLES = {
    "table2": ("Table II - task-space error (distance to the reference segments)", table_ii),
    "table3": ("Table III - mean power exchange |F·v| per sensor", table_iii),
    "targets": ("Targets reached", table_targets),
    "segments": ("Task-space error, both readings of the formula", table_segment_error),
    "comfort": ("Comfort level cl_j = 1 - |τ_j|/τ_j,max during reach/return", table_comfort),
    "jerk": ("Joint jerk |d³q/dt³| (rad/s³) during reach/return", table_jerk),
    "truth": ("Torque estimate against ground truth: RMS of Γ̂ - Γ per joint (simulation only)", table_truth),
}


def _md_table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    out = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)


# --------------------------------------------------------------------------------------- output
def _safe(s: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in s) or "_"


_FIGURE_TEXT = {
    "fig6_joint_trajectories": "Joint angles of the seven joints over the reach/return part of each scheme "
    "(paper Fig. 6): which joints each scheme lets the subject use for the same task.",
    "fig7a_joint_positions": "Distribution of each joint's angle during reach/return, scheme A beside B "
    "(paper Fig. 7a): joint-usage preference.",
    "fig7b_joint_jerk": "Distribution of each joint's jerk (third finite difference of q at the sample rate) during "
    "reach/return (paper Fig. 7b): smoothness of the admittance response; boxes are quartiles, whiskers 1.5 IQR.",
    "fig8_task_space": "Tip position (x anterior, y left, z up; arm base frame) over time (paper Fig. 8); dotted "
    "lines are the target coordinates.",
    "fig9_tip_path": "Tip path projected into the plane of the target matrix with the reference segments #0 -> #i "
    "(paper Fig. 9): the deviations that Table II condenses.",
}


def write_report(trial: Trial, out_dir: str | Path, *, report: Report | None = None,
                 kinematics: Mapping[str, Kinematics] | None = None, dpi: int = 110) -> Path:
    """Write the figures (PNG), ``report.md`` and ``report.json`` into ``out_dir``; return report.md's path."""
    from exo_analysis import figures as F

    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RecordingError(f"cannot create report directory {str(out)!r}: {e}") from None
    rep = report if report is not None else compute_report(trial, kinematics=kinematics)
    for subj, arm in rep.groups():
        blocks = [b for b in rep.blocks if (b.subject, b.arm) == (subj, arm)]
        names = {}
        for name, (fn, _label) in F.FIGURES.items():
            fig = fn(blocks)
            path = out / f"{name}_{_safe(subj)}_{arm}.png"
            F.save(fig, path, dpi=dpi)
            names[name] = path.name
        rep.figures[(subj, arm)] = names
    md = out / "report.md"
    md.write_text(render_markdown(rep))
    (out / "report.json").write_text(json.dumps(rep.to_dict(), indent=1))
    return md


def render_markdown(rep: Report) -> str:
    trial_md = rep.metadata.get("trial", {})
    lines = [f"# Trial report: {trial_md.get('trial', Path(rep.source).stem)}", "",
             f"Recording: `{rep.source}`"]
    if trial_md:
        lines += ["", "Trial metadata: " + ", ".join(f"{k} = `{v}`" for k, v in sorted(trial_md.items())
                                                    if k != "timing")]
    lines += ["", "Definitions and their relation to the paper are in `docs/report.md`.", ""]
    explain = {
        "table2": "Minimum distance of every reach/return sample to the cued straight segment (#0 -> #i, then "
        "#i -> #0), from forward kinematics of the measured joint angles. \"paper's metric\": the paper's formula "
        "sqrt(Σ_γ (d²_γ,1 + ... + d²_γ,n) / n), the square root of the sum over the 16 segments of each segment's "
        "mean squared distance, which is what the paper's Table II (0.06-0.12 m) reports and what it is compared "
        "with; \"RMS\": the RMS over all samples, about a quarter of it with 16 segments.",
        "table3": "Mean over the reach/return samples of |P_s|, P_s = F_s · v_s, the measured cuff wrench "
        "[f; τ] dotted with the sensor frame's twist J_s(q) dq (both in the sensor frame); paper Table III "
        "(\"Lower\" is the forearm sensor). Lower is more transparent.",
        "targets": f"A target counts as reached when the tip came within {rep.reach_tolerance_m * 100:.1f} cm of it "
        "during its reach phase (Algorithm 1's \"touched\"), and the return as done when the tip came back within "
        "that distance of #0; distances and times to reach (from the cue's beat) are of the reach phases.",
        "segments": "Per block, the two quantities of Table II (the paper's metric sqrt(Σ over segments of each "
        "segment's mean squared distance), and the RMS over all samples) with the sample count; the worst segment "
        "helps to spot a miss.",
        "comfort": "Comfort level of eq. 6 from the estimator's TorqueEstimate.comfort during reach/return: 1 is no "
        "effort, 0 is the joint's Table I strength; p5 is the 5th percentile.",
        "jerk": "Median and 95th percentile of |jerk| per joint, the numbers behind Fig. 7(b).",
        "truth": "RMS over the reach/return samples of the published Γ̂ minus the true joint torque the simulated "
        "person applied (Σ_s J_s^T F_s of the noise-free cuff wrenches, exo/{arm}/truth); n/a for a recording "
        "without ground truth (hardware). Scheme A weighs the sensors' contributions (eq. 4) and scheme B's paper "
        "model (eq. 10) takes each cuff's contribution as a measurement of the whole torque, so there part of the "
        "error is the model, not noise: the human's torque is shared between the cuffs. Scheme B's per_cuff model "
        "(estimator.kalman.model, docs/tuning.md) filters each cuff's contribution and sums them. \"B model\" is "
        "the model in the config recorded at the start.",
    }
    for key, (title, fn) in TABLES.items():
        head, rows = fn(rep)
        lines += [f"## {title}", "", _md_table(head, rows), "", explain[key], ""]
    from exo_analysis import repeats

    lines += repeats.render_markdown(repeats.summarize(rep.blocks))
    lines += [repeats.PAPER_NOTE, ""]
    from exo_analysis.figures import FIGURES

    lines += ["## Figures", ""]
    for (subj, arm), names in rep.figures.items():
        lines += [f"### Subject {subj}, {arm} arm", ""]
        for name, fname in names.items():
            label = FIGURES[name][1]
            lines += [f"![{label} subject {subj}]({fname})", "", f"*{label}.* {_FIGURE_TEXT[name]}", ""]
    if rep.warnings:
        lines += ["## Warnings", ""] + [f"- {w}" for w in rep.warnings] + [""]
    return "\n".join(lines)


def print_tables(report: Report | str | Path, console: Any = None, file: Any = None) -> None:
    """Print the tables: rich on a terminal, plain Markdown (every digit of every cell) when piped
    (:func:`exo_runtime.cli.print_table`). ``report``: a :class:`Report`, or the path of a written
    report.md (or its directory): the tables are then read from the report.json beside it."""
    import sys

    from exo_runtime.cli import print_table

    if isinstance(report, Report):
        tables = [(title, *fn(report)) for title, fn in TABLES.values()]
        warns = report.warnings
    else:
        p = Path(report)
        js = (p if p.is_dir() else p.parent) / "report.json"
        if not js.is_file():
            raise RecordingError(f"no report.json beside {str(p)!r}: write the report first")
        d = json.loads(js.read_text())
        tables = [(t["title"], t["head"], t["rows"]) for t in d.get("tables", [])]
        warns = d.get("warnings", [])
    out = file or sys.stdout
    for title, head, rows in tables:
        print_table(head, rows, title, console=console, file=out,
                    right=lambda h: h not in ("subject", "arm", "scheme", "stat"))
    for w in warns:
        if console is not None:
            console.print(f"[yellow]warning:[/] {w}")
        else:
            print(f"warning: {w}", file=out)
