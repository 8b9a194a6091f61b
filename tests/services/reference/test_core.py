"""Tests of the reference core (paper eq. 18-20, limits and hold)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from exo_ul8.config import load_config
from exo_ul8.errors import ConfigError, SafetyError
from services.reference.core import (
    ReferenceGenerator,
    TrackingTarget,
    braking_speed,
    limit_velocity,
)
from tests.cfg_helpers import unchecked

BASE = load_config(None).arm("right")
WIDE = {  # limits that never act in the analytic tests
    "limits.q_min": [-6.0] * 7, "limits.q_max": [6.0] * 7,
    "limits.dq_max": [20.0] * 7, "limits.ddq_max": [500.0] * 7,
}


def make(changes: dict) -> ReferenceGenerator:
    return ReferenceGenerator(unchecked(BASE, changes))


def run(gen: ReferenceGenerator, gammas, q_meas=None):
    q_meas = np.zeros(7) if q_meas is None else q_meas
    qs, dqs, lims, modes = [], [], [], []
    for g in gammas:
        q, dq, lim, mode = gen.step(np.asarray(g, dtype=float), q_meas)
        qs.append(q)
        dqs.append(dq)
        lims.append(lim)
        modes.append(mode)
    return np.array(qs), np.array(dqs), np.array(lims), modes


# ------------------------------------------------------------------------------------------- scheme A
def test_scheme_a_eq18_hand_computed():
    dt = 0.01
    f_hz = math.log(2.0) / (2.0 * math.pi * dt)  # a = exp(-2π f Δt) = 1/2 exactly
    gen = make({**WIDE, "loop.rate_hz": 100.0, "reference.scheme": "A", "reference.pd.filter_hz": f_hz,
                "reference.pd.kp": [0.1] * 7, "reference.pd.kd": [0.002] * 7})
    assert gen.params.a_filt == pytest.approx(0.5, abs=1e-15)
    q0 = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7])
    gen.arm(q0)
    g = np.zeros((4, 7))
    g[:3, 0] = [2.0, 2.0, 0.0]  # j1 torque 2, 2, 0, 0 N·m
    g[:, 3] = -4.0  # j4 constant -4 N·m
    qs, dqs, lims, modes = run(gen, g)
    # j1: Γ̃ = 1, 1.5, 0.75, 0.375; dΓ̃/dt = 100, 50, -75, -37.5; dq = 0.1 Γ̃ + 0.002 dΓ̃/dt
    np.testing.assert_allclose(dqs[:, 0], [0.3, 0.25, -0.075, -0.0375], rtol=0, atol=1e-12)
    # j4: Γ̃ = -2, -3, -3.5, -3.75; dΓ̃/dt = -200, -100, -50, -25
    np.testing.assert_allclose(dqs[:, 3], [-0.6, -0.5, -0.45, -0.425], rtol=0, atol=1e-12)
    # q_ref[k+1] = q_ref[k] + Δt dq_ref[k], starting at the armed pose
    np.testing.assert_allclose(qs[:, 0], [0.1, 0.103, 0.1055, 0.10475], rtol=0, atol=1e-12)
    np.testing.assert_allclose(qs[:, 3], [0.4, 0.394, 0.389, 0.3845], rtol=0, atol=1e-12)
    np.testing.assert_allclose(gen.q_ref[0], 0.10475 - 0.000375, rtol=0, atol=1e-12)
    assert np.all(dqs[:, [1, 2, 4, 5, 6]] == 0.0) and not lims.any() and set(modes) == {"admittance"}


def test_scheme_a_filter_discretisation_is_exact():
    """A constant torque: Γ̃[k] = Γ (1 - a^(k+1)), a = exp(-2π f Δt), as the ZOH solution."""
    dt, f_hz = 0.002, 3.0
    gen = make({**WIDE, "loop.rate_hz": 1 / dt, "reference.pd.filter_hz": f_hz,
                "reference.pd.kp": [0.05] * 7, "reference.pd.kd": [0.0] * 7})
    gen.arm(np.zeros(7))
    _, dqs, lims, _ = run(gen, [np.full(7, 2.0)] * 200)
    a = math.exp(-2 * math.pi * f_hz * dt)
    k = np.arange(200)
    np.testing.assert_allclose(dqs[:, 2], 0.05 * 2.0 * (1 - a ** (k + 1)), rtol=1e-12, atol=1e-15)
    assert not lims.any()


# ------------------------------------------------------------------------------------------- scheme B
@pytest.mark.parametrize("rate_hz", [100.0, 1000.0])
def test_scheme_b_velocity_matches_the_analytic_step_response(rate_hz):
    dt = 1.0 / rate_hz
    tau = np.array([0.08, 0.05, 0.2, 0.1, 0.03, 0.5, 0.08])
    A = np.array([0.25, 0.3, 0.1, 0.35, 1.0, 1.5, 0.0])
    U = np.array([2.0, -1.5, 3.0, 1.0, -0.5, 0.4, 5.0])
    gen = make({**WIDE, "loop.rate_hz": rate_hz, "reference.scheme": "B", "reference.first_order.output": "velocity",
                "reference.first_order.tau": tau, "reference.first_order.gain": A})
    q0 = np.linspace(-0.5, 0.5, 7)
    gen.arm(q0)
    n = 300
    qs, dqs, lims, _ = run(gen, [U] * n)
    t_next = (np.arange(n)[:, None] + 1) * dt
    y = A * U * (1 - np.exp(-t_next / tau))  # τ y' + y = A u, u a step at t = 0, at t_{k+1}
    np.testing.assert_allclose(dqs, y, rtol=1e-10, atol=1e-13)
    # position: integral of the commanded (piecewise-constant) velocity
    np.testing.assert_allclose(qs[1:], q0 + dt * np.cumsum(y, axis=0)[:-1], rtol=0, atol=1e-12)
    assert not lims.any()


@pytest.mark.parametrize("rate_hz", [100.0, 500.0])
def test_scheme_b_position_matches_the_analytic_step_response(rate_hz):
    dt = 1.0 / rate_hz
    tau = np.array([0.08, 0.1, 0.2, 0.15, 0.3, 0.5, 0.08])
    A = np.array([0.03, 0.02, 0.04, 0.03, 0.1, 0.2, 0.01])  # rad/(N·m), A U / τ small enough for ddq_max
    U = np.array([2.0, -1.5, 3.0, 1.0, -0.5, 0.4, 5.0])
    gen = make({**WIDE, "loop.rate_hz": rate_hz, "reference.scheme": "B", "reference.first_order.output": "position",
                "reference.first_order.tau": tau, "reference.first_order.gain": A})
    q0 = np.linspace(-0.5, 0.5, 7)
    gen.arm(q0)
    n = 400
    qs, dqs, lims, _ = run(gen, [U] * n)
    assert not lims.any()
    t = np.arange(n)[:, None] * dt
    np.testing.assert_allclose(qs, q0 + A * U * (1 - np.exp(-t / tau)), rtol=0, atol=1e-12)
    np.testing.assert_allclose(dqs[:-1], np.diff(qs, axis=0) / dt, rtol=1e-9, atol=1e-9)
    assert not lims.any()


# ------------------------------------------------------------------------------------------- switching
def _assert_consistent(qs, dqs, dt, ddq_max, tol_acc=1e-9):
    np.testing.assert_allclose(np.diff(qs, axis=0), dt * dqs[:-1], rtol=0, atol=1e-12)
    assert np.all(np.abs(np.diff(dqs, axis=0)) <= ddq_max * dt + tol_acc)


@pytest.mark.parametrize("output", ["velocity", "position"])
def test_scheme_switch_mid_motion_has_no_jump(output):
    cfg = BASE.with_changes({"reference.first_order.output": output, "reference.scheme": "A"})
    if output == "position":
        cfg = cfg.with_changes({"reference.first_order.gain": [0.02] * 7})
    gen = ReferenceGenerator(cfg)
    q0 = (cfg["limits.q_min"] + cfg["limits.q_max"]) / 2
    gen.arm(q0)
    dt = cfg.dt
    qs, dqs = [], []
    for k in range(300):
        if k == 100:
            gen.set_scheme("B")
        if k == 200:
            gen.set_scheme("A")
        g = 1.5 * np.sin(2 * np.pi * 0.5 * k * dt + np.arange(7))
        q, dq, _, mode = gen.step(g, q0)
        assert mode == "admittance"
        qs.append(q)
        dqs.append(dq)
    qs, dqs = np.array(qs), np.array(dqs)
    _assert_consistent(qs, dqs, dt, cfg["limits.ddq_max"])
    assert np.abs(dqs[95:105]).max() > 1e-3  # the switch happened mid-motion
    # no jump in q_ref across either switch: the increment is the commanded velocity times Δt
    for k in (100, 200):
        assert np.all(np.abs(qs[k] - qs[k - 1]) <= cfg["limits.dq_max"] * dt + 1e-12)


def test_switch_into_first_order_position_keeps_the_velocity():
    cfg = unchecked(BASE, {**WIDE, "reference.first_order.output": "position",
                             "reference.first_order.gain": [0.05] * 7, "reference.pd.filter_hz": 5.0})
    gen = ReferenceGenerator(cfg)
    q0 = np.zeros(7)
    gen.arm(q0)
    g = np.full(7, 0.5)
    for _ in range(60):  # scheme A reaches a steady velocity kp Γ
        q, dq, lim, _ = gen.step(g, q0)
    assert not lim.any() and np.all(dq > 0.05)
    gen.set_scheme("B")
    q2, dq2, _, _ = gen.step(g, q0)
    np.testing.assert_allclose(q2, q + cfg.dt * dq, rtol=0, atol=1e-12)
    np.testing.assert_allclose(dq2, dq, rtol=1e-9, atol=1e-12)  # anchor placed for velocity continuity
    # B->A at constant torque: the warm filter gives the scheme-A velocity again (no kd spike)
    for _ in range(5):
        gen.step(g, q0)
    gen.set_scheme("A")
    _, dq3, lim3, _ = gen.step(g, q0)
    assert np.all(np.abs(dq3 - gen.params.kp * 0.5) < 1e-6) or lim3.any()


# ------------------------------------------------------------------------------------------- limits
def _stopping_distance(v: float, dt: float, dv: float) -> float:
    """Distance covered moving at v for one cycle, then v - dv, v - 2 dv, ... while positive."""
    d = 0.0
    while v > 0.0:
        d += dt * v
        v -= dv
    return d


@given(room=st.floats(0.0, 3.0), dt=st.sampled_from([0.0002, 0.001, 0.01, 0.05]),
       ddq=st.floats(0.05, 500.0))
@settings(max_examples=300, deadline=None)
def test_braking_speed_is_the_exact_discrete_bound(room, dt, ddq):
    dv = ddq * dt
    v = float(braking_speed(np.array([room]), dt, np.array([dv]))[0])
    assert v >= 0.0
    assert _stopping_distance(v, dt, dv) <= room * (1 + 1e-9) + 1e-15
    bigger = v * (1 + 1e-6) + 1e-9
    assert _stopping_distance(bigger, dt, dv) > room


def test_braking_stops_exactly_at_the_limit():
    cfg = BASE.with_changes({"reference.scheme": "B", "reference.first_order.gain": [5.0] * 7,
                             "reference.soft_limit_margin": [0.0] * 7})  # the hard limiter alone
    gen = ReferenceGenerator(cfg)
    lo, hi = cfg["limits.q_min"], cfg["limits.q_max"]
    gen.arm((lo + hi) / 2)
    qs, dqs, lims, _ = run(gen, [np.full(7, 10.0)] * 400)
    _assert_consistent(qs, dqs, cfg.dt, cfg["limits.ddq_max"])
    np.testing.assert_allclose(qs[-1], hi, rtol=0, atol=1e-12)  # parked on the limit
    assert np.all(dqs[-1] == 0.0) and lims[-1].all()
    assert np.all(qs <= hi) and np.all(np.abs(dqs) <= cfg["limits.dq_max"])
    assert lims[:5].any()  # acceleration-limited start


def test_limit_velocity_pure_function_clips_and_flags():
    q_min, q_max = np.zeros(7), np.ones(7)
    dq, lim = limit_velocity(np.array([0.5, -5.0, 5.0, 0.0, 0.1, 0.2, 0.3]), np.full(7, 0.5), np.zeros(7),
                             q_min, q_max, np.full(7, 1.0), np.full(7, 10.0), 0.01)
    np.testing.assert_allclose(dq, [0.1, -0.1, 0.1, 0.0, 0.1, 0.1, 0.1])
    assert lim.tolist() == [True, True, True, False, False, True, True]


@st.composite
def config_and_stream(draw):
    n_steps = draw(st.integers(20, 160))
    rate = draw(st.sampled_from([20.0, 100.0, 250.0, 1000.0, 5000.0]))
    lo = np.array(draw(st.lists(st.floats(-3.0, 2.0), min_size=7, max_size=7)))
    width = np.array(draw(st.lists(st.floats(1e-3, 3.0), min_size=7, max_size=7)))
    vec = lambda a, b: draw(st.lists(st.floats(a, b), min_size=7, max_size=7))  # noqa: E731
    changes = {
        "loop.rate_hz": rate,
        "limits.q_min": lo.tolist(), "limits.q_max": (lo + width).tolist(),
        "limits.dq_max": vec(1e-3, 20.0), "limits.ddq_max": vec(1e-2, 500.0),
        "reference.scheme": draw(st.sampled_from(["A", "B"])),
        "reference.first_order.output": draw(st.sampled_from(["velocity", "position"])),
        "reference.pd.kp": vec(0.0, 100.0), "reference.pd.kd": vec(0.0, 10.0),
        "reference.pd.filter_hz": draw(st.floats(0.01, 1000.0)),
        "reference.first_order.tau": vec(1e-4, 100.0), "reference.first_order.gain": vec(0.0, 100.0),
        # soft zones of any size, 0 (off) included, overlapping ones too (unchecked config)
        "reference.soft_limit_margin": draw(st.lists(st.one_of(st.just(0.0), st.floats(1e-6, 2.0)),
                                                     min_size=7, max_size=7)),
    }
    big = st.floats(allow_nan=False, allow_infinity=False)  # up to ±1.8e308
    fmax = float(np.finfo(float).max)
    element = st.one_of(st.floats(-20.0, 20.0), big, st.sampled_from([1e6, -1e6, 1e12, -1e12, fmax, -fmax, 0.0]))
    pattern = draw(st.sampled_from(["random", "alternating", "constant"]))
    if pattern == "random":
        stream = [draw(st.lists(element, min_size=7, max_size=7)) for _ in range(n_steps)]
    else:
        amp = np.array(draw(st.lists(element, min_size=7, max_size=7)))
        period = draw(st.integers(1, 7))
        stream = [(amp * (1 if (k // period) % 2 == 0 or pattern == "constant" else -1)).tolist()
                  for k in range(n_steps)]
    q_start = draw(st.lists(st.floats(-4.0, 4.0), min_size=7, max_size=7))
    switches = draw(st.lists(st.integers(0, n_steps - 1), max_size=3))
    return changes, stream, q_start, switches


@given(config_and_stream())
@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
def test_reference_never_leaves_position_velocity_or_acceleration_limits(case):
    changes, stream, q_start, switches = case
    cfg = unchecked(BASE, changes)
    gen = ReferenceGenerator(cfg)
    lo, hi = cfg["limits.q_min"], cfg["limits.q_max"]
    vmax, dv, dt = cfg["limits.dq_max"], cfg["limits.ddq_max"] * cfg.dt, cfg.dt
    q_meas = np.array(q_start)
    gen.arm(q_meas)
    assert np.all(gen.q_ref >= lo) and np.all(gen.q_ref <= hi)
    prev_q, prev_dq = None, np.zeros(7)
    for k, g in enumerate(stream):
        if k in switches:
            gen.set_scheme("B" if gen.scheme == "A" else "A")
        q, dq, lim, mode = gen.step(np.array(g), q_meas)
        assert mode == "admittance" and lim.dtype == bool and lim.shape == (7,)
        assert np.all(np.isfinite(q)) and np.all(np.isfinite(dq))
        assert np.all(q >= lo) and np.all(q <= hi)
        assert np.all(np.abs(dq) <= vmax)
        assert np.all(np.abs(dq - prev_dq) <= dv + 1e-9)
        if prev_q is not None:
            assert np.all(np.abs(q - prev_q - dt * prev_dq) <= 1e-12)
        prev_q, prev_dq = q, dq
        nxt = gen.q_ref
        assert np.all(nxt >= lo) and np.all(nxt <= hi)


def test_non_finite_torque_latches_hold():
    gen = ReferenceGenerator(BASE)
    q0 = np.full(7, 0.2)
    gen.arm(q0)
    gen.step(np.ones(7), q0)
    q_meas = np.full(7, 0.21)
    q, dq, _, mode = gen.step(np.array([0, 0, np.nan, 0, 0, 0, 0.0]), q_meas)
    assert mode == "hold" and gen.state == "hold" and "non-finite" in gen.hold_reason
    np.testing.assert_array_equal(q, np.clip(q_meas, BASE["limits.q_min"], BASE["limits.q_max"]))
    assert np.all(dq == 0.0)
    with pytest.raises(SafetyError):
        gen.arm(np.full(7, np.inf))
    assert gen.state == "hold"
    gen.arm(q_meas)
    with pytest.raises(SafetyError, match="gamma"):
        gen.step(np.ones(3), q_meas)


# ------------------------------------------------------------------------------------------- hold
def test_hold_freezes_at_the_measured_pose_and_latches_until_arm():
    gen = ReferenceGenerator(BASE)
    lo, hi = BASE["limits.q_min"], BASE["limits.q_max"]
    assert gen.state == "hold"
    # initial hold: frozen at the first measured pose, clipped into the limits
    q_first = np.array([-0.5, 0.3, 0.2, 0.5, 0.1, 0.0, 0.1])  # j1 below its minimum 0
    q, dq, lim, mode = gen.step(np.full(7, 50.0), q_first)
    assert mode == "hold" and np.all(dq == 0.0)
    np.testing.assert_array_equal(q, np.clip(q_first, lo, hi))
    assert lim.tolist() == [True] + [False] * 6
    q2, _, _, _ = gen.step(np.full(7, 50.0), q_first + 0.1)  # frozen, not tracking
    np.testing.assert_array_equal(q2, q)

    q_arm = np.full(7, 0.1)
    gen.arm(q_arm)
    assert gen.state == "armed" and gen.hold_reason == ""
    for _ in range(30):
        q_run, dq_run, _, mode = gen.step(np.full(7, 8.0), q_arm)
        assert mode == "admittance"
    assert np.abs(dq_run).max() > 0.1

    q_meas = q_run - 0.01
    gen.hold(q_meas, "estop")
    assert gen.state == "hold" and gen.hold_reason == "estop"
    for k in range(20):
        q, dq, _, mode = gen.step(np.full(7, 8.0), q_meas + 0.05 * k)
        assert mode == "hold" and np.all(dq == 0.0)
        np.testing.assert_array_equal(q, np.clip(q_meas, lo, hi))
    gen.hold(q_meas + 0.3, "stale")  # already latched: pose and reason unchanged
    assert gen.hold_reason == "estop"
    np.testing.assert_array_equal(gen.q_ref, np.clip(q_meas, lo, hi))
    gen.set_scheme("B")  # changing the scheme does not release hold
    assert gen.step(np.full(7, 8.0), q_meas)[3] == "hold"

    q_new = np.full(7, 0.15)
    gen.arm(q_new)
    q, dq, _, mode = gen.step(np.zeros(7), q_new)
    assert mode == "admittance"
    np.testing.assert_array_equal(q, np.clip(q_new, lo, hi))  # restarts at the measured pose


def test_arm_clips_into_limits_and_rearm_while_armed_is_a_no_op():
    gen = ReferenceGenerator(BASE)
    hi = BASE["limits.q_max"]
    gen.arm(hi + 1.0)
    np.testing.assert_array_equal(gen.q_ref, hi)
    assert np.all(gen.dq_ref == 0.0)
    gen.step(-np.ones(7), hi)
    before = gen.q_ref
    gen.arm(np.zeros(7))
    np.testing.assert_array_equal(gen.q_ref, before)


# ------------------------------------------------------------------------------------------- config
def test_apply_config_is_bumpless_and_refuses_limits_that_exclude_the_reference():
    gen = ReferenceGenerator(BASE)
    q0 = np.full(7, 0.1)
    gen.arm(q0)
    for _ in range(20):
        q, dq, _, _ = gen.step(np.full(7, 4.0), q0)
    new = BASE.with_changes({"reference.pd.kp": [0.1] * 7, "reference.scheme": "B"})
    gen.apply_config(new)
    assert gen.scheme == "B" and gen.state == "armed"
    q2, dq2, _, _ = gen.step(np.full(7, 4.0), q0)
    np.testing.assert_allclose(q2, q + BASE.dt * dq, rtol=0, atol=1e-12)
    assert np.all(np.abs(dq2 - dq) <= BASE["limits.ddq_max"] * BASE.dt + 1e-9)

    cur = gen.q_ref
    bad = BASE.with_changes({"limits.q_max": np.minimum(cur - 0.01, BASE["limits.q_max"]).tolist()})
    bad_lo = np.minimum(bad["limits.q_min"], bad["limits.q_max"] - 0.01)
    bad = bad.with_changes({"limits.q_min": bad_lo.tolist()})
    with pytest.raises(SafetyError, match="limits.q_max"):
        gen.apply_config(bad)
    assert gen.scheme == "B"  # nothing changed
    with pytest.raises(ConfigError, match="reference.scheme"):
        gen.set_scheme("Z")


def test_lowering_dq_max_mid_motion_keeps_hard_limits():
    cfg = unchecked(BASE, {**WIDE, "limits.dq_max": [2.0] * 7, "limits.ddq_max": [10.0] * 7})
    gen = ReferenceGenerator(cfg)
    q0 = np.zeros(7)
    gen.arm(q0)
    for _ in range(60):
        _, dq, _, _ = gen.step(np.full(7, 20.0), q0)
    assert np.all(np.abs(dq) > 0.5)
    slow = cfg.with_changes({"limits.dq_max": [0.2] * 7})
    gen.apply_config(slow)
    _, dq, lim, _ = gen.step(np.full(7, 20.0), q0)
    assert np.all(np.abs(dq) <= 0.2) and lim.all()


def test_mirror_target_path_reports_mode_mirror():
    gen = ReferenceGenerator(BASE)
    gen.arm(np.full(7, 0.1))
    *_, mode = gen.step(np.zeros(7), gen.q_ref, target=TrackingTarget(gen.q_ref, np.zeros(7), 1.0))
    assert mode == "mirror"

