"""Scheme B's opt-in per_cuff model (beyond the paper): state = the 15 per-cuff contributions, H = I15,
Γ̂ = their sum per joint; against filterpy and a hand-written Joseph filter; config and model changes."""

from __future__ import annotations

import numpy as np
import pytest

from exo_ul8 import SENSORS
from exo_ul8.config import load_config
from exo_ul8.errors import ConfigError
from exo_ul8.messages import SensorSample
from services.estimator.core import (
    H_MEAS,
    KALMAN_MODELS,
    Estimator,
    KalmanEstimator,
    kalman_args,
    sensor_contributions,
)
from tests.services.estimator.test_core import FakeModel, random_jacobians, random_wrenches, stacked_z


class JosephKF15:
    """The per_cuff model written out by hand: x (15) random walks, H = I15, Joseph form, Γ̂ = H_MEAS^T x."""

    def __init__(self, q: np.ndarray, r: np.ndarray, dt: float):
        self.Qd, self.R = dt * np.diag(q), np.diag(r)
        self.P, self.x = dt * np.diag(q), np.zeros(15)

    def step(self, z: np.ndarray) -> np.ndarray:
        Pp = self.P + self.Qd
        K = Pp @ np.linalg.inv(Pp + self.R)
        IK = np.eye(15) - K
        self.x = IK @ self.x + K @ z
        self.P = IK @ Pp @ IK.T + K @ self.R @ K.T
        return H_MEAS.T @ self.x


def _filters(rng, dt):
    q, r = rng.uniform(1e-3, 500.0, 15), rng.uniform(1e-4, 20.0, 15)
    return q, r, KalmanEstimator(q, r[:3], r[3:8], r[8:], dt, model="per_cuff")


