"""Scheme B's sensor-space noise models: per_cuff with r_model "sensor" (R_k = J_s^T Σ_s J_s) and the
wrench model (state = the sensors' wrenches, optional innovation-adaptive Q): the covariance is
J^T Σ J, the filters are filterpy's recursion, the config is validated naming the key, the live
Estimator and an offline KalmanEstimator give the same bits, the adaptive Q stays in its bounds."""

from __future__ import annotations

import numpy as np
import pytest

from exo_ul8 import SENSORS
from exo_ul8.config import load_config
from exo_ul8.errors import ConfigError
from exo_ul8.messages import SensorSample
from exo_ul8.model import ArmModel
from exo_ul8.protocol import start_posture
from services.estimator.core import (
    MEAS_BLOCKS,
    N_MEAS,
    N_WRENCH,
    Estimator,
    KalmanEstimator,
    kalman_args,
    kalman_q_adapt,
    kalman_sensor_noise,
    sensor_contributions,
    sensor_noise_covariance,
)
from tests.services.estimator.test_core import random_jacobians, random_wrenches, stacked_z

SIG = np.array([[0.1, 0.2, 0.3, 0.01, 0.02, 0.03], [0.15, 0.15, 0.25, 0.008, 0.008, 0.012],
                [0.3, 0.1, 0.2, 0.02, 0.005, 0.01]])


def test_state_dependent_r_is_jt_sigma_j_per_sensor_block():
    rng = np.random.default_rng(4)
    J = random_jacobians(rng)
    R = sensor_noise_covariance(J, SIG)
    assert R.shape == (N_MEAS, N_MEAS)
    for i, (s, (a, b, n)) in enumerate(zip(SENSORS, MEAS_BLOCKS, strict=True)):
        Js = J[s][:, :n]
        np.testing.assert_allclose(R[a:b, a:b], Js.T @ np.diag(SIG[i] ** 2) @ Js, rtol=1e-13, atol=1e-15)
        other = np.ones(N_MEAS, bool)
        other[a:b] = False
        assert not R[a:b][:, other].any()  # independent sensors: no cross-sensor block
    # the covariance of z̄ = stacked J_s^T (F_s + v_s), v_s ~ N(0, diag σ_s^2), sampled
    F = random_wrenches(rng)
    n = 20000
    zs = np.hstack([(F[s] + SIG[i] * rng.standard_normal((n, 6))) @ J[s][:, :MEAS_BLOCKS[i][2]]
                    for i, s in enumerate(SENSORS)])
    np.testing.assert_allclose(zs.mean(axis=0), stacked_z(J, F), atol=0.05 * np.abs(R).max() ** 0.5)
    np.testing.assert_allclose(np.cov(zs.T), R, atol=0.03 * np.abs(R).max())
    # the filter uses it: filterpy's R after a step is this pose's R_k
    kf = KalmanEstimator(np.ones(N_MEAS), np.ones(3), np.ones(5), np.ones(7), 0.01, model="per_cuff",
                         sensor_noise=SIG)
    kf.step(sensor_contributions(J, F), J)
    np.testing.assert_array_equal(kf.filter.R, R)
    assert kf.r_model == "sensor" and not kf.converged


