"""The reference generator: estimated joint torques Γ̂ -> joint references, with limits and hold.

Paper III-B. numpy arrays in and out, no I/O. Units: Γ̂ in N·m, q in rad,
dq in rad/s, ddq in rad/s^2, Δt in s.

Timing convention (one call of :meth:`ReferenceGenerator.step` per control cycle k):
``step(Γ̂[k], q_meas[k])`` returns ``q_ref[k]`` (the reference at t_k, fixed by the previous cycles) and
``dq_ref[k]`` (the constant velocity commanded over [t_k, t_k+1], computed from Γ̂[k]); the next
reference is ``q_ref[k+1] = q_ref[k] + Δt dq_ref[k]``. So the torque of cycle k acts on the velocity
at once and on the position one cycle later, and the (q_ref, dq_ref) pair sent to the drives is
self-consistent.

Admittance laws, giving the desired velocity v_des[k] before limits:

- Scheme A (eq. 18): Γ̃[k] = a Γ̃[k-1] + (1 - a) Γ̂[k] with a = exp(-2π f Δt) (the exact
  zero-order-hold discretisation of a first-order low pass of cut-off f = ``reference.pd.filter_hz``),
  v_des[k] = kp Γ̃[k] + kd (Γ̃[k] - Γ̃[k-1]) / Δt. Γ̃ starts at 0 when armed.
- Scheme B (eq. 19-20, exact discretisation, e = exp(-Δt/τ), A = ``reference.first_order.gain``):
  y[k+1] = e y[k] + A (1 - e) Γ̂[k].

  * ``output = "velocity"`` (default, shipped): y is the velocity reference, v_des[k] = y[k+1]: the
    first-order model τ dq' + dq = A Γ̂, i.e. a mass-damper admittance with M = τ/A, D = 1/A, whose
    velocity at the end of the cycle is commanded over the cycle.
  * ``output = "position"`` (the paper's literal reading): y is the offset of q_ref from the anchor
    pose q_a (the pose at arming), q_des[k+1] = q_a + y[k+1], v_des[k] = (q_des[k+1] - q_ref[k]) / Δt,
    so q_ref[k] = q_a + y[k] exactly while no limit acts.

  The model state is the reference actually sent (y[k] = dq_ref[k-1], resp. q_ref[k] - q_a): when a
  limit clipped the reference the model continues from the clipped value (no wind-up; the virtual
  mass stops at a virtual wall).

States: ``"hold"`` (initial; q_ref frozen at the measured pose clipped into the limits, dq_ref = 0,
latched until :meth:`ReferenceGenerator.arm`) and ``"armed"`` (admittance, or mirror when a target is given).

Mirror mode (``step(..., target=TrackingTarget(q, dq, assist))``, docs/mirror.md): the admittance
velocity v_adm of the active scheme is blended with a virtual spring toward the target,

    v_des = (1 - assist) v_adm + assist (dq_t + v_spring),
    v_spring_j = sign(e_j) min(k_j |e_j|, braking_speed(|e_j|)),  e = q_t - q_ref[k],

k = ``mirror.stiffness`` capped at 1/Δt (k Δt = 1 is dead-beat; above it the discrete spring would
overshoot), and the braking cap makes the spring's own approach stop at the target within ddq_max
(no overshoot when the limiter holds it at dq_max, e.g. while engaging from far away). v_des then
passes through the same limiter (position, velocity, acceleration, braking) and the mode is "mirror".
:class:`services.mirror.core.MirrorFollower` supervises the follower (target freshness, engagement,
discrepancy) and :class:`services.mirror.core.BilateralFeedback` gives the leader the follower's
tracking error as a resisting torque.

Soft limit: v_des (either scheme, after the mirror blend) passes :func:`.limits.soft_limit` first:
within ``reference.soft_limit_margin`` of a position limit the velocity toward it is scaled by
room / margin (never increased, never reversed), so a joint slows down before its range ends and the
hard limiter below is the backstop.

Limits: :mod:`.limits`; parameters: :mod:`.params`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from exo_ul8 import N_JOINTS
from exo_ul8.errors import ConfigError, SafetyError
from exo_ul8.messages import SCHEMES

from .limits import VelocityLimiter, braking_speed, soft_limit
from .params import ReferenceParams

log = logging.getLogger(__name__)

#: |Γ̂| above this (N·m) is saturated before the admittance laws: far beyond human strength (Table I is
#: ~15 N·m) and small enough that every gain in the config ranges keeps the arithmetic finite
GAMMA_ABS_MAX: float = 1e6
STATES: tuple[str, str] = ("hold", "armed")


@dataclass(frozen=True, slots=True)
class TrackingTarget:
    """A target to track in mirror mode: ``q`` (7,) rad, ``dq`` (7,) rad/s (already in this arm's joint
    space), ``assist`` in [0, 1] (1 = follow strictly, 0 = own admittance only).

    ``step(gamma, q_meas, target=TrackingTarget(q, dq, assist))`` blends the own admittance velocity
    v_adm with a virtual spring toward the target (module docstring), passes the result through the
    same limiter and reports mode "mirror"."""

    q: np.ndarray
    dq: np.ndarray
    assist: float


class ReferenceGenerator:
    """One arm's joint reference generator (see the module docstring for laws, timing and limits).

    ``step(gamma, q_measured) -> (q_ref, dq_ref, limited, mode)``; :meth:`arm`, :meth:`hold`,
    :meth:`set_scheme`, :meth:`apply_config`; read-only :attr:`state`, :attr:`hold_reason`,
    :attr:`q_ref`, :attr:`dq_ref`, :attr:`scheme`.

    Bumpless switching (:meth:`set_scheme`, or a scheme/output change in :meth:`apply_config`): q_ref
    and dq_ref continue from their current values (the limiter bounds any change of velocity by
    ddq_max Δt). The scheme-A filter Γ̃ runs in every admittance cycle, whichever scheme is active, so
    its derivative term is warm at a switch to A. Scheme B "velocity" continues from dq_ref (its state).
    Scheme B "position" re-places its anchor q_a = q_ref - A Γ̂_last + dq_ref Δt / (1 - e), so that
    with an unchanged torque the next desired velocity equals the current one.
    """

    def __init__(self, cfg: Any):
        self._p = ReferenceParams.from_config(cfg)
        self._limiter = self._make_limiter(self._p)
        self._k = _Consts(self._p)
        # The state is kept as 7-element float lists: the per-cycle arithmetic on them is scalar float
        # arithmetic in the order of the array formulation (the same IEEE double results) at a fraction
        # of the cost of ~40 numpy calls on 7-vectors (docs in :meth:`step`).
        n = N_JOINTS
        self._q = [0.0] * n  # q_ref[k]: the reference the next step returns (rad)
        self._dq = [0.0] * n  # dq_ref[k-1] (rad/s)
        self._gf = [0.0] * n  # scheme-A filtered torque Γ̃ (N·m)
        self._dgf = [0.0] * n  # Γ̃[k] - Γ̃[k-1]
        self._g_last = [0.0] * n  # last (saturated) Γ̂ seen while armed (N·m)
        self._anchor = [0.0] * n  # scheme-B "position" anchor q_a (rad)
        self._state = "hold"
        self._reason = "not armed"
        self._has_pose = False  # False until a pose was frozen or armed
        self._hold_limited = np.zeros(n, dtype=bool)
        self._soft = False  # the soft limit slowed a joint in the last step

    # -- read-only state
    @property
    def state(self) -> str:
        """"hold" or "armed"."""
        return self._state

    @property
    def hold_reason(self) -> str:
        """Why the generator holds ("" when armed)."""
        return self._reason

    @property
    def scheme(self) -> str:
        return self._p.scheme

    @property
    def params(self) -> ReferenceParams:
        return self._p

    @property
    def q_ref(self) -> np.ndarray:
        """The reference the next :meth:`step` returns (rad), a copy (zeros before any pose is known)."""
        return np.array(self._q)

    @property
    def dq_ref(self) -> np.ndarray:
        """The last commanded velocity (rad/s), a copy (0 in hold)."""
        return np.array(self._dq)

    @property
    def soft_limited(self) -> bool:
        """Whether the soft joint limit (``reference.soft_limit_margin``) slowed a joint in the last
        admittance/mirror step (False after a hold step)."""
        return self._soft

    def tracking_error(self, q_measured: np.ndarray) -> float:
        """max_j |q_ref[j] - q_measured[j]| (rad), NaN if any difference is NaN (as ``np.abs(q_ref - q).max()``,
        which it replaces: the same value, without three numpy calls)."""
        err = 0.0
        for a, b in zip(self._q, np.asarray(q_measured, dtype=np.float64).tolist(), strict=True):
            e = abs(a - b)
            if e != e:
                return e
            if e > err:
                err = e
        return err

    # -- transitions
    def _clip_pose(self, q_measured: Any) -> tuple[np.ndarray, np.ndarray] | None:
        q = np.array(q_measured, dtype=np.float64)
        if q.shape != (N_JOINTS,):
            raise SafetyError(f"q_measured: expected shape ({N_JOINTS},), got {q.shape}")
        if not np.isfinite(q).all():
            return None
        c = np.minimum(np.maximum(q, self._p.q_min), self._p.q_max)
        return c, c != q

    def arm(self, q_measured: Any) -> None:
        """Start admittance: q_ref = the measured pose (rad) clipped into the limits, dq_ref = 0, the
        scheme-A filter at 0 and the scheme-B anchor at this pose. Raises SafetyError for a
        non-finite pose (and stays in hold). Arming while armed changes nothing (no jump of q_ref)."""
        if self._state == "armed":
            return
        pose = self._clip_pose(q_measured)
        if pose is None:
            raise SafetyError(f"cannot arm at a non-finite measured pose {np.asarray(q_measured).tolist()}")
        n = N_JOINTS
        self._q = pose[0].tolist()
        self._dq, self._gf, self._dgf, self._g_last = [0.0] * n, [0.0] * n, [0.0] * n, [0.0] * n
        self._anchor = list(self._q)
        self._has_pose = True
        log.info("armed (scheme %s) at %s", self._p.scheme, np.round(self._q, 4).tolist())
        self._state, self._reason = "armed", ""

    def hold(self, q_measured: Any, reason: str) -> None:
        """Latch hold: q_ref frozen at the measured pose (rad) clipped into the limits, dq_ref = 0, until
        :meth:`arm`. While already holding at a known pose this changes nothing (the first pose and
        reason stay). A non-finite pose freezes at the current q_ref instead."""
        if self._state == "hold" and self._has_pose:
            if self._reason == "not armed":
                self._reason = str(reason)
            return
        pose = self._clip_pose(q_measured)
        if pose is not None:
            self._q, self._hold_limited[:] = pose[0].tolist(), pose[1]
            self._has_pose = True
        else:
            self._hold_limited[:] = False
        self._dq = [0.0] * N_JOINTS
        log.warning("hold: %s", reason)
        self._state, self._reason = "hold", str(reason)

    def set_scheme(self, scheme: str) -> None:
        """Switch to scheme "A" or "B" bumplessly (see the class docstring)."""
        if scheme not in SCHEMES:
            raise ConfigError(f"config key 'reference.scheme': {scheme!r} is not one of {list(SCHEMES)}")
        if scheme == self._p.scheme:
            return
        self._adopt(replace(self._p, scheme=scheme))

    def apply_config(self, cfg: Any) -> None:
        """Adopt a new config bumplessly: q_ref, dq_ref and the filter states are kept, new gains and
        limits apply from the next step (a scheme or output change is a bumpless switch).

        Raises SafetyError (and changes nothing) if the current reference lies outside the new position
        limits: q_ref can never be outside them, and jumping into them would move the arm."""
        p = ReferenceParams.from_config(cfg)
        if self._has_pose:
            q = np.array(self._q)
            out = np.nonzero((q < p.q_min) | (q > p.q_max))[0]
            if out.size:
                j = int(out[0])
                key = "limits.q_min" if self._q[j] < p.q_min[j] else "limits.q_max"
                raise SafetyError(f"config key {key!r}: the current reference of j{j + 1} ({self._q[j]:.4f} rad) "
                                  f"lies outside the new range [{p.q_min[j]:.4f}, {p.q_max[j]:.4f}] rad")
        self._adopt(p)

    @staticmethod
    def _make_limiter(p: ReferenceParams) -> VelocityLimiter:
        return VelocityLimiter(p.q_min, p.q_max, p.dq_max, p.ddq_max, p.dt)

    def _adopt(self, p: ReferenceParams) -> None:
        old = self._p
        if not (old.dt == p.dt and all(np.array_equal(getattr(old, k), getattr(p, k))
                                       for k in ("q_min", "q_max", "dq_max", "ddq_max"))):
            self._limiter = self._make_limiter(p)
        self._p = p
        self._k = _Consts(p)
        was_pos = old.scheme == "B" and old.output == "position"
        is_pos = p.scheme == "B" and p.output == "position"
        if is_pos and not was_pos and self._state == "armed":
            # bumpless entry into the position reading: equilibrium placed so that v_des stays dq_ref
            self._anchor = (np.array(self._q) - p.gain * np.array(self._g_last) + np.array(self._dq) * p.coast).tolist()
        if old.scheme != p.scheme:
            log.info("reference scheme %s -> %s (bumpless)", old.scheme, p.scheme)

    # -- cycle
    def step(self, gamma: Any, q_measured: Any, *, target: TrackingTarget | None = None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
        """One control cycle: Γ̂[k] (7,) N·m and the measured pose (7,) rad ->
        (q_ref[k] rad, dq_ref[k] rad/s, limited (7,) bool, mode "admittance" | "mirror" | "hold"), all new
        arrays.

        In hold, q_measured is only used to freeze the pose if none is known yet (initial hold). A
        non-finite Γ̂ latches hold at the measured pose. With ``target`` (:class:`TrackingTarget`) the
        velocity is the mirror blend (module docstring) and the mode "mirror"; a malformed target
        (shape, non-finite, assist outside [0, 1]) raises SafetyError and changes nothing."""
        if self._state == "hold":
            self._soft = False
            return self._hold_output(q_measured)
        p = self._p
        if target is not None:
            target = _check_target(target)
        if getattr(gamma, "shape", None) != (N_JOINTS,):
            gamma = np.asarray(gamma, dtype=np.float64)
            if gamma.shape != (N_JOINTS,):
                raise SafetyError(f"gamma: expected shape ({N_JOINTS},), got {gamma.shape}")
        elif gamma.dtype != np.float64:
            gamma = gamma.astype(np.float64)
        k = self._k
        M = GAMMA_ABS_MAX
        g = []
        for x in gamma.tolist():
            if x != x:  # NaN (an infinity saturates below, as np.minimum/np.maximum did)
                self.hold(q_measured, "non-finite torque estimate")
                return self._hold_output(q_measured)
            g.append(M if not x < M else (x if x > -M else -M))
        self._g_last = g
        # Scalar float arithmetic, each expression in the order of the former array code (one IEEE double
        # operation per numpy call), so the results are the same bits.
        # scheme-A filter, kept warm whichever scheme runs: Γ̃[k] - Γ̃[k-1] = (1 - a)(Γ̂ - Γ̃[k-1])
        oma = p.one_minus_a
        d = [(gj - fj) * oma for gj, fj in zip(g, self._gf, strict=True)]
        gf = [fj + dj for fj, dj in zip(self._gf, d, strict=True)]
        self._gf, self._dgf = gf, d
        q = self._q
        if p.scheme == "A":
            v = [dj * kdj + fj * kpj for dj, kdj, fj, kpj in zip(d, k.kd_dt, gf, k.kp, strict=True)]
        elif p.output == "velocity":
            # y[k+1] = e y[k] + b Γ̂ with y[k] = dq_ref[k-1]
            v = [ej * yj + bj * gj for ej, yj, bj, gj in zip(k.e_fo, self._dq, k.b_fo, g, strict=True)]
        else:
            inv_dt = p.inv_dt
            # y[k] = q_ref[k] - q_a; y[k+1] = e y[k] + b Γ̂; v = (q_a + y[k+1] - q_ref[k]) / Δt
            v = [((((qj - aj) * ej) + bj * gj) + aj - qj) * inv_dt
                 for qj, aj, ej, bj, gj in zip(q, self._anchor, k.e_fo, k.b_fo, g, strict=True)]
        if target is not None:
            va = np.array(v)
            self._blend_target(va, target)
            v = va.tolist()
        if k.soft:
            v, self._soft = soft_limit(v, q, k.q_min, k.q_max, k.inv_margin)
        dq, limited = self._limiter.limit(v, q, self._dq)
        dt = p.dt
        q_new = []
        for qj, dqj, lo, hi in zip(q, dq, k.q_min, k.q_max, strict=True):
            x = qj + dqj * dt
            x = x if x > lo else lo  # rounding only: the limiter keeps q inside
            q_new.append(x if x < hi else hi)
        self._q, self._dq = q_new, dq
        return np.array(q), np.array(dq), np.array(limited, dtype=bool), "admittance" if target is None else "mirror"

    def _blend_target(self, v_des: np.ndarray, target: TrackingTarget) -> None:
        """Mirror blend in place: v_des <- (1 - assist) v_des + assist (dq_t + v_spring) (module docstring)."""
        p = self._p
        e = target.q - np.array(self._q)
        dist = np.abs(e)
        speed = np.minimum(p.k_track * dist, braking_speed(dist, p.dt, p.dv))
        v_track = target.dq + np.copysign(speed, e)
        a = target.assist
        if a >= 1.0:
            v_des[:] = v_track
        else:
            v_des *= 1.0 - a
            v_des += a * v_track

    def _hold_output(self, q_measured: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
        if not self._has_pose:
            pose = self._clip_pose(q_measured)
            if pose is None:
                raise SafetyError("hold without a known pose and a non-finite measured pose")
            self._q, self._hold_limited[:] = pose[0].tolist(), pose[1]
            self._has_pose = True
        return np.array(self._q), np.zeros(N_JOINTS), self._hold_limited.copy(), "hold"


class _Consts:
    """The per-joint parameters of :class:`ReferenceParams` the step uses, as float lists."""

    __slots__ = ("kp", "kd_dt", "e_fo", "b_fo", "q_min", "q_max", "inv_margin", "soft")

    def __init__(self, p: ReferenceParams):
        self.kp, self.kd_dt = p.kp.tolist(), p.kd_dt.tolist()
        self.e_fo, self.b_fo = p.e_fo.tolist(), p.b_fo.tolist()
        self.q_min, self.q_max = p.q_min.tolist(), p.q_max.tolist()
        self.inv_margin = [1.0 / m if m > 0.0 else 0.0 for m in p.soft_margin.tolist()]
        self.soft = any(m > 0.0 for m in self.inv_margin)


def _check_target(target: TrackingTarget) -> TrackingTarget:
    """Validate a TrackingTarget (SafetyError naming the bad value); returns it with float arrays."""
    q = np.asarray(target.q, dtype=np.float64)
    dq = np.asarray(target.dq, dtype=np.float64)
    for name, v in (("q", q), ("dq", dq)):
        if v.shape != (N_JOINTS,):
            raise SafetyError(f"mirror target {name}: expected shape ({N_JOINTS},), got {v.shape}")
        if not np.isfinite(v).all():
            raise SafetyError(f"mirror target {name}: non-finite value in {v.tolist()}")
    a = target.assist
    if isinstance(a, bool) or not isinstance(a, (int, float)) or not (0.0 <= a <= 1.0):
        raise SafetyError(f"mirror target assist: must be a number in [0, 1], got {a!r}")
    if q is target.q and dq is target.dq:
        return target
    return TrackingTarget(q, dq, float(a))
