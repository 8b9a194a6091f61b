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

Per axis i and mode j, without a rate (``imm_rate_tau_s = 0``): F[k] = F[k-1] + w, w ~ N(0, Δt s_j q_i);
z = F + v, v ~ N(0, σ_i²) (the wrench model's per-axis random walk with its q scaled by s_j, the geometric
series ``imm_q_range`` in ``imm_modes`` steps). Every mode-matched step is then the scalar Kalman step of
eq. 14-17 (Joseph form), and the estimate, the probability-weighted mean of the mode estimates, is a
convex combination of convex combinations of the axis's measurements (bounded by them).

With a rate (``imm_rate_tau_s`` = τ > 0, ``imm_rate_share`` = φ): the state per axis is [F, Ḟ], the
force's rate a first-order Markov process (Singer, "Estimating optimal tracking filter performance for
manned maneuvering targets", IEEE TAES 6(4), 1970, applied to the force instead of the acceleration):
F[k] = F[k-1] + Δt Ḟ[k-1] + w_F, Ḟ[k] = a Ḟ[k-1] + w_Ḟ with a = exp(-Δt/τ). The mode's random-walk
intensity s_j q_i is split: w_F ~ N(0, (1 - φ) Δt s_j q_i), and w_Ḟ is sized so that the rate's
stationary share of the per-step increment is φ: Δt² var(Ḟ) = φ Δt s_j q_i, i.e. var(w_Ḟ) = φ s_j q_i
(1 - a²) / Δt. φ = 0 or τ = 0 is the random walk. The rate lets the estimate follow a smooth change
without lag (the person's force between rest and a reach), so the innovations are whiter; like
``wrench_order = 2`` it can overshoot a step, by a bounded amount (tests/services/estimator/test_imm.py).

Mode transitions: stay with ``p_stay``, else any other mode with equal probability. Pure numpy, no I/O.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from exo_ul8.config import IMM_MODES_MAX, IMM_RATE_SHARE_MAX, IMM_RATE_TAU_MAX_S
from exo_ul8.errors import ConfigError


def check_imm(modes: Any, q_range: Any, p_stay: Any, rate_tau_s: Any = 0.0,
              rate_share: Any = 0.0) -> tuple[int, float, float, float, float, float]:
    """(modes, lower, upper, p_stay, rate_tau_s, rate_share) validated, naming the offending
    ``estimator.kalman.imm_*`` key."""
    if isinstance(modes, bool) or not isinstance(modes, (int, np.integer)) or not 2 <= int(modes) <= IMM_MODES_MAX:
        raise ConfigError(f"estimator.kalman.imm_modes: need an integer in [2, {IMM_MODES_MAX}] (0 = off), "
                          f"got {modes!r}")
    lo, hi = (float(v) for v in q_range)
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 < lo < hi):
        raise ConfigError(f"estimator.kalman.imm_q_range: need 0 < lower < upper, finite, got [{lo:g}, {hi:g}]")
    p = float(p_stay)
    if not (math.isfinite(p) and 0.5 <= p < 1.0):
        raise ConfigError(f"estimator.kalman.imm_p_stay: need 0.5 <= p_stay < 1, got {p_stay!r}")
    tau, share = float(rate_tau_s), float(rate_share)
    if not (math.isfinite(tau) and 0.0 <= tau <= IMM_RATE_TAU_MAX_S):
        raise ConfigError(f"estimator.kalman.imm_rate_tau_s: need 0 <= tau <= {IMM_RATE_TAU_MAX_S:g} s "
                          f"(0 = no rate), got {rate_tau_s!r}")
    if not (math.isfinite(share) and 0.0 <= share <= IMM_RATE_SHARE_MAX):
        raise ConfigError(f"estimator.kalman.imm_rate_share: need 0 <= share <= {IMM_RATE_SHARE_MAX:g}, "
                          f"got {rate_share!r}")
    if (tau > 0.0) != (share > 0.0):
        raise ConfigError(f"estimator.kalman.imm_rate_share: a rate needs both imm_rate_tau_s > 0 and "
                          f"imm_rate_share > 0 (or both 0: the random walk), got {tau:g} s and {share:g}")
    return int(modes), lo, hi, p, tau, share


