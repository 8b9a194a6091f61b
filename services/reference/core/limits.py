"""Per-cycle joint velocity limits of the reference (pure, numpy). Units: q in rad, dq in rad/s,
ddq in rad/s^2, Δt in s.

Soft limit (:func:`soft_limit`, before the limits below, ``reference.soft_limit_margin``): within the
margin of a position limit the velocity toward it is scaled by room / margin, so the reference slows
down before the hard limits and they are the backstop, not the usual way a joint stops.

Limits (:func:`limit_velocity`, every admittance cycle, for ANY input): with dv = ddq_max Δt,

- |dq_ref[k] - dq_ref[k-1]| <= dv (acceleration), |dq_ref[k]| <= dq_max (velocity),
- braking-aware position limit: after the step, the reference can still stop inside [q_min, q_max]
  when decelerating at ddq_max (:func:`braking_speed` gives the exact discrete bound), which
  implies q_min <= q_ref[k+1] <= q_max. The set {position, velocity, acceleration, braking} is
  recursively feasible: decelerating by dv is always admissible, so the limits never conflict while
  the configuration is unchanged. ``limited[j]`` is True where a limit changed joint j's velocity.
- Γ̂ is saturated at ±:data:`GAMMA_ABS_MAX` before the laws (keeps every intermediate finite); a
  non-finite Γ̂ latches hold.
"""

from __future__ import annotations

import math

import numpy as np

from exo_ul8 import N_JOINTS

#: an admissible velocity interval emptier than this (rad/s) is a real conflict, not rounding
_INFEASIBLE_TOL: float = 1e-12


def braking_speed(room_rad: np.ndarray, dt_s: float, dv_rad_s: np.ndarray) -> np.ndarray:
    """Largest velocity v >= 0 (rad/s) that may be commanded for the coming cycle toward a limit
    ``room_rad`` (>= 0) away, such that the reference can still stop before the limit while its
    velocity changes by at most ``dv_rad_s`` (= ddq_max Δt) per cycle.

    Moving at v for one cycle, then at v - dv, v - 2 dv, ... covers D(v) = Δt (v + Σ_{i>=1} max(v - i dv, 0)),
    a piecewise-linear increasing function with D(n dv) = Δt dv n (n + 1) / 2. Its inverse: with
    R = room / Δt and n = floor((sqrt(1 + 8 R / dv) - 1) / 2), v = R / (n + 1) + dv n / 2.
    For room < Δt dv this is room / Δt (the plain position limit); v = 0 at room = 0.
    """
    R = np.asarray(room_rad, dtype=np.float64) / dt_s
    n = np.floor((np.sqrt(1.0 + 8.0 * R / dv_rad_s) - 1.0) * 0.5)
    return R / (n + 1.0) + (0.5 * dv_rad_s) * n


def soft_limit(v_des: list[float], q: list[float], q_min: list[float], q_max: list[float],
               inv_margin: list[float]) -> tuple[list[float], bool]:
    """The soft joint limit (``reference.soft_limit_margin``), before :class:`VelocityLimiter`: a joint
    nearer than its margin m to a limit, moving toward it, gets v_des scaled by (room / m), room >= 0
    the distance (rad) to that limit at the cycle's start; velocities away from the limit and joints
    outside the zone are unchanged (plain float lists (7,), rad/s and rad; ``inv_margin`` 1/m, 0 where
    the zone is off). Returns (velocities, whether any joint was scaled).

    What it guarantees, for any input: |v| never grows and never changes sign (it can only slow a joint
    toward its limit, so it cannot move an arm the admittance would not); inside the zone the
    approach is exponential, room[k+1] = room[k] (1 - v_des Δt / m) > 0 while v_des < m / Δt (8.7
    rad/s for 5 deg at 100 Hz, above every drive's maximum), so the position limit is approached but
    not reached; the hard limiter (braking, acceleration) stays the backstop for what the zone does
    not catch (a very small margin, a fast entry into the zone).
    The person feels the range's end as a growing damping, not as the limiter's braking at ddq_max."""
    out: list[float] = []
    hit = False
    for vj, qj, lo, hi, im in zip(v_des, q, q_min, q_max, inv_margin, strict=True):
        if im > 0.0:
            if vj > 0.0:
                s = (hi - qj) * im
            elif vj < 0.0:
                s = (qj - lo) * im
            else:
                s = 1.0
            if s < 1.0:
                vj = vj * s if s > 0.0 else 0.0
                hit = True
        out.append(vj)
    return out, hit


