"""Pure core of the estimator service: human-applied joint torques from the three wrench sensors.

Paper III-A. Everything here works on numpy arrays, does no I/O and, in the
per-cycle path, allocates only the arrays it hands back.

Units: joint torques Γ in N·m, wrenches F = [fx fy fz tx ty tz] in N and N·m (sensor frame),
Jacobians J_s (6, 7) in m/rad (linear rows) and 1 (angular rows), Δt in s.

- :func:`sensor_contributions`: Γ̂_{j,s} = (J_s^T F̂_s)_j, per sensor.
- :class:`HyperGainEstimator` (scheme A, eq. 4): Γ̂_j = Σ_s α_{j,s} Γ̂_{j,s}.
- :class:`KalmanEstimator` (scheme B, eq. 8-17): random-walk state Γ (7), stacked measurement
  z̄ (15), Joseph-form posterior: filterpy's ``KalmanFilter`` recursion (:class:`FilterpyRecursion`).
  ``model="per_cuff"`` (opt-in, beyond the paper): the state is the 15 per-cuff contributions,
  Γ̂ = their sum over the cuffs that reach each joint (:data:`KALMAN_MODELS`); with ``sensor_noise``
  (``r_model = "sensor"``) its R is R_k = J_s^T Σ_s J_s at the sample's pose
  (:func:`sensor_noise_covariance`). ``model="wrench"`` (opt-in, beyond the paper): the state is the
  three sensors' wrenches (18), R = diag(σ²) the sensor noise itself, Γ̂ = Σ_s J_s^T x̂_s; optionally
  with an innovation-adaptive Q (``q_adapt``, Mohamed & Schwarz 1999), or (``wrench_order=2``) a
  constant-rate state [F; dF/dt] per wrench axis with a white-noise rate derivative
  (:func:`rate_process_noise`). docs/tuning.md.
- :func:`comfort_level` (eq. 6, Table I).
- :class:`Estimator`: the per-arm convenience wrapper the service runs (model Jacobians at the
  sample's pose -> contributions -> both schemes -> comfort -> :class:`TorqueEstimate`).

Stacked contributions: where an array is accepted instead of a ``{sensor: (7,)}`` map, it is a
(3, 7) array whose rows follow :data:`exo_ul8.SENSORS` ("upper", "forearm", "handle").
"""

from __future__ import annotations

import dataclasses
import logging
import math
import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np
import pinocchio as _pin_mod

from exo_ul8 import N_JOINTS, SENSORS
from exo_ul8.errors import ConfigError, SafetyError
from exo_ul8.messages import SCHEMES, SensorSample, TorqueEstimate
from exo_ul8.model import SENSOR_REACH
from services.estimator.imm import WrenchIMM as WrenchIMM  # the IMM bank, public through this core
from services.estimator.imm import check_imm

log = logging.getLogger(__name__)

#: a covariance schedule: gains M, posteriors P, converged, P at the start, P at the end
_Schedule = tuple[np.ndarray, np.ndarray, bool, np.ndarray, np.ndarray]

#: (7, 3) bool: REACH_MASK[j, s] is True when sensor s (column order SENSORS) can feel joint j
REACH_MASK: np.ndarray = np.array([[j < SENSOR_REACH[s] for s in SENSORS] for j in range(N_JOINTS)])
#: size of the scheme-B measurement z̄ = [(Ju^T Fu)_1:3; (Jf^T Ff)_1:5; (Jw^T Fw)_1:7]
N_MEAS: int = sum(SENSOR_REACH.values())  # 15
#: z̄ = C.ravel()[MEAS_INDEX] for stacked contributions C (3, 7)
MEAS_INDEX: np.ndarray = np.array(
    [i * N_JOINTS + j for i, s in enumerate(SENSORS) for j in range(SENSOR_REACH[s])], dtype=np.intp
)
#: H (15, 7) of eq. 10: [I3 0; I5 0; I7]
H_MEAS: np.ndarray = np.eye(N_JOINTS)[[j for s in SENSORS for j in range(SENSOR_REACH[s])]]
#: S (15, 21): z̄ = S @ C.ravel()
_SELECT: np.ndarray = np.eye(len(SENSORS) * N_JOINTS)[MEAS_INDEX]
#: scheme B's measurement models (``estimator.kalman.model``): "paper" = eq. 8-17 (state Γ (7), H =
#: H_MEAS: every cuff measures the whole Γ); "per_cuff" = state z̄ (15) (each cuff's own share, a
#: random walk each), H = I15, output Γ̂ = H_MEAS^T z̄ = Σ_s (J_s^T F_s)_j (beyond the paper)
KALMAN_MODELS: tuple[str, ...] = ("paper", "per_cuff", "wrench")
#: the wrench model's process models (``estimator.kalman.wrench_order``): 1 = a random walk per wrench axis
#: (state = the 18 wrench axes), 2 = constant rate per axis (state = [F (18); dF/dt (18)], white-noise rate
#: derivative: the continuous white-noise acceleration model of Bar-Shalom, Li & Kirubarajan 2001, 6.2.2)
WRENCH_ORDERS: tuple[int, ...] = (1, 2)
#: size of the "wrench" model's state and measurement: the three sensors' wrenches [fx fy fz tx ty tz]
N_WRENCH: int = 6 * len(SENSORS)  # 18
#: (18, 7) 1.0 where wrench axis row's sensor reaches the joint, else 0.0 (Γ̂ = x̂ @ (J_stacked * this))
_WRENCH_REACH: np.ndarray = np.repeat(np.array([[1.0 if j < SENSOR_REACH[s] else 0.0 for j in range(N_JOINTS)]
                                                for s in SENSORS]), 6, axis=0)
#: scheme B's measurement-noise models (``estimator.kalman.r_model``): "diagonal" = the constant
#: diag(r_upper, r_forearm, r_handle); "sensor" (per_cuff only) = R_k = J_s(q_k)^T Σ_s J_s(q_k) per
#: sensor block, Σ_s = diag(sensor_noise_s^2) per wrench axis (the noise where it enters: the sensor)
R_MODELS: tuple[str, ...] = ("diagonal", "sensor")
#: (start, end, reach) of each sensor's block of z̄ (SENSORS order): z̄[a:b] = (J_s[:, :n]^T F_s)
MEAS_BLOCKS: tuple[tuple[int, int, int], ...] = tuple(
    (sum(SENSOR_REACH[t] for t in SENSORS[:i]), sum(SENSOR_REACH[t] for t in SENSORS[:i + 1]), SENSOR_REACH[s])
    for i, s in enumerate(SENSORS))
_ONES_21: np.ndarray = np.ones(len(SENSORS) * N_JOINTS)
_S0, _S1, _S2 = SENSORS  # the three sensors, in the row order of stacked contributions
# the finiteness row of HyperGainEstimator's W8 meets exact zeros of the other rows: inf * 0 is NaN by
# design there (the step is then refused), not a numerical accident worth a warning per sample
warnings.filterwarnings("ignore", "invalid value encountered in dot", RuntimeWarning, module=__name__)


# ----------------------------------------------------------------------------------------- helpers
def _vector(name: str, value: Any, n: int, positive: bool = False) -> np.ndarray:
    a = np.array(value, dtype=np.float64)
    if a.shape != (n,):
        raise ConfigError(f"{name}: expected shape ({n},), got {a.shape}")
    if not np.isfinite(a).all():
        raise ConfigError(f"{name}: non-finite value in {a.tolist()}")
    if positive and (a <= 0.0).any():
        raise ConfigError(f"{name}: every entry must be > 0, got {a.tolist()}")
    return a


def _stacked(contrib: Mapping[str, np.ndarray] | np.ndarray, out: np.ndarray) -> np.ndarray:
    """Contributions as a (3, 7) array (rows in SENSORS order), written into ``out`` when given a map."""
    if isinstance(contrib, np.ndarray):
        if contrib.shape != (len(SENSORS), N_JOINTS):
            raise ValueError(f"stacked contributions must have shape (3, 7), got {contrib.shape}")
        return contrib
    for i, s in enumerate(SENSORS):
        out[i] = contrib[s]
    return out


def sensor_contributions(
    jacobians: Mapping[str, np.ndarray],
    wrench: Mapping[str, np.ndarray],
    out: dict[str, np.ndarray] | None = None,
) -> dict[str, np.ndarray]:
    """Per-sensor joint-torque contributions Γ̂_{j,s} = (J_s^T F̂_s)_j (N·m).

    ``jacobians[s]`` is (6, 7) in sensor s's own frame, ``wrench[s]`` (6,) the wrench measured in that
    frame (N, N·m). Returns ``{s: (7,)}``; pass ``out`` (same keys, float64 (7,) arrays) to reuse
    buffers. Joints past a sensor get exactly 0 when the Jacobian's columns are exactly 0.
    """
    if out is None:
        out = {s: np.empty(N_JOINTS) for s in SENSORS}
    for s in SENSORS:
        # F @ J == J^T F, computed without a transpose into the caller's buffer
        np.dot(np.asarray(wrench[s], dtype=np.float64), jacobians[s], out=out[s])
    return out