class WrenchIMM:
    """The IMM bank on the wrench axes. ``q`` (n,) the random-walk intensity per axis (N²/s, (N·m)²/s),
    ``r`` (n,) the sensor-noise variances (N², (N·m)²), ``dt`` s; ``modes``, ``q_range`` (lower, upper
    factor on q), ``p_stay``, ``rate_tau_s``, ``rate_share`` as :func:`check_imm`. State after each
    :meth:`step`: :attr:`x` (n,) the combined force estimate, :attr:`mu` (modes,) the mode probabilities
    (with a rate also :attr:`rate` (n,), the combined rate estimate, per s)."""

    def __init__(self, q: Any, r: Any, dt: float, modes: int, q_range: Any, p_stay: float,
                 rate_tau_s: float = 0.0, rate_share: float = 0.0):
        self.modes, lo, hi, self.p_stay, self.rate_tau_s, self.rate_share = check_imm(
            modes, q_range, p_stay, rate_tau_s, rate_share)
        self.q_range = (lo, hi)
        self.has_rate = self.rate_tau_s > 0.0
        m = self.modes
        self.scales = np.geomspace(lo, hi, m)
        #: transition matrix Π[i, j] = P(mode j at k | mode i at k-1)
        self.Pi = np.full((m, m), (1.0 - self.p_stay) / (m - 1))
        np.fill_diagonal(self.Pi, self.p_stay)
        self.set_noise(q, r, dt)
        self.reset()

    @property
    def spec(self) -> tuple[int, float, float, float, float, float]:
        """(modes, lower, upper, p_stay, rate_tau_s, rate_share) of this bank."""
        return (self.modes, self.q_range[0], self.q_range[1], self.p_stay, self.rate_tau_s, self.rate_share)

    def set_noise(self, q: Any, r: Any, dt: float) -> None:
        """New q, r or Δt; the mode estimates, covariances and probabilities are kept (bumpless)."""
        self.q = np.array(q, dtype=np.float64).reshape(-1)
        self.r = np.array(r, dtype=np.float64).reshape(-1)
        self.dt = float(dt)
        sq = self.scales[:, None] * self.q[None, :]  # (modes, n) the modes' random-walk intensities
        if self.has_rate:
            self.a = math.exp(-self.dt / self.rate_tau_s)
            phi = self.rate_share
            self.QF = (1.0 - phi) * self.dt * sq  # per-step noise on F, (modes, n)
            self.Qv = phi * sq * (1.0 - self.a * self.a) / self.dt  # per-step noise on the rate
        else:
            self.a = 0.0
            self.QF = self.dt * sq
            self.Qv = np.zeros_like(sq)

    def reset(self, x0: Any | None = None) -> None:
        """Eq. 13 in every mode: P = the mode's per-step Q, x̂ = 0 (or the forces ``x0`` (n,), rates 0);
        equal mode probabilities."""
        n = self.q.size
        x = np.zeros(n) if x0 is None else np.asarray(x0, dtype=np.float64)
        self.xm = np.tile(x, (self.modes, 1))
        self.vm = np.zeros((self.modes, n))
        self.Pm = self.QF.copy()
        self.P01 = np.zeros((self.modes, n))
        self.P11 = self.Qv.copy()
        self.mu = np.full(self.modes, 1.0 / self.modes)
        self.x = self.mu @ self.xm
        self.rate = np.zeros(n)
        self._cbar = self.mu.copy()
        self._zj = self.xm.copy()
        self._Sj = self.Pm + self.r
        self._e = np.zeros(n)
        self.log_likelihood = 0.0

    def step(self, z: np.ndarray) -> np.ndarray:
        """One IMM cycle on the wrenches ``z`` (n,); returns the combined force estimate :attr:`x`."""
        mu, xm, Pm = self.mu, self.xm, self.Pm
        cbar = mu @ self.Pi  # predicted mode probabilities
        mix = self.Pi * mu[:, None] / cbar[None, :]  # mix[i, j] = P(mode i at k-1 | mode j at k)
        mt = mix.T
        x0 = mt @ xm
        # mixed covariance Σ_i mix[i, j] (P_i + (x̂_i - x̂0_j)²) = Σ_i mix[i, j] (P_i + x̂_i²) - x̂0_j² (the mixing
        # weights sum to 1); its rounding (~1e-16 x̂²) is floored at 0 before the mode's Q is added
        P0 = np.maximum(mt @ (Pm + xm * xm) - x0 * x0, 0.0)
        r = self.r
        if self.has_rate:
            vm, a, dt = self.vm, self.a, self.dt
            v0 = mt @ vm
            P11 = np.maximum(mt @ (self.P11 + vm * vm) - v0 * v0, 0.0)
            P01 = mt @ (self.P01 + xm * vm) - x0 * v0
            lim = np.sqrt(P0 * P11)
            P01 = np.clip(P01, -lim, lim)  # rounding must not make the mixed 2 x 2 indefinite
            xp = x0 + dt * v0
            vp = a * v0
            Pp = P0 + 2.0 * dt * P01 + dt * dt * P11 + self.QF
            Pp01 = a * (P01 + dt * P11)
            Pp11 = a * a * P11 + self.Qv
            S = Pp + r
            ej = z - xp
            K0, K1 = Pp / S, Pp01 / S
            self.xm = xp + K0 * ej
            self.vm = vp + K1 * ej
            IK = 1.0 - K0
            self.Pm = IK * IK * Pp + K0 * K0 * r  # Joseph form, H = [1 0]
            self.P01 = IK * (Pp01 - K1 * Pp) + K0 * K1 * r
            self.P11 = Pp11 - K1 * Pp01
        else:
            xp = x0
            Pp = P0 + self.QF  # prediction (F = I)
            S = Pp + r
            ej = z - xp
            K0 = Pp / S
            self.xm = xp + K0 * ej
            IK = 1.0 - K0
            self.Pm = IK * IK * Pp + K0 * K0 * r  # Joseph form
        ll = -0.5 * np.sum(ej * ej / S + np.log(2.0 * math.pi * S), axis=1)
        top = float(ll.max())
        lw = cbar * np.exp(ll - top)
        total = float(lw.sum())
        self.mu = lw / total
        self.log_likelihood = top + math.log(total)
        self._cbar, self._zj, self._Sj = cbar, xp, S
        self._e = z - cbar @ xp
        self.x = self.mu @ self.xm
        if self.has_rate:
            self.rate = self.mu @ self.vm
        return self.x

    @property
    def innovation(self) -> np.ndarray:
        """z - ẑ of the last step, ẑ the mixture's one-step prediction Σ_j c̄_j x̂_j⁻ (n,), a copy."""
        return self._e.copy()

    @property
    def innovation_cov(self) -> np.ndarray:
        """The mixture's innovation covariance (n, n) of the last step, computed before its data:
        Σ_j c̄_j (diag S_j + (ẑ_j - ẑ)(ẑ_j - ẑ)^T) (the modes' spread couples the axes)."""
        zh = self._cbar @ self._zj
        D = self._zj - zh
        return np.diag(self._cbar @ self._Sj) + (D.T * self._cbar) @ D

    @property
    def P(self) -> np.ndarray:
        """The combined posterior covariance of the forces (n, n): Σ_j μ_j (diag P_j + (x̂_j - x̂)(x̂_j - x̂)^T)."""
        D = self.xm - self.x
        return np.diag(self.mu @ self.Pm) + (D.T * self.mu) @ D

    @property
    def K(self) -> np.ndarray:
        """The mode-probability-weighted gain on the force per axis (n,) of the last step (P⁻/S of each mode)."""
        Pp = self._Sj - self.r
        return self.mu @ (Pp / self._Sj)

    @property
    def q_current(self) -> np.ndarray:
        """The probability-weighted random-walk intensity Σ_j μ_j s_j q (n,) of the last step."""
        return float(self.mu @ self.scales) * self.q
