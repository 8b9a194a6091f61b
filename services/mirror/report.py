"""The mirror session's report from its recording (``trials/<id>/mirror.mcap``).

    rec = load_mirror_recording("trials/x/mirror.mcap")
    rep = compute_mirror_report(rec)               # numbers (a JSON-able dict)
    write_mirror_report(rec, "trials/x")           # mirror_report.md, mirror_report.json, figures

Definitions (docs/mirror.md has the long form):

* **Tracking window**: the follower's samples from its engagement (the reference's Status
  ``mirror_engaged``; failing that the first reference within ``mirror.engage_tolerance`` of its target)
  to the end of the mirror mode, excluding every cycle whose reference is not ``mirror``.
* **Simultaneous** comparison: each follower sample is compared with the leader's pose *at the same
  sample time* (mirror mode requires both arms' ``t_ns`` on one clock: simulation time, or the host's
  monotonic clock), the leader's q interpolated at the follower sample's ``t_ns``. Joint-space error
  e_q = q_follower - map(q_leader) (the model joint map, :class:`services.mirror.core.JointMap`);
  task-space error |p_follower - M p_leader| with p the tip by forward kinematics of the measured q and
  M the sagittal reflection. Both include the whole leader -> follower delay in sample time (the
  follower uses the leader's sample of its own cycle or the one before, then its drives follow).
* **Latency**: for each follower reference in mode ``mirror``, the MirrorTarget it used is the newest
  one sampled no later than the follower's sample (the follower's sample-time join) among those the
  recorder logged before that reference (the target reaches the reference service and the recorder
  over the same router, and the reference is published after it used the target, so it is logged
  later; exact up to a target that lands at the reference during its ~0.1 ms computation). Its
  ``seq`` is the leader sample's: latency = log time of the follower reference - log time of that
  leader sensor sample (wall clock, ms); also in sample-clock terms, ``t_ns`` of the follower reference
  - ``t_ns`` of the leader sample (cycles). The **clock skew** row compares the two arms' sample
  clocks at the same recorder log time: near 0 when the simulation keeps its pace.
* **Limits**: every recorded follower reference against the follower's recorded config: q_ref within
  [q_min, q_max], |dq_ref| <= dq_max, and |dq_ref[k] - dq_ref[k-1]| <= ddq_max Δt between consecutive
  non-hold references (a hold is the brakes: dq_ref = 0 at once, by design).
* **Engagement**: from the first ``mirror`` reference to engagement: its duration, the peak |dq_ref| and
  the peak measured |dq| relative to dq_max.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from exo_analysis.recording import iter_decoded
from exo_analysis.recording import metadata as recording_metadata
from exo_ul8 import ARMS, N_JOINTS, SAGITTAL_M, keys
from exo_ul8.config import parse_config
from exo_ul8.errors import RecordingError
from exo_ul8.messages import Cue, Status
from exo_ul8.model import ArmModel
from services.mirror.core import JointMap, other_arm

log = logging.getLogger(__name__)

REPORT_MD = "mirror_report.md"
REPORT_JSON = "mirror_report.json"


# ------------------------------------------------------------------------------------------- loading
@dataclass
class Series:
    """Columns of one stream in log-time order: ``seq``, ``t_ns``, ``log_ns`` (N,) int64 and named arrays."""

    seq: np.ndarray
    t_ns: np.ndarray
    log_ns: np.ndarray
    cols: dict[str, np.ndarray]

    def __len__(self) -> int:
        return int(self.seq.size)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.cols[name]


def _series(items: list[tuple[int, Any]], cols: dict[str, Any]) -> Series:
    msgs = [m for _, m in items]
    out = {}
    for name, get in cols.items():
        vals = [get(m) for m in msgs]
        out[name] = np.array(vals) if vals else np.zeros((0, N_JOINTS))
    return Series(np.array([m.seq for m in msgs], dtype=np.int64), np.array([m.t_ns for m in msgs], dtype=np.int64),
                  np.array([t for t, _ in items], dtype=np.int64), out)


@dataclass
class MirrorRecording:
    path: Path
    leader: str
    follower: str
    sensors: dict[str, Series]
    refs: dict[str, Series]
    targets: Series
    statuses: list[tuple[int, Status]] = field(default_factory=list)
    cues: list[tuple[int, Cue]] = field(default_factory=list)
    configs: dict[str, dict] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)


def load_mirror_recording(path: str | Path, leader: str | None = None) -> MirrorRecording:
    """Decode what the report needs (RecordingError if there is no mirror traffic)."""
    p = Path(path)
    topics = [keys.sensors(a) for a in ARMS] + [keys.reference(a) for a in ARMS] + [keys.mirror(a) for a in ARMS]
    topics += [keys.status(a, svc) for a in ARMS for svc in ("reference", "sensor_io")] + [keys.CUE]
    raw: dict[str, list[tuple[int, Any]]] = {t: [] for t in topics}
    statuses: list[tuple[int, Status]] = []
    cues: list[tuple[int, Cue]] = []
    for topic, msg, log_ns in iter_decoded(p, topics):
        if isinstance(msg, Status):
            statuses.append((log_ns, msg))
        elif isinstance(msg, Cue):
            cues.append((log_ns, msg))
        elif keys.parse(topic)[0] == getattr(msg, "arm", None):
            raw[topic].append((log_ns, msg))
    metadata: dict[str, dict[str, str]] = {}
    try:
        metadata = recording_metadata(p)
    except RecordingError as e:  # a recovered file may lack its summary: metadata is optional here
        log.warning("%s", e)
    configs = {}
    for a in ARMS:
        md = metadata.get(f"config/{a}")
        if md and "json" in md:
            configs[a] = json.loads(md["json"])
    if leader is None:
        sources = {m.source_arm for a in ARMS for _, m in raw[keys.mirror(a)]}
        if len(sources) == 1:
            leader = sources.pop()
        elif configs:
            leader = next(iter(configs.values())).get("mirror", {}).get("leader")
    if leader not in ARMS:
        raise RecordingError(f"{str(p)!r}: cannot tell the leader arm (no MirrorTarget, no config); pass leader=")
    follower = other_arm(leader)
    vec = {"q": lambda m: m.q, "dq": lambda m: m.dq}
    sensors = {a: _series(raw[keys.sensors(a)], vec) for a in ARMS}
    refs = {a: _series(raw[keys.reference(a)], {"mode": lambda m: m.mode, "q_ref": lambda m: m.q_ref,
                                                 "dq_ref": lambda m: m.dq_ref, "limited": lambda m: m.limited})
            for a in ARMS}
    targets = _series(raw[keys.mirror(follower)], {**vec, "clipped": lambda m: m.clipped})
    if not len(targets):
        raise RecordingError(f"{str(p)!r}: no MirrorTarget on {keys.mirror(follower)}")
    if not len(sensors[leader]) or not len(refs[follower]):
        raise RecordingError(f"{str(p)!r}: no leader sensor samples or no follower references")
    statuses = [(t, s) for t, s in statuses if s.arm == follower]
    return MirrorRecording(p, leader, follower, sensors, refs, targets, statuses, cues, configs, metadata)


# ------------------------------------------------------------------------------------------- analysis
def associate_targets(target_log_ns: np.ndarray, target_t_ns: np.ndarray, ref_log_ns: np.ndarray,
                      ref_t_ns: np.ndarray) -> np.ndarray:
    """Per reference, the index of the newest target logged before it whose sample time is not after the
    reference's (-1 if none); targets in log-time order."""
    out = np.searchsorted(target_log_ns, ref_log_ns, side="left") - 1
    for i in range(out.size):
        j = out[i]
        while j >= 0 and target_t_ns[j] > ref_t_ns[i]:
            j -= 1
        out[i] = j
    return out


