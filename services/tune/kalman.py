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

With ``model="wrench"`` and ``order=2`` (:func:`tune_wrench`; ``estimator.kalman.wrench_order = 2``: state
[F, dF/dt] per wrench axis, white-noise rate derivative) σ is identified as for order 1 and each axis's
rate spectral density q_rate from the same lag-0 equation for the 2-state model (:func:`consistent_q_rate`).

Consistency and whiteness of the filter (before = the given/shipped values, after = the tuned
ones) are measured on the same data with the steady-state filter: the normalised innovation
squared (NIS) summed over 1 s windows against its two-sided 95 % chi-square bounds, and the
normalised autocorrelation of every innovation channel at lags 1..20 against +-1.96/sqrt(N).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import brentq
from scipy.signal import lfilter
from scipy.special import gammainc, gammaincinv

from exo_ul8.config import IMM_MODES_MAX
from exo_ul8.errors import ExoError
from services.estimator.core import H_MEAS, KALMAN_MODELS, N_MEAS, N_WRENCH, SENSOR_REACH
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
#: at least this much held calibration (s) before the sensor noise is identified from it instead of the
#: armed samples (two WHITE_WINDOW_S windows: the median of one window alone is too noisy)
CALIBRATION_MIN_S = 4.0
#: lower bound of the identified q ((N·m)^2/s): a joint whose torque the data never excites would
#: otherwise get q = 0, a filter that never moves
Q_FLOOR = 1e-3
#: lower bound of a per_cuff channel's q ((N·m)^2/s): a contribution that never changes (a cuff that
#: feels nothing of a joint) gets the slowest filter, not one that never moves
Q_FLOOR_CUFF = 1e-6

#: channel names of z̄, e.g. "upper.j1", "handle.j7"
CHANNELS: tuple[str, ...] = tuple(f"{s}.j{j + 1}" for s in SENSOR_REACH for j in range(SENSOR_REACH[s]))
#: the wrench axes, per sensor
AXES: tuple[str, ...] = ("fx", "fy", "fz", "tx", "ty", "tz")
#: channel names of the wrench model's measurement, e.g. "upper.fx", "handle.tz"
WRENCH_CHANNELS: tuple[str, ...] = tuple(f"{s}.{a}" for s in SENSOR_REACH for a in AXES)


#: one candidate of :func:`select_imm`: (1 if consistent else 0, lower, upper, p_stay, rate_tau_s,
#: rate_share, mean NIS / dof, log-likelihood nats)
IMMCandidate = tuple[int, float, float, float, float, float, float, float]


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


def _whiteness(u: np.ndarray) -> tuple[int, int, float]:
    """Whiteness of each column of ``u`` (innovations, one row per sample), centred: how many of its
    lag-1..WHITENESS_LAGS autocorrelations lie inside the 95 % band of white noise, of how many, and the
    largest |rho|; (0, 0, 0.0) for fewer than 4 x WHITENESS_LAGS rows."""
    u = u - u.mean(axis=0)
    n = u.shape[0]
    if n <= 4 * WHITENESS_LAGS:
        return 0, 0, 0.0
    var = (u * u).sum(axis=0)
    band = 1.96 / np.sqrt(n)
    inside = total = 0
    largest = 0.0
    for j in range(1, WHITENESS_LAGS + 1):
        rho = (u[j:] * u[:-j]).sum(axis=0) / np.where(var > 0, var, 1.0)
        inside += int(np.sum(np.abs(rho) <= band))
        total += rho.size
        largest = max(largest, float(np.max(np.abs(rho))))
    return inside, total, largest

class _WindowedNIS:
    """What both filter checks accumulate over the segments and how they summarise it: the filter's NIS
    over 1 s windows (``win`` samples of ``p_ch`` channels), each channel's own NIS over the same windows,
    the cross-correlation of the normalised innovations, the whiteness of the whitened ones, and the
    windows' activity (mean |Δz| of the data) for the rest / moving split."""

    def __init__(self, p_ch: int, win: int):
        self.p_ch, self.win, self.dof = p_ch, win, p_ch * win
        # chi-square 95 % bounds of a window's NIS (dof) and of one channel's (win): 2 gammaincinv(k / 2, p)
        self.lo, self.hi = 2.0 * gammaincinv(self.dof / 2.0, 0.025), 2.0 * gammaincinv(self.dof / 2.0, 0.975)
        self.lo1, self.hi1 = 2.0 * gammaincinv(win / 2.0, 0.025), 2.0 * gammaincinv(win / 2.0, 0.975)
        self.nis_w: list[float] = []
        self.act_w: list[float] = []
        self.nis_all: list[np.ndarray] = []
        self.inside_ch = self.total_ch = self.inside_ac = self.total_ac = 0
        self.max_ac = 0.0
        self.cross, self.n_cross = np.zeros((p_ch, p_ch)), 0

    def add(self, nis: np.ndarray, en: np.ndarray, white: np.ndarray, z: np.ndarray) -> None:
        """One segment after its burn-in: ``nis`` (N,), ``en`` (N, p_ch) the innovations over their assumed
        SD, ``white`` (N, p_ch) the whitened innovations; ``z`` the segment's data (N + BURN_SAMPLES, ...).
        A segment shorter than one window is left out."""
        win, p_ch = self.win, self.p_ch
        if nis.shape[0] < win:
            return
        self.nis_all.append(nis)
        nw = nis.shape[0] // win
        self.nis_w.extend(nis[: nw * win].reshape(nw, win).sum(axis=1).tolist())
        act = np.abs(np.diff(z[BURN_SAMPLES - 1:], axis=0)).sum(axis=1)
        self.act_w.extend(act[: nw * win].reshape(nw, win).mean(axis=1).tolist())
        ch = (en[: nw * win] ** 2).reshape(nw, win, p_ch).sum(axis=1)
        self.inside_ch += int(np.sum((ch >= self.lo1) & (ch <= self.hi1)))
        self.total_ch += ch.size
        self.cross += en.T @ en
        self.n_cross += en.shape[0]
        a_in, a_tot, a_max = _whiteness(white)
        self.inside_ac, self.total_ac = self.inside_ac + a_in, self.total_ac + a_tot
        self.max_ac = max(self.max_ac, a_max)

    def cross_correlation(self) -> np.ndarray | None:
        """The channels' correlation matrix of the normalised innovations, or None before any segment."""
        if not self.n_cross:
            return None
        cc = self.cross / self.n_cross
        d = np.sqrt(np.diag(cc))
        return cc / np.outer(d, d)

    def result(self, ceiling: float) -> FilterCheck:
        nw = np.array(self.nis_w)
        mean = float(np.concatenate(self.nis_all).mean() / self.p_ch) if self.nis_all else float("nan")
        rest = moving = max_cc = float("nan")
        if nw.size >= 3:
            order = np.argsort(np.array(self.act_w), kind="stable")
            third = nw.size // 3
            rest, moving = float(nw[order[:third]].mean() / self.dof), float(nw[order[-third:]].mean() / self.dof)
        cc = self.cross_correlation()
        if cc is not None:
            max_cc = float(np.max(np.abs(cc - np.diag(np.diag(cc)))))
        return FilterCheck(float(np.mean((nw >= self.lo) & (nw <= self.hi))) if nw.size else float("nan"), mean,
                           int(nw.size), self.inside_ac / self.total_ac if self.total_ac else float("nan"),
                           self.max_ac, self.inside_ch / self.total_ch if self.total_ch else float("nan"), max_cc,
                           rest, moving, ceiling)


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