def sensor_noise_covariance(jacobians: Any, sensor_noise: Any, out: np.ndarray | None = None) -> np.ndarray:
    """R (15, 15) (N·m)^2 of z̄ for white sensor noise of std ``sensor_noise`` (3, 6) per wrench axis
    [fx fy fz tx ty tz] (N, N·m; rows in SENSORS order) at the pose of ``jacobians`` (three (6, 7)
    Jacobians in SENSORS order, or a ``{sensor: (6, 7)}`` map): block s is
    J_s[:, :n_s]^T diag(σ_s^2) J_s[:, :n_s] (the noise v_s of F_s seen in J_s^T F_s), zero across sensors
    (independent sensors). The handle block (7 x 7 from 6 axes) has rank 6 at most."""
    sig = np.asarray(sensor_noise, dtype=np.float64)
    Js = [jacobians[s] for s in SENSORS] if isinstance(jacobians, Mapping) else list(jacobians)
    R = np.zeros((N_MEAS, N_MEAS)) if out is None else out
    for (a, b, n), J, sg in zip(MEAS_BLOCKS, Js, sig, strict=True):
        A = np.asarray(J, dtype=np.float64)[:, :n] * sg[:, None]  # diag(σ) J_s (6, n)
        R[a:b, a:b] = A.T @ A
    return R


def rate_process_noise(q_rate: Any, dt: float) -> np.ndarray:
    """Per-step process covariance (36, 36) of the constant-rate wrench model, state [F (18); dF/dt (18)]:
    the exact discretisation of a white-noise rate derivative of spectral density q_rate (18,) per axis
    (N^2/s^3, (N·m)^2/s^3), Q_i = q_i [[Δt^3/3, Δt^2/2], [Δt^2/2, Δt]] per axis (the continuous white-noise
    acceleration model, Bar-Shalom, Li & Kirubarajan, Estimation with Applications to Tracking and
    Navigation, 2001, sec. 6.2.2, applied to the force), no coupling across axes."""
    q = np.asarray(q_rate, dtype=np.float64)
    d = float(dt)
    Q = np.zeros((2 * N_WRENCH, 2 * N_WRENCH))
    i = np.arange(N_WRENCH)
    Q[i, i] = q * (d ** 3 / 3.0)
    Q[i, i + N_WRENCH] = Q[i + N_WRENCH, i] = q * (d ** 2 / 2.0)
    Q[i + N_WRENCH, i + N_WRENCH] = q * d
    return Q


def measurement_vector(contrib: Mapping[str, np.ndarray] | np.ndarray) -> np.ndarray:
    """Scheme-B measurement z̄ (15,) = [(Ju^T Fu)_1:3; (Jf^T Ff)_1:5; (Jw^T Fw)_1:7] (N·m)."""
    c = _stacked(contrib, np.empty((len(SENSORS), N_JOINTS)))
    return np.ascontiguousarray(c, dtype=np.float64).ravel()[MEAS_INDEX]


# ----------------------------------------------------------------------------------------- scheme A
class HyperGainEstimator:
    """Scheme A (eq. 4): Γ̂_j = α_{j,u} Γ̂_{j,u} + α_{j,f} Γ̂_{j,f} + α_{j,w} Γ̂_{j,w}.

    ``alpha`` (7, 3): rows j1..j7, columns [upper, forearm, handle] (dimensionless). Entries for joints a
    sensor cannot reach (upper: j4..j7, forearm: j6..j7) are ignored (treated as 0), so a stray
    contribution there never leaks into Γ̂. Stateless apart from the gains.
    """

    def __init__(self, alpha: Any):
        # [Γ̂; Σ C] = W8 @ C.ravel(): rows 0..6 are eq. 4, row 7 sums every input (a single non-finite
        # contribution makes it inf or NaN: the finiteness check of Estimator.step, in the same product)
        self._W8 = np.zeros((N_JOINTS + 1, len(SENSORS) * N_JOINTS))
        self._W8[N_JOINTS] = 1.0
        self._W = self._W8[:N_JOINTS]  # Γ̂ = W @ C.ravel() (a view)
        self._alpha = np.zeros((N_JOINTS, len(SENSORS)))
        self._c = np.zeros((len(SENSORS), N_JOINTS))
        self.set_alpha(alpha)

    def set_alpha(self, alpha: Any) -> None:
        """Replace the hyper gains (7, 3); raises ConfigError naming ``estimator.hyper_gains.alpha``."""
        a = np.array(alpha, dtype=np.float64)
        if a.shape != (N_JOINTS, len(SENSORS)):
            raise ConfigError(f"estimator.hyper_gains.alpha: expected shape (7, 3), got {a.shape}")
        if not np.isfinite(a).all():
            raise ConfigError("estimator.hyper_gains.alpha: non-finite value")
        self._alpha[:] = np.where(REACH_MASK, a, 0.0)
        self._W[:] = 0.0
        for i in range(len(SENSORS)):
            for j in range(N_JOINTS):
                self._W[j, i * N_JOINTS + j] = self._alpha[j, i]

    @property
    def alpha(self) -> np.ndarray:
        """Effective gains (7, 3) (unreachable entries zeroed), a copy."""
        return self._alpha.copy()

    def step(self, contrib: Mapping[str, np.ndarray] | np.ndarray) -> np.ndarray:
        """Γ̂ (7,) in N·m (a new array) from ``{sensor: Γ̂_s (7,)}`` or stacked (3, 7) contributions."""
        c = np.ascontiguousarray(_stacked(contrib, self._c), dtype=np.float64)
        return self._W8.dot(c.ravel())[:N_JOINTS]  # the product Estimator.step computes (same bits)


# ----------------------------------------------------------------------------------------- scheme B
class FilterpyRecursion:
    """filterpy's ``KalmanFilter.predict()`` / ``update(z)`` (filterpy 1.4.5, kalman_filter.py), the
    same numpy operations in the same order, for the attributes scheme B uses (x, P, K, F, H, Q, R).

    Why not filterpy itself: ``import filterpy`` imports scipy.stats (0.59 s, most of the start-up of
    ``exo replay`` and of the estimator service). The results are bit for bit filterpy's (tested
    against filterpy over random tunings, data and step counts). :meth:`to_filterpy` gives a filterpy
    ``KalmanFilter`` in the same state for anyone who wants the library object.
    """

    def __init__(self, dim_x: int, dim_z: int):
        self.dim_x, self.dim_z = dim_x, dim_z
        self.x = np.zeros((dim_x, 1))
        self.P = np.eye(dim_x)
        self.Q = np.eye(dim_x)
        self.F = np.eye(dim_x)
        self.H = np.zeros((dim_z, dim_x))
        self.R = np.eye(dim_z)
        self.K = np.zeros((dim_x, dim_z))
        self.y = np.zeros((dim_z, 1))  #: innovation of the last update (filterpy's ``y``)
        self.S = np.eye(dim_z)  #: its covariance H P- H^T + R (filterpy's ``S``)
        self._I = np.eye(dim_x)

    def predict(self) -> None:
        F = self.F
        self.x = np.dot(F, self.x)
        self.P = 1.0 * np.dot(np.dot(F, self.P), F.T) + self.Q  # filterpy: self._alpha_sq * ... (1.0)

    def update(self, z: np.ndarray) -> None:
        z = np.atleast_2d(np.asarray(z, dtype=np.float64))  # filterpy.common.reshape_z(z, dim_z, 2)
        if z.shape[1] == self.dim_z:
            z = z.T
        if z.shape != (self.dim_z, 1):
            raise ValueError(f"z (shape {z.shape}) must be convertible to shape ({self.dim_z}, 1)")
        H, R = self.H, self.R
        y = z - np.dot(H, self.x)
        PHT = np.dot(self.P, H.T)
        S = np.dot(H, PHT) + R
        SI = np.linalg.inv(S)
        self.y, self.S = y, S  # filterpy keeps them too (references, no copy)
        self.K = np.dot(PHT, SI)
        self.x = self.x + np.dot(self.K, y)
        I_KH = self._I - np.dot(self.K, H)
        self.P = np.dot(np.dot(I_KH, self.P), I_KH.T) + np.dot(np.dot(self.K, R), self.K.T)

    def to_filterpy(self) -> Any:
        """A filterpy ``KalmanFilter`` in this state (imports filterpy)."""
        from filterpy.kalman import KalmanFilter

        kf = KalmanFilter(dim_x=self.dim_x, dim_z=self.dim_z)
        for name in ("x", "P", "Q", "F", "H", "R", "K"):
            setattr(kf, name, getattr(self, name).copy())
        return kf