def interpolate_at(log_ns: np.ndarray, values: np.ndarray, at_ns: np.ndarray) -> np.ndarray:
    """``values`` (N, k) sampled at ``log_ns`` (sorted), linearly interpolated at ``at_ns`` (clamped)."""
    x = (log_ns - log_ns[0]).astype(np.float64)
    xa = (at_ns - log_ns[0]).astype(np.float64)
    return np.stack([np.interp(xa, x, values[:, j]) for j in range(values.shape[1])], axis=1)


def _limits(cfg: dict | None, arm: str) -> dict[str, Any]:
    dep = parse_config({arm: cfg} if cfg else {})
    c = dep.arm(arm)
    return {k: np.asarray(c[f"limits.{k}"], dtype=float) for k in ("q_min", "q_max", "dq_max", "ddq_max")} | {
        "dt": c.dt, "engage_tolerance": float(c["mirror.engage_tolerance"]), "assist": float(c["mirror.assist"]),
        "stale_cycles": int(c["watchdog.stale_cycles"]), "rate_hz": float(c["loop.rate_hz"]),
        "max_discrepancy": float(c["mirror.max_discrepancy"])}


def _pct(x: np.ndarray) -> dict[str, float | None]:
    if x.size == 0:
        return {"n": 0, "p50": None, "p99": None, "max": None, "mean": None}
    return {"n": int(x.size), "p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99)),
            "max": float(x.max()), "mean": float(x.mean())}


