"""The reference core's per-cycle path is scalar float arithmetic on 7-element lists (it was ~40 numpy
calls on 7-vectors). These tests hold it to the former array formulation bit for bit: ``_ArrayOracle``
below is that formulation (numpy ufuncs with ``out=``, the same operation order), and every output of
``ReferenceGenerator.step`` (q_ref, dq_ref, limited, mode) must have the same bytes, over random
torque sequences that drive joints into every limit (position, velocity, acceleration, braking), with
infinite torques (saturated), schemes A / B velocity / B position, bumpless scheme switches, limit
changes that make the admissible interval empty (the fallback) and mirror targets."""

from __future__ import annotations

import numpy as np
import pytest

from exo_ul8.config import load_config
from services.reference.core import ReferenceGenerator, TrackingTarget, braking_speed, limit_velocity
from services.reference.core.generator import GAMMA_ABS_MAX
from tests.cfg_helpers import unchecked

BASE = load_config(None).arm("right")


class _ArrayOracle:
    """The former array formulation of ``ReferenceGenerator.step`` (admittance/mirror path) and of
    ``VelocityLimiter.__call__``, driven with the generator's own state so only one step is compared."""

    def __init__(self, gen: ReferenceGenerator):
        p = gen.params
        self.p = p
        dv = p.ddq_max * p.dt
        self.dv = np.stack([dv, dv])
        self.k8 = 8.0 / (self.dv * p.dt)
        self.hdv = 0.5 * self.dv
        self.vmax = np.stack([p.dq_max] * 2)
        n = np.floor(self.vmax / self.dv)
        self.room_free = p.dt * (self.vmax + n * self.vmax - self.dv * n * (n + 1) / 2) * (1 + 1e-9) + 1e-12
        self.lim = np.stack([p.q_max, -p.q_min])
        self.sign = np.array([[1.0], [-1.0]])

    def braking(self, room: np.ndarray) -> np.ndarray:
        n = np.multiply(room, self.k8)
        n += 1.0
        np.sqrt(n, out=n)
        n *= 0.5
        n -= 0.5
        np.floor(n, out=n)
        t = np.add(n, 1.0)
        t *= self.p.dt
        out = np.divide(room, t)
        n *= self.hdv
        out += n
        return out

    def limit(self, dq_des, q, dq_prev, first: bool):
        p = self.p
        room = np.stack([np.subtract(p.q_max, q), np.subtract(q, p.q_min)])
        np.maximum(room, 0.0, out=room)
        cap = np.stack([np.add(dq_prev, self.dv[0]), np.subtract(self.dv[1], dq_prev)])
        np.minimum(cap, self.vmax, out=cap)
        braking = bool(np.count_nonzero(room < self.room_free))
        if braking:
            np.minimum(cap, self.braking(room), out=cap)
        out = np.maximum(dq_des, -cap[1])
        np.minimum(out, cap[0], out=out)
        if braking or first:
            bad = np.add(cap[0], cap[1]) < -1e-12
            if np.count_nonzero(bad):
                dv = self.dv[0]
                brake = dq_prev - np.minimum(np.maximum(dq_prev, -dv), dv)
                r = np.maximum(self.lim - self.sign * q, 0.0) / p.dt
                hard_hi = np.minimum(self.vmax[0], r[0])
                hard_lo = -np.minimum(self.vmax[1], r[1])
                out[bad] = np.minimum(np.maximum(brake, hard_lo), hard_hi)[bad]
        return out, out != dq_des

    def step(self, gen: ReferenceGenerator, gamma: np.ndarray, target: TrackingTarget | None, first: bool):
        p = self.p
        q, dq_prev = np.array(gen._q), np.array(gen._dq)
        g = np.maximum(np.minimum(np.array(gamma, dtype=np.float64), GAMMA_ABS_MAX), -GAMMA_ABS_MAX)
        gf = np.array(gen._gf)
        d = np.subtract(g, gf)
        d *= p.one_minus_a
        gf += d
        if p.scheme == "A":
            v = np.multiply(d, p.kd_dt)
            v += np.multiply(gf, p.kp)
        elif p.output == "velocity":
            v = np.multiply(p.e_fo, dq_prev)
            v += np.multiply(p.b_fo, g)
        else:
            a = np.array(gen._anchor)
            v = np.subtract(q, a)
            v *= p.e_fo
            v += np.multiply(p.b_fo, g)
            v += a
            v -= q
            v *= p.inv_dt
        if target is not None:
            e = target.q - q
            dist = np.abs(e)
            speed = np.minimum(p.k_track * dist, braking_speed(dist, p.dt, p.dv))
            v_track = target.dq + np.copysign(speed, e)
            if target.assist >= 1.0:
                v[:] = v_track
            else:
                v *= 1.0 - target.assist
                v += target.assist * v_track
        m = p.soft_margin
        if np.any(m > 0.0):  # the soft limit: v toward a limit within the margin scaled by room / margin
            on = m > 0.0
            inv = np.divide(1.0, m, out=np.zeros(7), where=on)
            up = np.multiply(np.subtract(p.q_max, q), inv)
            dn = np.multiply(np.subtract(q, p.q_min), inv)
            scale = np.where(v > 0.0, up, np.where(v < 0.0, dn, 1.0))
            slow = on & (scale < 1.0)
            v = np.where(slow, np.where(scale > 0.0, np.multiply(v, scale), 0.0), v)
        dq, limited = self.limit(v, q, dq_prev, first)
        q_next = q + np.multiply(dq, p.dt)
        np.maximum(q_next, p.q_min, out=q_next)
        np.minimum(q_next, p.q_max, out=q_next)
        return q, dq, limited, q_next


