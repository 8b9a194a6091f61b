"""The thin I/O of ``exo tune kalman``: a recording's sensor samples -> contiguous segments of scheme
B's measurement z̄ (15) of one arm, leaving out held and flagged samples."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from exo_ul8 import SENSORS
from exo_ul8.config import ArmConfig, load_config, parse_config
from exo_ul8.errors import ConfigError
from exo_ul8.model import ArmModel
from services.estimator.core import MEAS_INDEX, N_MEAS
from services.tune.kalman import MIN_SEGMENT_S, TuningError, segments_of


@dataclass
class Contributions:
    """z̄ (N, 15) N·m of every sample, the usable mask, the arm's config at recording time, and the
    sensor noise injected by the simulator mapped to z̄ (15,) (N·m)^2 when the recording is simulated."""

    arm: str
    z: np.ndarray
    usable: np.ndarray
    n_held: int
    n_flagged: int
    cfg: ArmConfig
    dt: float
    injected: np.ndarray | None
    #: the simulation's true joint torques Γ (N, 7) N·m at every sample (NaN where none), when recorded
    z_true: np.ndarray | None = None
    #: the wrenches (N, 3, 6) N, N·m per sensor (SENSORS order) and the sensor Jacobians (N, 3, 6, 7) at
    #: every sample's pose (the inputs of r_model sensor's R_k = J_s^T Σ_s J_s)
    wrench: np.ndarray | None = None
    jac: np.ndarray | None = None
    #: the simulator's injected white sensor noise, std per axis (3, 6) (N, N·m), when simulated
    injected_sigma: np.ndarray | None = None
    #: the recording's sensor samples (exo_analysis.trial.SensorSeries), for re-running the estimator core
    samples: Any = None
    #: (N,) the sensor-calibration samples: held (the loop open), unflagged, inside a protocol cue of the
    #: held calibration (``exo trial``'s ``--calibrate-s``: a "rest" cue while the arm is held), no seq gap
    calibration: np.ndarray | None = None

    def slices(self) -> list[slice]:
        """The contiguous usable runs of at least MIN_SEGMENT_S."""
        return segments_of(self.usable, int(round(MIN_SEGMENT_S / self.dt)))

    def segments(self) -> list[np.ndarray]:
        return [self.z[s] for s in self.slices()]

    def calibration_slices(self) -> list[slice]:
        """The contiguous runs of sensor-calibration samples (:attr:`calibration`) of at least
        MIN_SEGMENT_S: where the sensor noise can be identified with the loop open."""
        if self.calibration is None:
            return []
        return segments_of(self.calibration, int(round(MIN_SEGMENT_S / self.dt)))

    def calibration_s(self) -> float:
        """Seconds of usable calibration runs (:meth:`calibration_slices`)."""
        return sum(sl.stop - sl.start for sl in self.calibration_slices()) * self.dt


def _recorded_config(trial: Any, arm: str) -> ArmConfig:
    raw = trial.config(arm)
    if raw is None:
        return load_config().arm(arm)
    try:
        return parse_config(raw, f"{trial.path} config/{arm}").arm(arm)
    except ConfigError:
        return load_config().arm(arm)


def injected_sigma(sensor_noise_n: float) -> np.ndarray:
    """The simulator's white sensor noise std per axis (3, 6) (N, N·m): force std ``sim.sensor_noise``,
    torque std 0.05 m x that (exo_sim.arm), the same for the three sensors."""
    from exo_sim.arm import TORQUE_NOISE_ARM_M

    row = sensor_noise_n * np.array([1.0, 1.0, 1.0] + [TORQUE_NOISE_ARM_M] * 3)
    return np.tile(row, (len(SENSORS), 1))


def injected_noise(model: ArmModel, q: np.ndarray, sensor_noise_n: float) -> np.ndarray:
    """Mean over the poses ``q`` (N, 7) of diag(J_s^T Σ_s J_s) selected into z̄ (15,): the simulator's
    white sensor noise (force std ``sensor_noise_n`` N, torque std 0.05 m x that) seen in the
    contributions."""
    from exo_sim.arm import TORQUE_NOISE_ARM_M

    sig2 = (sensor_noise_n * np.array([1.0, 1.0, 1.0] + [TORQUE_NOISE_ARM_M] * 3)) ** 2
    idx = np.linspace(0, len(q) - 1, min(len(q), 400)).astype(int)
    acc = np.zeros((len(SENSORS), 7))
    for k in idx:
        J = model.sensor_jacobians(q[k])
        for i, s in enumerate(SENSORS):
            acc[i] += (J[s] * J[s]).T @ sig2
    return (acc / len(idx)).ravel()[MEAS_INDEX]


def contributions(path: str | Path, arm: str | None = None) -> Contributions:
    """Read ``path`` and compute z̄ of ``arm`` (default: the only / first arm with sensor samples).

    Raises RecordingError (missing/damaged file, no sensor samples at all) or TuningError (no
    samples of ``arm``, every sample held or flagged)."""
    from exo_analysis.trial import load_trial

    trial = load_trial(path)
    arms = trial.arms
    if arm is None:
        arm = arms[0]
    if arm not in trial.sensors:
        raise TuningError(f"recording {str(path)!r} has no sensor samples of arm {arm!r} (arms: {arms})")
    S = trial.sensors[arm]
    cfg = _recorded_config(trial, arm)
    urdf = trial.urdf(arm)
    model = ArmModel(arm, urdf) if urdf else ArmModel.load(arm)
    n = len(S)
    flagged = np.zeros(n, bool)
    for s in SENSORS:
        flagged |= S.flags[s] != 0
    held = np.zeros(n, bool)
    ref = trial.reference.get(arm)
    if ref is not None and len(ref):
        hold_t = set(ref.t_ns[ref.mode == "hold"].tolist())
        known = set(ref.t_ns.tolist())
        held = np.array([t in hold_t or t not in known for t in S.t_ns.tolist()])
    usable = ~(held | flagged)
    if not usable.any():
        raise TuningError(f"recording {str(path)!r}, arm {arm}: every one of the {n} sensor samples is held "
                          f"({int(held.sum())}) or flagged ({int(flagged.sum())}): nothing to identify the "
                          f"noise from (a trial's armed, unsaturated samples are needed)")
    # gaps in seq break contiguity
    gap = np.zeros(n, bool)
    gap[1:] = np.diff(S.seq) != 1
    usable_c = usable.copy()
    usable_c[gap] = False
    # the held calibration of `exo trial` (ProtocolTiming.calibrate_s): a "rest" cue while held
    # (in float ns: a valid cue may carry any t_ns and a huge duration; the sample period is far coarser
    # than float64's resolution at these magnitudes)
    in_rest = np.zeros(n, bool)
    t_f = S.t_ns.astype(np.float64)
    for ev in getattr(trial, "cues", []):
        c = ev.cue
        if c.arm in (arm, "both") and c.phase == "rest" and c.duration_s > 0:
            t0 = float(c.t_ns)
            in_rest |= (t_f >= t0) & (t_f < t0 + c.duration_s * 1e9)
    calibration = held & ~flagged & in_rest
    calibration[gap] = False
    z = np.zeros((n, N_MEAS))
    C = np.zeros((len(SENSORS), 7))
    wrench = np.stack([np.asarray(S.wrench[s], dtype=float) for s in SENSORS], axis=1)  # (N, 3, 6)
    jac = np.zeros((n, len(SENSORS), 6, 7))
    for k in range(n):
        J = model.sensor_jacobians(S.q[k])
        for i, s in enumerate(SENSORS):
            jac[k, i] = J[s]
            np.dot(S.wrench[s][k], J[s], out=C[i])
        z[k] = C.ravel()[MEAS_INDEX]
    z_true = None
    tr = trial.truth.get(arm) if hasattr(trial, "truth") else None
    if tr is not None and len(tr.t_ns):
        order = np.argsort(tr.t_ns, kind="stable")
        tt, tg = tr.t_ns[order], tr.gamma[order]
        i = np.clip(np.searchsorted(tt, S.t_ns), 0, len(tt) - 1)
        z_true = np.where((tt[i] == S.t_ns)[:, None], tg[i], np.nan)  # (N, 7) N·m, NaN where no truth
    injected = sig = None
    if cfg["sensor_io.backend"] == "sim":
        injected = injected_noise(model, S.q[usable], float(cfg["sim.sensor_noise"]))
        sig = injected_sigma(float(cfg["sim.sensor_noise"]))
    return Contributions(arm, z, usable_c, int(held.sum()), int(flagged.sum()), cfg, cfg.dt, injected, z_true,
                         wrench=wrench, jac=jac, injected_sigma=sig, samples=S, calibration=calibration)
