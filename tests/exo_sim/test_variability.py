"""Motor variability of the simulated person: seeded, per subject, scaled by sim.variability."""

from __future__ import annotations

import numpy as np

from exo_sim import SimArm
from exo_sim.person import SUBJECTS, Muscles
from exo_ul8.config import load_config
from exo_ul8.protocol import start_posture, target_positions

CFG = load_config().arm("right")


def _reach(seed: int, variability: float = 1.0, cycles: int = 120) -> np.ndarray:
    cfg = CFG.with_changes({"sim.variability": variability})
    sim = SimArm("right", cfg, subject="S2", seed=seed)
    sim.reset(start_posture("right"))
    sim.set_cue(target_positions("right")[3], 1.0, 0)
    q_ref = start_posture("right")
    out = []
    for _ in range(cycles):
        s = sim.sample()
        out.append(np.concatenate([s.q, *s.wrench.values()]))
        dq_ref = 0.3 * sim.true_joint_torque()
        sim.step(q_ref, dq_ref, False)
        q_ref = q_ref + cfg.dt * dq_ref
    return np.array(out)


def test_same_seed_identical_different_seeds_differ():
    a, b, c = _reach(4), _reach(4), _reach(5)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


def test_variability_zero_is_the_deterministic_person():
    """With sim.variability 0 the motor stream is not used: the sample path depends on the seed only
    through the person's fitted misalignment and the sensor noise, exactly as before."""
    m = Muscles(SUBJECTS["S1"], np.random.default_rng(1), 0.0)
    m.advance(0.01)
    tau = m.torque(np.ones(7), np.zeros(7), np.zeros(7), np.zeros(7), np.zeros(7), 0.3)
    assert np.array_equal(tau, np.ones(7))


def test_signal_dependent_noise_grows_with_the_command():
    sub = SUBJECTS["S3"]
    m = Muscles(sub, np.random.default_rng(2), 1.0)
    m.tremor_amp[:] = 0.0
    small, big = [], []
    for k in range(4000):
        m.advance(0.01)
        small.append(m.torque(np.full(7, 0.5), np.zeros(7), np.zeros(7), np.zeros(7), np.zeros(7), k * 0.01)[0])
        big.append(m.torque(np.full(7, 2.0), np.zeros(7), np.zeros(7), np.zeros(7), np.zeros(7), k * 0.01)[0])
    ratio = np.std(big) / np.std(small)
    assert abs(ratio - 4.0) < 0.05  # SD proportional to the command (Harris & Wolpert 1998)
    assert abs(np.std(big) / 2.0 - sub.variability.sdn) < 0.3 * sub.variability.sdn


def test_motor_noise_is_unit_variance_and_smooth_at_the_sample_scale():
    """The twitch-shaped noise: unit variance, and its increments correlated from one control period
    to the next (a smooth force), unlike a first-order stage whose increments are almost white
    (lag-1 correlation of the increments -0.11 at Δt = 10 ms, T = 40 ms): those put a white-looking
    part into the cuff wrenches that a sensor-noise fit takes for sensor noise."""
    m = Muscles(SUBJECTS["S1"], np.random.default_rng(4), 1.0)
    x = []
    for _ in range(60000):
        m.advance(0.01)
        x.append(m.noise[0])
    x = np.array(x[500:])
    assert abs(np.var(x) - 1.0) < 0.1
    d = np.diff(x)
    assert np.corrcoef(d[:-1], d[1:])[0, 1] > 0.5


def test_tremor_is_in_the_physiological_band():
    for name, sub in SUBJECTS.items():
        m = Muscles(sub, np.random.default_rng(3), 1.0)
        m._gain[:] = 1.0
        x = []
        for k in range(8192):
            m.advance(0.001)
            m._gain[:] = 1.0
            x.append(m.torque(np.zeros(7), np.zeros(7), np.zeros(7), np.zeros(7), np.zeros(7), k * 0.001)[0])
        f = np.fft.rfftfreq(len(x), 0.001)
        peak = f[np.argmax(np.abs(np.fft.rfft(x))[1:]) + 1]
        assert 8.0 <= peak <= 12.5, (name, peak)