def _rms(x: np.ndarray, axis: int | None = None) -> Any:
    return np.sqrt(np.mean(np.square(x), axis=axis)) if x.size else math.nan


def compute_mirror_report(rec: MirrorRecording) -> dict[str, Any]:
    """Every number of the report (module docstring), plus the arrays the figures need under ``_arrays``."""
    L, F = rec.leader, rec.follower
    lim = _limits(rec.configs.get(F), F)
    jmap = JointMap.from_model()
    models = {a: ArmModel.load(a) for a in (L, F)}
    ls, fs, fr, tg = rec.sensors[L], rec.sensors[F], rec.refs[F], rec.targets
    ref_by_seq = {int(s): i for i, s in enumerate(fr.seq)}
    mirror_ref = fr["mode"] == "mirror"
    if not mirror_ref.any():
        raise RecordingError(f"{str(rec.path)!r}: the {F} arm never ran in mode 'mirror'")
    # engagement
    i_first = int(np.argmax(mirror_ref))
    t_first_log = int(fr.log_ns[i_first])
    # engagements: changes of the follower reference's Status to mirror_engaged (Status repeats every
    # second). The session re-arms an engagement that the follower's sensor_io refused: the last one is
    # the one that stood (tracking is measured from it; the ramp figures below are of the first ramp)
    ref_st = [(t, s) for t, s in rec.statuses if s.service == "reference"]
    engaged_logs = [t for (t, s), (_t0, prev) in zip(ref_st[1:], ref_st[:-1], strict=True)
                    if s.code == "mirror_engaged" and prev.code != "mirror_engaged" and t >= t_first_log]
    used = associate_targets(tg.log_ns, tg.t_ns, fr.log_ns, fr.t_ns)
    if engaged_logs:
        t_engaged_log = engaged_logs[-1]
        i_eng = int(np.searchsorted(fr.log_ns, t_engaged_log))
        i_eng = min(i_eng, len(fr) - 1)
    else:
        ok = mirror_ref & (used >= 0)
        err = np.full(len(fr), np.inf)
        err[ok] = np.abs(tg["q"][used[ok]] - fr["q_ref"][ok]).max(axis=1)
        cand = np.nonzero((err <= lim["engage_tolerance"]) & (np.arange(len(fr)) >= i_first))[0]
        i_eng = int(cand[0]) if cand.size else len(fr) - 1
    # tracking window: follower samples whose reference is 'mirror', from engagement on
    f_ref_idx = np.array([ref_by_seq.get(int(s), -1) for s in fs.seq])
    in_win = (f_ref_idx >= i_eng) & (f_ref_idx >= 0)
    in_win[in_win] = mirror_ref[f_ref_idx[in_win]]
    order = np.argsort(ls.t_ns, kind="stable")
    l_t, l_q = ls.t_ns[order], ls["q"][order]
    idx = np.nonzero(in_win)[0]
    q_f = fs["q"][idx]
    q_l = interpolate_at(l_t, l_q, fs.t_ns[idx]) if idx.size else np.zeros((0, N_JOINTS))
    q_l_mapped = np.array([jmap.to_follower(L, q) for q in q_l]) if idx.size else q_l
    e_q = q_f - q_l_mapped
    tip_f = np.array([models[F].tip_position(q) for q in q_f]) if idx.size else np.zeros((0, 3))
    tip_l = np.array([models[L].tip_position(q) for q in q_l]) if idx.size else np.zeros((0, 3))
    tip_f_reflected = tip_f @ SAGITTAL_M.T
    e_tip = np.linalg.norm(tip_f_reflected - tip_l, axis=1) if idx.size else np.zeros(0)
    t0 = int(ls.t_ns.min()) if len(ls) else 0
    t_win_s = (fs.t_ns[idx] - t0) * 1e-9
    # latency
    sel = mirror_ref & (used >= 0)
    l_by_seq = {int(s): i for i, s in enumerate(ls.seq)}
    lat_ms, lat_cycles, age = [], [], []
    for i in np.nonzero(sel)[0]:
        seq = int(tg.seq[used[i]])
        j = l_by_seq.get(seq)
        if j is None:
            continue
        lat_ms.append((int(fr.log_ns[i]) - int(ls.log_ns[j])) / 1e6)
        lat_cycles.append((int(fr.t_ns[i]) - int(ls.t_ns[j])) * 1e-9 * lim["rate_hz"])
        age.append(int(fr.seq[i]) - seq)
    lat_ms_a, lat_cyc_a = np.array(lat_ms), np.array(lat_cycles)
    # limits of every follower reference
    tol = 1e-9
    q_ref, dq_ref = fr["q_ref"], fr["dq_ref"]
    pos_ok = bool(((q_ref >= lim["q_min"] - tol) & (q_ref <= lim["q_max"] + tol)).all())
    vel_ratio = float((np.abs(dq_ref) / lim["dq_max"]).max()) if len(fr) else 0.0
    consecutive = (np.diff(fr.seq) == 1) & (fr["mode"][1:] != "hold") & (fr["mode"][:-1] != "hold")
    acc = np.abs(np.diff(dq_ref, axis=0))[consecutive] / (lim["ddq_max"] * lim["dt"]) if len(fr) > 1 else np.zeros(0)
    acc_ratio = float(acc.max()) if acc.size else 0.0
    # engagement
    eng = slice(i_first, i_eng + 1)
    eng_seqs = set(int(s) for s in fr.seq[eng])
    eng_meas = np.array([fs["dq"][k] for k, s in enumerate(fs.seq) if int(s) in eng_seqs]) if eng_seqs else None
    engagement = {
        "duration_s": float((fr.t_ns[i_eng] - fr.t_ns[i_first]) * 1e-9),
        "peak_dq_ref_over_dq_max": float((np.abs(dq_ref[eng]) / lim["dq_max"]).max()),
        "peak_dq_measured_over_dq_max": (float((np.abs(eng_meas) / lim["dq_max"]).max())
                                         if eng_meas is not None and eng_meas.size else None),
        "start_error_rad": (float(np.abs(tg["q"][used[i_first]] - q_ref[i_first]).max())
                            if used[i_first] >= 0 else None),
        "by_status": bool(engaged_logs),
    }
    # sample-clock skew between the arms at the same log time (sim: both clocks should agree)
    lo = np.argsort(ls.log_ns, kind="stable")
    skew = (interpolate_at(ls.log_ns[lo], ls.t_ns[lo][:, None].astype(float), fs.log_ns[idx])[:, 0] - fs.t_ns[idx]) \
        if idx.size else np.zeros(0)
    # the follower's holds once it ran in mirror mode, per service (deduplicated); sensor_io's
    # ``reference_hold`` only follows the reference's own hold
    holds: list[tuple[int, str, str, str]] = []
    for t, st in rec.statuses:
        if st.state not in ("hold", "fault") or t < t_first_log or st.code == "reference_hold":
            continue
        if not any(h[1:] == (st.service, st.code, st.detail) for h in holds[-2:]):
            holds.append((t, st.service, st.code, st.detail))
    rep: dict[str, Any] = {
        "recording": str(rec.path), "leader": L, "follower": F, "assist": lim["assist"],
        "rate_hz": lim["rate_hz"],
        "cycles": {"leader_samples": len(ls), "follower_references": len(fr),
                   "mirror_references": int(mirror_ref.sum()), "tracking_samples": int(idx.size),
                   "targets": len(tg), "targets_clipped": int(tg["clipped"].any(axis=1).sum()) if len(tg) else 0},
        "tracking": {
            "joint_rms_deg": np.degrees(_rms(e_q, axis=0)).tolist() if idx.size else None,
            "joint_max_deg": np.degrees(np.abs(e_q).max(axis=0)).tolist() if idx.size else None,
            "joint_rms_all_deg": float(np.degrees(_rms(e_q))) if idx.size else None,
            "tip_rms_mm": float(1e3 * _rms(e_tip)) if idx.size else None,
            "tip_max_mm": float(1e3 * e_tip.max()) if idx.size else None,
            "tip_p99_mm": float(1e3 * np.percentile(e_tip, 99)) if idx.size else None,
        },
        "latency_ms": _pct(lat_ms_a),
        "latency_sample_clock_cycles": _pct(lat_cyc_a),
        "target_age_cycles": _pct(np.array(age, dtype=float)),
        "limits": {"position_ok": pos_ok, "peak_dq_ref_over_dq_max": vel_ratio,
                   "peak_ddq_ref_over_ddq_max": acc_ratio,
                   "all_ok": pos_ok and vel_ratio <= 1.0 + 1e-9 and acc_ratio <= 1.0 + 1e-6},
        "engagement": engagement,
        "clock_skew_ms": _pct(np.abs(skew) / 1e6),
        "follower_holds": [{"service": svc, "code": c, "detail": d} for _t, svc, c, d in holds],
    }
    rep["_arrays"] = {"t_s": t_win_s, "e_q_deg": np.degrees(e_q), "e_tip_mm": 1e3 * e_tip, "tip_leader": tip_l,
                      "tip_follower_reflected": tip_f_reflected, "latency_ms": lat_ms_a}
    return rep


