"""Identify scheme B's noise model (``estimator.kalman.q`` (7), ``r_upper`` (3), ``r_forearm`` (5),
``r_handle`` (7)) from the measured joint-torque contributions of a recording. Pure core: arrays
in, :class:`KalmanTuning` out; reading the recording is :mod:`services.tune.main`'s job.

Two autocovariance least-squares (ALS, Odelson, Rajamani & Rawlings, Automatica 42:303, 2006; see
:mod:`services.tune.als`) identifications run on the same samples:

* **Scheme B's own model** (paper eq. 8, 10): the state Γ (7) is a random walk with per-step
  covariance Δt·diag(q) (the estimator core's eq. 14), every measured contribution
  z̄ = [(Ju^T Fu)_1:3; (Jf^T Ff)_1:5; (Jw^T Fw)_1:7] sees Γ plus white noise of variance r_i. ALS
  gives q (7) and r (15): the values for ``[estimator.kalman]``, with which the filter's innovations
  have the covariance the filter assumes.
* **Per-channel sensor noise**: each of the 15 contributions alone as a band-limited signal plus
  white noise; least squares on the autocovariance of its first differences (the signal's part
  smooth in the lag, the white part the alternating [2, -1] at lags 0, 1: :func:`white_noise_variance`)
  gives the white part of each, i.e. the sensor noise mapped through J_s^T; the median over 2 s
  windows keeps fast movements (the familiarisation tour) from leaking into it. (A state-space signal
  model, a double integrator, was tried first: it counts the person's tremor and motor noise as
  sensor noise, 1.2-6x too much on a simulated trial.) The paper's model calls everything in which the three
  sensors disagree "measurement noise", so its r is the sensor noise *plus* that disagreement
  (each sensor physically carries only part of the arm's torque); the report gives both, and their
  ratio says how much of scheme B's r is sensor noise.

With ``model="per_cuff"`` (:func:`tune_per_cuff`; the estimator's opt-in model beyond the paper:
each of the 15 contributions is its own random walk, H = I15, Γ̂ = their sum per joint) the model
decouples into 15 scalar random-walk + white-noise channels (Q and R diagonal, H = I), identified
channel by channel: r_i = the white (sensor-noise) part above, and q_i from the lag-0 ALS equation
of that channel at the filter's own gain, ``E[e^2] = P-(q_i, r_i) + r_i`` (solved exactly, a 1-D root:
the innovations then have the variance the filter assumes). Why not the lags 1..N of ALS for q: the
contributions are smooth, not random walks, and the lag >= 1 equations of a random walk trade q
against r to fit a shape the data do not have (r 0.8-1.5x the sensor noise); fixing r at the
identified sensor noise and matching the variance keeps both where they are physically meaningful.

Consistency and whiteness of the filter (before = the given/shipped values, after = the tuned
ones) are measured on the same data with the steady-state filter: the normalised innovation
squared (NIS) summed over 1 s windows against its two-sided 95 % chi-square bounds, and the
normalised autocorrelation of every innovation channel at lags 1..20 against +-1.96/sqrt(N).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import brentq
from scipy.signal import lfilter
from scipy.special import gammainc, gammaincinv

from exo_ul8.errors import ExoError
from services.estimator.core import H_MEAS, KALMAN_MODELS, N_MEAS, SENSOR_REACH
from services.tune.als import ALSResult, LinearModel, als, innovations, steady_gain

#: samples of a filter's start-up left out of the statistics, per segment
BURN_SAMPLES = 50
#: the shortest contiguous run of usable samples that is used (s)
MIN_SEGMENT_S = 2.0
#: usable samples needed in total (s) for 22 parameters from autocovariances at 10 lags
MIN_USABLE_S = 20.0
#: NIS window (s)
NIS_WINDOW_S = 1.0
#: fraction of NIS windows that must be inside the bounds for the model to count as fitting the data
NIS_GOAL = 0.9
#: lags of the whiteness test
WHITENESS_LAGS = 20
#: lags of the ALS fit
ALS_LAGS = 10
#: lags and polynomial degree of the per-channel white-noise fit (:func:`white_noise_variance`)
WHITE_LAGS = 12
WHITE_DEGREE = 4
#: window of the robust per-channel white-noise fit (s)
WHITE_WINDOW_S = 2.0
#: lower bound of the identified q ((N·m)^2/s): a joint whose torque the data never excites would
#: otherwise get q = 0, a filter that never moves
Q_FLOOR = 1e-3
#: lower bound of a per_cuff channel's q ((N·m)^2/s): a contribution that never changes (a cuff that
#: feels nothing of a joint) gets the slowest filter, not one that never moves
Q_FLOOR_CUFF = 1e-6

#: channel names of z̄, e.g. "upper.j1", "handle.j7"
CHANNELS: tuple[str, ...] = tuple(f"{s}.j{j + 1}" for s in SENSOR_REACH for j in range(SENSOR_REACH[s]))


class TuningError(ExoError):
    """The data cannot identify the noise model (names what is missing and how much is needed)."""


@dataclass(frozen=True)
class FilterCheck:
    """NIS and whiteness of scheme B's steady-state filter on the data."""

    nis_inside: float          #: fraction of NIS windows inside the 95 % chi-square bounds
    nis_mean_per_dof: float    #: mean NIS / 15 (1 when consistent)
    n_windows: int
    white_inside: float        #: fraction of (channel, lag 1..20) autocorrelations inside +-1.96/sqrt(N)
    max_abs_autocorr: float
    #: fraction of (channel, window) NIS of each channel alone (its e_i^2 / S_ii) inside the 95 % bounds
    nis_inside_channel: float = float("nan")
    #: the largest |correlation| between two channels' normalised innovations (NIS assumes 0)
    max_abs_cross_corr: float = float("nan")
    #: mean NIS / dof over the third of the windows with the least / the most change of the data
    nis_rest: float = float("nan")
    nis_moving: float = float("nan")
    #: the fraction of windows inside the bounds if the innovations were white, Gaussian, of the variance
    #: the filter assumes per channel and cross-correlated as measured: the ceiling the measured
    #: cross-correlation alone sets (1 - 0.05 when uncorrelated)
    nis_ceiling: float = float("nan")

    @property
    def consistent(self) -> bool:
        """The check the goal asks for: NIS inside its 95 % bounds in at least 90 % of windows."""
        return bool(self.nis_inside >= NIS_GOAL)