def _assert_same_bits(a: np.ndarray, b: np.ndarray, what: str, k: int) -> None:
    assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), f"cycle {k}: {what} differs: {a!r} vs {b!r}"


def _assert_cycle_same_bits(gen: ReferenceGenerator, got: tuple, oracle: tuple, k: int) -> None:
    """One cycle's q_ref, dq_ref, limited and the generator's next q against the oracle's, bit for bit."""
    (q, dq, lim), (q0, dq0, lim0, q_next) = got, oracle
    _assert_same_bits(q, q0, "q_ref", k)
    _assert_same_bits(dq, dq0, "dq_ref", k)
    _assert_same_bits(lim, lim0, "limited", k)
    _assert_same_bits(np.array(gen._q), q_next, "q_ref[k+1]", k)


CASES = [("A", "velocity"), ("B", "velocity"), ("B", "position")]


@pytest.mark.parametrize(("scheme", "output"), CASES)
def test_step_is_bit_exact_against_the_array_formulation(scheme, output):
    rng = np.random.default_rng(hash((scheme, output)) % 2**32)
    cfg = unchecked(BASE, {"reference.scheme": scheme, "reference.first_order.output": output,
                           "reference.pd.kp": rng.uniform(0.05, 0.6, 7), "limits.ddq_max": rng.uniform(1.0, 8.0, 7)})
    gen = ReferenceGenerator(cfg)
    gen.arm(cfg["limits.q_max"] - rng.uniform(0.0, 0.05, 7))  # at the upper limits: braking at once
    oracle = _ArrayOracle(gen)
    first = True
    for k in range(600):
        phase = (k // 100) % 3  # push up, push down, light noise: every limit binds somewhere, and none
        gamma = (rng.normal(scale=2.0, size=7) + (8.0 if phase == 0 else -8.0) if phase < 2
                 else rng.normal(scale=0.02, size=7))
        if k % 97 == 5:
            gamma[rng.integers(7)] = np.inf * rng.choice([-1.0, 1.0])  # saturated, not a hold
        if k % 53 == 7:
            gamma[rng.integers(7)] = rng.choice([-1.0, 1.0]) * 2 * GAMMA_ABS_MAX
        q0, dq0, lim0, q_next = oracle.step(gen, gamma, None, first)
        q, dq, lim, mode = gen.step(gamma, np.zeros(7))
        first = False
        assert mode == "admittance"
        _assert_cycle_same_bits(gen, (q, dq, lim), (q0, dq0, lim0, q_next), k)


def test_scheme_switches_limit_changes_and_mirror_targets_are_bit_exact():
    rng = np.random.default_rng(7)
    cfg = BASE
    gen = ReferenceGenerator(cfg)
    gen.arm((cfg["limits.q_min"] + cfg["limits.q_max"]) / 2)
    oracle, first = _ArrayOracle(gen), True
    for k in range(900):
        if k % 150 == 0 and k:
            scheme, output = CASES[(k // 150) % 3]
            new = cfg.with_changes({"reference.scheme": scheme, "reference.first_order.output": output})
            if k == 450:  # a smaller dq_max: |dq_prev| > dq_max, the interval can be empty (fallback)
                new = unchecked(new, {"limits.dq_max": np.full(7, 0.05)})
            gen.apply_config(new)
            oracle, first = _ArrayOracle(gen), True
        target = None
        if 600 <= k < 750:
            target = TrackingTarget(np.array(gen._q) + rng.normal(scale=0.2, size=7), rng.normal(scale=0.1, size=7),
                                    float(rng.choice([1.0, rng.uniform(0.0, 1.0)])))
        gamma = rng.normal(scale=6.0 if k % 300 < 150 else 0.02, size=7)
        q0, dq0, lim0, q_next = oracle.step(gen, gamma, target, first)
        q, dq, lim, mode = gen.step(gamma, np.zeros(7), target=target)
        first = False
        assert mode == ("mirror" if target is not None else "admittance")
        _assert_cycle_same_bits(gen, (q, dq, lim), (q0, dq0, lim0, q_next), k)


def test_limit_velocity_array_interface_matches_the_scalar_path():
    rng = np.random.default_rng(3)
    gen = ReferenceGenerator(BASE)
    gen.arm(BASE["limits.q_min"] + 0.001)
    oracle = _ArrayOracle(gen)
    p = gen.params
    for _ in range(200):
        q = rng.uniform(p.q_min, p.q_max)
        q[rng.integers(7)] = p.q_max[0] if rng.random() < 0.5 else q[0]
        dq_prev = rng.uniform(-p.dq_max, p.dq_max)
        dq_des = rng.normal(scale=2.0, size=7)
        dq, lim = limit_velocity(dq_des, q, dq_prev, p.q_min, p.q_max, p.dq_max, p.ddq_max, p.dt)
        dq0, lim0 = oracle.limit(dq_des, q, dq_prev, True)
        _assert_same_bits(dq, dq0, "dq", 0)
        _assert_same_bits(lim, lim0, "limited", 0)


def test_nan_torque_still_latches_hold_and_inf_saturates():
    gen = ReferenceGenerator(BASE)
    q_mid = (BASE["limits.q_min"] + BASE["limits.q_max"]) / 2
    gen.arm(q_mid)
    g = np.zeros(7)
    g[2] = np.inf
    *_, mode = gen.step(g, q_mid)
    assert mode == "admittance" and gen.state == "armed"
    g[2] = np.nan
    q, dq, _lim, mode = gen.step(g, q_mid)
    assert mode == "hold" and gen.state == "hold" and not dq.any()