def test_per_cuff_sensor_r_is_filterpys_recursion():
    from filterpy.kalman import KalmanFilter

    rng = np.random.default_rng(7)
    q, dt = rng.uniform(0.1, 50.0, N_MEAS), 0.01
    kf = KalmanEstimator(q, np.ones(3), np.ones(5), np.ones(7), dt, model="per_cuff", sensor_noise=SIG)
    fp = KalmanFilter(dim_x=N_MEAS, dim_z=N_MEAS)
    fp.F, fp.H, fp.Q, fp.P, fp.x = np.eye(N_MEAS), np.eye(N_MEAS), dt * np.diag(q), dt * np.diag(q), np.zeros((15, 1))
    for _ in range(60):
        J, F = random_jacobians(rng), random_wrenches(rng, scale=3.0)
        g = kf.step(sensor_contributions(J, F), J)
        fp.R = sensor_noise_covariance(J, SIG)
        fp.predict()
        fp.update(stacked_z(J, F))
        np.testing.assert_array_equal(kf.x, fp.x[:, 0])
        np.testing.assert_array_equal(kf.P, fp.P)
        np.testing.assert_allclose(g, np.array([fp.x[[j, 3 + j, 8 + j] if j < 3 else
                                                     ([3 + j, 8 + j] if j < 5 else [8 + j]), 0].sum()
                                                for j in range(7)]), rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(kf.innovation, fp.y[:, 0])
        np.testing.assert_array_equal(kf.innovation_cov, fp.S)


def test_wrench_model_is_filterpys_recursion_and_maps_through_jt():
    from filterpy.kalman import KalmanFilter

    rng = np.random.default_rng(8)
    q, dt = rng.uniform(0.01, 50.0, N_WRENCH), 0.01
    r = (SIG.ravel()) ** 2
    kf = KalmanEstimator(q, r[:6], r[6:12], r[12:], dt, model="wrench", max_schedule=30)
    fp = KalmanFilter(dim_x=N_WRENCH, dim_z=N_WRENCH)
    fp.F, fp.H, fp.Q, fp.R = np.eye(N_WRENCH), np.eye(N_WRENCH), dt * np.diag(q), np.diag(r)
    fp.P, fp.x = dt * np.diag(q), np.zeros((N_WRENCH, 1))
    for _ in range(80):  # past the 30 precomputed steps (then filterpy online until converged)
        J, F = random_jacobians(rng), random_wrenches(rng, scale=3.0)
        kf.input_buffer[:] = np.stack([F[s] for s in SENSORS])
        g = kf.step_buffer(J)
        fp.predict()
        fp.update(np.concatenate([F[s] for s in SENSORS]))
        np.testing.assert_allclose(kf.x, fp.x[:, 0], rtol=0, atol=1e-12)
        xs = {s: fp.x[6 * i:6 * i + 6, 0] for i, s in enumerate(SENSORS)}
        np.testing.assert_allclose(g, sum(sensor_contributions(J, xs).values()), rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="Jacobians"):
        kf.step_buffer()


def test_config_fields_are_validated_naming_the_key():
    cfg = load_config().arm("right")
    assert cfg["estimator.kalman.r_model"] == "diagonal" and cfg["estimator.kalman.q_adapt_tau_s"] == 0.0
    assert kalman_sensor_noise(cfg) is None and kalman_q_adapt(cfg) is None  # shipped: unchanged behaviour
    for changes, key in [
        ({"estimator.kalman.r_model": "sensor"}, "estimator.kalman.r_model"),  # paper model
        ({"estimator.kalman.r_model": "sensors"}, "estimator.kalman.r_model"),
        ({"estimator.kalman.sensor_noise_handle": [0.1] * 5}, "estimator.kalman.sensor_noise_handle"),
        ({"estimator.kalman.sensor_noise_upper": [0.0] * 6}, "estimator.kalman.sensor_noise_upper"),
        ({"estimator.kalman.q_wrench_forearm": [1.0] * 7}, "estimator.kalman.q_wrench_forearm"),
        ({"estimator.kalman.model": "per_cuff", "estimator.kalman.q_adapt_tau_s": 0.5},
         "estimator.kalman.q_adapt_tau_s"),
        ({"estimator.kalman.model": "wrench", "estimator.kalman.q_adapt_bounds": [2.0, 10.0]},
         "estimator.kalman.q_adapt_bounds"),
    ]:
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            cfg.with_changes(changes)
    with pytest.raises(ConfigError, match=r"estimator\.kalman\.sensor_noise_forearm"):
        KalmanEstimator(np.ones(15), np.ones(3), np.ones(5), np.ones(7), 0.01, model="per_cuff",
                        sensor_noise=np.vstack([SIG[0], -SIG[1], SIG[2]]))
    with pytest.raises(ConfigError, match=r"estimator\.kalman\.r_model"):
        KalmanEstimator(np.ones(7), np.ones(3), np.ones(5), np.ones(7), 0.01, sensor_noise=SIG)
    with pytest.raises(ConfigError, match=r"estimator\.kalman\.q_adapt_tau_s"):
        KalmanEstimator(np.ones(15), np.ones(3), np.ones(5), np.ones(7), 0.01, model="per_cuff",
                        q_adapt=(0.5, 0.1, 10.0))
    w = cfg.with_changes({"estimator.kalman.model": "wrench", "estimator.kalman.q_adapt_tau_s": 0.5})
    model, (q, r_u, _r_f, _r_h, _dt) = kalman_args(w)
    assert model == "wrench" and q.shape == (18,)
    np.testing.assert_array_equal(r_u, np.asarray(w["estimator.kalman.sensor_noise_upper"]) ** 2)
    assert kalman_q_adapt(w) == (0.5, 0.1, 10.0)


def _samples(n: int, seed: int) -> list[SensorSample]:
    rng = np.random.default_rng(seed)
    q0 = start_posture("right")
    out = []
    for k in range(n):
        q = q0 + 0.2 * np.sin(0.02 * k + np.arange(7))
        burst = 20.0 if 40 <= k < 45 else 1.0  # a push: the adaptive Q must stay bounded
        wr = {s: burst * np.array([3.0, -2.0, 5.0, 0.2, 0.1, -0.1]) * np.sin(0.05 * k + i)
              + SIG[i] * rng.standard_normal(6) for i, s in enumerate(SENSORS)}
        out.append(SensorSample(arm="right", seq=k, t_ns=k * 10_000_000, q=q, dq=np.zeros(7), wrench=wr,
                                flags={s: 0 for s in SENSORS}))
    return out


@pytest.mark.parametrize("changes", [
    {"estimator.kalman.model": "per_cuff", "estimator.kalman.r_model": "sensor"},
    {"estimator.kalman.model": "wrench"},
    {"estimator.kalman.model": "wrench", "estimator.kalman.q_adapt_tau_s": 0.3},
])
def test_live_estimator_and_offline_filter_are_bit_exact(changes):
    """The live service's core (Estimator.step on SensorSamples, pinocchio's fast path) and the offline
    tools' filter (KalmanEstimator on the same wrenches/contributions and the model's Jacobians) give the
    same Γ̂ bits: tuning, checks and replays run the filter that runs live."""
    sig = {f"estimator.kalman.sensor_noise_{s}": SIG[i].tolist() for i, s in enumerate(SENSORS)}
    cfg = load_config().arm("right").with_changes({"estimator.scheme": "B", **sig, **changes})
    model = ArmModel.load("right")
    est = Estimator(cfg, model)
    m, args = kalman_args(cfg)
    off = KalmanEstimator(*args, model=m, sensor_noise=kalman_sensor_noise(cfg), q_adapt=kalman_q_adapt(cfg))
    for smp in _samples(120, 3):
        live = est.step(smp).gamma
        J = model.sensor_jacobians(smp.q)
        if m == "wrench":
            off.input_buffer[:] = np.stack([smp.wrench[s] for s in SENSORS])
            g = off.step_buffer(J)
        else:
            g = off.step(sensor_contributions(J, smp.wrench), J)
        assert live.tobytes() == g.tobytes()
    if kalman_q_adapt(cfg) is not None:
        lo, hi = cfg["estimator.kalman.q_adapt_bounds"]
        q = args[0]
        assert np.all(off.q_current >= lo * q * (1 - 1e-12)) and np.all(off.q_current <= hi * q * (1 + 1e-12))


def test_adaptive_q_is_bounded_deterministic_and_resets():
    rng = np.random.default_rng(11)
    q = np.full(N_WRENCH, 2.0)
    r = SIG.ravel() ** 2

    def run() -> tuple[np.ndarray, np.ndarray]:
        kf = KalmanEstimator(q, r[:6], r[6:12], r[12:], 0.01, model="wrench", q_adapt=(0.2, 0.5, 4.0))
        J = random_jacobians(np.random.default_rng(1))
        g, qs = [], []
        data = np.random.default_rng(2)
        for k in range(300):
            kf.input_buffer[:] = (1e3 if 100 <= k < 110 else 1.0) * data.standard_normal((3, 6))
            g.append(kf.step_buffer(J))
            qs.append(kf.q_current)
        return np.array(g), np.array(qs)

    g1, q1 = run()
    g2, q2 = run()
    assert g1.tobytes() == g2.tobytes()
    assert q1.min() >= 0.5 * 2.0 * (1 - 1e-12) and q1.max() <= 4.0 * 2.0 * (1 + 1e-12)
    assert q1.max() > 2.0 * 3.9 and q1.min() < 2.0 * 0.6  # it does adapt, both ways, within the bounds
    assert np.isfinite(g1).all()
    del rng


def test_apply_config_switches_the_noise_model():
    cfg = load_config().arm("right").with_changes({"estimator.kalman.model": "per_cuff"})
    model = ArmModel.load("right")
    est = Estimator(cfg, model)
    for smp in _samples(10, 1):
        est.step(smp)
    sensor = cfg.with_changes({"estimator.kalman.r_model": "sensor"})
    est.apply_config(sensor)
    assert est.kalman.r_model == "sensor" and est.kalman.steps == 0  # another model: from eq. 13
    for smp in _samples(5, 2):
        est.step(smp)
    x, P = est.kalman.x, est.kalman.P
    est.apply_config(sensor.with_changes({"estimator.kalman.sensor_noise_handle": [0.2] * 3 + [0.01] * 3}))
    assert est.kalman.r_model == "sensor"
    np.testing.assert_array_equal(est.kalman.x, x)  # a noise change is bumpless
    np.testing.assert_array_equal(est.kalman.P, P)
    np.testing.assert_array_equal(est.kalman.sensor_noise[2], [0.2] * 3 + [0.01] * 3)
    wrench = cfg.with_changes({"estimator.kalman.model": "wrench"})
    est.apply_config(wrench)
    assert est.kalman.model == "wrench"
    outs = [est.step(smp) for smp in _samples(5, 3)]
    assert all(np.isfinite(o.gamma).all() for o in outs)
    C = est.contributions(outs[-1] and _samples(1, 3)[0].q, _samples(1, 3)[0].wrench)
    assert C.shape == (3, 7) and C is not est.kalman.input_buffer  # scheme A's contributions stay (3, 7)
