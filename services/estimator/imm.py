"""Interacting multiple models (IMM) of the wrench model (``estimator.kalman.imm_modes``; opt-in, beyond
the paper): a bank of random-walk filters per wrench axis that differ only in their process noise, one
Markov mode shared by all 18 axes (the person at rest, reaching, pushing), mixed every step.

Blom & Bar-Shalom, "The interacting multiple model algorithm for systems with Markovian switching
coefficients", IEEE TAC 33(8), 1988; the form of Bar-Shalom, Li & Kirubarajan, *Estimation with
Applications to Tracking and Navigation*, 2001, sec. 11.6.6 (mixing, mode-matched filtering, mode
probability update, combination). Why: a fixed process noise is too large at rest and too small at a
reach onset (docs/tuning.md, "the rest floor"); an innovation-adaptive Q follows only after its window.
The IMM's mode probabilities follow the data within a few samples, because the 18 axes' likelihoods
multiply.

Per axis i and mode j: F[k] = F[k-1] + w, w ~ N(0, Δt s_j q_i); z = F + v, v ~ N(0, σ_i²) (the wrench
model's per-axis random walk with its q scaled by s_j, the geometric series ``imm_q_range`` in
``imm_modes`` steps). Mode transitions: stay with ``p_stay``, else any other mode with equal probability.
Every mode-matched step is the scalar Kalman step of eq. 14-17 (Joseph form); the estimate is the
probability-weighted mean of the mode estimates, so each axis's estimate is a convex combination of
convex combinations of its measurements (bounded by them). Pure numpy, no I/O.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from exo_ul8.config import IMM_MODES_MAX
from exo_ul8.errors import ConfigError


def check_imm(modes: Any, q_range: Any, p_stay: Any) -> tuple[int, float, float, float]:
    """(modes, lower, upper, p_stay) validated, naming the offending ``estimator.kalman.imm_*`` key."""
    if isinstance(modes, bool) or not isinstance(modes, (int, np.integer)) or not 2 <= int(modes) <= IMM_MODES_MAX:
        raise ConfigError(f"estimator.kalman.imm_modes: need an integer in [2, {IMM_MODES_MAX}] (0 = off), "
                          f"got {modes!r}")
    lo, hi = (float(v) for v in q_range)
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 < lo < hi):
        raise ConfigError(f"estimator.kalman.imm_q_range: need 0 < lower < upper, finite, got [{lo:g}, {hi:g}]")
    p = float(p_stay)
    if not (math.isfinite(p) and 0.5 <= p < 1.0):
        raise ConfigError(f"estimator.kalman.imm_p_stay: need 0.5 <= p_stay < 1, got {p_stay!r}")
    return int(modes), lo, hi, p


class WrenchIMM:
    """The IMM bank on the 18 wrench axes. ``q`` (18,) the random-walk intensity per axis (N²/s,
    (N·m)²/s), ``r`` (18,) the sensor-noise variances (N², (N·m)²), ``dt`` s; ``modes``, ``q_range``
    (lower, upper factor on q), ``p_stay`` as :func:`check_imm`. State after each :meth:`step`:
    :attr:`x` (18,) the combined estimate, :attr:`mu` (modes,) the mode probabilities."""

    def __init__(self, q: Any, r: Any, dt: float, modes: int, q_range: Any, p_stay: float):
        self.modes, lo, hi, self.p_stay = check_imm(modes, q_range, p_stay)
        self.q_range = (lo, hi)
        m = self.modes
        self.scales = np.geomspace(lo, hi, m)
        #: transition matrix Π[i, j] = P(mode j at k | mode i at k-1)
        self.Pi = np.full((m, m), (1.0 - self.p_stay) / (m - 1))
        np.fill_diagonal(self.Pi, self.p_stay)
        self.set_noise(q, r, dt)
        self.reset()

    def set_noise(self, q: Any, r: Any, dt: float) -> None:
        """New q, r or Δt; the mode estimates, covariances and probabilities are kept (bumpless)."""
        self.q = np.array(q, dtype=np.float64).reshape(-1)
        self.r = np.array(r, dtype=np.float64).reshape(-1)
        self.dt = float(dt)
        #: per-step process noise of every mode and axis (modes, 18)
        self.Q = self.scales[:, None] * (self.dt * self.q)[None, :]

    def reset(self, x0: Any | None = None) -> None:
        """Eq. 13 in every mode: P = the mode's per-step Q, x̂ = 0 (or ``x0`` (18,)); equal mode probabilities."""
        n = self.q.size
        x = np.zeros(n) if x0 is None else np.asarray(x0, dtype=np.float64)
        self.xm = np.tile(x, (self.modes, 1))
        self.Pm = self.Q.copy()
        self.mu = np.full(self.modes, 1.0 / self.modes)
        self.x = self.mu @ self.xm
        self._cbar = self.mu.copy()
        self._zj = self.xm.copy()
        self._Sj = self.Pm + self.r
        self._e = np.zeros(n)
        self.log_likelihood = 0.0

    def step(self, z: np.ndarray) -> np.ndarray:
        """One IMM cycle on the wrenches ``z`` (18,); returns the combined estimate :attr:`x` (a view)."""
        mu, xm, Pm = self.mu, self.xm, self.Pm
        cbar = mu @ self.Pi  # predicted mode probabilities
        mix = self.Pi * mu[:, None] / cbar[None, :]  # mix[i, j] = P(mode i at k-1 | mode j at k)
        x0 = mix.T @ xm
        # mixed covariance Σ_i mix[i, j] (P_i + (x̂_i - x̂0_j)²) = Σ_i mix[i, j] (P_i + x̂_i²) - x̂0_j² (the mixing
        # weights sum to 1); its rounding (~1e-16 x̂²) is floored at 0 before the mode's Q is added
        P0 = mix.T @ (Pm + xm * xm) - x0 * x0
        Pp = np.maximum(P0, 0.0) + self.Q  # prediction (F = I)
        S = Pp + self.r
        ej = z - x0
        K = Pp / S
        self.xm = x0 + K * ej
        IK = 1.0 - K
        self.Pm = IK * IK * Pp + K * K * self.r  # Joseph form
        ll = -0.5 * np.sum(ej * ej / S + np.log(2.0 * math.pi * S), axis=1)
        top = float(ll.max())
        lw = cbar * np.exp(ll - top)
        total = float(lw.sum())
        self.mu = lw / total
        self.log_likelihood = top + math.log(total)
        self._cbar, self._zj, self._Sj = cbar, x0, S
        self._e = z - cbar @ x0
        self.x = self.mu @ self.xm
        return self.x

    @property
    def innovation(self) -> np.ndarray:
        """z - ẑ of the last step, ẑ the mixture's one-step prediction Σ_j c̄_j x̂_j⁻ (18,), a copy."""
        return self._e.copy()

    @property
    def innovation_cov(self) -> np.ndarray:
        """The mixture's innovation covariance (18, 18) of the last step, computed before its data:
        Σ_j c̄_j (diag S_j + (ẑ_j - ẑ)(ẑ_j - ẑ)^T) (the modes' spread couples the axes)."""
        zh = self._cbar @ self._zj
        D = self._zj - zh
        return np.diag(self._cbar @ self._Sj) + (D.T * self._cbar) @ D

    @property
    def P(self) -> np.ndarray:
        """The combined posterior covariance (18, 18): Σ_j μ_j (diag P_j + (x̂_j - x̂)(x̂_j - x̂)^T)."""
        D = self.xm - self.x
        return np.diag(self.mu @ self.Pm) + (D.T * self.mu) @ D

    @property
    def K(self) -> np.ndarray:
        """The mode-probability-weighted gain per axis (18,) of the last step (P⁻/S of each mode)."""
        Pp = self._Sj - self.r
        return self.mu @ (Pp / self._Sj)

    @property
    def q_current(self) -> np.ndarray:
        """The probability-weighted process-noise intensity Σ_j μ_j s_j q (18,) of the last step."""
        return float(self.mu @ self.scales) * self.q
