"""Simulated exoskeleton + person: determinism, hold, servo tracking, intent sign, saturation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exo_sim import SUBJECTS, SimArm
from exo_sim.arm import H_MAX_S, SENSOR_RANGE
from exo_sim.person import minimum_jerk, strength_limits
from exo_ul8 import SENSORS
from exo_ul8.config import load_config
from exo_ul8.errors import ConfigError, SafetyError
from exo_ul8.messages import FLAG_SATURATED, SensorSample
from exo_ul8.model import ArmModel, ik_position
from exo_ul8.protocol import start_posture, target_positions

# the physics tests run the deterministic person (sim.variability 0); motor variability: test_variability.py
CFG = {side: load_config().arm(side).with_changes({"sim.variability": 0.0}) for side in ("right", "left")}
Z7 = np.zeros(7)


def _run_hold(sim: SimArm, n: int) -> list[SensorSample]:
    out = []
    for _ in range(n):
        sim.step(sim.q, Z7, True)
        out.append(sim.sample())
    return out


def test_deterministic_for_a_seed():
    runs = []
    for seed in (7, 7, 8):
        sim = SimArm("right", CFG["right"], subject="S2", seed=seed)
        sim.set_cue(target_positions("right")[3], 1.0, 0)
        samples = []
        for k in range(60):
            q_ref = start_posture("right") + 0.002 * k * np.ones(7)
            sim.step(q_ref, 0.2 * np.ones(7), False)
            samples.append(sim.sample())
        runs.append(samples)
    for a, b in zip(runs[0], runs[1], strict=True):
        assert a.t_ns == b.t_ns
        np.testing.assert_array_equal(a.q, b.q)
        for s in SENSORS:
            np.testing.assert_array_equal(a.wrench[s], b.wrench[s])
    assert any(not np.array_equal(a.wrench["handle"], c.wrench["handle"])
               for a, c in zip(runs[0], runs[2], strict=True))


def test_reset_is_relaxed_and_tared():
    sim = SimArm("left", CFG["left"])
    s = sim.sample()
    assert s.t_ns == 0
    np.testing.assert_allclose(s.q, start_posture("left"))
    for w in s.wrench.values():
        np.testing.assert_allclose(w, 0.0, atol=1e-9)
    # relaxed person, braked exo: only noise (std 0.15 N) shows
    samples = _run_hold(sim, 100)
    f = np.array([x.wrench["handle"][:3] for x in samples])
    assert np.abs(f.mean(axis=0)).max() < 0.1
    assert 0.05 < f.std() < 0.3
    assert samples[-1].t_ns == 100 * 10_000_000


def test_with_hold_the_exo_does_not_move_while_the_person_pushes():
    sim = SimArm("right", CFG["right"], subject="S1", seed=3)
    q0 = sim.q.copy()
    sim.set_cue(target_positions("right")[2], 1.0, 0)
    samples = _run_hold(sim, 150)
    for s in samples:
        np.testing.assert_array_equal(s.q, q0)
        np.testing.assert_array_equal(s.dq, Z7)
    assert np.linalg.norm(samples[-1].wrench["handle"][:3]) > 2.0    # the person pushes hard
    assert np.abs(sim.human_q - q0).max() > math.radians(1)               # and deforms the cuffs


def test_hold_ignores_the_reference():
    sim = SimArm("right", CFG["right"])
    q0 = sim.q.copy()
    sim.step(q0 + 0.3, np.ones(7), True)
    np.testing.assert_array_equal(sim.q, q0)


def test_servo_tracks_a_slow_reference_and_attenuates_a_fast_one():
    cfg = CFG["right"]
    dt = cfg.dt
    q0 = start_posture("right")
    amp = 0.05

    def response(freq_hz: float, n: int) -> tuple[np.ndarray, np.ndarray]:
        sim = SimArm("right", cfg)
        w = 2 * math.pi * freq_hz
        q, r = [], []
        for k in range(n):
            t = k * dt
            q_ref = q0 + amp * math.sin(w * t) * np.ones(7)
            dq_ref = amp * w * math.cos(w * t) * np.ones(7)
            sim.step(q_ref, dq_ref, False)
            q.append(sim.q.copy())
            r.append(q0 + amp * math.sin(w * (t + dt)) * np.ones(7))
        return np.array(q), np.array(r)

    q, r = response(0.5, 400)  # well inside the 8 Hz bandwidth: tracked to a few percent
    assert np.abs(q[100:] - r[100:]).max() < 0.05 * amp
    sim = SimArm("right", cfg, subject="S1")
    sim.step(q0, Z7, False)
    # far above the bandwidth (30 Hz, reference without feed-forward): strongly attenuated
    w, qs = 2 * math.pi * 30.0, []
    sim = SimArm("right", cfg.with_changes({"loop.rate_hz": 1000.0}))
    for k in range(600):
        sim.step(q0 + amp * math.sin(w * k * 1e-3) * np.ones(7), Z7, False)
        qs.append(sim.q.copy())
    swing = np.ptp(np.array(qs)[300:], axis=0)
    assert (swing < 0.3 * 2 * amp).all()


def test_velocity_never_exceeds_the_limits_on_a_large_step():
    cfg = CFG["right"]
    sim = SimArm("right", cfg)
    q_target = np.clip(sim.q + np.radians([30, -30, 40, -40, 20, -20, 25]), sim.q_min, sim.q_max)
    dq_abs = []
    for _ in range(300):
        sim.step(q_target, Z7, False)
        dq_abs.append(np.abs(sim.sample().dq))
    dq_abs = np.array(dq_abs)
    assert (dq_abs <= cfg["limits.dq_max"] + 1e-12).all()
    assert (dq_abs.max(axis=0) > 0.9 * cfg["limits.dq_max"]).any()   # the limit was reached, not just respected
    np.testing.assert_allclose(sim.q, q_target, atol=1e-3)              # and the step completed


def test_joint_limits_are_hard_stops():
    sim = SimArm("right", CFG["right"])
    for _ in range(300):
        sim.step(sim.q_max + 0.5, Z7, False)
    assert (sim.q <= sim.q_max).all()
    np.testing.assert_allclose(sim.q, sim.q_max, atol=1e-9)


@pytest.mark.parametrize("side", ["right", "left"])
@pytest.mark.parametrize("target", [1, 3, 5, 7])
def test_reach_intent_gives_torques_with_the_sign_of_the_intended_motion(side, target):
    """Exo braked; the person starts reaching. J^T F (what the estimator computes from the measured
    wrenches) has the sign of the intended joint motion, and the tip velocity it would command through
    a positive admittance gain points at the target."""
    sim = SimArm(side, CFG[side], subject="S1", seed=5)
    exo = ArmModel.load(side)
    q0 = sim.q.copy()
    p_target = target_positions(side)[target]
    q_goal, res = ik_position(exo, p_target, q0, q0)
    assert res < 1e-4
    sim.set_cue(p_target, 1.0, 0)
    samples = _run_hold(sim, 60)
    w = {s: np.mean([x.wrench[s] for x in samples[-20:]], axis=0) for s in SENSORS}
    J = exo.sensor_jacobians(q0)
    gamma = sum(J[s].T @ w[s] for s in SENSORS)
    dq_int = q_goal - q0
    big = np.abs(dq_int) > math.radians(3)
    assert big.any()
    assert (np.sign(gamma[big]) == np.sign(dq_int[big])).all(), (gamma, dq_int)
    # at least the bulk of the torque points along the intended motion
    assert gamma @ dq_int > 0.5 * np.linalg.norm(gamma) * np.linalg.norm(dq_int)
    # the tip motion a joint-space admittance dq = k Γ (k > 0) would start points at the target
    v_tip = exo.frame_jacobian(q0, "tip", "world_aligned")[:3] @ gamma
    to_target = p_target - exo.tip_position(q0)
    assert v_tip @ to_target > 0.7 * np.linalg.norm(v_tip) * np.linalg.norm(to_target)


def test_positive_admittance_moves_the_exo_toward_the_target():
    """Crude admittance on the true joint torque (dq_ref = k Γ): the exo's tip approaches the target.
    This loop (no estimator, no filter) amplifies a rounding difference about tenfold every 0.2 s, so
    one late sample of the distance is at the mercy of the last bit of any operation (0.020 or 0.030 m
    from an SVD or a closed-form pseudo-inverse); its mean over the last 2 s is not (0.0190 / 0.0189 m)."""
    sim = SimArm("right", CFG["right"], subject="S1")
    target = target_positions("right")[6]
    sim.set_cue(target, 2.0, 0)
    d0 = np.linalg.norm(sim.tip_position() - target)
    q_ref, dist = sim.q.copy(), []
    for _ in range(400):
        dq_ref = 0.3 * sim.true_joint_torque()
        sim.step(q_ref, dq_ref, False)
        q_ref = q_ref + sim.dt_s * dq_ref
        dist.append(np.linalg.norm(sim.tip_position() - target))
    assert np.mean(dist[-200:]) < 0.2 * d0


@pytest.mark.parametrize("rate_hz", [100.0, 1000.0])
def test_stable_at_100_and_1000_hz(rate_hz):
    """A strong push against the braked exo, then release: everything stays finite and bounded and
    the person comes back to rest (no numerical oscillation growing)."""
    cfg = CFG["right"].with_changes({"loop.rate_hz": rate_hz})
    sim = SimArm("right", cfg, subject="S3", seed=2)
    assert sim.h_s <= H_MAX_S + 1e-15
    sim.set_cue(target_positions("right")[4], 0.3, 0)
    n = int(1.0 * rate_hz)
    forces = []
    for _ in range(n):
        sim.step(sim.q, Z7, True)
        forces.append(np.linalg.norm(sim.cuff_wrench["handle"][:3]))
    sim.intent.hold(sim.q)  # the person relaxes back to the exo's pose
    late = []
    for k in range(n):
        sim.step(sim.q, Z7, True)
        if k > n // 2:
            late.append(np.abs(sim.human_dq).max())
    assert np.isfinite(sim.human_q).all()
    assert max(forces) > 2.0
    assert max(late) < 0.05  # settled (rad/s)


def test_saturation_flags_and_clipping():
    sim = SimArm("right", CFG["right"])
    sim.human_q = sim.human_q + np.radians([0, 0, 0, 25, 0, 0, 0])  # the elbow forced far out of the cuff
    sim.step(sim.q, Z7, True)
    s = sim.sample()
    assert any(s.flags[k] & FLAG_SATURATED for k in SENSORS)
    for k in SENSORS:
        assert (np.abs(s.wrench[k]) <= SENSOR_RANGE).all()


def test_bad_inputs_are_refused():
    sim = SimArm("right", CFG["right"])
    with pytest.raises(SafetyError):
        sim.step(np.full(7, np.nan), Z7, False)
    with pytest.raises(SafetyError):
        sim.step(np.zeros(6), Z7, False)
    with pytest.raises(ConfigError, match="sim.subject"):
        SimArm("right", CFG["right"], subject="S9")


def test_subjects_differ():
    assert set(SUBJECTS) == {"S1", "S2", "S3"}
    masses = {k: v.body_mass_kg for k, v in SUBJECTS.items()}
    assert len(set(masses.values())) == 3
    pos = {k: strength_limits(v)[0][1] for k, v in SUBJECTS.items()}
    assert len(set(pos.values())) == 3
    assert strength_limits(SUBJECTS["S1"])[0][1] == pytest.approx(13.13)  # Table I shoulder flexion
    # heavier person -> heavier arm segments in the human model
    m = {k: SimArm("right", CFG["right"], subject=k).person.model.inertias[3].mass for k in ("S1", "S3")}
    assert m["S3"] > m["S1"]


@settings(max_examples=50, deadline=None)
@given(p0=st.lists(st.floats(-1, 1), min_size=3, max_size=3), pf=st.lists(st.floats(-1, 1), min_size=3, max_size=3),
       T=st.floats(0.1, 10.0), u=st.floats(0.0, 1.0))
def test_minimum_jerk_profile(p0, pf, T, u):
    p0, pf = np.array(p0), np.array(pf)
    p, v = minimum_jerk(p0, pf, T, u * T)
    s = 10 * u**3 - 15 * u**4 + 6 * u**5
    np.testing.assert_allclose(p, p0 + s * (pf - p0), atol=1e-9)
    assert v @ (pf - p0) >= -1e-12                      # never moves backwards
    np.testing.assert_allclose(minimum_jerk(p0, pf, T, 0.0)[1], 0.0, atol=1e-12)
    np.testing.assert_allclose(minimum_jerk(p0, pf, T, T)[0], pf)
    # peak speed 1.875 |pf - p0| / T at mid-course
    np.testing.assert_allclose(np.linalg.norm(minimum_jerk(p0, pf, T, T / 2)[1]),
                               1.875 * np.linalg.norm(pf - p0) / T, rtol=1e-9, atol=1e-12)


def test_a_new_person_keeps_the_clock_in_the_very_next_sample():
    """sensor_io swaps the simulated person between blocks (sim.subject): the first sample after the
    swap must carry the session clock, not the new simulation's zero (it would make pacing and the
    report's segmentation see time jump backwards)."""
    from services.sensor_io.sim.backend import SimBackend

    cfg = CFG["right"]
    b = SimBackend("right", cfg)
    for _ in range(50):
        s = b.read()
        b.write(s.q, Z7, True)
    t_before = b.read().t_ns
    b.apply_config(cfg.with_changes({"sim.subject": "S3"}))
    assert b.read().t_ns >= t_before > 0