def wrench_model(dt: float) -> LinearModel:
    """The wrench model: A = I18, C = I18, Qw = Δt diag(q) (18), R = diag(σ^2) (18), per wrench axis."""
    E = np.eye(N_WRENCH)
    return LinearModel(np.eye(N_WRENCH), np.eye(N_WRENCH), tuple(dt * np.outer(E[i], E[i]) for i in range(N_WRENCH)),
                       tuple(np.outer(E[i], E[i]) for i in range(N_WRENCH)))


def wrench_rate_model(dt: float) -> LinearModel:
    """The constant-rate wrench model (``wrench_order = 2``): state [F (18); dF/dt (18)], A = [[I, Δt I],
    [0, I]], C = [I18 0], one Q basis per axis (:func:`services.estimator.core.rate_process_noise` of a unit
    spectral density on that axis: q_i [[Δt^3/3, Δt^2/2], [Δt^2/2, Δt]]), R = diag(σ^2) (18)."""
    from services.estimator.core import rate_process_noise

    n = 2 * N_WRENCH
    A = np.eye(n)
    A[:N_WRENCH, N_WRENCH:] = dt * np.eye(N_WRENCH)
    E = np.eye(N_WRENCH)
    return LinearModel(A, np.eye(N_WRENCH, n), tuple(rate_process_noise(E[i], dt) for i in range(N_WRENCH)),
                       tuple(np.outer(E[i], E[i]) for i in range(N_WRENCH)))


def model_of(name: str, dt: float) -> LinearModel:
    """The :class:`LinearModel` of ``estimator.kalman.model`` ``name``."""
    if name not in KALMAN_MODELS:
        raise TuningError(f"unknown scheme B model {name!r}: one of {list(KALMAN_MODELS)}")
    return {"paper": paper_model, "per_cuff": per_cuff_model, "wrench": wrench_model}[name](dt)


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
                 model: str = "paper", order: int = 1) -> FilterCheck:
    """NIS over 1 s windows and innovation whiteness of the steady-state scheme-B filter of ``model``
    (q (7,) paper, (15,) per_cuff; r (15,)); besides the filter's NIS: each channel's own NIS over the
    same windows, the largest cross-correlation of the normalised innovations, and the mean NIS of the
    quietest and the busiest third of the windows (by the mean |Δz̄| in the window). ``order`` 2 (model
    "wrench" only): the constant-rate wrench model, q (18) the rate derivatives' spectral densities."""
    if order == 2:
        if model != "wrench":
            raise TuningError(f"wrench_order 2 is a wrench model, got model {model!r}")
        m = wrench_rate_model(dt)
        Qw, R = m.covariances(np.concatenate([np.asarray(q, dtype=float), np.zeros(N_WRENCH)]))[0], np.diag(r)
    else:
        m = model_of(model, dt)
        Qw, R = dt * np.diag(q), np.diag(r)
    L, P = steady_gain(m.A, m.C, Qw, R)
    S = m.C @ P @ m.C.T + R
    Sinv = np.linalg.inv(S)
    # whitening: u = W e has identity covariance when S is right
    W = np.linalg.cholesky(Sinv).T
    win = max(1, int(round(NIS_WINDOW_S / dt)))
    acc = _WindowedNIS(m.C.shape[0], win)  # channels: 15 contributions, 18 wrench axes (model "wrench")
    sd = np.sqrt(np.diag(S))
    for y in z_segments:
        e = innovations(m, L, y, np.linalg.pinv(m.C) @ y[0])[BURN_SAMPLES:]
        if e.shape[0] < win:
            continue
        acc.add(np.einsum("ki,ij,kj->k", e, Sinv, e), e / sd, e @ W.T, y)
    ceiling = float("nan")
    cc = acc.cross_correlation()
    if cc is not None:
        # NIS of a window = sum of win i.i.d. u^T A u, u ~ N(0, cc), A = D^1/2 S^-1 D^1/2 (D = diag S):
        # mean win tr(A cc), variance 2 win tr((A cc)^2); a moment-matched gamma gives the fraction inside
        A = sd[:, None] * Sinv * sd[None, :]
        Ac = A @ cc
        mean_w, var_w = win * float(np.trace(Ac)), 2.0 * win * float(np.trace(Ac @ Ac))
        shape, scale = mean_w * mean_w / var_w, var_w / mean_w
        ceiling = float(gammainc(shape, acc.hi / scale) - gammainc(shape, acc.lo / scale))
    return acc.result(ceiling)