def limit_velocity(
    dq_des: np.ndarray, q: np.ndarray, dq_prev: np.ndarray, q_min: np.ndarray, q_max: np.ndarray,
    dq_max: np.ndarray, ddq_max: np.ndarray, dt_s: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The admissible velocity nearest to ``dq_des`` (rad/s) for the cycle starting at ``q`` (rad) after
    ``dq_prev`` (rad/s): returns (dq (7,), limited (7,) bool). Pure form of :class:`VelocityLimiter`
    (same code), see there."""
    dq = np.empty(N_JOINTS)
    limited = VelocityLimiter(q_min, q_max, dq_max, ddq_max, dt_s)(dq_des, q, dq_prev, dq)
    return dq, limited


class VelocityLimiter:
    """Per-cycle velocity limiter (constants precomputed at construction; the per-cycle path,
    :meth:`limit`, is scalar float arithmetic on 7-element lists).

    Admissible velocities for the cycle starting at q with previous velocity dq_prev:
    |dq| <= dq_max, |dq - dq_prev| <= ddq_max Δt, -braking_speed(q - q_min) <= dq <= braking_speed(q_max - q);
    the result is ``dq_des`` clipped into that interval. Both directions are handled at once as the
    speed "toward" each limit (row 0: toward q_max, +dq; row 1: toward q_min, -dq).

    If the interval is empty by more than rounding (only possible after a change of the limits) the joint
    decelerates by ddq_max Δt toward 0, clipped to the hard position and velocity
    bounds: position and velocity win over acceleration.
    """

    def __init__(self, q_min: np.ndarray, q_max: np.ndarray, dq_max: np.ndarray, ddq_max: np.ndarray,
                 dt_s: float):
        self.dt = float(dt_s)
        q_min, q_max = np.asarray(q_min, dtype=np.float64), np.asarray(q_max, dtype=np.float64)
        dv = np.asarray(ddq_max, dtype=np.float64) * self.dt
        self._q_min, self._q_max = q_min.copy(), q_max.copy()
        self._sign = np.array([[1.0], [-1.0]])
        self._lim = np.stack([q_max, -q_min])
        self._dv = np.stack([dv, dv])
        self._k8 = 8.0 / (self._dv * self.dt)  # 8 / (dv Δt): room -> 8 R / dv
        self._hdv = 0.5 * self._dv
        self._vmax = np.stack([np.asarray(dq_max, dtype=np.float64)] * 2)
        # Rooms at or beyond the braking distance from dq_max cannot make the braking bound bind
        # (braking_speed(room) >= dq_max there), so the bound is only evaluated when a joint is closer.
        vmax = self._vmax
        n = np.floor(vmax / self._dv)
        self._room_free = self.dt * (vmax + n * vmax - self._dv * n * (n + 1) / 2) * (1 + 1e-9) + 1e-12
        self._first = True  # the first call after (re)configuration checks feasibility unconditionally
        # the same constants per joint as float lists, for the scalar per-cycle path (:meth:`limit`)
        self._consts = (self._q_max.tolist(), self._q_min.tolist(), self._dv[0].tolist(), self._vmax[0].tolist(),
                        self._room_free[0].tolist(), self._k8[0].tolist(), self._hdv[0].tolist())

    def __call__(self, dq_des: np.ndarray, q: np.ndarray, dq_prev: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Write the limited velocity (7,) into ``out`` (must not alias ``dq_prev``); return ``limited``
        (7,) bool (a new array)."""
        dq, limited = self.limit(np.asarray(dq_des, dtype=np.float64).tolist(),
                                 np.asarray(q, dtype=np.float64).tolist(),
                                 np.asarray(dq_prev, dtype=np.float64).tolist())
        out[:] = dq
        return np.array(limited, dtype=bool)

    def limit(self, dq_des: list[float], q: list[float], dq_prev: list[float]) -> tuple[list[float], list[bool]]:
        """The limiter on plain float lists (7,) (the generator's per-cycle path): returns (the limited
        velocity (7,) rad/s, ``limited`` (7,)). Scalar float arithmetic in the order of the array
        formulation (IEEE double either way, so the same bits; ``a if a < b else b`` is numpy's
        ``minimum(a, b)`` for non-NaN values, ties included), a fraction of the cost of ~40 numpy calls
        on 7-vectors. The braking bound is evaluated only for a room nearer than the braking distance
        from dq_max: farther, it is above dq_max >= the cap and cannot change it."""
        dt, tol = self.dt, -_INFEASIBLE_TOL
        out: list[float] = []
        limited: list[bool] = []
        braking = False
        bad: list[bool] = []
        for d, qj, dpj, qmx, qmn, dvj, vmj, fr, k8, hdv in zip(dq_des, q, dq_prev, *self._consts, strict=True):
            c0 = dpj + dvj  # speed toward q_max after max acceleration
            c0 = c0 if c0 < vmj else vmj
            c1 = dvj - dpj  # ... toward q_min
            c1 = c1 if c1 < vmj else vmj
            r0 = qmx - qj
            r0 = r0 if r0 > 0.0 else 0.0  # >= 0 by the invariant; kept so sqrt never sees < 0
            r1 = qj - qmn
            r1 = r1 if r1 > 0.0 else 0.0
            if r0 < fr:
                braking = True
                n = math.floor(math.sqrt(r0 * k8 + 1.0) * 0.5 - 0.5)  # floor((sqrt(1 + 8 R / dv) - 1) / 2)
                b = r0 / ((n + 1.0) * dt) + n * hdv
                c0 = c0 if c0 < b else b
            if r1 < fr:
                braking = True
                n = math.floor(math.sqrt(r1 * k8 + 1.0) * 0.5 - 0.5)
                b = r1 / ((n + 1.0) * dt) + n * hdv
                c1 = c1 if c1 < b else b
            lo = -c1
            v = d if d > lo else lo
            v = v if v < c0 else c0
            out.append(v)
            limited.append(v != d)
            bad.append(c0 + c1 < tol)  # hi - lo
        # Empty interval (hi < lo)? Without the braking bound it cannot be, as long as |dq_prev| <= dq_max,
        # which only a new dq_max (first call) can break. Rounding at the braking boundary gives
        # hi = lo - O(1e-16): then out = hi is right; only a real conflict takes the fallback.
        if braking or self._first:
            self._first = False
            if any(bad):
                arr = np.array(out)
                self._fallback(np.array(q), np.array(dq_prev), arr, np.array(bad))
                out = arr.tolist()
                limited = [o != d for o, d in zip(out, dq_des, strict=True)]
        return out, limited

    def _fallback(self, q: np.ndarray, dq_prev: np.ndarray, out: np.ndarray, bad: np.ndarray) -> None:
        dv = self._dv[0]
        brake = dq_prev - np.minimum(np.maximum(dq_prev, -dv), dv)
        room = np.maximum(self._lim - self._sign * q, 0.0) / self.dt
        hard_hi = np.minimum(self._vmax[0], room[0])
        hard_lo = -np.minimum(self._vmax[1], room[1])
        out[bad] = np.minimum(np.maximum(brake, hard_lo), hard_hi)[bad]