def test_subjects_differ_and_repeats_vary():
    v = [SUBJECTS[s].variability for s in ("S1", "S2", "S3")]
    assert v[0].via_sd_m < v[1].via_sd_m < v[2].via_sd_m  # S1 most precise .. S3 least (paper Table II)
    assert v[0].endpoint_sd_m < v[2].endpoint_sd_m
    durations = []
    for seed in range(6):
        sim = SimArm("right", CFG, subject="S3", seed=seed)
        sim.set_cue(target_positions("right")[1], 3.0, 0)
        durations.append(sim.intent._T)
    assert np.std(durations) > 0.05  # trial-to-trial movement time (CV 14 % for S3)


def test_own_pace_cuffs_and_co_contraction_per_subject():
    from dataclasses import replace

    from exo_sim.person import CUFFS, cuff_parameters

    cfg0 = CFG.with_changes({"sim.variability": 0.0})
    for name, sub in SUBJECTS.items():
        sim = SimArm("right", cfg0, subject=name, seed=1)
        sim.set_cue(target_positions("right")[1], 3.0, 0)
        assert sim.intent._T == sub.movement_time_s < 3.0  # the person's own pace within the beat
        sim.set_cue(target_positions("right")[0], 0.3, 0)
        assert sim.intent._T == 0.3  # a shorter beat is obeyed
        k = sub.co_contraction
        assert np.allclose(sim.muscles.K, k * np.array(sub.stiffness_nm_per_rad))
        assert np.allclose(sim.muscles.D, k * np.array(sub.damping_nms_per_rad))
        for i, (s, m) in enumerate(zip(("upper", "forearm", "handle"), sub.cuff_scale, strict=True)):
            assert sim._k0[i, 0] == CUFFS[s]["k0"] * m and cuff_parameters(sub)[s]["d0"] == CUFFS[s]["d0"]
    follow = replace(SUBJECTS["S1"], movement_time_s=0.0)  # 0: spread the reach over the cue
    from exo_sim.person import Intent

    sim = SimArm("right", cfg0, subject="S1", seed=1)
    it = Intent(sim.person, follow, start_posture("right"))
    it.plan(target_positions("right")[1], 3.0, 0.0, sim.human_tip_position(), sim.tip_position())
    assert it._T == 3.0


def test_subject_parameters_are_validated():
    from dataclasses import replace

    import pytest

    from exo_sim.person import validate_subject
    from exo_ul8.errors import ConfigError

    for sub in SUBJECTS.values():
        assert validate_subject(sub) is sub
    s1 = SUBJECTS["S1"]
    for change, field in [({"co_contraction": 6.0}, "co_contraction"), ({"movement_time_s": 0.1}, "movement_time_s"),
                          ({"cuff_scale": (1.0, 1.0)}, "cuff_scale"), ({"cuff_scale": (1.0, 1.0, 50.0)}, "cuff_scale"),
                          ({"stiffness_nm_per_rad": (30.0,) * 6}, "stiffness_nm_per_rad"),
                          ({"body_mass_kg": 300.0}, "body_mass_kg"), ({"sex": "x"}, "sex"),
                          ({"variability": replace(s1.variability, via_sd_m=-0.01)}, "via_sd_m")]:
        with pytest.raises(ConfigError, match=field):
            validate_subject(replace(s1, **change))
    assert validate_subject(replace(s1, movement_time_s=0.0)).movement_time_s == 0.0


def test_lead_effort_bounds_the_active_torque_and_gravity_is_kept():
    from exo_sim.person import strength_limits

    sub = SUBJECTS["S3"]
    m = Muscles(sub, None, 0.0)
    pos, neg = strength_limits(sub)
    g = np.full(7, 0.5)
    far = m.torque(g, np.zeros(7), np.zeros(7), np.full(7, 2.0), np.full(7, 5.0))  # arm far behind the intent
    assert np.allclose(far, np.minimum(g + sub.lead_effort * pos, pos))
    back = m.torque(g, np.zeros(7), np.zeros(7), np.full(7, -2.0), np.full(7, -5.0))
    assert np.allclose(back, np.maximum(g - sub.lead_effort * neg, -neg))
    near = m.torque(g, np.zeros(7), np.zeros(7), np.full(7, 1e-3), np.zeros(7))  # small lead: the impedance
    assert np.allclose(near, g + m.K * 1e-3)