class KalmanEstimator:
    """Scheme B (eq. 8-17): Kalman filter of the human-applied joint torques, filterpy's recursion.

    Model ``"paper"`` (the default, the paper's scheme B): Γ[k+1] = Γ[k] + Δt w_Γ[k] (eq. 8),
    z̄[k] = H Γ[k] + v[k] (eq. 10) with H (15, 7) = [I3 0; I5 0; I7] and R = diag(r_upper, r_forearm,
    r_handle). Initialisation Pm[0] = Δt Q, Γ̂[0] = 0 (eq. 13); prior Pp[k] = Pm[k-1] + Δt Q (eq. 14);
    gain (eq. 15); update Γ̂[k] = (I - K H) Γ̂[k-1] + K z̄[k] (eq. 16); Joseph-form posterior (eq. 17).
    This is filterpy's ``KalmanFilter`` with F = I, its Q = Δt·Q, H, R (paper eq. 8-17).

    Model ``"per_cuff"`` (opt-in, beyond the paper): each cuff carries its own share of the arm's
    torque, Γ = Σ_s J_s^T F_s, so the state is the 15 per-cuff contributions x = z̄ (a random walk
    each, per-step covariance Δt diag(q), q (15,) = [q_upper (3); q_forearm (5); q_handle (7)]),
    H = I15, the same R, and the output Γ̂_j = Σ_s x_{s,j} over the cuffs that reach joint j
    (Γ̂ = H^T x with the paper's H). Same eq. 13-17 otherwise (Pm[0] = Δt Q, x̂[0] = 0, Joseph form).

    Model ``"wrench"`` (opt-in, beyond the paper): the state is the three sensors' wrenches (18), a random
    walk per axis (``wrench_order=1``, per-step covariance Δt diag(q)), H = I18, R = diag(σ^2) of the
    sensor noise, output Γ̂ = Σ_s J_s^T x̂_s at the sample's pose. ``wrench_order=2``: the state is
    [F (18); dF/dt (18)], F[k+1] = F[k] + Δt dF[k], the rate driven by white noise of spectral density
    q (18) per axis (Q = :func:`rate_process_noise`, the exact discretisation), H = [I18 0]: 18 independent
    2 x 2 filters (every matrix of the recursion is block-diagonal per axis: exact zeros elsewhere),
    run as one 36-state filterpy recursion and one precomputed-gain product per step, M[k] =
    [(I - K H) F, K]. Same eq. 13-17 otherwise (Pm[0] = the per-step Q, x̂[0] = 0, Joseph form).
    ``imm`` (modes, lower, upper, p_stay[, rate_tau_s, rate_share]) with the wrench model, order 1: the
    interacting-multiple-model bank of :class:`services.estimator.imm.WrenchIMM` (random walks whose q is
    scaled by a geometric series from lower to upper, optionally with a first-order Markov rate per axis;
    one Markov mode shared by the 18 axes; each mode's step is eq. 14-17).

    Units: ``q`` process noise intensity (N·m)^2/s ((7,) paper, (15,) per_cuff; wrench N^2/s and
    (N·m)^2/s, order 2 N^2/s^3 and (N·m)^2/s^3), ``r_*`` measurement variances (N·m)^2, ``dt`` s.

    Speed (decided here): the covariance/gain recursion (eq. 14, 15, 17) does not depend on the data.
    Whenever the noise model is set (construction, :meth:`reset`, :meth:`set_noise`) filterpy's own
    recursion is run ahead on the covariance alone until the posterior is unchanged to ``rtol``
    (relative, max-abs) or for at most ``max_schedule`` steps; the gains K[k] it produced are stored as
    ``M[k] = [I - K[k] H, K[k] S]`` (n x (n + 21), S selecting z̄ from the stacked contributions). Step
    k then is one matrix-vector product ``x̂ = M[k] @ [x̂; C]``, which is exactly eq. 16 with filterpy's
    K[k] (per_cuff: M[k] has 7 more rows G M[k], so the same product gives Γ̂ = H^T x̂); after the
    last stored step the converged gain is reused (P stays at its fixed point, to rtol). If the
    recursion has not converged within ``max_schedule`` steps (slow tunings: roughly Δt q / r < 1e-3),
    the filter runs filterpy ``predict()``/``update()`` online on the data (filterpy's speed, ~25 µs)
    and switches to the cached gain as soon as the same convergence test passes. Either way every step
    is eq. 14-17. ``max_schedule`` bounds the set-up time (about 30 µs per step, i.e. ~15 ms at the
    default 500; the default tuning converges in 19 steps at 100 Hz, 55 at 1 kHz).
    """

    def __init__(self, q: Any, r_upper: Any, r_forearm: Any, r_handle: Any, dt: float, *,
                 model: str = "paper", rtol: float = 1e-15, max_schedule: int = 500,
                 sensor_noise: Any | None = None, q_adapt: tuple[float, float, float] | None = None,
                 wrench_order: int = 1, imm: tuple[float, ...] | None = None):
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0.0):
            raise ConfigError(f"loop.rate_hz: the time step must be a finite number > 0 s, got {dt!r}")
        if not (0.0 < rtol < 1e-3) or max_schedule < 1:
            raise ValueError(f"rtol must be in (0, 1e-3) and max_schedule >= 1, got {rtol}, {max_schedule}")
        if model not in KALMAN_MODELS:
            raise ConfigError(f"estimator.kalman.model: {model!r} is not one of {list(KALMAN_MODELS)}")
        if wrench_order not in WRENCH_ORDERS or isinstance(wrench_order, bool):
            raise ConfigError(f"estimator.kalman.wrench_order: {wrench_order!r} is not one of {list(WRENCH_ORDERS)}")
        if wrench_order == 2 and model != "wrench":
            raise ConfigError(f"estimator.kalman.wrench_order: 2 (constant-rate wrench) needs estimator.kalman.model = "
                              f"'wrench', got {model!r}")
        if wrench_order == 2 and q_adapt is not None:
            raise ConfigError("estimator.kalman.q_adapt_tau_s: the adaptive Q is for estimator.kalman.wrench_order = 1 "
                              "(the random walk); the constant-rate model's Q is fixed")
        if imm is not None:
            if model != "wrench" or wrench_order != 1:
                raise ConfigError(f"estimator.kalman.imm_modes: the IMM bank is of the wrench model's random walks "
                                  f"(model 'wrench', wrench_order 1), got model {model!r}, "
                                  f"wrench_order {wrench_order!r}")
            if q_adapt is not None:
                raise ConfigError("estimator.kalman.imm_modes: the IMM bank and the adaptive Q "
                                  "(estimator.kalman.q_adapt_tau_s > 0) are two answers to one problem: choose one")
            imm = check_imm(imm[0], imm[1:3], imm[3], *imm[4:6])
        self.model: str = model
        #: wrench model: 1 = a random walk per wrench axis, 2 = constant rate per axis, state [F (18); dF/dt (18)]
        self.wrench_order: int = int(wrench_order)
        self._order2 = order2 = self.wrench_order == 2
        self._rtol, self._max_schedule = float(rtol), int(max_schedule)
        wrench = model == "wrench"
        self._nx = nx = 2 * N_WRENCH if order2 else {"paper": N_JOINTS, "per_cuff": N_MEAS, "wrench": N_WRENCH}[model]
        #: the measurement's size, its selection from the input buffer (z = sel @ buffer.ravel())
        self._nz = nz = N_WRENCH if wrench else N_MEAS
        self._sel = np.eye(N_WRENCH) if wrench else _SELECT
        self._meas_index = np.arange(N_WRENCH) if wrench else MEAS_INDEX
        self._H = H_MEAS.copy() if model == "paper" else np.eye(nz, nx)  # order 2: [I18 0], F observed
        #: Γ̂ = _G @ x̂ (per_cuff), None when the state is Γ̂ itself (paper) or Γ̂ depends on the pose (wrench)
        self._G: np.ndarray | None = np.ascontiguousarray(H_MEAS.T) if model == "per_cuff" else None
        self._kf = FilterpyRecursion(dim_x=nx, dim_z=nz)
        self._kf.F = np.eye(nx)  # order 2: its upper right block Δt I is set with Δt (_set_params)
        self._kf.H = self._H.copy()
        n_in = N_WRENCH if wrench else len(SENSORS) * N_JOINTS
        self._v = np.zeros(nx + n_in)  # [x̂ (n); stacked contributions (21) | wrenches (18)]
        #: view into _v: the stacked contributions (3, 7), or the wrenches (3, 6) of the wrench model
        self._c = self._v[nx:].reshape(len(SENSORS), n_in // len(SENSORS))
        self._x = self._v[:nx]  # view into _v: the state x̂
        self._xF = self._x[:N_WRENCH]  # wrench model: the wrenches of the state (order 2: without their rates)
        self._xn = np.zeros(nx)
        self._g = np.zeros(N_JOINTS)  # per_cuff, wrench: Γ̂ of the last step
        self._Jw = np.zeros((N_WRENCH, N_JOINTS))  # wrench: the stacked Jacobians of the step
        #: steady state (gain matrix, posterior) once the covariance has converged, else None
        self._ss: tuple[np.ndarray, np.ndarray] | None = None
        #: r_model "sensor": the per-axis sensor noise std (3, 6) (None: the constant diagonal R)
        self._sigma: np.ndarray | None = None
        self._Rk = np.zeros((N_MEAS, N_MEAS))  # r_model sensor: R of the current step
        if sensor_noise is not None and model != "per_cuff":
            raise ConfigError(f"estimator.kalman.r_model: 'sensor' needs estimator.kalman.model = 'per_cuff', "
                              f"got {model!r}")
        self._set_params(q, r_upper, r_forearm, r_handle, dt)
        self._set_sigma(sensor_noise)
        #: innovation-adaptive Q (wrench model): (a = Δt/τ, lower factor, upper factor) or None (fixed Q)
        self._adapt: tuple[float, float, float] | None = None
        if q_adapt is not None:
            self._set_adapt(q_adapt)
        self._P0 = self._initial_P()
        self._initial: _Schedule | None = None
        #: the IMM bank (wrench model, order 1) or None
        self._imm: WrenchIMM | None = None
        if imm is not None:
            self._imm = WrenchIMM(self._q, self._r, self.dt, int(imm[0]), imm[1:3], imm[3], imm[4], imm[5])
            self._load_imm()
        elif self._adapt is not None:
            self._load_adaptive(np.diag(self._P0).copy())
        elif self._sigma is None:
            self._initial = self._schedule_from(self._P0)  # reused by reset() while the noise model holds
            self._load(self._initial)
        else:
            self._load_time_varying(self._P0)

    # -- configuration
    def _set_params(self, q: Any, r_upper: Any, r_forearm: Any, r_handle: Any, dt: float) -> None:
        if self.model == "wrench":  # q (18) = q_wrench_*, r_* = the variances (6,) of sensor_noise_*
            qa = np.asarray(q, dtype=np.float64)
            key = "q_wrench_rate" if self._order2 else "q_wrench"
            if qa.shape != (N_WRENCH,):
                raise ConfigError(f"estimator.kalman.{key}_upper/forearm/handle: expected {N_WRENCH} values "
                                  f"(6 per sensor) in all, got shape {qa.shape}")
            self._q = np.concatenate([_vector(f"estimator.kalman.{key}_{s}", qa[6 * i:6 * i + 6], 6, positive=True)
                                      for i, s in enumerate(SENSORS)])
            self._r = np.concatenate([_vector(f"estimator.kalman.sensor_noise_{s} (variance)", v, 6, positive=True)
                                      for s, v in zip(SENSORS, (r_upper, r_forearm, r_handle), strict=True)])
            self.dt = float(dt)
            if self._order2:  # F = [[I, Δt I], [0, I]]: F[k+1] = F[k] + Δt dF[k]
                self._kf.F[:N_WRENCH, N_WRENCH:] = self.dt * np.eye(N_WRENCH)
            self._kf.Q = rate_process_noise(self._q, self.dt) if self._order2 else self.dt * np.diag(self._q)
            self._kf.R = np.diag(self._r)
            return
        if self.model == "paper":
            self._q = _vector("estimator.kalman.q", q, N_JOINTS, positive=True)
        else:
            qa = np.asarray(q, dtype=np.float64)
            if qa.shape != (N_MEAS,):
                raise ConfigError(f"estimator.kalman.q_upper/q_forearm/q_handle: expected {N_MEAS} values "
                                  f"(3 + 5 + 7) in all, got shape {qa.shape}")
            parts, i = [], 0
            for s in SENSORS:
                n = SENSOR_REACH[s]
                parts.append(_vector(f"estimator.kalman.q_{s}", qa[i:i + n], n, positive=True))
                i += n
            self._q = np.concatenate(parts)
        r = [_vector(f"estimator.kalman.r_{s}", v, SENSOR_REACH[s], positive=True)
             for s, v in zip(SENSORS, (r_upper, r_forearm, r_handle), strict=True)]
        self._r = np.concatenate(r)
        self.dt = float(dt)
        self._kf.Q = self.dt * np.diag(self._q)
        self._kf.R = np.diag(self._r)

    def _initial_P(self) -> np.ndarray:
        """Pm[0] of eq. 13: Δt Q, the process noise of one step (order 2: its exact discretisation,
        :func:`rate_process_noise`)."""
        if self._order2:
            return self._kf.Q.copy()
        return self.dt * np.diag(self._q)

    def _set_sigma(self, sensor_noise: Any | None) -> None:
        if sensor_noise is None:
            self._sigma = None
            return
        sig = np.array(sensor_noise, dtype=np.float64)
        if sig.shape != (len(SENSORS), 6):
            raise ConfigError(f"estimator.kalman.sensor_noise_upper/forearm/handle: expected (3, 6) values "
                              f"(6 axes per sensor), got shape {sig.shape}")
        self._sigma = np.stack([_vector(f"estimator.kalman.sensor_noise_{s}", sig[i], 6, positive=True)
                                for i, s in enumerate(SENSORS)])

    @property
    def r_model(self) -> str:
        """``estimator.kalman.r_model`` of this filter: "diagonal" or "sensor"."""
        return "diagonal" if self._sigma is None else "sensor"

    @property
    def sensor_noise(self) -> np.ndarray | None:
        """r_model sensor: the per-axis sensor-noise std (3, 6) (N, N·m), a copy; None otherwise."""
        return None if self._sigma is None else self._sigma.copy()

    def _set_adapt(self, q_adapt: tuple[float, float, float]) -> None:
        tau, lo, hi = (float(v) for v in q_adapt)
        if self.model != "wrench":
            raise ConfigError(f"estimator.kalman.q_adapt_tau_s: the adaptive Q needs estimator.kalman.model = "
                              f"'wrench', got {self.model!r}")
        if not (math.isfinite(tau) and tau > 0.0):
            raise ConfigError(f"estimator.kalman.q_adapt_tau_s: must be a finite number > 0 s, got {tau!r}")
        if not (0.0 < lo <= 1.0 <= hi < math.inf):
            raise ConfigError(f"estimator.kalman.q_adapt_bounds: need 0 < lower <= 1 <= upper, got [{lo}, {hi}]")
        self._adapt = (min(1.0, self.dt / tau), lo, hi)

    def _load_adaptive(self, P_diag: np.ndarray) -> None:
        """Adaptive Q: no precomputed schedule (the gain follows the data), the diagonal recursion."""
        self._load_time_varying(np.diag(P_diag))
        self._Pd = P_diag.copy()  # posterior covariance, diagonal (Q, R, P0 diagonal and H = I)
        self._qk = self._q.copy()  # the current Q intensity (18,)
        self._cbar = self.dt * self._q + self._r  # windowed innovation variance, from the model's S
        self._ek = np.zeros(N_WRENCH)
        self._Sk = self._cbar.copy()
        self._Kk = np.zeros(N_WRENCH)

    def _load_imm(self) -> None:
        """IMM: no precomputed schedule (the mode probabilities follow the data)."""
        self._load_time_varying(self._P0)

    @property
    def imm(self) -> tuple[int, float, float, float, float, float] | None:
        """(modes, lower, upper, p_stay, rate_tau_s, rate_share) of the IMM bank, None without one."""
        return None if self._imm is None else self._imm.spec

    @property
    def imm_bank(self) -> WrenchIMM | None:
        """The IMM bank itself (mode probabilities :attr:`WrenchIMM.mu`, log-likelihood of the last step),
        None without one."""
        return self._imm

    def _imm_step(self, jacobians: Any) -> np.ndarray:
        """One IMM cycle on this sample's wrenches, then Γ̂ = Σ_s J_s^T x̂_s."""
        if jacobians is None:
            raise ValueError("estimator.kalman.model = 'wrench': the step needs the sample's sensor Jacobians")
        bank = self._imm
        assert bank is not None
        self._x[:] = bank.step(self._c.ravel())
        self._k += 1
        return self._wrench_output(jacobians)

    @property
    def q_adapt(self) -> tuple[float, float, float] | None:
        """(τ s, lower, upper factor) of the innovation-adaptive Q, None when Q is fixed."""
        if self._adapt is None:
            return None
        a, lo, hi = self._adapt
        return (self.dt / a, lo, hi)

    @property
    def q_current(self) -> np.ndarray:
        """The process-noise intensity of the next step ((N·m)^2/s or N^2/s), a copy: the configured q,
        or the adapted one."""
        if self._imm is not None:
            return self._imm.q_current
        return self._q.copy() if self._adapt is None else self._qk.copy()

    def _adaptive_step(self, jacobians: Any) -> np.ndarray:
        """Wrench model with innovation-based adaptive Q (Mohamed & Schwarz 1999, Q̂ = K Ĉ K^T with Ĉ the
        innovation covariance over an exponential window τ; Mehra 1970), diagonal: one Kalman step
        (eq. 14-17, elementwise since every matrix is diagonal) with the current Q̂, then Q̂ for the next
        step from this innovation. Q̂ stays within [lower, upper] x the configured q (bounded), the gain
        in (0, 1): Γ̂ stays a weighted average of measured wrenches mapped by J_s^T."""
        if jacobians is None:
            raise ValueError("estimator.kalman.model = 'wrench': the step needs the sample's sensor Jacobians")
        a, lo, hi = self._adapt  # type: ignore[misc]
        dt, r, q = self.dt, self._r, self._q
        Pp = self._Pd + dt * self._qk
        S = Pp + r
        e = self._c.ravel() - self._x
        K = Pp / S
        self._x[:] = self._x + K * e
        IK = 1.0 - K
        self._Pd = IK * IK * Pp + K * K * r  # Joseph form
        self._cbar = (1.0 - a) * self._cbar + a * (e * e)
        self._qk = np.clip(K * K * self._cbar / dt, lo * q, hi * q)
        self._ek, self._Sk, self._Kk = e, S, K
        self._k += 1
        return self._wrench_output(jacobians)

    def _load_time_varying(self, P_start: np.ndarray) -> None:
        """r_model sensor: no precomputed schedule (R_k depends on the pose), filterpy's recursion every step."""
        self._M = np.zeros((0, self._nx, self._nx + len(SENSORS) * N_JOINTS))
        self._Ps = np.zeros((0, self._nx, self._nx))
        self._n, self._k = 0, 0
        self._ss = None
        self._P_load = P_start.copy()
        self._kf.P = P_start.copy()

    def _gain_matrix(self, K: np.ndarray) -> np.ndarray:
        """M = [I - K H, K S] (n, n + 21) of eq. 16 on [x̂; C]; per_cuff: [M; G M] (15 + 7 rows), so one
        product gives the new state and Γ̂ = G x̂ together."""
        IKH = np.eye(self._nx) - K @ self._H
        if self._order2:  # x̂ = (I - K H) F x̂[k-1] + K z: the prediction is not the identity
            IKH = IKH @ self._kf.F
        M = np.hstack((IKH, K @ self._sel))
        return M if self._G is None else np.vstack((M, self._G @ M))

    def _schedule_from(self, P_start: np.ndarray) -> _Schedule:
        """Run filterpy's covariance recursion from posterior ``P_start``.

        Returns (M[k] (n, nx (+ 7 per_cuff), nx + 21), Pm[k] (n, nx, nx), converged, P_start, P_end)."""
        kf = self._kf
        kf.x = np.zeros((self._nx, 1))
        kf.P = P_start.copy()
        z0 = np.zeros(self._nz)
        Ms, Ps = [], []
        prev = kf.P
        converged = False
        for _ in range(self._max_schedule):
            kf.predict()
            kf.update(z0)  # x stays 0; K and P do not depend on z
            Ms.append(self._gain_matrix(kf.K))
            Ps.append(kf.P.copy())
            if np.max(np.abs(kf.P - prev)) <= self._rtol * np.max(np.abs(kf.P)):
                converged = True
                break
            prev = Ps[-1]
        if not converged:
            log.info("Kalman covariance not converged within %d precomputed steps (model=%s, q=%s, r=%s, dt=%g): "
                     "filterpy runs online until it is", self._max_schedule, self.model, self._q.tolist(),
                     self._r.tolist(), self.dt)
        return np.stack(Ms), np.stack(Ps), converged, P_start.copy(), kf.P.copy()

    def _load(self, schedule: _Schedule) -> None:
        self._M, self._Ps, converged, self._P_load, P_end = schedule
        self._n = len(self._M)
        self._k = 0  # steps taken since the schedule was loaded
        self._kf.P = P_end.copy()  # where filterpy continues if the schedule runs out unconverged
        # steady state (gain matrix, posterior) once converged, else None
        self._ss = (self._M[-1], self._Ps[-1]) if converged else None

    def set_noise(self, q: Any, r_upper: Any, r_forearm: Any, r_handle: Any, dt: float,
                  sensor_noise: Any | None = None) -> None:
        """New Q, R or Δt (of this filter's model), bumplessly: x̂ and the current posterior P are kept,
        and the recursion (eq. 14-17) continues from that P with the new noise model. ``sensor_noise``
        (3, 6): the per-axis std of r_model sensor (None: the diagonal r_*)."""
        if sensor_noise is not None and self.model != "per_cuff":
            raise ConfigError("estimator.kalman.r_model: 'sensor' needs estimator.kalman.model = 'per_cuff'")
        P_now = self.P
        self._set_params(q, r_upper, r_forearm, r_handle, dt)
        self._set_sigma(sensor_noise)
        self._P0 = self._initial_P()
        self._initial = None  # recomputed on the next reset()
        if self._imm is not None:
            self._imm.set_noise(self._q, self._r, self.dt)  # its estimates and mode probabilities are kept
            self._P_load = self._P0.copy()
        elif self._adapt is not None:
            self._load_adaptive(np.diag(P_now).copy())
        elif self._sigma is None:
            self._load(self._schedule_from(P_now))
        else:
            self._load_time_varying(P_now)

    def reset(self, gamma0: Any | None = None) -> None:
        """Back to eq. 13: Pm[0] = Δt Q and x̂[0] = 0 (or ``gamma0``: the state, (7,) N·m for the paper
        model, e.g. a scheme-A estimate; (15,) per-cuff contributions for per_cuff; (18,) wrenches for wrench,
        also for order 2, whose rates then start at 0, or its whole state (36,))."""
        if self._imm is not None:
            self._load_imm()
            self._imm.reset(None if gamma0 is None else _vector("gamma0", gamma0, self._nx))
        elif self._adapt is not None:
            self._load_adaptive(np.diag(self._P0).copy())
        elif self._sigma is not None:
            self._load_time_varying(self._P0)
        else:
            if self._initial is None:
                self._initial = self._schedule_from(self._P0)
            self._load(self._initial)
        if self._order2 and gamma0 is not None and np.shape(gamma0) == (N_WRENCH,):  # wrenches, at rest
            self._x[:] = 0.0
            self._xF[:] = _vector("gamma0", gamma0, N_WRENCH)
        else:
            self._x[:] = 0.0 if gamma0 is None else _vector("gamma0", gamma0, self._nx)
        if self._G is not None:
            self._g[:] = self._G.dot(self._x)
        elif self.model == "wrench":
            self._g[:] = 0.0  # Γ̂ of the state needs a pose: 0 until the first step

    # -- state
    @property
    def x(self) -> np.ndarray:
        """The state x̂, a copy: Γ̂ (7,) N·m (paper), the per-cuff contributions (15,) N·m (per_cuff), the
        wrenches (18,) (wrench), [wrenches (18); their rates (18) per s] (wrench, order 2)."""
        return self._x.copy()

    @property
    def gamma(self) -> np.ndarray:
        """Γ̂ (7,) N·m after the last step, a new array (paper: = :attr:`x`)."""
        return self._x.copy() if self.model == "paper" else self._g.copy()

    @property
    def P(self) -> np.ndarray:
        """Posterior covariance Pm (n, n) in (N·m)^2 after the last step (at load: Δt Q after a reset,
        the carried-over posterior after :meth:`set_noise`). A copy."""
        k = self._k
        if self._imm is not None:
            return self._imm.P if k else self._P_load.copy()
        if k == 0:
            return self._P_load.copy()
        if self._adapt is not None:
            return np.diag(self._Pd)
        if self._sigma is not None:
            return self._kf.P.copy()
        if k <= self._n:
            return self._Ps[k - 1].copy()
        return self._ss[1].copy() if self._ss is not None else self._kf.P.copy()

    @property
    def K(self) -> np.ndarray:
        """Kalman gain (n, 15) used by the last step (of the next step before the first; r_model sensor:
        zeros before the first step, R_k being unknown until the pose is)."""
        k = self._k
        if self._imm is not None:  # no single gain: the mode-probability-weighted one
            return np.diag(self._imm.K)
        if self._adapt is not None:
            return np.diag(self._Kk)
        if self._sigma is not None:
            return self._kf.K.copy()
        if k > self._n:
            M = self._ss[0] if self._ss is not None else None
            if M is None:
                return self._kf.K.copy()
        else:
            M = self._M[min(max(k - 1, 0), self._n - 1)]
        return M[: self._nx, self._nx:] @ self._sel.T

    @property
    def converged(self) -> bool:
        """True once the covariance reached its fixed point (the gain is cached from then on)."""
        return self._ss is not None

    @property
    def schedule_length(self) -> int:
        """Number of precomputed gain steps (the last one is reused once converged)."""
        return self._n

    @property
    def steps(self) -> int:
        """Steps taken since the last reset()/set_noise()."""
        return self._k

    @property
    def filter(self) -> FilterpyRecursion:
        """The recursion object (filterpy's operations; its x is not kept live: use :attr:`x`)."""
        return self._kf

    def _online_step(self) -> None:
        """filterpy predict()+update() on this cycle's data; caches the gain once P has converged."""
        kf = self._kf
        P_prev = kf.P
        kf.x = self._x.reshape(self._nx, 1).copy()
        kf.predict()
        kf.update(self._c.ravel()[self._meas_index])
        self._xn[:] = kf.x[:, 0]
        if np.max(np.abs(kf.P - P_prev)) <= self._rtol * np.max(np.abs(kf.P)):
            self._ss = (self._gain_matrix(kf.K), kf.P.copy())
            log.info("Kalman covariance converged online after %d steps: gain cached", self._k + 1)

    # -- step
    @property
    def input_buffer(self) -> np.ndarray:
        """The (3, 7) contributions buffer :meth:`step_buffer` reads (a view; write the cycle's
        contributions into it)."""
        return self._c

    def step(self, contrib: Mapping[str, np.ndarray] | np.ndarray, jacobians: Any = None) -> np.ndarray:
        """One filter step with this cycle's contributions ({sensor: (7,)} or stacked (3, 7), N·m).
        ``jacobians``: the three sensor Jacobians (6, 7) of the sample's pose (SENSORS order, or a map),
        needed by r_model sensor (R_k), ignored otherwise. Returns Γ̂[k] (7,) N·m, a new array."""
        if isinstance(contrib, np.ndarray):
            if contrib is not self._c:
                self._c[:] = _stacked(contrib, self._c)
        else:
            _stacked(contrib, self._c)
        return self.step_buffer(jacobians)

    @property
    def innovation(self) -> np.ndarray:
        """r_model sensor / adaptive Q: the innovation z - x̂⁻ of the last step ((15,) N·m, or the (18,)
        wrench axes), a copy; IMM: z - ẑ of the mixture's prediction."""
        if self._imm is not None:
            return self._imm.innovation
        if self._adapt is not None:
            return self._ek.copy()
        return self._kf.y[:, 0].copy()

    @property
    def innovation_cov(self) -> np.ndarray:
        """r_model sensor / adaptive Q: its covariance S = P⁻ + R_k of the last step, a copy; IMM: the
        mixture's (18, 18), :attr:`WrenchIMM.innovation_cov`."""
        if self._imm is not None:
            return self._imm.innovation_cov
        if self._adapt is not None:
            return np.diag(self._Sk)
        return np.array(self._kf.S, dtype=np.float64)

    def _sensor_step(self, jacobians: Any) -> np.ndarray:
        """r_model sensor: R_k = J^T Σ J at this pose, then filterpy's predict()/update() (eq. 14-17)."""
        if jacobians is None:
            raise ValueError("estimator.kalman.r_model = 'sensor': the step needs the sample's sensor Jacobians")
        kf = self._kf
        kf.R = sensor_noise_covariance(jacobians, self._sigma, self._Rk)
        kf.x = self._x.reshape(self._nx, 1).copy()
        kf.predict()
        kf.update(self._c.ravel()[MEAS_INDEX])
        self._k += 1
        x = kf.x[:, 0]
        self._x[:] = x
        G = self._G
        assert G is not None  # per_cuff: Γ̂ = G x̂
        self._g[:] = G.dot(x)
        return self._g.copy()

    def _wrench_output(self, jacobians: Any) -> np.ndarray:
        """wrench model: Γ̂_j = Σ_s (J_s^T x̂_s)_j over the joints 1..reach_s of each sensor (7,), new."""
        if jacobians is None:
            raise ValueError("estimator.kalman.model = 'wrench': the step needs the sample's sensor Jacobians")
        Js = [jacobians[s] for s in SENSORS] if isinstance(jacobians, Mapping) else jacobians
        Jw = self._Jw  # the three Jacobians stacked (18, 7), columns past each sensor's reach zeroed
        Jw[0:6], Jw[6:12], Jw[12:18] = Js[0], Js[1], Js[2]
        np.multiply(Jw, _WRENCH_REACH, out=Jw)
        g = self._xF.dot(Jw)
        self._g[:] = g
        return g

    def step_buffer(self, jacobians: Any = None) -> np.ndarray:
        """:meth:`step` on the contributions (wrench model: the wrenches (3, 6)) already in
        :attr:`input_buffer`. Returns Γ̂[k] (7,), a new array."""
        if self._sigma is not None:
            return self._sensor_step(jacobians)
        if self._imm is not None:
            return self._imm_step(jacobians)
        if self._adapt is not None:
            return self._adaptive_step(jacobians)
        if self.model == "wrench" and jacobians is None:
            raise ValueError("estimator.kalman.model = 'wrench': the step needs the sample's sensor Jacobians")
        k = self._k
        if k < self._n:
            x = self._M[k].dot(self._v)
        elif self._ss is not None:
            x = self._ss[0].dot(self._v)
        else:
            self._online_step()
            x = self._xn.copy() if self._G is None else np.concatenate((self._xn, self._G.dot(self._xn)))
        self._k = k + 1
        if self.model == "wrench":
            self._x[:] = x
            return self._wrench_output(jacobians)
        if self._G is None:
            self._x[:] = x
            return x
        nx = self._nx
        self._x[:] = x[:nx]
        self._g[:] = x[nx:]
        return x[nx:]  # Γ̂ = G x̂, a view of this step's new array


# ----------------------------------------------------------------------------------------- comfort
def comfort_level(gamma: Any, tau_max_pos: Any, tau_max_neg: Any) -> np.ndarray:
    """Comfort level (eq. 6, Table I): cl_j = 1 - |τ_j| / τ_j,max (dimensionless, (7,)).

    τ_j,max is ``tau_max_pos[j]`` (N·m, Table I second column, positive rotation) when τ_j >= 0 and
    ``tau_max_neg[j]`` (third column, negative rotation) when τ_j < 0. Not clipped: cl < 0 means the
    torque exceeds the tabulated maximum strength. Uses 1 - max(τ/τ_pos, -τ/τ_neg), which equals the
    direction-dependent expression because exactly one of the two terms is >= 0.
    """
    g = np.asarray(gamma, dtype=np.float64)
    return 1.0 - np.maximum(g / tau_max_pos, g / -np.asarray(tau_max_neg, dtype=np.float64))


class _Comfort:
    """comfort_level with precomputed reciprocals (the per-cycle form), in three numpy calls:
    ``[-τ/τ_pos, τ/τ_neg] = τ @ A`` with A (7, 14) = [diag(-1/τ_pos) | diag(1/τ_neg)] (each output is
    one product plus exact zeros: the same bits as the elementwise products), then
    cl = 1 + min(-τ/τ_pos, τ/τ_neg) = 1 - max(τ/τ_pos, -τ/τ_neg)."""

    def __init__(self, tau_max_pos: Any, tau_max_neg: Any):
        pos = _vector("comfort.tau_max_pos", tau_max_pos, N_JOINTS, positive=True)
        neg = _vector("comfort.tau_max_neg", tau_max_neg, N_JOINTS, positive=True)
        self._ip, self._ineg = 1.0 / pos, -1.0 / neg
        self._A = np.hstack((np.diag(-self._ip), np.diag(-self._ineg)))  # (7, 14)
        self._t = np.zeros(2 * N_JOINTS)  # [-τ/τ_pos; τ/τ_neg]
        self._t0, self._t1 = self._t[:N_JOINTS], self._t[N_JOINTS:]
        self._ones = np.ones(N_JOINTS)  # an array operand: numpy adds it faster than the scalar 1.0

    def __call__(self, gamma: np.ndarray) -> np.ndarray:
        """cl (7,) of Γ̂ (7,) N·m, a new array."""
        return self.of_f64(_f64(gamma))

    def of_f64(self, gamma: np.ndarray) -> np.ndarray:
        """:meth:`__call__` of a float64 array (7,) (Estimator.step's own Γ̂: no conversion)."""
        gamma.dot(self._A, self._t)
        return np.add(np.minimum(self._t0, self._t1), self._ones)


# ----------------------------------------------------------------------------------------- wrapper
def _check_scheme(scheme: Any, key: str = "estimator.scheme") -> str:
    if scheme not in SCHEMES:
        raise ConfigError(f"{key}: {scheme!r} is not one of {list(SCHEMES)}")
    return scheme


def kalman_args(cfg: Any) -> tuple[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]]:
    """(``estimator.kalman.model``, (q, r_upper, r_forearm, r_handle, Δt)) of an arm config: q is
    ``estimator.kalman.q`` (7) for the paper model, [q_upper; q_forearm; q_handle] (15) for per_cuff,
    [q_wrench_upper; q_wrench_forearm; q_wrench_handle] (18) for wrench (whose r_* are the per-axis
    variances sensor_noise_s^2, (6,) each); with ``wrench_order`` 2 q is [q_wrench_rate_*] (18) instead."""
    model = cfg["estimator.kalman.model"]
    if model == "wrench":  # q_wrench_* (18) and the variances of sensor_noise_* (6 per sensor)
        key = "q_wrench_rate" if kalman_wrench_order(cfg) == 2 else "q_wrench"
        q = np.concatenate([cfg[f"estimator.kalman.{key}_{s}"] for s in SENSORS])
        r = [np.asarray(cfg[f"estimator.kalman.sensor_noise_{s}"], dtype=np.float64) ** 2 for s in SENSORS]
        return model, (q, r[0], r[1], r[2], cfg.dt)
    q = (cfg["estimator.kalman.q"] if model == "paper"
         else np.concatenate([cfg[f"estimator.kalman.q_{s}"] for s in SENSORS]))
    return model, (q, cfg["estimator.kalman.r_upper"], cfg["estimator.kalman.r_forearm"],
                   cfg["estimator.kalman.r_handle"], cfg.dt)