@dataclass(frozen=True)
class KalmanTuning:
    """Result of :func:`tune_kalman` / :func:`tune_per_cuff`. Units: q (N·m)^2/s, r and r_sensor (N·m)^2."""

    q: np.ndarray                    #: (7,) paper model, (15,) per_cuff (CHANNELS order)
    r: np.ndarray                    #: (15,) in CHANNELS order
    r_sensor: np.ndarray             #: (15,) white (sensor-noise) part per channel
    before: FilterCheck
    after: FilterCheck
    n_samples: int
    n_segments: int
    duration_s: float
    dt: float
    residual: float
    q_before: np.ndarray = field(default_factory=lambda: np.zeros(7))
    r_before: np.ndarray = field(default_factory=lambda: np.zeros(N_MEAS))
    model: str = "paper"             #: estimator.kalman.model the values are for

    def r_split(self, r: np.ndarray | None = None) -> dict[str, np.ndarray]:
        r = self.r if r is None else r
        out, i = {}, 0
        for s, n in SENSOR_REACH.items():
            out[s] = r[i:i + n]
            i += n
        return out

    def toml(self) -> str:
        """The ``[estimator.kalman]`` snippet."""
        def fmt(a: np.ndarray) -> str:
            return "[" + ", ".join(f"{float(x):.6g}" for x in a) + "]"
        rs = self.r_split()
        head = ("[estimator.kalman]\n"
                f"# identified by `exo tune kalman --model {self.model}` (ALS, Odelson et al. 2006) from "
                f"{self.duration_s:.1f} s of data\n"
                f"model = \"{self.model}\"\n")
        if self.model == "paper":
            q = f"q = {fmt(self.q)}\n"
        else:
            qs = self.r_split(self.q)
            q = "".join(f"q_{s} = {fmt(qs[s])}\n" for s in SENSOR_REACH)
        return head + q + "".join(f"r_{s} = {fmt(rs[s])}\n" for s in SENSOR_REACH)