def _usable_segments(z_segments: Sequence[np.ndarray], dt: float, p: int = N_MEAS) -> list[np.ndarray]:
    """The segments (N_s, p) of at least MIN_SEGMENT_S, checked; TuningError when there are too few."""
    z_segments = [np.asarray(z, dtype=float) for z in z_segments]
    for z in z_segments:
        if z.ndim != 2 or z.shape[1] != p:
            raise TuningError(f"each segment of contributions must have shape (N, {p}), got {z.shape}")
        if not np.isfinite(z).all():
            raise TuningError("non-finite joint-torque contribution or wrench in the data")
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


def _steady_rate(rho: float, dt: float) -> tuple[float, np.ndarray, np.ndarray]:
    """One axis of the constant-rate model with the rate's spectral density ρ r seen with white noise of
    variance r (so r = 1 here): (steady prior variance of F, P-_00 / r; the predictor's transfer function
    from y to the innovation e: numerator, denominator for lfilter). Predictor x-[k+1] = Φ x-[k] + A K y[k],
    Φ = A (I - K C), e[k] = y[k] - C x-[k] (the filter of :func:`check_filter` and of the estimator)."""
    from scipy.linalg import solve_discrete_are
    from scipy.signal import ss2tf

    A = np.array([[1.0, dt], [0.0, 1.0]])
    C = np.array([[1.0, 0.0]])
    Q = rho * np.array([[dt ** 3 / 3.0, dt * dt / 2.0], [dt * dt / 2.0, dt]])
    P = solve_discrete_are(A.T, C.T, Q + 1e-300 * np.eye(2), np.eye(1))
    K = P @ C.T / (P[0, 0] + 1.0)
    Phi = A @ (np.eye(2) - K @ C)
    num, den = ss2tf(Phi, A @ K, -C, np.ones((1, 1)))
    return float(P[0, 0]), np.asarray(num[0], dtype=float), np.asarray(den, dtype=float)


#: bounds of the identified rate spectral density (N^2/s^3, (N·m)^2/s^3) of the constant-rate model
Q_RATE_FLOOR = 1e-6
Q_RATE_CEIL = 1e12


def consistent_q_rate(segments: Sequence[np.ndarray], r: float, dt: float) -> float:
    """q_rate of one wrench axis for the constant-rate model (``wrench_order = 2``): the root of the lag-0
    covariance-matching equation at the filter's own steady gain, mean(e^2) = P-_00(q_rate, r) + r (the
    same equation as :func:`consistent_q`, Mehra 1970's and ALS's lag 0, for the 2-state model), with r
    the axis's white part. mean(e^2) falls and P-_00 rises with q_rate: one root, bracketed and solved
    by Brent's method (deterministic). Bounded to [Q_RATE_FLOOR, Q_RATE_CEIL]."""
    ys = [np.asarray(y, dtype=float) for y in segments]

    def excess(log_rho: float) -> float:
        p, num, den = _steady_rate(math.exp(log_rho), dt)
        e = np.concatenate([lfilter(num, den, y - y[0])[BURN_SAMPLES:] for y in ys])
        return float(np.mean(e * e) / (r * (p + 1.0)) - 1.0)
    lo, hi = math.log(Q_RATE_FLOOR / r), math.log(Q_RATE_CEIL / r)
    if excess(lo) <= 0.0:
        return Q_RATE_FLOOR
    if excess(hi) >= 0.0:
        return Q_RATE_CEIL
    return math.exp(brentq(excess, lo, hi, xtol=1e-6)) * r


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


# ------------------------------------------------------------------ per_cuff, r_model "sensor"
#: samples per window of the batched likelihood (:func:`block_log_likelihood`) and its filter burn-in
ML_WINDOW = 400
ML_BURN = 30
#: Nelder-Mead evaluations per sensor block (3 log-scale parameters: force, torque, q)
ML_MAXFEV = 60
#: the ML's log-scales stay within +-ML_BOUND of the starting point (a factor e^1.5 = 4.5)
ML_BOUND = 1.5


@dataclass(frozen=True)
class SensorTuning:
    """Result of :func:`tune_sensor`: per_cuff with r_model "sensor". Units: q (N·m)^2/s (15, CHANNELS
    order), sigma std per wrench axis (3, 6) (N, N·m), r_mapped (15,) (N·m)^2 = the mean over the
    usable samples of diag(J_s^T Σ_s J_s), sigma_white the sensor-space white fit the ML started from."""

    q: np.ndarray
    sigma: np.ndarray
    sigma_white: np.ndarray
    r_mapped: np.ndarray
    before: FilterCheck
    after: FilterCheck
    after_diagonal: FilterCheck | None   #: the diagonal-R per_cuff tuning on the same data (for comparison)
    log_likelihood: tuple[float, float]   #: (at the white fit, at the ML) summed over the blocks
    n_samples: int
    n_segments: int
    duration_s: float
    dt: float
    q_before: np.ndarray
    r_before: np.ndarray
    model: str = "per_cuff"
    r_model: str = "sensor"

    def toml(self) -> str:
        def fmt(a: np.ndarray) -> str:
            return "[" + ", ".join(f"{float(x):.6g}" for x in a) + "]"
        qs = _split15(self.q)
        return ("[estimator.kalman]\n"
                "# identified by `exo tune kalman --model per_cuff --r-model sensor` (sensor-space white-noise "
                f"ALS, then maximum likelihood of the innovations) from {self.duration_s:.1f} s of data\n"
                "model = \"per_cuff\"\nr_model = \"sensor\"\n"
                + "".join(f"q_{s} = {fmt(qs[s])}\n" for s in SENSOR_REACH)
                + "".join(f"sensor_noise_{s} = {fmt(self.sigma[i])}\n" for i, s in enumerate(SENSOR_REACH)))


def _split15(a: np.ndarray) -> dict[str, np.ndarray]:
    out, i = {}, 0
    for s, n in SENSOR_REACH.items():
        out[s] = a[i:i + n]
        i += n
    return out