def test_a_person_held_for_long_gives_up_and_relaxes():
    # without it, a held arm whose person has a plan pushes on for ever: forces above the wrench limit,
    # saturated flags, and an arm that can never be re-armed (seen in a live trial)
    from exo_sim.arm import GIVE_UP_S

    sim = SimArm("right", CFG["right"], subject="S3", seed=2)
    sim.set_cue(target_positions("right")[2], 1.0, 0)
    rate = round(1.0 / CFG["right"].dt)
    pushing = [np.linalg.norm(s.wrench["handle"][:3]) for s in _run_hold(sim, int(0.9 * GIVE_UP_S * rate))]
    assert sim.intent.target_m is not None and max(pushing[-20:]) > 2.0  # still pushing before GIVE_UP_S
    later = [np.linalg.norm(s.wrench["handle"][:3]) for s in _run_hold(sim, int(2.0 * rate))]
    assert sim.intent.target_m is None  # gave the move up
    assert max(later[-20:]) < 0.25 * max(pushing[-20:])  # and relaxed
    sim.step(sim.q, Z7, False)  # a cycle out of hold starts the count again
    assert sim.held_s == 0.0


def test_physics_step_is_within_its_accuracy_bound_of_a_finer_integration():
    """The default physics step (h = H_MAX_S = 2 ms at 100 Hz) against h = 0.625 ms (16 substeps): the
    person reaching while the drives follow a smooth reference, 0.8 s. Measured: 0.04 mm / 0.09 N at
    2 ms; 3.33 ms gives 0.08 mm / 0.18 N and 5 ms 0.53 mm / 15.6 N (near its stability limit: S2's full
    protocol diverges at 5 ms), so the bound fails for any coarser step."""
    assert H_MAX_S == 2e-3

    def run(substeps: int) -> tuple[np.ndarray, np.ndarray]:
        sim = SimArm("right", CFG["right"].with_changes({"sim.substeps": substeps}), subject="S2", seed=3)
        sim.set_cue(target_positions("right")[4], 0.6, 0)
        q_ref, tips, forces = start_posture("right").copy(), [], []
        for k in range(80):
            dq_ref = 0.05 * np.sin(np.arange(7) + 0.1 * k)
            sim.step(q_ref, dq_ref, False)
            q_ref = q_ref + sim.dt_s * dq_ref
            tips.append(sim.human_tip_position())
            forces.append(np.concatenate([sim.cuff_wrench[s][:3] for s in SENSORS]))
        return np.array(tips), np.array(forces)

    tip, force = run(1)
    tip_fine, force_fine = run(16)
    assert np.abs(tip - tip_fine).max() < 0.06e-3  # m
    assert np.abs(force - force_fine).max() < 0.15  # N


def test_cached_frame_poses_follow_the_kinematics():
    """SimArm keeps views into pinocchio's data.oMf (no per-substep lookup): after steps they are the
    poses of the current state, not of the state they were taken at."""
    from exo_ul8.model import SENSOR_FRAMES

    sim = SimArm("right", CFG["right"], subject="S1", seed=4)
    sim.set_cue(target_positions("right")[3], 0.5, 0)
    for k in range(30):
        sim.step(start_posture("right") + 0.003 * k, 0.3 * np.ones(7), False)
    exo = ArmModel.load("right")
    poses = [[(R.copy(), p.copy()) for R, p in sim._exo_pose], [(R.copy(), p.copy()) for R, p in sim._hum_pose]]
    for i, s in enumerate(SENSORS):   # the references after the copies: person.frame_pose rewrites sim's data
        for (R, p), model, q in ((poses[0][i], exo, sim.q), (poses[1][i], sim.person, sim.human_q)):
            R_ref, p_ref = model.frame_pose(q, SENSOR_FRAMES[s])
            np.testing.assert_array_equal(R, R_ref)
            np.testing.assert_array_equal(p, p_ref)