def paper_model(dt: float) -> LinearModel:
    """Scheme B's model (eq. 8, 10): A = I7, C = H (15, 7), Qw = Δt diag(q), R = diag(r)."""
    n = H_MEAS.shape[1]
    E, F = np.eye(n), np.eye(N_MEAS)
    return LinearModel(np.eye(n), H_MEAS.copy(), tuple(dt * np.outer(E[i], E[i]) for i in range(n)),
                       tuple(np.outer(F[i], F[i]) for i in range(N_MEAS)))


def per_cuff_model(dt: float) -> LinearModel:
    """The per_cuff model: A = I15, C = I15, Qw = Δt diag(q) (15), R = diag(r) (15)."""
    E = np.eye(N_MEAS)
    return LinearModel(np.eye(N_MEAS), np.eye(N_MEAS), tuple(dt * np.outer(E[i], E[i]) for i in range(N_MEAS)),
                       tuple(np.outer(E[i], E[i]) for i in range(N_MEAS)))


def model_of(name: str, dt: float) -> LinearModel:
    """The :class:`LinearModel` of ``estimator.kalman.model`` ``name``."""
    if name not in KALMAN_MODELS:
        raise TuningError(f"unknown scheme B model {name!r}: one of {list(KALMAN_MODELS)}")
    return paper_model(dt) if name == "paper" else per_cuff_model(dt)


def channel_model(dt: float) -> LinearModel:
    """One contribution as a smooth signal: [s, ds/dt] double integrator (white acceleration of
    per-step covariance G G^T, G = [dt^2/2, dt]) observed with white noise."""
    A = np.array([[1.0, dt], [0.0, 1.0]])
    G = np.array([dt * dt / 2.0, dt])
    return LinearModel(A, np.array([[1.0, 0.0]]), (np.outer(G, G),), (np.eye(1),))


def white_noise_variance(segments: Sequence[np.ndarray], lags: int = WHITE_LAGS, degree: int = WHITE_DEGREE) -> float:
    """Variance of the white part of one channel (its segments (N_s,) each): autocovariance least squares
    on the first differences d = Δy, whose autocovariance is ``g(k) = s(k) + r w(k)`` with
    ``w = [2, -1, 0, ...]`` (white noise of variance r, differenced) and ``s(k)`` the autocovariance of
    the signal's increments, smooth in the lag k for a band-limited signal (physiological content
    < 15 Hz at 100 Hz sampling): ``s`` is a polynomial of ``degree`` in k over lags 0..``lags``, and
    (r, polynomial) is one linear least-squares solve. The alternating w cannot be mimicked by the
    smooth polynomial, which is what separates sensor noise from tremor and motor noise."""
    acc = np.zeros(lags + 1)
    cnt = np.zeros(lags + 1)
    for y in segments:
        d = np.diff(np.asarray(y, dtype=float))
        d = d - d.mean()
        n = d.size
        for k in range(min(lags + 1, n)):
            acc[k] += d[k:] @ d[: n - k]
            cnt[k] += n - k
    g = acc / np.maximum(cnt, 1)
    w = np.zeros(lags + 1)
    w[0], w[1] = 2.0, -1.0
    kk = np.arange(lags + 1) / lags
    A = np.column_stack([w] + [kk ** p for p in range(degree + 1)])
    sol = np.linalg.lstsq(A, g, rcond=None)[0]
    return max(float(sol[0]), 1e-12)