def mapped_noise(jac: np.ndarray, sigma: np.ndarray, max_poses: int = 400) -> np.ndarray:
    """Mean of diag(R_k) (15,) (N·m)^2 over (up to ``max_poses`` evenly spaced of) the poses of ``jac``
    (N, 3, 6, 7): the sensor noise of std ``sigma`` (3, 6) seen in each contribution."""
    from services.estimator.core import sensor_noise_covariance

    idx = np.linspace(0, len(jac) - 1, min(len(jac), max_poses)).astype(int)
    acc = np.zeros(N_MEAS)
    for k in idx:
        acc += np.diag(sensor_noise_covariance(jac[k], sigma))
    return acc / len(idx)


def sensor_white_noise(w_segments: Sequence[np.ndarray], dt: float) -> np.ndarray:
    """Per-axis white-noise variance (3, 6) (N^2, (N·m)^2) of the wrenches (segments (N_s, 3, 6)), in the
    sensor's own space, where the noise is white and stationary: :func:`robust_white_noise_variance`
    (autocovariance least squares on the first differences) of every axis."""
    win = int(round(WHITE_WINDOW_S / dt))
    return np.array([[robust_white_noise_variance([w[:, i, a] for w in w_segments], win) for a in range(6)]
                     for i in range(w_segments[0].shape[1])])


def _windows(arrays: Sequence[np.ndarray], length: int) -> np.ndarray:
    """Consecutive windows of ``length`` samples of every segment, stacked (M, length, ...)."""
    out = [a[i:i + length] for a in arrays for i in range(0, a.shape[0] - length + 1, length)]
    return np.stack(out)


def block_log_likelihood(zw: np.ndarray, Aw: np.ndarray, sig2: np.ndarray, q: np.ndarray, dt: float,
                         burn: int = ML_BURN) -> float:
    """:func:`block_filter_stats`' log-likelihood."""
    return block_filter_stats(zw, Aw, sig2, q, dt, burn)[0]


def block_filter_stats(zw: np.ndarray, Aw: np.ndarray, sig2: np.ndarray, q: np.ndarray, dt: float,
                       burn: int = ML_BURN, need_ll: bool = True) -> tuple[float, float]:
    """Gaussian log-likelihood of the innovations (prediction-error decomposition) of one sensor block of
    the per_cuff filter with the state-dependent R_k = A_k^T diag(sig2) A_k, over windows filtered in
    parallel: ``zw`` (M, L, n) contributions, ``Aw`` (M, L, 6, n) the block's Jacobian columns, ``sig2``
    (6,) per-axis noise variance, ``q`` (n,) process noise intensity. Each window starts at x̂ = z[0],
    P = Δt Q + R_0; the first ``burn`` innovations of a window are left out. Returns (log-likelihood,
    mean NIS per degree of freedom; the log-likelihood is 0 when ``need_ll`` is False)."""
    M, L, n = zw.shape
    Qd = dt * np.asarray(q, dtype=float)
    sd = np.sqrt(np.asarray(sig2, dtype=float))
    eye = np.eye(n)
    x = zw[:, 0].copy()
    B0 = Aw[:, 0] * sd[None, :, None]
    P = np.swapaxes(B0, 1, 2) @ B0 + np.diag(Qd)
    ll, nis, cnt = 0.0, 0.0, 0
    for k in range(1, L):
        Pp = P + np.diag(Qd)
        Bk = Aw[:, k] * sd[None, :, None]
        R = np.swapaxes(Bk, 1, 2) @ Bk
        S = Pp + R
        Sinv = np.linalg.inv(S)
        e = zw[:, k] - x
        if k >= burn:
            m2 = float(np.einsum("mi,mij,mj->", e, Sinv, e))
            ll -= 0.5 * ((float(np.sum(np.linalg.slogdet(S)[1])) if need_ll else 0.0) + m2)
            nis += m2
            cnt += M * n
        K = Pp @ Sinv
        x = x + np.einsum("mij,mj->mi", K, e)
        IK = eye - K
        P = IK @ Pp @ np.swapaxes(IK, 1, 2) + K @ R @ np.swapaxes(K, 1, 2)
    return ll, nis / max(cnt, 1)


#: samples per window of :func:`block_consistent_scale`'s batched filter, its iterations and tolerance
CONSISTENCY_WINDOW = 150
CONSISTENCY_ITER = 6
CONSISTENCY_TOL = 0.005


def block_consistent_scale(zw: np.ndarray, Aw: np.ndarray, sig2: np.ndarray, q: np.ndarray, dt: float) -> float:
    """The factor c on a block's q that makes the state-dependent filter's mean NIS per dof 1 (the lag-0
    covariance-matching equation of :func:`consistent_q`, for the block's full S_k): secant iterations
    on log(mean NIS) against log c from c = 1 (mean NIS falls as q grows), at most CONSISTENCY_ITER
    filter passes, |log mean NIS| <= CONSISTENCY_TOL, c within [e^-4, e^4]. Deterministic."""
    def g(log_c: float) -> float:
        return math.log(block_filter_stats(zw, Aw, sig2, q * math.exp(log_c), dt, need_ll=False)[1])
    x0, g0 = 0.0, g(0.0)
    if abs(g0) <= CONSISTENCY_TOL:
        return 1.0
    x1 = float(np.clip(x0 + g0, -4.0, 4.0))  # first step: mean NIS ∝ 1/c
    g1 = g(x1)
    for _ in range(CONSISTENCY_ITER - 2):
        if abs(g1) <= CONSISTENCY_TOL or g1 == g0:
            break
        x2 = float(np.clip(x1 - g1 * (x1 - x0) / (g1 - g0), -4.0, 4.0))
        if x2 == x1:
            break
        x0, g0, x1, g1 = x1, g1, x2, g(x2)
    return math.exp(x1 if abs(g1) <= abs(g0) else x0)


