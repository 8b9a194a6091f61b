"""Tests of the estimator core (paper eq. 1-17, Table I)."""

from __future__ import annotations

import numpy as np
import pytest

from exo_ul8 import SENSORS
from exo_ul8.config import TABLE_I_NEG, TABLE_I_POS, load_config
from exo_ul8.errors import ConfigError, SafetyError
from exo_ul8.messages import SensorSample, TorqueEstimate
from exo_ul8.model import SENSOR_REACH
from services.estimator.core import (
    H_MEAS,
    Estimator,
    HyperGainEstimator,
    KalmanEstimator,
    _Comfort,
    comfort_level,
    measurement_vector,
    sensor_contributions,
)

REACH = {"upper": 3, "forearm": 5, "handle": 7}


def random_jacobians(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """(6, 7) Jacobians with exactly zero columns past each sensor, as the model gives them."""
    out = {}
    for s in SENSORS:
        J = rng.normal(size=(6, 7))
        J[:, REACH[s]:] = 0.0
        out[s] = J
    return out


def random_wrenches(rng: np.random.Generator, scale: float = 10.0) -> dict[str, np.ndarray]:
    return {s: rng.normal(scale=scale, size=6) for s in SENSORS}


class FakeModel:
    """Stands in for ArmModel: fixed random Jacobians per pose, same contract."""

    def __init__(self, seed: int = 0):
        self.rng = np.random.default_rng(seed)
        self.J = random_jacobians(self.rng)
        self.calls = 0

    def sensor_jacobians(self, q: np.ndarray) -> dict[str, np.ndarray]:
        self.calls += 1
        scale = 1.0 + 0.1 * float(np.sum(q))
        return {s: J * scale for s, J in self.J.items()}


class JosephKF:
    """Eq. 13-17 written out by hand (plain numpy, no filterpy)."""

    def __init__(self, q: np.ndarray, r: np.ndarray, dt: float):
        self.Qd = dt * np.diag(q)
        self.R = np.diag(r)
        self.H = np.zeros((15, 7))
        row = 0
        for n in (3, 5, 7):
            for j in range(n):
                self.H[row, j] = 1.0
                row += 1
        self.P = dt * np.diag(q)  # Pm[0] = Δt Q (eq. 13)
        self.x = np.zeros(7)  # Γ̂[0] = 0

    def step(self, z: np.ndarray) -> np.ndarray:
        Pp = self.P + self.Qd  # eq. 14
        S = self.H @ Pp @ self.H.T + self.R
        K = Pp @ self.H.T @ np.linalg.inv(S)  # eq. 15
        IKH = np.eye(7) - K @ self.H
        self.x = IKH @ self.x + K @ z  # eq. 16
        self.P = IKH @ Pp @ IKH.T + K @ self.R @ K.T  # eq. 17 (Joseph form)
        return self.x


def stacked_z(J: dict, F: dict) -> np.ndarray:
    """z̄ (eq. 9-10) by hand: [(Ju^T Fu)_1:3; (Jf^T Ff)_1:5; (Jw^T Fw)_1:7]."""
    return np.concatenate([(J["upper"].T @ F["upper"])[:3], (J["forearm"].T @ F["forearm"])[:5],
                           (J["handle"].T @ F["handle"])[:7]])


# ------------------------------------------------------------------------------------------- contributions
def test_sensor_contributions_are_jt_f_and_zero_past_the_sensor():
    rng = np.random.default_rng(1)
    J, F = random_jacobians(rng), random_wrenches(rng)
    c = sensor_contributions(J, F)
    for s in SENSORS:
        np.testing.assert_allclose(c[s], J[s].T @ F[s], rtol=0, atol=1e-12)
        assert np.all(c[s][REACH[s]:] == 0.0)
    buf = {s: np.empty(7) for s in SENSORS}
    out = sensor_contributions(J, F, out=buf)
    assert out is buf and all(np.array_equal(buf[s], c[s]) for s in SENSORS)


def test_measurement_vector_and_H_match_the_paper():
    assert SENSOR_REACH == REACH
    c = {s: np.arange(7.0) + 10 * i for i, s in enumerate(SENSORS)}
    z = measurement_vector(c)
    np.testing.assert_array_equal(z, [0, 1, 2, 10, 11, 12, 13, 14, 20, 21, 22, 23, 24, 25, 26])
    assert H_MEAS.shape == (15, 7)
    np.testing.assert_array_equal(H_MEAS[:3], np.eye(7)[:3])
    np.testing.assert_array_equal(H_MEAS[3:8], np.eye(7)[:5])
    np.testing.assert_array_equal(H_MEAS[8:], np.eye(7))


# ------------------------------------------------------------------------------------------- scheme A
def test_hyper_gains_eq4_hand_computed_and_unreachable_entries_ignored():
    alpha = np.array([
        [0.5, 0.25, 0.25],
        [1.0, 0.0, 0.0],
        [0.0, 2.0, 1.0],
        [9.0, 0.5, 0.5],  # 9.0: upper cannot reach j4 -> ignored
        [7.0, 0.0, 2.0],  # 7.0 ignored
        [3.0, 4.0, 1.0],  # upper and forearm cannot reach j6 -> ignored
        [5.0, 6.0, 0.5],
    ])
    # contributions deliberately non-zero past each sensor: they must not leak into Γ̂
    c = {"upper": np.array([1.0, 2.0, 3.0, 100.0, 100.0, 100.0, 100.0]),
         "forearm": np.array([4.0, 5.0, 6.0, 7.0, 8.0, 100.0, 100.0]),
         "handle": np.array([-1.0, -2.0, -3.0, -4.0, -5.0, -6.0, -7.0])}
    expected = np.array([
        0.5 * 1 + 0.25 * 4 + 0.25 * -1,  # 1.25
        1.0 * 2,  # 2
        2.0 * 6 + 1.0 * -3,  # 9
        0.5 * 7 + 0.5 * -4,  # 1.5
        0.0 * 8 + 2.0 * -5,  # -10
        1.0 * -6,  # -6
        0.5 * -7,  # -3.5
    ])
    est = HyperGainEstimator(alpha)
    np.testing.assert_allclose(est.step(c), expected, rtol=0, atol=1e-14)
    stacked = np.stack([c[s] for s in SENSORS])
    np.testing.assert_allclose(est.step(stacked), expected, rtol=0, atol=1e-14)
    assert est.alpha[3, 0] == 0.0 and est.alpha[5, 1] == 0.0 and est.alpha[5, 2] == 1.0


def test_hyper_gains_rejects_bad_shape_naming_the_key():
    with pytest.raises(ConfigError, match="estimator.hyper_gains.alpha"):
        HyperGainEstimator(np.ones((7, 2)))


# ------------------------------------------------------------------------------------------- scheme B
def test_kalman_matches_handwritten_joseph_filter():
    rng = np.random.default_rng(7)
    dt = 0.004
    q = rng.uniform(5.0, 500.0, 7)
    r = rng.uniform(0.2, 20.0, 15)
    kf = KalmanEstimator(q, r[:3], r[3:8], r[8:], dt)
    ref = JosephKF(q, r, dt)
    np.testing.assert_allclose(kf.P, dt * np.diag(q), rtol=0, atol=1e-15)
    n_steps = 600
    for _ in range(n_steps):
        J, F = random_jacobians(rng), random_wrenches(rng, scale=rng.uniform(0.1, 30.0))
        c = sensor_contributions(J, F)
        np.testing.assert_allclose(measurement_vector(c), stacked_z(J, F), rtol=0, atol=1e-12)
        g = kf.step(c)
        x = ref.step(stacked_z(J, F))
        np.testing.assert_allclose(g, x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(kf.P, ref.P, rtol=0, atol=1e-9)
    # the cached-gain path was exercised (not just the transient)
    assert kf.converged and kf.schedule_length < n_steps // 2
    np.testing.assert_allclose(kf.x, ref.x, rtol=0, atol=1e-9)


@pytest.mark.parametrize("q_val, r_val, dt, converges", [
    (400.0, 4.0, 0.001, True),  # converges after ~55 steps: online filterpy from step 10, then cached
    (1e-3, 50.0, 0.001, False),  # converges only after ~1e5 steps: filterpy online throughout
])
def test_kalman_past_the_precomputed_schedule_runs_filterpy_online_and_still_matches(q_val, r_val, dt, converges):
    rng = np.random.default_rng(3)
    q, r = np.full(7, q_val), np.full(15, r_val)
    kf = KalmanEstimator(q, r[:3], r[3:8], r[8:], dt, max_schedule=10)
    ref = JosephKF(q, r, dt)
    assert not kf.converged and kf.schedule_length == 10
    for _ in range(150):
        J, F = random_jacobians(rng), random_wrenches(rng)
        np.testing.assert_allclose(kf.step(sensor_contributions(J, F)), ref.step(stacked_z(J, F)),
                                   rtol=0, atol=1e-9)
        np.testing.assert_allclose(kf.P, ref.P, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(kf.K, ref.P @ ref.H.T @ np.linalg.inv(ref.R), rtol=1e-6, atol=1e-12)
    assert kf.converged is converges


def test_kalman_converges_to_a_constant_torque_under_noise():
    rng = np.random.default_rng(11)
    dt, q_val, r_val = 0.01, 1.0, 1.0
    kf = KalmanEstimator(np.full(7, q_val), np.full(3, r_val), np.full(5, r_val), np.full(7, r_val), dt)
    gamma_true = np.array([3.0, -2.0, 1.5, 4.0, -0.8, 0.6, -0.4])
    est, raw = [], []
    for _ in range(3000):
        z_noise = rng.normal(scale=np.sqrt(r_val), size=(3, 7))
        contrib = {s: gamma_true + z_noise[i] for i, s in enumerate(SENSORS)}
        est.append(kf.step(contrib))
        raw.append(contrib["handle"])
    tail = np.array(est[-1000:])
    assert np.all(np.abs(tail.mean(axis=0) - gamma_true) < 0.15)
    rms = np.sqrt(((tail - gamma_true) ** 2).mean(axis=0))
    raw_rms = np.sqrt(((np.array(raw[-1000:]) - gamma_true) ** 2).mean(axis=0))
    assert np.all(rms < 0.6 * raw_rms)  # the filter removes most of the measurement noise
    # joints seen by three sensors are estimated better than those seen by the handle alone
    assert rms[:3].max() < rms[5:].min()
    # the reported covariance is consistent with the actual error
    assert np.all(rms < 3.0 * np.sqrt(np.diag(kf.P)))


def test_kalman_covariance_stays_symmetric_positive_definite_for_1e6_steps():
    dt = 0.001
    q, r = np.full(7, 400.0), np.full(15, 4.0)
    q[6], r[14] = 1e6, 1e-6  # stiff corner of the legal range: a very sure handle, a nervous j7
    kf = KalmanEstimator(q, r[:3], r[3:8], r[8:], dt)
    ref = JosephKF(q, r, dt)
    assert kf.converged
    for k in range(kf.schedule_length):
        ref.step(np.zeros(15))
        P = kf._Ps[k]
        assert np.array_equal(P, P.T) or np.abs(P - P.T).max() < 1e-15 * np.abs(P).max()
        assert np.linalg.eigvalsh(0.5 * (P + P.T)).min() > 0.0
        np.testing.assert_allclose(P, ref.P, rtol=1e-9, atol=0)
    c = np.zeros((3, 7))
    step = kf.step
    for k in range(1, 1_000_001):
        step(c)
        if k % 100_000 == 0:
            P = kf.P
            assert np.abs(P - P.T).max() <= 1e-15 * np.abs(P).max()
            assert np.linalg.eigvalsh(0.5 * (P + P.T)).min() > 0.0
    assert kf.steps == 1_000_000 and np.all(kf.x == 0.0)
    # the cached posterior is the fixed point of eq. 14-17: more Joseph steps do not move it
    P_end = kf.P
    for _ in range(200):
        ref.step(np.zeros(15))
    np.testing.assert_allclose(ref.P, P_end, rtol=1e-12, atol=0)


def test_kalman_reset_and_set_noise():
    rng = np.random.default_rng(5)
    kf = KalmanEstimator(np.full(7, 100.0), np.ones(3), np.ones(5), np.ones(7), 0.01)
    for _ in range(50):
        kf.step(rng.normal(size=(3, 7)))
    x, P = kf.x, kf.P
    kf.set_noise(np.full(7, 10.0), np.ones(3), np.ones(5), np.ones(7), 0.01)
    np.testing.assert_array_equal(kf.x, x)  # bumpless: state kept
    np.testing.assert_array_equal(kf.P, P)  # covariance carried over
    kf.reset()
    assert np.all(kf.x == 0.0)
    np.testing.assert_allclose(kf.P, 0.01 * np.diag(np.full(7, 10.0)))
    with pytest.raises(ConfigError, match="estimator.kalman.r_forearm"):
        KalmanEstimator(np.ones(7), np.ones(3), np.ones(4), np.ones(7), 0.01)
    with pytest.raises(ConfigError, match="estimator.kalman.q"):
        KalmanEstimator(-np.ones(7), np.ones(3), np.ones(5), np.ones(7), 0.01)


# ------------------------------------------------------------------------------------------- comfort
def test_comfort_level_table_i_both_directions():
    cfg = load_config(None).arm("right")
    pos, neg = cfg["comfort.tau_max_pos"], cfg["comfort.tau_max_neg"]
    np.testing.assert_allclose(pos, TABLE_I_POS)
    np.testing.assert_allclose(neg, TABLE_I_NEG)

    def cl(j: int, tau: float) -> float:
        g = np.zeros(7)
        g[j] = tau
        out = comfort_level(g, pos, neg)
        assert np.all(np.delete(out, j) == 1.0)
        return float(out[j])

    assert cl(1, 13.13) == pytest.approx(0.0, abs=1e-12)  # j2 flexion at max strength
    assert cl(1, -8.90) == pytest.approx(0.0, abs=1e-12)  # j2 extension at max strength
    assert cl(3, 5.0) == pytest.approx(1 - 5 / 10.75, abs=1e-12)
    assert cl(3, -5.0) == pytest.approx(1 - 5 / 8.76, abs=1e-12)
    assert cl(4, 1.42) == pytest.approx(1 - 1.42 / 3.39, abs=1e-12)
    assert cl(4, -1.42) == pytest.approx(0.0, abs=1e-12)
    assert cl(0, -31.24) == pytest.approx(-1.0, abs=1e-12)  # beyond max strength: not clipped
    np.testing.assert_array_equal(comfort_level(np.zeros(7), pos, neg), np.ones(7))


# ------------------------------------------------------------------------------------------- wrapper
def _sample(rng: np.random.Generator, seq: int, arm: str = "right") -> SensorSample:
    return SensorSample(arm=arm, seq=seq, t_ns=1000 * seq, q=rng.uniform(0.0, 0.5, 7), dq=np.zeros(7),
                        wrench=random_wrenches(rng, 5.0), flags={s: 0 for s in SENSORS})


def test_estimator_wrapper_runs_both_schemes_and_switches_without_state_handover():
    rng = np.random.default_rng(2)
    cfg = load_config(None).arm("right").with_changes({"estimator.scheme": "A"})
    model = FakeModel()
    est = Estimator(cfg, model)
    hyper = HyperGainEstimator(cfg["estimator.hyper_gains.alpha"])
    kalman = KalmanEstimator(cfg["estimator.kalman.q"], cfg["estimator.kalman.r_upper"],
                             cfg["estimator.kalman.r_forearm"], cfg["estimator.kalman.r_handle"], cfg.dt)
    for k in range(80):
        if k == 40:
            est.set_scheme("B")
        s = _sample(rng, k)
        out = est.step(s)
        J = model.sensor_jacobians(s.q)
        c = sensor_contributions(J, s.wrench)
        g_a, g_b = hyper.step(c), kalman.step(c)
        assert (out.arm, out.seq, out.t_ns) == (s.arm, s.seq, s.t_ns)
        assert out.scheme == ("A" if k < 40 else "B")
        np.testing.assert_allclose(out.gamma, g_a if k < 40 else g_b, rtol=0, atol=1e-12)
        for sname in SENSORS:
            np.testing.assert_allclose(out.contrib[sname], c[sname], rtol=0, atol=1e-12)
        np.testing.assert_allclose(out.comfort, comfort_level(out.gamma, cfg["comfort.tau_max_pos"],
                                                              cfg["comfort.tau_max_neg"]))
        assert TorqueEstimate.decode(out.encode()).gamma.tolist() == out.gamma.tolist()
    with pytest.raises(ConfigError, match="estimator.scheme"):
        est.set_scheme("C")


def test_estimator_apply_config_is_bumpless():
    rng = np.random.default_rng(4)
    cfg = load_config(None).arm("left").with_changes({"estimator.scheme": "B"})
    est = Estimator(cfg, FakeModel(1))
    for k in range(30):
        est.step(_sample(rng, k, "left"))
    x, P = est.kalman.x, est.kalman.P
    est.apply_config(cfg.with_changes({"estimator.hyper_gains.alpha": [[1.0, 0.0, 0.0]] * 7,
                                       "comfort.tau_max_pos": [1.0] * 7}))
    np.testing.assert_array_equal(est.kalman.x, x)  # filter untouched by unrelated keys
    np.testing.assert_array_equal(est.kalman.P, P)
    assert est.kalman.steps == 30
    est.apply_config(cfg.with_changes({"estimator.kalman.q": [50.0] * 7, "estimator.scheme": "A"}))
    np.testing.assert_array_equal(est.kalman.x, x)  # new Q: estimate and covariance carried over
    np.testing.assert_array_equal(est.kalman.P, P)
    assert est.scheme == "A"
    out = est.step(_sample(rng, 31, "left"))
    assert out.scheme == "A"
    with pytest.raises(ConfigError):
        est.apply_config(load_config(None).arm("right"))


def test_estimator_rejects_non_finite_input_before_touching_state():
    rng = np.random.default_rng(6)
    est = Estimator(load_config(None).arm("right"), FakeModel())
    for k in range(5):
        est.step(_sample(rng, k))
    x, steps = est.kalman.x, est.kalman.steps
    bad = _sample(rng, 6)
    bad.wrench["forearm"][2] = np.nan
    with pytest.raises(SafetyError, match="forearm"):
        est.step(bad)
    np.testing.assert_array_equal(est.kalman.x, x)
    assert est.kalman.steps == steps


def test_estimator_with_the_real_arm_model():
    model_mod = pytest.importorskip("exo_ul8.model")
    rng = np.random.default_rng(8)
    for arm in ("right", "left"):
        model = model_mod.ArmModel.load(arm)
        est = Estimator(load_config(None).arm(arm), model)
        s = _sample(rng, 1, arm)
        out = est.step(s)
        J = model.sensor_jacobians(s.q)
        for sname in SENSORS:
            np.testing.assert_allclose(out.contrib[sname], J[sname].T @ s.wrench[sname], rtol=0, atol=1e-12)
            assert np.all(out.contrib[sname][REACH[sname]:] == 0.0)


class _GeneralPath:
    """The real arm model seen only through ``sensor_jacobians``: Estimator takes its general path."""

    def __init__(self, model):
        self.sensor_jacobians = model.sensor_jacobians


@pytest.mark.parametrize("arm", ["right", "left"])
def test_fast_path_is_bit_identical_to_the_general_path(arm):
    """The pinocchio fast path of Estimator.step (no per-sensor zeroing, contributions written into the
    Kalman buffer) gives the same bits as the documented composition model.sensor_jacobians ->
    sensor_contributions -> HyperGainEstimator / KalmanEstimator -> the comfort level, through a scheme
    switch, a config change that re-runs the Kalman schedule, and a reset."""
    from exo_ul8.model import ArmModel

    cfg = load_config(None).arm(arm)
    model = ArmModel.load(arm)
    fast = Estimator(cfg, model)
    assert fast._pin is not None
    general = Estimator(cfg, _GeneralPath(ArmModel.load(arm)))
    assert general._pin is None
    hyper = HyperGainEstimator(cfg["estimator.hyper_gains.alpha"])
    kal = KalmanEstimator(cfg["estimator.kalman.q"], cfg["estimator.kalman.r_upper"],
                          cfg["estimator.kalman.r_forearm"], cfg["estimator.kalman.r_handle"], cfg.dt)
    comfort = _Comfort(cfg["comfort.tau_max_pos"], cfg["comfort.tau_max_neg"])  # the per-cycle form (reciprocals)
    rng = np.random.default_rng(7)
    lo, hi = cfg["limits.q_min"], cfg["limits.q_max"]
    scheme = cfg["estimator.scheme"]
    for i in range(400):
        if i == 100:
            scheme = "B" if scheme == "A" else "A"
            for e in (fast, general):
                e.set_scheme(scheme)
        if i == 200:
            new = cfg.with_changes({"estimator.kalman.q": list(np.asarray(cfg["estimator.kalman.q"]) * 3),
                                    "estimator.scheme": scheme})
            for e in (fast, general):
                e.apply_config(new)
            kal.set_noise(new["estimator.kalman.q"], new["estimator.kalman.r_upper"],
                          new["estimator.kalman.r_forearm"], new["estimator.kalman.r_handle"], new.dt)
        if i == 300:
            for e in (fast, general, kal):
                e.reset()
        s = SensorSample(arm=arm, seq=i, t_ns=i, q=rng.uniform(lo, hi),
                         wrench={x: rng.normal(scale=(20, 20, 20, 1, 1, 1)) for x in SENSORS})
        a, b = fast.step(s), general.step(s)
        contrib = sensor_contributions(model.sensor_jacobians(s.q), s.wrench)
        g_a, g_b = hyper.step(contrib), kal.step(contrib)
        gamma = g_a if scheme == "A" else g_b
        assert a.scheme == b.scheme == scheme
        for t in (a, b):
            assert t.gamma.tobytes() == gamma.tobytes(), i
            for x in SENSORS:
                assert t.contrib[x].tobytes() == contrib[x].tobytes(), (i, x)
                assert not np.shares_memory(t.contrib[x], a.contrib[x] if t is b else b.contrib[x])
            assert t.comfort.tobytes() == comfort(gamma).tobytes()


def test_fast_path_messages_do_not_alias_internal_buffers():
    """A published TorqueEstimate keeps its values after later steps (no view of a reused buffer)."""
    from exo_ul8.model import ArmModel

    cfg = load_config(None).arm("right")
    est = Estimator(cfg, ArmModel.load("right"))
    rng = np.random.default_rng(3)
    s1 = SensorSample(arm="right", seq=1, t_ns=1, q=cfg["limits.q_min"] + 0.1,
                      wrench={x: rng.normal(size=6) for x in SENSORS})
    first = est.step(s1)
    kept = (first.gamma.copy(), {x: v.copy() for x, v in first.contrib.items()}, first.comfort.copy())
    for i in range(5):
        est.step(SensorSample(arm="right", seq=2 + i, t_ns=2 + i, q=cfg["limits.q_max"] - 0.1,
                              wrench={x: rng.normal(size=6) for x in SENSORS}))
    np.testing.assert_array_equal(first.gamma, kept[0])
    for x in SENSORS:
        np.testing.assert_array_equal(first.contrib[x], kept[1][x])
    np.testing.assert_array_equal(first.comfort, kept[2])


@pytest.mark.filterwarnings("ignore:invalid value encountered in dot")  # inf * 0 in the finiteness row
def test_fast_path_takes_lists_and_other_dtypes_as_the_same_numbers():
    """A sample whose wrenches are lists or integer arrays (not the float64 arrays a decoder gives)
    gives the same contributions as the float64 sample; a non-finite one is still refused."""
    from exo_ul8.model import ArmModel

    cfg = load_config(None).arm("right")
    a, b = Estimator(cfg, ArmModel.load("right")), Estimator(cfg, ArmModel.load("right"))
    rng = np.random.default_rng(11)
    for i, kind in enumerate(["list", "int", "float32"]):
        w = {x: np.round(rng.normal(scale=(20, 20, 20, 1, 1, 1))) for x in SENSORS}
        conv = {"list": lambda v: v.tolist(), "int": lambda v: v.astype(np.int64),
                "float32": lambda v: v.astype(np.float32)}[kind]
        q = cfg["limits.q_min"] + 0.2
        ta = a.step(SensorSample(arm="right", seq=i, t_ns=i, q=q, wrench=w))
        tb = b.step(SensorSample(arm="right", seq=i, t_ns=i, q=q.tolist(), wrench={x: conv(v) for x, v in w.items()}))
        for x in SENSORS:
            assert ta.contrib[x].tobytes() == tb.contrib[x].tobytes(), (kind, x)
        assert ta.gamma.tobytes() == tb.gamma.tobytes()
    bad = {x: [0.0] * 6 for x in SENSORS}
    bad["handle"][3] = float("inf")
    with pytest.raises(SafetyError, match="handle"):
        b.step(SensorSample(arm="right", seq=9, t_ns=9, q=cfg["limits.q_min"] + 0.2, wrench=bad))


def test_fast_path_builds_the_same_message_as_the_keyword_constructor():
    """Estimator.step passes TorqueEstimate's fields positionally (checked against the dataclass at
    import): the message equals the keyword construction, field for field."""
    import dataclasses

    from exo_ul8.model import ArmModel
    from services.estimator import core

    assert core._TE_POSITIONAL  # the positional path is the one taken (else a field was added: update step)
    cfg = load_config(None).arm("left")
    est = Estimator(cfg, ArmModel.load("left"))
    rng = np.random.default_rng(12)
    t = est.step(SensorSample(arm="left", seq=3, t_ns=30, q=cfg["limits.q_min"] + 0.3, wrench=random_wrenches(rng)))
    kw = TorqueEstimate(arm="left", seq=3, t_ns=30, scheme=t.scheme, gamma=t.gamma, contrib=t.contrib,
                        comfort=t.comfort)
    for f in dataclasses.fields(TorqueEstimate):
        assert getattr(t, f.name) is getattr(kw, f.name) or getattr(t, f.name) == getattr(kw, f.name), f.name
    assert t.encode() == kw.encode()


def test_the_fast_path_skips_frame_placements_only_where_pinocchio_places_the_frame():
    """getFrameJacobian computes its frame's placement itself in this pinocchio (checked at construction;
    otherwise the estimator takes the general path)."""
    from exo_ul8.model import ArmModel
    from services.estimator.core import _frame_jacobian_places_frame

    model = ArmModel.load("right")
    assert _frame_jacobian_places_frame(model.model, list(Estimator(load_config(None).arm("right"), model)._pin[2]))


def test_scheme_b_matches_filterpy_to_rtol_1e_12():
    """Scheme B of the wrapper (Jacobians, contributions, scheduled gain) against a plain filterpy
    KalmanFilter fed the same measurement z̄, over 300 steps (past the schedule: the cached gain)."""
    from filterpy.kalman import KalmanFilter

    from exo_ul8.model import ArmModel

    cfg = load_config(None).arm("right").with_changes({"estimator.scheme": "B"})
    model = ArmModel.load("right")
    est = Estimator(cfg, model)
    kf = KalmanFilter(dim_x=7, dim_z=15)
    kf.F, kf.H = np.eye(7), H_MEAS.copy()
    kf.Q = cfg.dt * np.diag(cfg["estimator.kalman.q"])
    kf.R = np.diag(np.concatenate([cfg["estimator.kalman.r_upper"], cfg["estimator.kalman.r_forearm"],
                                   cfg["estimator.kalman.r_handle"]]))
    kf.P = cfg.dt * np.diag(cfg["estimator.kalman.q"])
    rng = np.random.default_rng(13)
    for i in range(300):
        s = SensorSample(arm="right", seq=i, t_ns=i, q=rng.uniform(cfg["limits.q_min"], cfg["limits.q_max"]),
                         wrench=random_wrenches(rng, 5.0))
        t = est.step(s)
        kf.predict()
        kf.update(measurement_vector(sensor_contributions(model.sensor_jacobians(s.q), s.wrench)))
        np.testing.assert_allclose(t.gamma, kf.x[:, 0], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("seed", range(4))
def test_filterpy_recursion_is_bit_for_bit_filterpy(seed):
    """The replica of filterpy's predict()/update() (so that the estimator does not import scipy) gives
    filterpy's x, P and K bit for bit, over random tunings and data."""
    from filterpy.kalman import KalmanFilter

    from services.estimator.core import FilterpyRecursion

    rng = np.random.default_rng(seed)
    ours, ref = FilterpyRecursion(7, 15), KalmanFilter(dim_x=7, dim_z=15)
    Q = np.diag(rng.uniform(1e-3, 1e3, 7)) * rng.uniform(1e-4, 1e-1)
    R = np.diag(rng.uniform(1e-2, 1e2, 15))
    P0 = np.diag(rng.uniform(1e-3, 10.0, 7))
    for kf in (ours, ref):
        kf.F, kf.H, kf.Q, kf.R, kf.P = np.eye(7), H_MEAS.copy(), Q.copy(), R.copy(), P0.copy()
        kf.x = np.zeros((7, 1))
    for k in range(60):
        z = rng.normal(scale=10.0, size=15) if k % 3 else np.zeros(15)
        ours.predict()
        ref.predict()
        ours.update(z)
        ref.update(z)
        for name in ("x", "P", "K"):
            assert getattr(ours, name).tobytes() == np.asarray(getattr(ref, name)).tobytes(), (k, name)
    kf = ours.to_filterpy()
    assert np.array_equal(kf.P, ours.P) and np.array_equal(kf.x, ours.x)


def test_the_estimator_does_not_import_scipy():
    import subprocess
    import sys

    code = "import sys, services.estimator.core; print('scipy' in sys.modules, 'filterpy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.split() == ["False", "False"]