def kalman_wrench_order(cfg: Any) -> int:
    """``estimator.kalman.wrench_order`` of an arm config (1 when the model is not "wrench")."""
    return int(cfg["estimator.kalman.wrench_order"]) if cfg["estimator.kalman.model"] == "wrench" else 1


def kalman_sensor_noise(cfg: Any) -> np.ndarray | None:
    """The per-axis sensor-noise std (3, 6) (N, N·m) of ``estimator.kalman.sensor_noise_*`` when
    ``estimator.kalman.r_model`` is "sensor", else None (the diagonal r_*)."""
    if cfg["estimator.kalman.r_model"] != "sensor":
        return None
    return np.stack([np.asarray(cfg[f"estimator.kalman.sensor_noise_{s}"], dtype=np.float64) for s in SENSORS])


def kalman_q_adapt(cfg: Any) -> tuple[float, float, float] | None:
    """(τ s, lower, upper) of ``estimator.kalman.q_adapt_tau_s`` / ``q_adapt_bounds``, None when τ = 0 (fixed Q)."""
    tau = float(cfg["estimator.kalman.q_adapt_tau_s"])
    if tau <= 0.0:
        return None
    lo, hi = (float(v) for v in cfg["estimator.kalman.q_adapt_bounds"])
    return (tau, lo, hi)