def _ml_block(zw: np.ndarray, Aw: np.ndarray, sig2_0: np.ndarray, q0: np.ndarray, dt: float
              ) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Maximum likelihood of one block over three log-scales (force axes, torque axes, q) from
    (``sig2_0`` (6,), ``q0`` (n,)); Nelder-Mead from 0, deterministic. Returns (sig2, q, ll0, ll)."""
    from scipy.optimize import minimize

    def unpack(th: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        th = np.clip(th, -ML_BOUND, ML_BOUND)
        s = sig2_0 * np.exp(np.r_[np.full(3, th[0]), np.full(3, th[1])])
        return s, q0 * math.exp(th[2])

    def nll(th: np.ndarray) -> float:
        s, qq = unpack(th)
        return -block_log_likelihood(zw, Aw, s, qq, dt)

    ll0 = -nll(np.zeros(3))
    res = minimize(nll, np.zeros(3), method="Nelder-Mead",
                   options={"maxfev": ML_MAXFEV, "xatol": 0.01, "fatol": 0.05, "initial_simplex":
                            np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.0, 0.3, 0.0], [0.0, 0.0, 0.3]])})
    th = res.x if -res.fun >= ll0 else np.zeros(3)
    s, qq = unpack(th)
    return s, qq, ll0, max(-float(res.fun), ll0)


def check_filter_core(z_segments: Sequence[np.ndarray], jac_segments: Sequence[np.ndarray],
                      make_filter: Any, model: str = "per_cuff") -> FilterCheck:
    """The filter check of :func:`check_filter` for a time-varying filter (per_cuff with r_model "sensor",
    or the wrench model with adaptive Q), run on the estimator's own core: ``make_filter()`` returns a
    :class:`services.estimator.core.KalmanEstimator` (the live filter), stepped sample by sample with
    the Jacobians of every sample; its one-step-ahead innovation e_k and covariance S_k (computed before
    e_k is seen) give the NIS e_k^T S_k^-1 e_k over 1 s windows and the whitened S_k^-1/2 e_k for the
    autocorrelation. ``z_segments``: (N_s, 15) contributions (per_cuff) or (N_s, 18) wrenches (wrench)."""
    from services.estimator.core import MEAS_INDEX

    p_ch = N_WRENCH if model == "wrench" else N_MEAS
    acc = _WindowedNIS(p_ch, max(1, int(round(NIS_WINDOW_S / dt_of(make_filter)))))
    for z, jac in zip(z_segments, jac_segments, strict=True):
        kf = make_filter()
        N = z.shape[0]
        u = np.empty((N, p_ch))
        en = np.empty((N, p_ch))
        nis = np.empty(N)
        c = kf.input_buffer
        kf.reset(z[0])
        flat = c.reshape(-1)
        for k in range(N):
            if model == "wrench":
                flat[:] = z[k]
            else:
                flat[MEAS_INDEX] = z[k]
            kf.step_buffer(jac[k])
            y = kf.innovation
            S = kf.innovation_cov
            w = np.linalg.solve(np.linalg.cholesky(S), y)
            u[k], nis[k] = w, float(w @ w)
            en[k] = y / np.sqrt(np.diag(S))
        acc.add(nis[BURN_SAMPLES:], en[BURN_SAMPLES:], u[BURN_SAMPLES:], z)
    # the NIS uses the full S_k: its ceiling is chi-square's own 95 % (no cross-correlation left out)
    return acc.result(0.95)


def dt_of(make_filter: Any) -> float:
    """Δt (s) of the filters ``make_filter`` makes."""
    return float(make_filter().dt)


def tune_sensor(z_segments: Sequence[np.ndarray], w_segments: Sequence[np.ndarray],
                jac_segments: Sequence[np.ndarray], dt: float, q0: np.ndarray, r0: np.ndarray, *,
                compare_diagonal: bool = True, ml: bool = False) -> SensorTuning:
    """Identify per_cuff's q (15) and the per-axis sensor noise Σ_s (3 x 6) of r_model "sensor" from
    contiguous segments of z̄ (N_s, 15) N·m, the wrenches (N_s, 3, 6) and the sensor Jacobians
    (N_s, 3, 6, 7) of the same samples, ``dt`` s apart. ``q0`` (15) / ``r0`` (15): the current
    (diagonal-R) values, the "before" of the report.

    1. Σ_s: the white part of every wrench axis in sensor space (:func:`sensor_white_noise`).
    2. q: each channel's lag-0 consistency (:func:`consistent_q`) at the mean mapped noise, then one
       factor per sensor block so that the state-dependent filter's mean NIS is 1 there
       (:func:`block_consistent_scale`: the same covariance-matching equation with the full S_k).
    3. ``ml=True`` only (a diagnostic, not the default: docs/tuning.md has why): maximum likelihood of
       the innovations of the state-dependent filter (prediction-error decomposition: Schweppe 1965;
       Mehra 1970; Shumway & Stoffer, Time Series Analysis, ch. 6), per sensor block (Q diagonal and
       R_k block-diagonal with H = I15: the likelihood is the sum of the three blocks'), over three
       log-scales per block (force axes, torque axes, q) around 1-2, Nelder-Mead, deterministic.
       With the random-walk process model it moves Σ away from the injected noise (force +3..+23 %,
       torque -20 %, mapped contributions up to +49 % on S1): the likelihood spends the noise on the
       process model's misfit.
    """
    z_segments = _usable_segments(z_segments, dt)
    min_len = int(round(MIN_SEGMENT_S / dt))
    w_segments = [np.asarray(w, dtype=float) for w in w_segments if w.shape[0] >= min_len]
    jac_segments = [np.asarray(j, dtype=float) for j in jac_segments if j.shape[0] >= min_len]
    if len(w_segments) != len(z_segments) or len(jac_segments) != len(z_segments):
        raise TuningError("r_model sensor: the wrench and Jacobian segments must match the contribution segments")
    for z, w, j in zip(z_segments, w_segments, jac_segments, strict=True):
        if w.shape != (z.shape[0], 3, 6) or j.shape != (z.shape[0], 3, 6, 7):
            raise TuningError(f"r_model sensor: wrench (N, 3, 6) and Jacobians (N, 3, 6, 7) per sample, got "
                              f"{w.shape} and {j.shape} for {z.shape[0]} samples")
    n = sum(z.shape[0] for z in z_segments)
    q0 = np.asarray(q0, dtype=float)
    r0 = np.asarray(r0, dtype=float)
    sig2_w = sensor_white_noise(w_segments, dt)
    jac_all = np.concatenate(jac_segments)
    r_map0 = mapped_noise(jac_all, np.sqrt(sig2_w))
    q_init = np.array([consistent_q([z[:, i] for z in z_segments], float(r_map0[i]), dt) for i in range(N_MEAS)])
    length = min(ML_WINDOW, min(z.shape[0] for z in z_segments))
    clen = min(CONSISTENCY_WINDOW, length)
    sig2, q = sig2_w.copy(), q_init.copy()
    ll0 = ll1 = 0.0
    from services.estimator.core import MEAS_BLOCKS
    for i, (a, b, nb) in enumerate(MEAS_BLOCKS):
        # the diagonal channels' q, scaled per block until the full-R filter's innovations are consistent
        q[a:b] = q_init[a:b] * block_consistent_scale(
            _windows([z[:, a:b] for z in z_segments], clen), _windows([j[:, i, :, :nb] for j in jac_segments], clen),
            sig2_w[i], q_init[a:b], dt)
        if ml:
            zw = _windows([z[:, a:b] for z in z_segments], length)
            Aw = _windows([j[:, i, :, :nb] for j in jac_segments], length)
            sig2[i], q[a:b], l0, l1 = _ml_block(zw, Aw, sig2_w[i], q[a:b], dt)
            ll0 += l0
            ll1 += l1
    q = np.maximum(q, Q_FLOOR_CUFF)
    sigma = np.sqrt(sig2)
    before = check_filter(z_segments, q0, r0, dt, "per_cuff")
    from services.estimator.core import KalmanEstimator

    def make() -> KalmanEstimator:
        return KalmanEstimator(q, np.ones(3), np.ones(5), np.ones(7), dt, model="per_cuff", sensor_noise=sigma)

    after = check_filter_core(z_segments, jac_segments, make)
    after_diag = None
    if compare_diagonal:
        r_d = sensor_noise(z_segments, dt)
        q_d = np.array([consistent_q([z[:, i] for z in z_segments], float(r_d[i]), dt) for i in range(N_MEAS)])
        after_diag = check_filter(z_segments, q_d, r_d, dt, "per_cuff")
    return SensorTuning(q, sigma, np.sqrt(sig2_w), mapped_noise(jac_all, sigma), before, after, after_diag,
                        (ll0, ll1), n, len(z_segments), n * dt, dt, q0, r0)


@dataclass(frozen=True)
class WrenchTuning:
    """Result of :func:`tune_wrench` (the wrench model: 18 decoupled wrench axes). Units: q N^2/s and
    (N·m)^2/s (18, WRENCH_CHANNELS order), sigma the per-axis std (3, 6) N and N·m, r_mapped (15,)
    (N·m)^2 = mean diag(J_s^T Σ_s J_s) over the usable poses (the noise seen in the contributions)."""

    q: np.ndarray
    sigma: np.ndarray
    r_mapped: np.ndarray
    before: FilterCheck
    after: FilterCheck
    n_samples: int
    n_segments: int
    duration_s: float
    dt: float
    q_before: np.ndarray
    sigma_before: np.ndarray
    model: str = "wrench"
    #: the innovation-adaptive Q (τ s, lower, upper) the snippet enables and its filter check, or None
    q_adapt: tuple[float, float, float] | None = None
    after_adaptive: FilterCheck | None = None
    #: ``estimator.kalman.wrench_order``: 1 = random walk (q N^2/s), 2 = constant rate (q = q_wrench_rate,
    #: N^2/s^3 and (N·m)^2/s^3)
    order: int = 1
    #: order 2: the order-1 (random-walk) tuning's q on the same Σ and its filter check, for comparison
    q_order1: np.ndarray | None = None
    after_order1: FilterCheck | None = None
    #: seconds of held calibration samples (the loop open) the sensor noise was identified from; 0 = from
    #: the armed samples (the recording had fewer than CALIBRATION_MIN_S of them)
    noise_calibration_s: float = 0.0
    #: the IMM bank (modes, lower, upper, p_stay, rate_tau_s, rate_share) the snippet enables, the most
    #: likely consistent one (:func:`select_imm`), and its filter check, or None; every candidate evaluated
    imm: tuple[int, float, float, float, float, float] | None = None
    after_imm: FilterCheck | None = None
    imm_candidates: tuple[IMMCandidate, ...] = ()

    def noise_source(self) -> str:
        """Where the sensor noise was identified (one phrase for the report and the snippet)."""
        if self.noise_calibration_s > 0.0:
            return f"{self.noise_calibration_s:.1f} s of held calibration (the loop open)"
        return "the armed samples (no held calibration: the admittance may feed the noise back)"

    def toml(self) -> str:
        def fmt(a: np.ndarray) -> str:
            return "[" + ", ".join(f"{float(x):.6g}" for x in a) + "]"
        rate = self.order == 2
        key, flag, what = ("q_wrench_rate", " --order 2", "q_rate") if rate else ("q_wrench", "", "q")
        return ("[estimator.kalman]\n"
                f"# identified by `exo tune kalman --model wrench{flag}` (per-axis white-noise ALS of the wrenches, "
                f"Odelson et al. 2006; {what}: lag-0 consistency) from {self.duration_s:.1f} s of data\n"
                f"# sensor noise from {self.noise_source()}\n"
                "model = \"wrench\"\n" + ("wrench_order = 2\n" if rate else "")
                + "".join(f"{key}_{s} = {fmt(self.q[6 * i:6 * i + 6])}\n" for i, s in enumerate(SENSOR_REACH))
                + "".join(f"sensor_noise_{s} = {fmt(self.sigma[i])}\n" for i, s in enumerate(SENSOR_REACH))
                + ("" if self.q_adapt is None else
                   f"q_adapt_tau_s = {self.q_adapt[0]:g}\n"
                   f"q_adapt_bounds = [{self.q_adapt[1]:g}, {self.q_adapt[2]:g}]\n")
                + ("" if self.imm is None else
                   "# the IMM bank (Blom & Bar-Shalom 1988): of the banks with mean NIS / dof within 1 % of 1, "
                   "the most likely\n"
                   f"imm_modes = {self.imm[0]}\n"
                   f"imm_q_range = [{self.imm[1]:g}, {self.imm[2]:g}]\n"
                   f"imm_p_stay = {self.imm[3]:g}\n"
                   f"imm_rate_tau_s = {self.imm[4]:g}\n"
                   f"imm_rate_share = {self.imm[5]:g}\n"))


#: the IMM banks ``exo tune kalman --imm`` compares (:func:`select_imm`): every rate model (rate_tau_s s,
#: rate_share; (0, 0) = random walks) with every q range (factors on q) and p_stay
IMM_RATES: tuple[tuple[float, float], ...] = ((0.0, 0.0), (0.015, 0.3), (0.015, 0.6), (0.015, 0.9), (0.045, 0.3),
                                              (0.045, 0.6), (0.045, 0.9))
IMM_Q_RANGES: tuple[tuple[float, float], ...] = ((0.003, 10.0), (0.003, 30.0), (0.01, 10.0))
IMM_P_STAY: tuple[float, ...] = (0.97,)
#: a bank is consistent when its mean NIS / dof on the tuning data is within this relative distance of 1;
#: if none is, the next tolerance (:func:`select_imm`)
IMM_CONSISTENT = 0.01
IMM_CONSISTENT_WIDER: tuple[float, ...] = (0.02, 0.05)


def imm_fit(segments: Sequence[np.ndarray], q: np.ndarray, r: np.ndarray, dt: float,
            imm: tuple[float, ...]) -> tuple[float, float]:
    """(mean NIS / dof, log-likelihood in nats) of the IMM bank ``imm`` (modes, lower, upper, p_stay,
    rate_tau_s, rate_share) on the wrenches ``segments`` (N_s, 18), over the samples after each segment's
    burn-in, every segment from eq. 13 at its first sample. The NIS is e^T S^-1 e with the mixture's
    innovation and covariance (:attr:`WrenchIMM.innovation_cov`), the likelihood log Σ_j c̄_j N(e_j; 0, S_j)."""
    from services.estimator.core import WrenchIMM

    ll, nis, n = 0.0, 0.0, 0  # n: innovation components summed
    for z in segments:
        bank = WrenchIMM(q, r, dt, int(imm[0]), imm[1:3], imm[3], imm[4], imm[5])
        bank.reset(z[0])
        for k in range(z.shape[0]):
            bank.step(z[k])
            if k >= BURN_SAMPLES:
                ll += bank.log_likelihood
                e = bank.innovation
                nis += float(e @ np.linalg.solve(bank.innovation_cov, e))
                n += e.size
    if n == 0:
        raise TuningError(f"the IMM bank needs segments longer than the {BURN_SAMPLES}-sample burn-in")
    return nis / n, ll


def select_imm(segments: Sequence[np.ndarray], q: np.ndarray, r: np.ndarray, dt: float, modes: int,
               ) -> tuple[tuple[int, float, float, float, float, float], tuple[IMMCandidate, ...]]:
    """The IMM bank of ``modes`` modes for the wrenches ``segments``: of the candidates (IMM_RATES x
    IMM_Q_RANGES x IMM_P_STAY) whose mean NIS / dof is within IMM_CONSISTENT of 1 (covariance matching,
    the criterion q itself is chosen by: the lag-0 equation, Mehra 1970), the one of maximum likelihood;
    if none is, the same within the first of IMM_CONSISTENT_WIDER that has one; if none is within the
    widest, the one nearest 1. Returns the bank (modes, lower, upper, p_stay, rate_tau_s, rate_share) and
    every candidate (first element 1 = consistent at the tolerance used, 0 = not). Maximum likelihood
    alone prefers wide banks whose modes' spread inflates the mixture's S; the consistency alone does not
    tell the rate models apart (docs/tuning.md). Deterministic."""
    fits = []
    for tau, share in IMM_RATES:
        for lo, hi in IMM_Q_RANGES:
            for p in IMM_P_STAY:
                m, ll = imm_fit(segments, q, r, dt, (modes, lo, hi, p, tau, share))
                fits.append((float(lo), float(hi), float(p), float(tau), float(share), m, ll))
    tol = next((t for t in (IMM_CONSISTENT, *IMM_CONSISTENT_WIDER)
                if any(abs(math.log(f[5])) <= math.log1p(t) for f in fits)), 0.0)
    cands: list[IMMCandidate] = [(int(tol > 0.0 and abs(math.log(f[5])) <= math.log1p(tol)), *f) for f in fits]
    consistent = [c for c in cands if c[0]]
    best = (max(consistent, key=lambda c: c[7]) if consistent else min(cands, key=lambda c: abs(math.log(c[6]))))
    return (int(modes), best[1], best[2], best[3], best[4], best[5]), tuple(cands)


def tune_wrench(w_segments: Sequence[np.ndarray], jac_segments: Sequence[np.ndarray], dt: float,
                q0: np.ndarray, sigma0: np.ndarray, q_adapt: tuple[float, float, float] | None = None,
                order: int = 1, noise_segments: Sequence[np.ndarray] | None = None,
                imm_modes: int = 0) -> WrenchTuning:
    """Identify the wrench model's q (18) and sensor noise Σ_s (3 x 6 std) from contiguous segments of
    the wrenches (N_s, 3, 6) (N, N·m) and the sensor Jacobians (N_s, 3, 6, 7) of the same samples.

    With H = I18 and diagonal Q and R the model decouples into 18 scalar random-walk + white-noise
    channels, one per wrench axis, where the sensor noise enters: σ_i^2 = the axis's white part
    (:func:`sensor_white_noise`: ALS on the autocovariance of the first differences), q_i = the root
    of the lag-0 ALS equation at the filter's own gain (:func:`consistent_q`). ``q0`` (18) /
    ``sigma0`` (3, 6): the current values (the "before" of the report). ``q_adapt`` (τ s, lower,
    upper): also check the filter with the innovation-adaptive Q on that q (the estimator core's own
    recursion, :func:`check_filter_core`).

    ``order`` 2: the constant-rate model (``wrench_order = 2``): the same σ_i^2, and q_i the spectral
    density of the axis's rate derivative from the same lag-0 equation for the 2-state model
    (:func:`consistent_q_rate`); ``q0`` is then the current q_wrench_rate (18). The report also checks
    the order-1 tuning on the same σ (``after_order1``).

    ``noise_segments`` (N_s, 3, 6): wrenches recorded with the loop open (the arm held: ``exo trial``'s
    sensor calibration). With at least CALIBRATION_MIN_S of them σ_i² comes from these, not from the
    armed segments: in admittance the exoskeleton yields to the noise of one sample, so the next
    sample's true force carries a copy of it (docs/tuning.md: up to 28 % of σ at a stiff handle), which
    a white-noise fit that assumes the noise independent of the signal reads as more noise.

    ``imm_modes`` >= 2 (order 1, no adaptive Q): also the IMM bank of that many modes around the tuned q
    (:class:`services.estimator.imm.WrenchIMM`), its rate model, q range and p_stay those of the most likely
    consistent candidate (:func:`select_imm`), and its filter check on the estimator core (``after_imm``)."""
    if order not in (1, 2):
        raise TuningError(f"wrench_order must be 1 or 2, got {order!r}")
    if imm_modes and (order != 1 or q_adapt is not None or not 2 <= imm_modes <= IMM_MODES_MAX):
        raise TuningError(f"the IMM bank ({imm_modes} modes) needs 2..{IMM_MODES_MAX} modes, wrench_order 1 and no "
                          "adaptive Q")
    if order == 2 and q_adapt is not None:
        raise TuningError("the adaptive Q is for wrench_order 1 (the random walk); order 2 has a fixed Q")
    w_segments = [np.asarray(w, dtype=float) for w in w_segments]
    for w in w_segments:
        if w.ndim != 3 or w.shape[1:] != (3, 6):
            raise TuningError(f"each segment of wrenches must have shape (N, 3, 6), got {w.shape}")
    flat = _usable_segments([w.reshape(w.shape[0], N_WRENCH) for w in w_segments], dt, N_WRENCH)
    min_len = int(round(MIN_SEGMENT_S / dt))
    w_segments = [w for w in w_segments if w.shape[0] >= min_len]
    jac_segments = [np.asarray(j, dtype=float) for j in jac_segments if j.shape[0] >= min_len]
    n = sum(z.shape[0] for z in flat)
    calib = [np.asarray(w, dtype=float) for w in (noise_segments or []) if np.asarray(w).shape[0] >= min_len]
    for w in calib:
        if w.ndim != 3 or w.shape[1:] != (3, 6) or not np.isfinite(w).all():
            raise TuningError(f"each calibration segment must be finite wrenches of shape (N, 3, 6), got {w.shape}")
    calib_s = sum(w.shape[0] for w in calib) * dt
    if calib_s >= CALIBRATION_MIN_S - 1e-9:
        sig2 = sensor_white_noise(calib, dt)
    else:
        calib_s = 0.0
        sig2 = sensor_white_noise(w_segments, dt)
    r = sig2.ravel()
    q = np.array([consistent_q([z[:, i] for z in flat], float(r[i]), dt) for i in range(N_WRENCH)])
    q0 = np.asarray(q0, dtype=float)
    sigma0 = np.asarray(sigma0, dtype=float)
    q1, after1 = None, None
    if order == 2:
        q1, after1 = q, check_filter(flat, q, r, dt, "wrench")
        q = np.array([consistent_q_rate([z[:, i] for z in flat], float(r[i]), dt) for i in range(N_WRENCH)])
    before = check_filter(flat, q0, sigma0.ravel() ** 2, dt, "wrench", order)
    after = check_filter(flat, q, r, dt, "wrench", order)
    r_mapped = mapped_noise(np.concatenate(jac_segments), np.sqrt(sig2)) if jac_segments else np.full(N_MEAS, np.nan)
    after_adaptive = None
    if q_adapt is not None:
        from services.estimator.core import KalmanEstimator

        def make() -> KalmanEstimator:
            return KalmanEstimator(q, r[:6], r[6:12], r[12:], dt, model="wrench", q_adapt=q_adapt)

        if len(jac_segments) != len(flat):
            raise TuningError("the wrench and Jacobian segments must match")
        after_adaptive = check_filter_core(flat, jac_segments, make, "wrench")
    imm, after_imm, cands = None, None, ()
    if imm_modes:
        from services.estimator.core import KalmanEstimator

        imm, cands = select_imm(flat, q, r, dt, imm_modes)
        if len(jac_segments) != len(flat):
            raise TuningError("the wrench and Jacobian segments must match")
        chosen = imm
        after_imm = check_filter_core(flat, jac_segments, lambda: KalmanEstimator(
            q, r[:6], r[6:12], r[12:], dt, model="wrench", imm=chosen), "wrench")
    return WrenchTuning(q, np.sqrt(sig2), r_mapped, before, after, n, len(flat), n * dt, dt, q0, sigma0,
                        q_adapt=q_adapt, after_adaptive=after_adaptive, order=order, q_order1=q1,
                        after_order1=after1, noise_calibration_s=calib_s, imm=imm, after_imm=after_imm,
                        imm_candidates=cands)