# ------------------------------------------------------------------------------------------- output
def _figures(rep: dict[str, Any], out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from exo_ul8.protocol import target_positions

    a = rep["_arrays"]
    names = []
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for j in range(N_JOINTS):
        ax1.plot(a["t_s"], a["e_q_deg"][:, j], lw=0.8, label=f"j{j + 1}")
    ax1.set_ylabel("q_follower - map(q_leader) (deg)")
    ax1.legend(ncol=7, fontsize=7, loc="upper right")
    ax1.set_title(f"mirror tracking, {rep['leader']} leads, {rep['follower']} follows "
                  f"(joint RMS {rep['tracking']['joint_rms_all_deg'] or 0:.3f} deg)")
    ax2.plot(a["t_s"], a["e_tip_mm"], lw=0.8, color="k")
    ax2.axhline(rep["tracking"]["tip_rms_mm"] or 0.0, color="r", ls="--", lw=0.8,
                label=f"RMS {rep['tracking']['tip_rms_mm'] or 0:.2f} mm")
    ax2.set_ylabel("|p_follower (reflected) - p_leader| (mm)")
    ax2.set_xlabel("leader sample time (s)")
    ax2.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(out / "mirror_tracking.png", dpi=110)
    plt.close(fig)
    names.append("mirror_tracking.png")

    fig, ax = plt.subplots(figsize=(6, 6))
    tl, tf = a["tip_leader"], a["tip_follower_reflected"]
    if len(tl):
        ax.plot(tl[:, 1], tl[:, 2], lw=1.5, label=f"leader tip ({rep['leader']})")
        ax.plot(tf[:, 1], tf[:, 2], lw=1.0, ls="--", label=f"follower tip ({rep['follower']}), reflected")
    tp = target_positions(rep["leader"])
    ax.scatter(tp[:, 1], tp[:, 2], marker="+", color="k", label="targets")
    for i, p in enumerate(tp):
        ax.annotate(f"#{i}", (p[1], p[2]), fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.set_xlabel(f"y (m, {rep['leader']} base frame; y to the person's left)")
    ax.set_ylabel("z (m, up)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title("both tips in the frontal plane")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "mirror_tips_frontal.png", dpi=110)
    plt.close(fig)
    names.append("mirror_tips_frontal.png")

    if a["latency_ms"].size:
        fig, ax = plt.subplots(figsize=(7, 3.5))
        ax.hist(a["latency_ms"], bins=60, color="0.4")
        ax.set_xlabel("leader sensor sample -> follower reference using it (ms, recorder log time)")
        ax.set_ylabel("references")
        lat = rep["latency_ms"]
        ax.set_title(f"latency p50 {lat['p50']:.2f} ms, p99 {lat['p99']:.2f} ms")
        fig.tight_layout()
        fig.savefig(out / "mirror_latency.png", dpi=110)
        plt.close(fig)
        names.append("mirror_latency.png")
    return names


def _num(x: Any, fmt: str = ".2f") -> str:
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)


def render_markdown(rep: dict[str, Any], figures: list[str], session: dict | None = None) -> str:
    t, lat, lim, eng = rep["tracking"], rep["latency_ms"], rep["limits"], rep["engagement"]
    lines = [f"# Mirror session: {rep['leader']} leads, {rep['follower']} follows", "",
             f"Recording `{rep['recording']}`; loop {rep['rate_hz']:g} Hz; assist {rep['assist']:g}.", ""]
    if session:
        lines += ["| session | |", "|---|---|"] + [f"| {k} | {v} |" for k, v in session.items()] + [""]
    lines += ["## Tracking (engaged, simultaneous)", "",
              "| | value |", "|---|---|",
              f"| task space, tip RMS | {_num(t['tip_rms_mm'])} mm |",
              f"| task space, tip p99 / max | {_num(t['tip_p99_mm'])} / {_num(t['tip_max_mm'])} mm |",
              f"| joint space, RMS over all joints | {_num(t['joint_rms_all_deg'], '.3f')} deg |",
              f"| samples | {rep['cycles']['tracking_samples']} |", "",
              "| joint | " + " | ".join(f"j{j + 1}" for j in range(N_JOINTS)) + " |",
              "|---|" + "---|" * N_JOINTS]
    if t["joint_rms_deg"]:
        lines += ["| RMS (deg) | " + " | ".join(_num(x, ".3f") for x in t["joint_rms_deg"]) + " |",
                  "| max (deg) | " + " | ".join(_num(x, ".3f") for x in t["joint_max_deg"]) + " |"]
    lines += ["", "![tracking](mirror_tracking.png)", "", "![tips](mirror_tips_frontal.png)", "",
              "## Leader-to-follower latency", "",
              "Leader sensor sample -> the follower reference that used its MirrorTarget (recorder log times).", "",
              "| | p50 | p99 | max | n |", "|---|---|---|---|---|",
              f"| wall clock (ms) | {_num(lat['p50'])} | {_num(lat['p99'])} | {_num(lat['max'])} | {lat['n']} |"]
    c = rep["latency_sample_clock_cycles"]
    a = rep["target_age_cycles"]
    lines += [f"| sample clock (cycles) | {_num(c['p50'])} | {_num(c['p99'])} | {_num(c['max'])} | {c['n']} |",
              f"| follower seq - leader seq used | {_num(a['p50'])} | {_num(a['p99'])} | {_num(a['max'])} "
              f"| {a['n']} |", ""]
    if "mirror_latency.png" in figures:
        lines += ["![latency](mirror_latency.png)", ""]
    lines += ["## Engagement and limits", "",
              "| | value |", "|---|---|",
              f"| engagement duration | {_num(eng['duration_s'])} s |",
              f"| start error max \\|q_target - q_ref\\| | {_num(eng['start_error_rad'], '.3f')} rad |",
              f"| peak \\|dq_ref\\| / dq_max while engaging | {_num(eng['peak_dq_ref_over_dq_max'], '.3f')} |",
              f"| peak measured \\|dq\\| / dq_max while engaging | "
              f"{_num(eng['peak_dq_measured_over_dq_max'], '.3f')} |",
              f"| every follower q_ref within [q_min, q_max] | {lim['position_ok']} |",
              f"| peak \\|dq_ref\\| / dq_max (whole session) | {_num(lim['peak_dq_ref_over_dq_max'], '.3f')} |",
              f"| peak \\|Δdq_ref\\| / (ddq_max Δt) (non-hold) | {_num(lim['peak_ddq_ref_over_ddq_max'], '.3f')} |",
              f"| MirrorTargets clipped to the follower's range | {rep['cycles']['targets_clipped']} |",
              f"| arms' sample clocks at the same log time, \\|skew\\| p99 | {_num(rep['clock_skew_ms']['p99'])} ms |",
              ""]
    if rep["follower_holds"]:
        held = "; ".join(f"{h['service']} `{h['code']}` {h['detail']}".strip() for h in rep["follower_holds"])
        lines += [f"Follower holds after it first ran in mirror mode (Status): {held}", ""]
    lines += ["Definitions: docs/mirror.md (section Report).", ""]
    return "\n".join(lines)


def write_mirror_report(rec: MirrorRecording, out_dir: str | Path, session: dict | None = None) -> Path:
    """Write mirror_report.md, mirror_report.json and the figures into ``out_dir``; returns the .md path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rep = compute_mirror_report(rec)
    figures = _figures(rep, out)
    body = {k: v for k, v in rep.items() if k != "_arrays"}
    if session:
        body["session"] = session
    (out / REPORT_JSON).write_text(json.dumps(body, indent=1, allow_nan=False, default=_json_default))
    md = out / REPORT_MD
    md.write_text(render_markdown(rep, figures, session))
    return md


def _json_default(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON-serialisable: {type(x).__name__}")


def main(argv: list[str] | None = None) -> int:
    """``python -m services.mirror.report MCAP [--out DIR]``."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m services.mirror.report", description=__doc__.split("\n")[0])
    p.add_argument("mcap")
    p.add_argument("--out", default=None, help="directory (default: beside the recording)")
    p.add_argument("--leader", default=None, choices=ARMS)
    args = p.parse_args(argv)
    rec = load_mirror_recording(args.mcap, args.leader)
    md = write_mirror_report(rec, args.out or Path(args.mcap).parent)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