def robust_white_noise_variance(segments: Sequence[np.ndarray], window: int) -> float:
    """Median of :func:`white_noise_variance` over consecutive windows of ``window`` samples: sensor
    noise is stationary, the person's movements are not, and the few windows of fast movement (which
    leak signal into the white part) do not move a median. Pooled over all samples when there are
    fewer than 5 windows."""
    est = [white_noise_variance([y[a:a + window]]) for y in segments
           for a in range(0, len(y) - window + 1, window)]
    if len(est) < 5:
        return white_noise_variance(segments)
    return float(np.median(est))


def segments_of(usable: np.ndarray, min_len: int) -> list[slice]:
    """Contiguous runs of True in ``usable`` (N,) at least ``min_len`` long."""
    u = np.concatenate(([False], np.asarray(usable, bool), [False]))
    d = np.diff(u.astype(np.int8))
    starts, ends = np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]
    return [slice(int(a), int(b)) for a, b in zip(starts, ends, strict=True) if b - a >= min_len]


def check_filter(z_segments: Sequence[np.ndarray], q: np.ndarray, r: np.ndarray, dt: float,
                 model: str = "paper") -> FilterCheck:
    """NIS over 1 s windows and innovation whiteness of the steady-state scheme-B filter of ``model``
    (q (7,) paper, (15,) per_cuff; r (15,)); besides the filter's NIS: each channel's own NIS over the
    same windows, the largest cross-correlation of the normalised innovations, and the mean NIS of the
    quietest and the busiest third of the windows (by the mean |Δz̄| in the window)."""
    m = model_of(model, dt)
    Qw, R = dt * np.diag(q), np.diag(r)
    L, P = steady_gain(m.A, m.C, Qw, R)
    S = m.C @ P @ m.C.T + R
    Sinv = np.linalg.inv(S)
    # whitening: u = W e has identity covariance when S is right
    W = np.linalg.cholesky(Sinv).T
    win = max(1, int(round(NIS_WINDOW_S / dt)))
    dof = N_MEAS * win  # chi-square quantile: 2 gammaincinv(dof / 2, p)
    lo, hi = 2.0 * gammaincinv(dof / 2.0, 0.025), 2.0 * gammaincinv(dof / 2.0, 0.975)
    lo1, hi1 = 2.0 * gammaincinv(win / 2.0, 0.025), 2.0 * gammaincinv(win / 2.0, 0.975)
    sd = np.sqrt(np.diag(S))
    nis_w, nis_all, act_w, inside_ch, total_ch = [], [], [], 0, 0
    inside_ac, total_ac, max_ac = 0, 0, 0.0
    cross = np.zeros((N_MEAS, N_MEAS))
    n_cross = 0
    for y in z_segments:
        e = innovations(m, L, y, np.linalg.pinv(m.C) @ y[0])[BURN_SAMPLES:]
        if e.shape[0] < win:
            continue
        nis = np.einsum("ki,ij,kj->k", e, Sinv, e)
        nis_all.append(nis)
        nw = e.shape[0] // win
        nis_w.extend(nis[: nw * win].reshape(nw, win).sum(axis=1).tolist())
        act = np.abs(np.diff(y[BURN_SAMPLES - 1:], axis=0)).sum(axis=1)
        act_w.extend(act[: nw * win].reshape(nw, win).mean(axis=1).tolist())
        en = e / sd
        ch = (en[: nw * win] ** 2).reshape(nw, win, N_MEAS).sum(axis=1)
        inside_ch += int(np.sum((ch >= lo1) & (ch <= hi1)))
        total_ch += ch.size
        cross += en.T @ en
        n_cross += en.shape[0]
        u = e @ W.T
        u = u - u.mean(axis=0)
        N = u.shape[0]
        if N > 4 * WHITENESS_LAGS:
            var = (u * u).sum(axis=0)
            band = 1.96 / np.sqrt(N)
            for j in range(1, WHITENESS_LAGS + 1):
                rho = (u[j:] * u[:-j]).sum(axis=0) / np.where(var > 0, var, 1.0)
                inside_ac += int(np.sum(np.abs(rho) <= band))
                total_ac += rho.size
                max_ac = max(max_ac, float(np.max(np.abs(rho))))
    nw = np.array(nis_w)
    mean = float(np.concatenate(nis_all).mean() / N_MEAS) if nis_all else float("nan")
    rest = moving = max_cc = float("nan")
    if nw.size >= 3:
        order = np.argsort(np.array(act_w), kind="stable")
        third = nw.size // 3
        rest, moving = float(nw[order[:third]].mean() / dof), float(nw[order[-third:]].mean() / dof)
    ceiling = float("nan")
    if n_cross:
        cc = cross / n_cross
        d = np.sqrt(np.diag(cc))
        cc = cc / np.outer(d, d)
        max_cc = float(np.max(np.abs(cc - np.diag(np.diag(cc)))))
        # NIS of a window = sum of win i.i.d. u^T A u, u ~ N(0, cc), A = D^1/2 S^-1 D^1/2 (D = diag S):
        # mean win tr(A cc), variance 2 win tr((A cc)^2); a moment-matched gamma gives the fraction inside
        A = sd[:, None] * Sinv * sd[None, :]
        Ac = A @ cc
        mean_w, var_w = win * float(np.trace(Ac)), 2.0 * win * float(np.trace(Ac @ Ac))
        shape, scale = mean_w * mean_w / var_w, var_w / mean_w
        ceiling = float(gammainc(shape, hi / scale) - gammainc(shape, lo / scale))
    return FilterCheck(float(np.mean((nw >= lo) & (nw <= hi))) if nw.size else float("nan"), mean, int(nw.size),
                       inside_ac / total_ac if total_ac else float("nan"), max_ac,
                       inside_ch / total_ch if total_ch else float("nan"), max_cc, rest, moving, ceiling)


