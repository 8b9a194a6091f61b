"""Closed loop without Zenoh: simulated arm + person -> estimator core -> reference service logic ->
drives, one process, the same cores as the live services (``services.estimator.core.Estimator`` and
the reference service's ``ArmReference`` join/watchdog/hold wrapper around ``ReferenceGenerator``).

    out = run_offline(cfg, "right", "S1", targets=[1, 2, 3], scheme="A")

The protocol is the paper's Algorithm 1 for one scheme: for every target ``i`` in ``targets``, the
person reaches from target #0 to #i in ``move_s`` (3 s, metronome), keeps correcting until touched
for up to ``settle_s``, then returns to #0 the same way. The arm is armed (re-arm request) at the
first cycle; the person starts at :func:`exo_ul8.protocol.start_posture` (tip on target #0).

Returns a dict of numpy arrays (N = number of control cycles, time base ``t_s``):
``t_s`` (N,), ``q``, ``dq``, ``q_ref``, ``dq_ref``, ``gamma``, ``gamma_true`` (the truth Σ_s J_s^T F_s of
the noise-free wrenches at the sample), ``human_q`` (N, 7), ``tip``,
``human_tip``, ``target`` (N, 3), ``wrench`` {sensor: (N, 6)}, ``power`` {sensor: (N,)} (W, person ->
exo, truth), ``mode`` (N,) str, ``segment`` (N,) int; per movement segment: ``seg_from``, ``seg_to``
(int), ``seg_t_start``, ``seg_t_end`` (s), ``final_error_m`` (exo tip to target at the segment's end),
``touch_time_s`` (first time within ``touch_m`` after the cue, NaN if never); and the scalars
``mean_power_W`` {sensor} (mean |power|), ``max_force_N`` {sensor}, ``n_hold`` (cycles in hold),
``n_limited`` (cycles in which a position, velocity or acceleration limit of the reference generator
clipped some joint's reference), ``n_soft_limited`` (cycles in which the soft joint limit,
``reference.soft_limit_margin``, slowed some joint).
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Sequence

import numpy as np

from exo_sim.arm import SimArm
from exo_ul8 import SENSORS
from exo_ul8.config import ArmConfig
from exo_ul8.messages import EStop, JointReference
from exo_ul8.protocol import start_posture, target_positions
from services.estimator.core import Estimator
from services.reference.core.arm import ArmReference

log = logging.getLogger(__name__)


def run_offline(cfg: ArmConfig, side: str, subject: str = "S1", targets: Sequence[int] | None = None,
                scheme: str = "A", *, move_s: float = 3.0, settle_s: float = 2.0, touch_m: float = 0.02,
                seed: int | None = None) -> dict:
    """Run the reaching protocol in closed loop (see the module docstring). ``targets``: target numbers
    1..8 to visit (default all); ``scheme``: "A" | "B" (estimator and reference)."""
    cfg = cfg.with_changes({"estimator.scheme": scheme, "reference.scheme": scheme})
    targets = list(range(1, 9)) if targets is None else [int(i) for i in targets]
    sim = SimArm(side, cfg, subject=subject, seed=cfg["sim.seed"] if seed is None else seed)
    sim.reset(start_posture(side))
    estimator = Estimator(cfg, sim.exo)
    refs: list[JointReference] = []
    reference = ArmReference(side, cfg, refs.append, lambda *a: None, Counter())
    reference.on_estop(EStop(arm=side, seq=0, t_ns=0, engaged=False, source="offline"))
    pos = target_positions(side)

    plan: list[tuple[int, int]] = []
    for i in targets:
        plan += [(0, i), (i, 0)]
    seg_cycles = int(math.ceil((move_s + settle_s) / cfg.dt))
    n = seg_cycles * len(plan)
    rec = {k: np.zeros((n, 7)) for k in ("q", "dq", "q_ref", "dq_ref", "gamma", "gamma_true", "human_q")}
    rec.update({k: np.zeros((n, 3)) for k in ("tip", "human_tip", "target")})
    wrench = {s: np.zeros((n, 6)) for s in SENSORS}
    power = {s: np.zeros(n) for s in SENSORS}
    t_s, mode, segment = np.zeros(n), np.empty(n, dtype=object), np.zeros(n, dtype=int)
    limited = np.zeros(n, dtype=bool)
    soft = np.zeros(n, dtype=bool)
    seg_t0, seg_t1, final_err, touch = [], [], [], []
    k = 0
    for si, (a, b) in enumerate(plan):
        sim.set_cue(pos[b], move_s, sim.t_ns)
        seg_t0.append(sim.t_s)
        touched = math.nan
        for _ in range(seg_cycles):
            s = sim.sample(k)
            g_true = sim.true_joint_torque()  # truth at the sample fed to the estimator
            est = estimator.step(s)
            reference.on_sensors(s)
            reference.on_torque(est)
            ref = refs[-1]
            sim.step(ref.q_ref, ref.dq_ref, hold=ref.mode == "hold")
            # record (the sample fed to the controller and the reference it produced)
            t_s[k], mode[k], segment[k] = s.t_ns * 1e-9, ref.mode, si
            limited[k] = bool(np.any(ref.limited))
            soft[k] = reference.core.soft_limited
            rec["q"][k], rec["dq"][k] = s.q, s.dq
            rec["q_ref"][k], rec["dq_ref"][k], rec["gamma"][k] = ref.q_ref, ref.dq_ref, est.gamma
            rec["human_q"][k] = sim.human_q
            rec["gamma_true"][k] = g_true
            rec["tip"][k], rec["human_tip"][k], rec["target"][k] = sim.tip_position(), sim.human_tip_position(), pos[b]
            for sn in SENSORS:
                wrench[sn][k] = s.wrench[sn]
                power[sn][k] = sim.cuff_power[sn]
            if math.isnan(touched) and np.linalg.norm(rec["tip"][k] - pos[b]) < touch_m:
                touched = sim.t_s - seg_t0[-1]
            k += 1
        seg_t1.append(sim.t_s)
        final_err.append(float(np.linalg.norm(sim.tip_position() - pos[b])))
        touch.append(touched)
        log.debug("segment %d (#%d -> #%d): final error %.4f m", si, a, b, final_err[-1])
    out: dict = {"t_s": t_s, **rec, "wrench": wrench, "power": power, "mode": mode, "segment": segment,
                 "seg_from": np.array([a for a, _ in plan]), "seg_to": np.array([b for _, b in plan]),
                 "seg_t_start": np.array(seg_t0), "seg_t_end": np.array(seg_t1),
                 "final_error_m": np.array(final_err), "touch_time_s": np.array(touch),
                 "mean_power_W": {s: float(np.mean(np.abs(power[s]))) for s in SENSORS},
                 "max_force_N": {s: float(np.max(np.linalg.norm(wrench[s][:, :3], axis=1))) for s in SENSORS},
                 "n_hold": int(np.sum(mode == "hold")), "n_limited": int(np.sum(limited)),
                 "n_soft_limited": int(np.sum(soft))}
    return out