@pytest.mark.parametrize("seed, dt, max_schedule", [(0, 0.01, 500), (1, 0.001, 500), (2, 0.01, 5)])
def test_per_cuff_matches_filterpy_and_a_handwritten_joseph_filter(seed, dt, max_schedule):
    from filterpy.kalman import KalmanFilter

    rng = np.random.default_rng(seed)
    q, r = rng.uniform(1.0, 500.0, 15), rng.uniform(1e-3, 5.0, 15)
    kf = KalmanEstimator(q, r[:3], r[3:8], r[8:], dt, model="per_cuff", max_schedule=max_schedule)
    ref = JosephKF15(q, r, dt)
    fp = KalmanFilter(dim_x=15, dim_z=15)
    fp.F, fp.H, fp.Q, fp.R, fp.P, fp.x = np.eye(15), np.eye(15), dt * np.diag(q), np.diag(r), dt * np.diag(q), \
        np.zeros((15, 1))
    np.testing.assert_allclose(kf.P, dt * np.diag(q), rtol=0, atol=1e-15)
    for _ in range(400):
        J, F = random_jacobians(rng), random_wrenches(rng, scale=rng.uniform(0.1, 30.0))
        z = stacked_z(J, F)
        g = kf.step(sensor_contributions(J, F))
        fp.predict()
        fp.update(z)
        np.testing.assert_allclose(g, ref.step(z), rtol=0, atol=1e-9)
        np.testing.assert_allclose(g, H_MEAS.T @ fp.x[:, 0], rtol=0, atol=1e-9)
        np.testing.assert_allclose(kf.x, fp.x[:, 0], rtol=0, atol=1e-9)
        np.testing.assert_allclose(kf.P, fp.P, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(kf.gamma, g, rtol=0, atol=0)
    assert kf.converged and kf.x.shape == (15,) and kf.P.shape == (15, 15) and kf.K.shape == (15, 15)


def test_per_cuff_output_is_the_sum_over_the_cuffs_that_reach_each_joint():
    """With a negligible R the filter follows z̄ at once: Γ̂_j = Σ_s (J_s^T F_s)_j, the truth's formula,
    and nothing past a sensor's reach leaks in."""
    rng = np.random.default_rng(3)
    kf = KalmanEstimator(np.full(15, 1e6), np.full(3, 1e-9), np.full(5, 1e-9), np.full(7, 1e-9), 0.01,
                         model="per_cuff")
    C = rng.normal(size=(3, 7))
    for _ in range(5):
        g = kf.step(C)
    expect = C[0] * (np.arange(7) < 3) + C[1] * (np.arange(7) < 5) + C[2]
    np.testing.assert_allclose(g, expect, rtol=1e-8, atol=1e-10)
    paper = KalmanEstimator(np.full(7, 1e6), np.full(3, 1e-9), np.full(5, 1e-9), np.full(7, 1e-9), 0.01)
    for _ in range(5):
        gp = paper.step(C)
    assert not np.allclose(gp, expect)  # the paper's model averages the cuffs instead


def test_per_cuff_errors_name_the_key():
    ok3, ok5, ok7 = np.ones(3), np.ones(5), np.ones(7)
    with pytest.raises(ConfigError, match="estimator.kalman.model"):
        KalmanEstimator(np.ones(7), ok3, ok5, ok7, 0.01, model="cuffs")
    with pytest.raises(ConfigError, match="q_upper/q_forearm/q_handle"):
        KalmanEstimator(np.ones(7), ok3, ok5, ok7, 0.01, model="per_cuff")
    q = np.ones(15)
    q[4] = -1.0
    with pytest.raises(ConfigError, match="estimator.kalman.q_forearm"):
        KalmanEstimator(q, ok3, ok5, ok7, 0.01, model="per_cuff")
    with pytest.raises(ConfigError, match="estimator.kalman.r_handle"):
        KalmanEstimator(np.ones(15), ok3, ok5, np.ones(6), 0.01, model="per_cuff")
    cfg = load_config(None).arm("right")
    with pytest.raises(ConfigError, match="estimator.kalman.model"):
        cfg.with_changes({"estimator.kalman.model": "per-cuff"})
    with pytest.raises(ConfigError, match="estimator.kalman.q_handle"):
        cfg.with_changes({"estimator.kalman.q_handle": [1.0] * 6})
    with pytest.raises(ConfigError, match="estimator.kalman.q_upper"):
        cfg.with_changes({"estimator.kalman.q_upper": [0.0] * 3})
    assert KALMAN_MODELS == ("paper", "per_cuff", "wrench") and cfg["estimator.kalman.model"] == "paper"


def _sample(rng, k):
    return SensorSample(arm="right", seq=k, t_ns=k * 10_000_000, q=rng.normal(scale=0.1, size=7), dq=np.zeros(7),
                        wrench={s: rng.normal(scale=5.0, size=6) for s in SENSORS}, flags={s: 0 for s in SENSORS})


def test_default_config_is_the_papers_filter_bit_for_bit():
    rng = np.random.default_rng(8)
    cfg = load_config(None).arm("right").with_changes({"estimator.scheme": "B"})
    est = Estimator(cfg, FakeModel())
    assert est.kalman.model == "paper"
    ref = KalmanEstimator(cfg["estimator.kalman.q"], cfg["estimator.kalman.r_upper"],
                          cfg["estimator.kalman.r_forearm"], cfg["estimator.kalman.r_handle"], cfg.dt)
    model = FakeModel()
    for k in range(60):
        s = _sample(rng, k)
        out = est.step(s)
        g = ref.step(sensor_contributions(model.sensor_jacobians(s.q), s.wrench))
        assert out.gamma.tobytes() == g.tobytes()


def test_model_change_at_run_time_resets_the_filter_and_keeps_publishing():
    rng = np.random.default_rng(9)
    cfg = load_config(None).arm("right").with_changes({"estimator.scheme": "B"})
    est, model = Estimator(cfg, FakeModel()), FakeModel()
    for k in range(30):
        est.step(_sample(rng, k))
    # unrelated per_cuff keys while the paper model runs: the filter is untouched
    x, P = est.kalman.x, est.kalman.P
    est.apply_config(cfg.with_changes({"estimator.kalman.q_handle": [3.0] * 7}))
    np.testing.assert_array_equal(est.kalman.x, x)
    np.testing.assert_array_equal(est.kalman.P, P)
    pc = cfg.with_changes({"estimator.kalman.model": "per_cuff", "estimator.kalman.q_upper": [2.0] * 3})
    est.apply_config(pc)
    assert est.kalman.model == "per_cuff" and est.kalman.steps == 0 and np.all(est.kalman.x == 0.0)
    _, args = kalman_args(pc)
    ref = KalmanEstimator(*args, model="per_cuff")
    for k in range(30, 60):
        s = _sample(rng, k)
        out = est.step(s)
        g = ref.step(sensor_contributions(model.sensor_jacobians(s.q), s.wrench))
        np.testing.assert_allclose(out.gamma, g, rtol=0, atol=1e-12)  # the new filter reads the new buffer
        assert out.scheme == "B" and np.isfinite(out.gamma).all()
    # a noise change of the per_cuff model is bumpless; back to the paper model resets again
    x, P = est.kalman.x, est.kalman.P
    est.apply_config(pc.with_changes({"estimator.kalman.q_forearm": [7.0] * 5}))
    np.testing.assert_array_equal(est.kalman.x, x)
    np.testing.assert_array_equal(est.kalman.P, P)
    est.apply_config(cfg)
    assert est.kalman.model == "paper" and est.kalman.steps == 0 and est.kalman.x.shape == (7,)
    assert np.isfinite(est.step(_sample(rng, 61)).gamma).all()


def test_per_cuff_reset_and_set_noise():
    rng = np.random.default_rng(5)
    q, r, kf = _filters(rng, 0.01)
    for _ in range(40):
        kf.step(rng.normal(size=(3, 7)))
    x, P = kf.x, kf.P
    kf.set_noise(q * 2, r[:3], r[3:8], r[8:], 0.01)
    np.testing.assert_array_equal(kf.x, x)
    np.testing.assert_array_equal(kf.P, P)
    kf.reset()
    assert np.all(kf.x == 0.0) and np.all(kf.gamma == 0.0)
    np.testing.assert_allclose(kf.P, 0.01 * np.diag(q * 2))
    kf.reset(np.arange(15.0))
    np.testing.assert_array_equal(kf.gamma, H_MEAS.T @ np.arange(15.0))


def test_per_cuff_estimates_do_not_alias_internal_buffers():
    rng = np.random.default_rng(10)
    cfg = load_config(None).arm("right").with_changes({"estimator.scheme": "B", "estimator.kalman.model": "per_cuff"})
    est = Estimator(cfg, FakeModel())
    first = est.step(_sample(rng, 0))
    kept = first.gamma.copy()
    for k in range(1, 30):  # through the schedule into the cached gain
        est.step(_sample(rng, k))
    np.testing.assert_array_equal(first.gamma, kept)
    g = est.kalman.step(np.ones((3, 7)))
    g[:] = 1e9
    assert np.all(est.kalman.gamma < 1e9)