def _usable_segments(z_segments: Sequence[np.ndarray], dt: float) -> list[np.ndarray]:
    """The segments of at least MIN_SEGMENT_S, checked; TuningError when there are too few."""
    z_segments = [np.asarray(z, dtype=float) for z in z_segments]
    for z in z_segments:
        if z.ndim != 2 or z.shape[1] != N_MEAS:
            raise TuningError(f"each segment of contributions must have shape (N, {N_MEAS}), got {z.shape}")
        if not np.isfinite(z).all():
            raise TuningError("non-finite joint-torque contribution in the data")
    min_len = int(round(MIN_SEGMENT_S / dt))
    z_segments = [z for z in z_segments if z.shape[0] >= min_len]
    n = sum(z.shape[0] for z in z_segments)
    if n * dt < MIN_USABLE_S:
        raise TuningError(f"too little data to identify the noise model: {n * dt:.1f} s of usable samples in runs "
                          f"of at least {MIN_SEGMENT_S:g} s; at least {MIN_USABLE_S:g} s are needed "
                          f"({int(MIN_USABLE_S / dt)} samples at {1 / dt:g} Hz)")
    return z_segments


def sensor_noise(z_segments: Sequence[np.ndarray], dt: float) -> np.ndarray:
    """The white (sensor-noise) part (15,) (N·m)^2 of every contribution (:func:`robust_white_noise_variance`)."""
    win = int(round(WHITE_WINDOW_S / dt))
    return np.array([robust_white_noise_variance([z[:, i] for z in z_segments], win) for i in range(N_MEAS)])


def tune_kalman(z_segments: Sequence[np.ndarray], dt: float, q0: np.ndarray, r0: np.ndarray) -> KalmanTuning:
    """Identify q (7) and r (15) of scheme B and the per-channel sensor noise from contiguous
    segments of z̄ (each (N_s, 15), N·m) sampled every ``dt`` s; ``q0``/``r0`` are the current
    values (the starting gain and the "before" of the report)."""
    z_segments = _usable_segments(z_segments, dt)
    n = sum(z.shape[0] for z in z_segments)
    q0 = np.asarray(q0, dtype=float)
    r0 = np.asarray(r0, dtype=float)
    # per-channel white noise first: it is the floor of scheme B's r (r = sensor noise + disagreement)
    r_sensor = sensor_noise(z_segments, dt)
    floor = np.concatenate((np.full(7, Q_FLOOR), r_sensor))
    res: ALSResult = als(paper_model(dt), z_segments, np.maximum(np.concatenate((q0, r0)), floor), lags=ALS_LAGS,
                         burn=BURN_SAMPLES, floor=floor)
    q = res.theta[:7]
    r = res.theta[7:]
    before = check_filter(z_segments, q0, r0, dt)
    after = check_filter(z_segments, q, r, dt)
    return KalmanTuning(q, r, r_sensor, before, after, n, len(z_segments), n * dt, dt, res.residual, q0, r0)