def kalman_imm(cfg: Any) -> tuple[int, float, float, float, float, float] | None:
    """(modes, lower, upper, p_stay, rate_tau_s, rate_share) of ``estimator.kalman.imm_*``, None when
    imm_modes = 0 (no IMM bank)."""
    modes = int(cfg["estimator.kalman.imm_modes"])
    if modes == 0:
        return None
    lo, hi = (float(v) for v in cfg["estimator.kalman.imm_q_range"])
    return (modes, lo, hi, float(cfg["estimator.kalman.imm_p_stay"]), float(cfg["estimator.kalman.imm_rate_tau_s"]),
            float(cfg["estimator.kalman.imm_rate_share"]))


def kalman_from_config(cfg: Any) -> KalmanEstimator:
    """Scheme B's filter of the config's ``estimator.kalman.*`` (model and noise), from eq. 13."""
    model, args = kalman_args(cfg)
    return KalmanEstimator(*args, model=model, sensor_noise=kalman_sensor_noise(cfg), q_adapt=kalman_q_adapt(cfg),
                           wrench_order=kalman_wrench_order(cfg), imm=kalman_imm(cfg))


class Estimator:
    """One arm's estimator: the model's sensor Jacobians at the sample's pose, the per-sensor
    contributions, Γ̂ of the configured scheme and the comfort level, as a :class:`TorqueEstimate`.

    ``cfg`` is the arm's :class:`exo_ul8.config.ArmConfig` (``estimator.*``, ``comfort.*``,
    ``loop.rate_hz``); ``model`` anything with ``sensor_jacobians(q) -> {sensor: (6, 7)}`` (LOCAL
    frames), normally :class:`exo_ul8.model.ArmModel`.

    Both schemes run on every sample (scheme A costs ~1 µs, the scheduled Kalman step ~2 µs), and only
    the selected one is published. So :meth:`set_scheme` is instantaneous and needs no state hand-over:
    the Kalman filter has seen every sample and holds the filter's own estimate when B is selected.
    (The published Γ̂ itself may step between the A and B estimates at a switch; the reference
    generator's limits keep the motion continuous.)
    """

    def __init__(self, cfg: Any, model: Any):
        self.arm: str = cfg.arm
        self._model = model
        self.hyper = HyperGainEstimator(cfg["estimator.hyper_gains.alpha"])
        self.kalman = kalman_from_config(cfg)
        # contributions are computed where scheme B reads them (the wrench model reads the wrenches instead)
        self._C = self.kalman.input_buffer if self.kalman.model != "wrench" else np.zeros((len(SENSORS), N_JOINTS))
        self._comfort = _Comfort(cfg["comfort.tau_max_pos"], cfg["comfort.tau_max_neg"])
        self.scheme: str = _check_scheme(cfg["estimator.scheme"])
        self.cfg = cfg
        self._pin = _pinocchio_frames(model)
        self._row_cache: tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...]] | None = None

    def set_scheme(self, scheme: str) -> None:
        """Publish scheme ``"A"`` or ``"B"`` from the next sample on (both keep running)."""
        scheme = _check_scheme(scheme)
        if scheme != self.scheme:
            log.info("%s arm: estimator scheme %s -> %s", self.arm, self.scheme, scheme)
        self.scheme = scheme

    def apply_config(self, cfg: Any) -> None:
        """Adopt a new (validated) config without resetting state needlessly: the Kalman filter keeps
        Γ̂ and P and only re-runs its covariance schedule when q, r or Δt changed; a change of
        ``estimator.kalman.model`` (another state) starts a new filter from eq. 13."""
        if cfg.arm != self.arm:
            raise ConfigError(f"config of arm {cfg.arm!r} given to the {self.arm} estimator")
        scheme = _check_scheme(cfg["estimator.scheme"])
        self.hyper.set_alpha(cfg["estimator.hyper_gains.alpha"])
        comfort = _Comfort(cfg["comfort.tau_max_pos"], cfg["comfort.tau_max_neg"])
        model, new = kalman_args(cfg)
        sig = kalman_sensor_noise(cfg)
        r_model = cfg["estimator.kalman.r_model"]
        if model != self.kalman.model or r_model != self.kalman.r_model or \
                kalman_q_adapt(cfg) != self.kalman.q_adapt or kalman_imm(cfg) != self.kalman.imm or \
                kalman_wrench_order(cfg) != self.kalman.wrench_order:  # another model: a new filter from eq. 13
            log.info("%s arm: scheme B model %s/%s -> %s/%s (filter reset)", self.arm, self.kalman.model,
                     self.kalman.r_model, model, r_model)
            kalman = kalman_from_config(cfg)
            if kalman.model == "wrench":
                self.kalman, self._C = kalman, np.array(self._C)
            else:
                kalman.input_buffer[:] = self._C
                self.kalman, self._C = kalman, kalman.input_buffer
        elif any(not np.array_equal(np.asarray(a), np.asarray(b))
                 for a, b in zip(new, kalman_args(self.cfg)[1], strict=True)) or (
                sig is not None and not np.array_equal(sig, np.asarray(self.kalman.sensor_noise))):
            self.kalman.set_noise(*new, sensor_noise=sig)
        self._comfort = comfort
        self.set_scheme(scheme)
        self.cfg = cfg

    def reset(self) -> None:
        """Restart the Kalman filter from eq. 13 (scheme A has no state)."""
        self.kalman.reset()

    def _rows(self) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        """(C.ravel(), the rows of C) for the current contributions buffer ``self._C`` (views, cached
        while the buffer is the same object: a new Kalman filter brings a new buffer)."""
        C = self._C
        cached = self._row_cache
        if cached is None or cached[0] is not C:
            cached = self._row_cache = (C, C.reshape(-1), tuple(C))
        return cached[1], cached[2]

    def contributions(self, q: np.ndarray, wrench: Mapping[str, np.ndarray]) -> np.ndarray:
        """Stacked contributions (3, 7) N·m at pose ``q`` (rad): row i is J_s^T F_s for SENSORS[i].
        An internal buffer, overwritten by the next call."""
        J = self._model.sensor_jacobians(q)
        rows = self._rows()[1]
        for i, s in enumerate(SENSORS):
            _f64(wrench[s]).dot(J[s], rows[i])  # the product of sensor_contributions (np.dot), into row i
        return self._C

    def step(self, sample: SensorSample) -> TorqueEstimate:
        """Γ̂ of the configured scheme for one sensor sample; ``seq``, ``t_ns`` and ``arm`` are copied.

        Raises SafetyError (before touching any filter state) if a contribution is not finite.

        The per-cycle path (≤ 10 µs per arm is the goal; every numpy/pinocchio call costs 0.3-0.6 µs,
        so the path is counted in calls): with an :class:`exo_ul8.model.ArmModel` the Jacobians come
        straight from pinocchio (one ``computeJointJacobians``, one ``getFrameJacobian`` per sensor,
        which places its frame itself: no ``updateFramePlacements``) and each contribution is the same
        ``F @ J`` product as :func:`sensor_contributions`, written straight into row i of the Kalman
        filter's input buffer. The columns past a sensor are left as pinocchio writes them (exactly +0.0
        where the frame's kinematic support is joints 1..reach, checked once at construction; otherwise
        set to 0.0 after the product): bit for bit what the general path (``model.sensor_jacobians``)
        gives. Scheme A and the finiteness check are one product (:class:`HyperGainEstimator`'s row 7
        sums the 21 contributions: any inf or NaN shows there), scheme B is the Kalman step on the
        shared buffer, the comfort level three ufunc calls, and the message gets one copy of the
        contributions (its three rows)."""
        C = self._C
        cached = self._row_cache
        if cached is None or cached[0] is not C:
            cached = self._row_cache = (C, C.reshape(-1), tuple(C))
        flat, rows = cached[1], cached[2]
        w = sample.wrench
        pin_ = self._pin
        if pin_ is None:
            J = self._model.sensor_jacobians(sample.q)
            for i, s in enumerate(SENSORS):
                _f64(w[s]).dot(J[s], rows[i])
            jac: Any = J
        else:
            m, d, (f_u, f_f, f_h), local, tails = pin_
            q = sample.q
            if q.__class__ is not np.ndarray or q.dtype is not _F64 or q.shape != (N_JOINTS,):
                q = self._model._qv(q)
            _pin_mod.computeJointJacobians(m, d, q)
            gfj = _pin_mod.getFrameJacobian
            J0, J1, J2 = gfj(m, d, f_u, local), gfj(m, d, f_f, local), gfj(m, d, f_h, local)
            jac = (J0, J1, J2)  # r_model sensor's R_k (only its columns 1..reach are read)
            try:  # float64 arrays (every decoded or simulated sample): F @ J straight into row i
                w[_S0].dot(J0, rows[0])
                w[_S1].dot(J1, rows[1])
                w[_S2].dot(J2, rows[2])
            except (AttributeError, TypeError):  # lists, other dtypes: the same product after conversion
                for i, s in enumerate(SENSORS):
                    _f64(w[s]).dot(jac[i], rows[i])
            for i, n_cols in tails:  # frames whose support is not exactly joints 1..reach (see _pinocchio_frames)
                rows[i][n_cols:] = 0.0
        g8 = self.hyper._W8.dot(flat)  # [Γ̂_A (7); Σ C]
        if not math.isfinite(g8[N_JOINTS]):  # any inf or nan propagates into the sum
            bad = [s for i, s in enumerate(SENSORS) if not np.isfinite(C[i]).all()]
            raise SafetyError(f"non-finite joint torque contribution from sensor(s) {bad or 'sum (overflow)'} "
                              f"(seq {sample.seq})")
        kal = self.kalman
        if kal.model == "wrench":  # its measurement is the wrenches themselves
            wb = kal.input_buffer
            for i, s in enumerate(SENSORS):
                wb[i] = w[s]
        g_b = kal.step_buffer(jac)
        scheme = self.scheme
        gamma = g8[:N_JOINTS] if scheme == "A" else g_b
        Cc = C.copy()
        contrib = {_S0: Cc[0], _S1: Cc[1], _S2: Cc[2]}
        if _TE_POSITIONAL:  # the dataclass's own __init__, without keyword matching
            return TorqueEstimate(sample.arm, sample.seq, sample.t_ns, 0, scheme, gamma, contrib,
                                  self._comfort.of_f64(gamma))
        return TorqueEstimate(arm=sample.arm, seq=sample.seq, t_ns=sample.t_ns, scheme=scheme, gamma=gamma,
                              contrib=contrib, comfort=self._comfort.of_f64(gamma))