def _steady_scalar(rho: float) -> tuple[float, float]:
    """Scalar random walk of per-step variance ρ r seen with white noise of variance r: the steady
    prior covariance P-/r and the gain K (Riccati: p^2 - ρ p - ρ = 0)."""
    p = 0.5 * (rho + math.sqrt(rho * rho + 4.0 * rho))
    return p, p / (p + 1.0)


def _scalar_innovations(y: np.ndarray, gain: float) -> np.ndarray:
    """Innovations of the fixed-gain scalar random-walk filter on ``y`` (N,), from x̂-[0] = y[0]."""
    pred = lfilter([0.0, gain], [1.0, -(1.0 - gain)], y - y[0]) + y[0]
    return (y - pred)[BURN_SAMPLES:]


def consistent_q(segments: Sequence[np.ndarray], r: float, dt: float) -> float:
    """q ((N·m)^2/s) of one per_cuff channel: the root of the lag-0 ALS equation at the filter's own
    steady gain, mean(e^2) = r (P-/r + 1), for the measurement variance ``r`` (segments (N_s,) each).
    Bounded to [Q_FLOOR_CUFF, 1e6]."""
    def excess(log_rho: float) -> float:
        p, gain = _steady_scalar(math.exp(log_rho))
        e2 = np.concatenate([_scalar_innovations(y, gain) for y in segments])
        return float(np.mean(e2 * e2) / (r * (p + 1.0)) - 1.0)
    lo, hi = math.log(Q_FLOOR_CUFF * dt / r), math.log(1e6 * dt / r)
    if excess(lo) <= 0.0:  # even the slowest filter's innovations are smaller than r: no signal
        return Q_FLOOR_CUFF
    if excess(hi) >= 0.0:
        return 1e6
    return math.exp(brentq(excess, lo, hi, xtol=1e-6)) * r / dt


def tune_per_cuff(z_segments: Sequence[np.ndarray], dt: float, q0: np.ndarray, r0: np.ndarray) -> KalmanTuning:
    """Identify the per_cuff model's q (15) and r (15) from contiguous segments of z̄ (each (N_s, 15),
    N·m) sampled every ``dt`` s: 15 decoupled scalar channels (Q, R diagonal, H = I15); r_i = the
    white (sensor-noise) part of channel i, q_i = :func:`consistent_q`. ``q0`` (15) / ``r0`` (15): the
    current values (the "before" of the report)."""
    z_segments = _usable_segments(z_segments, dt)
    n = sum(z.shape[0] for z in z_segments)
    q0 = np.asarray(q0, dtype=float)
    r0 = np.asarray(r0, dtype=float)
    if q0.shape != (N_MEAS,) or r0.shape != (N_MEAS,):
        raise TuningError(f"per_cuff: q0 and r0 must have {N_MEAS} entries, got {q0.shape} and {r0.shape}")
    r = sensor_noise(z_segments, dt)
    q = np.array([consistent_q([z[:, i] for z in z_segments], float(r[i]), dt) for i in range(N_MEAS)])
    before = check_filter(z_segments, q0, r0, dt, "per_cuff")
    after = check_filter(z_segments, q, r, dt, "per_cuff")
    return KalmanTuning(q, r, r.copy(), before, after, n, len(z_segments), n * dt, dt, 0.0, q0, r0, "per_cuff")