#: TorqueEstimate's fields in the order Estimator.step passes them positionally (checked at import: if
#: the message gains or reorders a field, step falls back to keywords)
_TE_POSITIONAL: bool = tuple(f.name for f in dataclasses.fields(TorqueEstimate)) == (
    "arm", "seq", "t_ns", "run", "scheme", "gamma", "contrib", "comfort")
_F64 = np.dtype(np.float64)


def _f64(a: Any) -> np.ndarray:
    """``a`` as a float64 array (no copy when it is one)."""
    return a if a.__class__ is np.ndarray and a.dtype is _F64 else np.asarray(a, dtype=np.float64)


def _pinocchio_frames(model: Any) -> tuple[Any, Any, tuple[int, int, int], Any, tuple[tuple[int, int], ...]] | None:
    """(pinocchio model, data, frame ids in SENSORS order, LOCAL, ((row, reachable joints) of the frames
    whose columns past the sensor must be zeroed, ...)) for the fast path of :meth:`Estimator.step` when
    ``model`` is an :class:`exo_ul8.model.ArmModel`; None otherwise (then
    ``model.sensor_jacobians`` is used, and also when this pinocchio's ``getFrameJacobian`` does not
    place its frame itself: checked here once, so the fast path never reads a stale frame placement)."""
    from exo_ul8.model import SENSOR_FRAMES, ArmModel

    if not isinstance(model, ArmModel) or type(model).sensor_jacobians is not ArmModel.sensor_jacobians:
        return None
    m = model.model
    frames = []
    for i, s in enumerate(SENSORS):
        fid, n_cols = model.frame_ids[SENSOR_FRAMES[s]], SENSOR_REACH[s]
        # pinocchio writes only the columns of the joints that support the frame and leaves the others
        # exactly +0.0: when that support is joints 1..n_cols (all joints have nv = 1), the zeroing of
        # ArmModel.sensor_jacobians is a no-op and is skipped (0 = skip); otherwise it is done here
        support = list(m.supports[m.frames[fid].parentJoint])
        structural = support == list(range(n_cols + 1)) and all(m.joints[j].nv == 1 for j in support[1:])
        frames.append((i, s, fid, 0 if structural or n_cols >= N_JOINTS else n_cols))
    if not _frame_jacobian_places_frame(m, [f[2] for f in frames]):
        log.warning("pinocchio %s: getFrameJacobian reads a stale frame placement; the estimator takes the "
                    "general path (model.sensor_jacobians)", getattr(_pin_mod, "__version__", "?"))
        return None
    fids = (frames[0][2], frames[1][2], frames[2][2])
    tails = tuple((i, n_cols) for i, _s, _fid, n_cols in frames if n_cols)
    return m, model.data, fids, _pin_mod.ReferenceFrame.LOCAL, tails


def _frame_jacobian_places_frame(m: Any, frame_ids: list[int]) -> bool:
    """True when ``getFrameJacobian`` after ``computeJointJacobians`` alone gives the same bits as after
    ``updateFramePlacements`` too (pinocchio computes oMf of the frame inside getFrameJacobian), at a few
    poses, on fresh data (whose frame placements are the identity, so a stale read would show)."""
    rng = np.random.default_rng(0)
    lo, hi = np.asarray(m.lowerPositionLimit), np.asarray(m.upperPositionLimit)
    local = _pin_mod.ReferenceFrame.LOCAL
    for _ in range(3):
        q = lo + (hi - lo) * rng.uniform(0.1, 0.9, m.nq)
        d_fast, d_full = m.createData(), m.createData()
        _pin_mod.computeJointJacobians(m, d_fast, q)
        _pin_mod.computeJointJacobians(m, d_full, q)
        _pin_mod.updateFramePlacements(m, d_full)
        for fid in frame_ids:
            a = _pin_mod.getFrameJacobian(m, d_fast, fid, local)
            b = _pin_mod.getFrameJacobian(m, d_full, fid, local)
            if a.tobytes() != b.tobytes():
                return False
    return True
