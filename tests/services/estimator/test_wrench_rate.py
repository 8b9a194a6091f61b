"""The constant-rate wrench model (``estimator.kalman.wrench_order = 2``): state [F; dF/dt] per wrench
axis, Q the exact discretisation of a white-noise rate derivative. It is 18 independent 2 x 2 Kalman
filters (checked against a plain per-axis implementation), the config is validated naming the key,
order 1 is unchanged, a step of force overshoots by a bounded amount, the live Estimator and the
offline filter give the same bits."""

from __future__ import annotations

import numpy as np
import pytest

from exo_ul8 import SENSORS
from exo_ul8.config import load_config
from exo_ul8.errors import ConfigError, SafetyError
from exo_ul8.model import ArmModel
from services.estimator.core import (
    N_WRENCH,
    Estimator,
    KalmanEstimator,
    kalman_args,
    kalman_from_config,
    kalman_wrench_order,
    rate_process_noise,
)
from tests.services.estimator.test_core import random_jacobians
from tests.services.estimator.test_sensor_noise import SIG, _samples

DT = 0.01
R = SIG.ravel() ** 2
#: the worst overshoot of the steady-state constant-rate filter on a noise-free step, over q/r from 0.1
#: to 1e9 per s^3 (computed: it rises toward 0.20 as q/r -> 0), and from a reset (eq. 13: x̂ = 0, P = the
#: per-step Q: the gain ramps up, 0.26 at the slowest tunings)
STEP_OVERSHOOT_STEADY = 0.21
STEP_OVERSHOOT_RESET = 0.27


def _rate_filter(q: np.ndarray, r: np.ndarray = R, **kw) -> KalmanEstimator:
    return KalmanEstimator(q, r[:6], r[6:12], r[12:], DT, model="wrench", wrench_order=2, **kw)


def _reference_2x2(q: float, r: float, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One axis as its own 2 x 2 Kalman filter (eq. 13-17, Joseph form): x̂ (N, 2), P (N, 2, 2)."""
    F = np.array([[1.0, DT], [0.0, 1.0]])
    Q = q * np.array([[DT ** 3 / 3, DT ** 2 / 2], [DT ** 2 / 2, DT]])
    H = np.array([[1.0, 0.0]])
    x, P = np.zeros(2), Q.copy()
    xs, Ps = [], []
    for zk in z:
        x, P = F @ x, F @ P @ F.T + Q
        S = float(P[0, 0]) + r
        K = (P @ H.T)[:, 0] / S
        x = x + K * (zk - x[0])
        IKH = np.eye(2) - np.outer(K, H)
        P = IKH @ P @ IKH.T + r * np.outer(K, K)
        xs.append(x.copy())
        Ps.append(P.copy())
    return np.array(xs), np.array(Ps)


def test_rate_process_noise_is_the_exact_discretisation():
    q = np.arange(1.0, 19.0)
    Q = rate_process_noise(q, DT)
    i = 4
    np.testing.assert_array_equal(Q[np.ix_([i, i + 18], [i, i + 18])],
                                  q[i] * np.array([[DT ** 3 / 3, DT ** 2 / 2], [DT ** 2 / 2, DT]]))
    # the exact discretisation: ∫0^Δt e^{At} G q G^T e^{A^T t} dt with A = [[0, 1], [0, 0]], G = [0, 1]
    ts = np.linspace(0.0, DT, 20001)
    integrand = np.array([[[t * t, t], [t, 1.0]] for t in ts])
    np.testing.assert_allclose(q[i] * np.trapezoid(integrand, ts, axis=0), Q[np.ix_([i, i + 18], [i, i + 18])],
                               rtol=1e-6)
    mask = np.zeros((36, 36), bool)
    for a in range(18):
        mask[np.ix_([a, a + 18], [a, a + 18])] = True
    assert not Q[~mask].any()  # no coupling across axes


def test_order_2_is_18_independent_2x2_filters():
    rng = np.random.default_rng(3)
    q = rng.uniform(0.5, 5e4, N_WRENCH)
    kf = _rate_filter(q, max_schedule=40)
    Js = random_jacobians(rng)
    z = np.cumsum(np.cumsum(rng.standard_normal((300, N_WRENCH)), axis=0), axis=0) * 1e-3 \
        + 0.2 * rng.standard_normal((300, N_WRENCH))
    xs, Ps = [], []
    for k in range(300):  # past the 40 precomputed steps: filterpy online until converged, then the cached gain
        kf.input_buffer[:] = z[k].reshape(3, 6)
        g = kf.step_buffer(Js)
        xs.append(kf.x)
        Ps.append(kf.P)
        F = {s: kf.x[6 * i:6 * i + 6] for i, s in enumerate(SENSORS)}
        np.testing.assert_allclose(g, sum(F[s] @ Js[s] for s in SENSORS), rtol=1e-12, atol=1e-12)
    xs, Ps = np.array(xs), np.array(Ps)
    assert kf.converged and xs.shape == (300, 36)
    for a in range(N_WRENCH):
        xr, Pr = _reference_2x2(q[a], R[a], z[:, a])
        np.testing.assert_allclose(xs[:, [a, a + 18]], xr, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(Ps[:, [a, a + 18]][:, :, [a, a + 18]], Pr, rtol=1e-9, atol=1e-14)
    off = np.ones((36, 36), bool)
    for a in range(18):
        off[np.ix_([a, a + 18], [a, a + 18])] = False
    assert not Ps[:, off].any()  # exactly block-diagonal per axis


def test_order_1_is_unchanged():
    """wrench_order 1 (the default) is the random-walk wrench model of before, bit for bit (the 36-state
    path is taken only for order 2); pinned against the former code by comparing digests at the change."""
    rng = np.random.default_rng(5)
    q = rng.uniform(0.1, 50.0, N_WRENCH)
    a = KalmanEstimator(q, R[:6], R[6:12], R[12:], DT, model="wrench", max_schedule=30)
    b = KalmanEstimator(q, R[:6], R[6:12], R[12:], DT, model="wrench", max_schedule=30, wrench_order=1)
    assert a.wrench_order == 1 and a.x.shape == (N_WRENCH,)
    for _ in range(80):
        J = random_jacobians(rng)
        w = rng.standard_normal((3, 6))
        a.input_buffer[:] = w
        b.input_buffer[:] = w
        assert a.step_buffer(J).tobytes() == b.step_buffer(J).tobytes()
        assert a.P.tobytes() == b.P.tobytes()
    cfg = load_config().arm("right").with_changes({"estimator.kalman.model": "wrench"})
    assert cfg["estimator.kalman.wrench_order"] == 1 and kalman_wrench_order(cfg) == 1
    np.testing.assert_array_equal(kalman_args(cfg)[1][0],
                                  np.concatenate([cfg[f"estimator.kalman.q_wrench_{s}"] for s in SENSORS]))


def test_config_is_validated_naming_the_key():
    cfg = load_config().arm("right")
    for changes, key in [
        ({"estimator.kalman.wrench_order": 3}, "estimator.kalman.wrench_order"),
        ({"estimator.kalman.wrench_order": 0}, "estimator.kalman.wrench_order"),
        ({"estimator.kalman.wrench_order": 2}, "estimator.kalman.wrench_order"),  # paper model
        ({"estimator.kalman.model": "per_cuff", "estimator.kalman.wrench_order": 2}, "estimator.kalman.wrench_order"),
        ({"estimator.kalman.model": "wrench", "estimator.kalman.wrench_order": 2,
          "estimator.kalman.q_adapt_tau_s": 0.5}, "estimator.kalman.q_adapt_tau_s"),
        ({"estimator.kalman.q_wrench_rate_handle": [1.0] * 5}, "estimator.kalman.q_wrench_rate_handle"),
        ({"estimator.kalman.q_wrench_rate_upper": [0.0] * 6}, "estimator.kalman.q_wrench_rate_upper"),
        ({"estimator.kalman.q_wrench_rate_forearm": [1e13] * 6}, "estimator.kalman.q_wrench_rate_forearm"),
    ]:
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            cfg.with_changes(changes)
    for kw, key in [
        ({"wrench_order": 3}, "wrench_order"),
        ({"wrench_order": 2, "q_adapt": (0.5, 0.1, 10.0)}, "q_adapt_tau_s"),
    ]:
        with pytest.raises(ConfigError, match=key):
            KalmanEstimator(np.ones(18), R[:6], R[6:12], R[12:], DT, model="wrench", **kw)
    with pytest.raises(ConfigError, match="wrench_order"):
        KalmanEstimator(np.ones(15), np.ones(3), np.ones(5), np.ones(7), DT, model="per_cuff", wrench_order=2)
    with pytest.raises(ConfigError, match=r"estimator\.kalman\.q_wrench_rate_forearm"):
        _rate_filter(np.r_[np.ones(6), -np.ones(6), np.ones(6)])
    w2 = cfg.with_changes({"estimator.kalman.model": "wrench", "estimator.kalman.wrench_order": 2,
                           "estimator.kalman.q_wrench_rate_handle": [7.0] * 6})
    model, (q, *_rest) = kalman_args(w2)
    assert model == "wrench" and kalman_wrench_order(w2) == 2
    np.testing.assert_array_equal(q[12:], [7.0] * 6)  # order 2 reads q_wrench_rate_*
    kf = kalman_from_config(w2)
    assert kf.wrench_order == 2 and kf.x.shape == (36,)


def _step_response(q: np.ndarray, r: np.ndarray, from_reset: bool, Js: dict, amp: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """x̂_F (N, 18) and Γ̂ (N, 7) for a noise-free step of the wrenches from 0 to ``amp`` (3, 6): at the
    filter's steady state (after 3000 samples of 0) or right after a reset."""
    kf = _rate_filter(q, r)
    if not from_reset:
        kf.input_buffer[:] = 0.0
        for _ in range(3000):
            kf.step_buffer(Js)
        assert kf.converged
    xs, gs = [], []
    kf.input_buffer[:] = amp
    for _ in range(3000):
        gs.append(kf.step_buffer(Js))
        xs.append(kf.x[:18])
    return np.array(xs), np.array(gs)


@pytest.mark.parametrize("from_reset", [False, True])
def test_a_step_of_force_overshoots_by_a_bounded_amount(from_reset):
    """Safety: Γ̂ feeds the admittance. A constant-rate (type-2) filter overshoots a step; its overshoot is
    bounded (per axis <= 21 % at steady state, <= 27 % after a reset, over q/r of 0.1..1e9 per s^3) and it settles
    on the step: Γ̂_j stays within 1 + overshoot of Σ_i |J_ij ΔF_i|, and ends at J^T ΔF."""
    rng = np.random.default_rng(12)
    Js = random_jacobians(rng)
    amp = rng.uniform(-20.0, 20.0, (3, 6))
    Jw = np.vstack([Js[s] for s in SENSORS])
    reach = np.repeat(np.array([[j < n for j in range(7)] for n in (3, 5, 7)], float), 6, axis=0)
    Jw = Jw * reach
    bound = STEP_OVERSHOOT_RESET if from_reset else STEP_OVERSHOOT_STEADY
    for ratio in (1e-1, 1e1, 1e3, 1e5, 1e7, 1e9):
        q = ratio * R * rng.uniform(0.5, 2.0, N_WRENCH)  # a different q per axis
        xs, gs = _step_response(q, R, from_reset, Js, amp)
        rel = xs / amp.ravel()
        assert np.isfinite(gs).all()
        assert rel.max() <= 1.0 + bound, (ratio, rel.max())
        assert rel.min() >= -1e-9 if not from_reset else True  # no undershoot below the start at steady state
        np.testing.assert_allclose(xs[-1], amp.ravel(), rtol=2e-3, atol=1e-9)  # settled (within 30 s)
        env = (np.abs(Jw) * np.abs(amp.ravel())[:, None]).sum(axis=0)
        assert np.all(np.abs(gs) <= (1.0 + bound) * env + 1e-9), ratio
        np.testing.assert_allclose(gs[-1], amp.ravel() @ Jw, rtol=2e-3, atol=1e-6)


def test_finite_for_any_finite_input_and_a_bad_sample_is_refused_before_the_state():
    q = np.full(N_WRENCH, 1e3)
    kf = _rate_filter(q)
    J = random_jacobians(np.random.default_rng(1))
    rng = np.random.default_rng(2)
    for k in range(400):  # alternating extreme finite wrenches (far past any sensor's range)
        kf.input_buffer[:] = (1e12 if k % 7 else -1e12) * rng.standard_normal((3, 6))
        assert np.isfinite(kf.step_buffer(J)).all()
    cfg = load_config().arm("right").with_changes({"estimator.scheme": "B", "estimator.kalman.model": "wrench",
                                                   "estimator.kalman.wrench_order": 2})
    est = Estimator(cfg, ArmModel.load("right"))
    smp = _samples(20, 4)
    for s in smp[:10]:
        est.step(s)
    x, steps = est.kalman.x, est.kalman.steps
    bad = smp[10]
    bad.wrench["upper"][1] = np.nan
    with pytest.raises(SafetyError, match="upper"):
        est.step(bad)
    np.testing.assert_array_equal(est.kalman.x, x)  # refused before touching the filter, as for order 1
    assert est.kalman.steps == steps


def test_live_estimator_and_offline_filter_are_bit_exact_and_switching_order_resets():
    sig = {f"estimator.kalman.sensor_noise_{s}": SIG[i].tolist() for i, s in enumerate(SENSORS)}
    cfg = load_config().arm("right").with_changes({"estimator.scheme": "B", "estimator.kalman.model": "wrench",
                                                   "estimator.kalman.wrench_order": 2, **sig})
    model = ArmModel.load("right")
    est = Estimator(cfg, model)
    m, args = kalman_args(cfg)
    off = KalmanEstimator(*args, model=m, wrench_order=2)
    for smp in _samples(120, 3):
        live = est.step(smp).gamma
        off.input_buffer[:] = np.stack([smp.wrench[s] for s in SENSORS])
        assert live.tobytes() == off.step_buffer(model.sensor_jacobians(smp.q)).tobytes()
    assert est.kalman.converged
    # a live change of the order is another state: a new filter from eq. 13; a change of q is bumpless
    x = est.kalman.x
    est.apply_config(cfg.with_changes({"estimator.kalman.q_wrench_rate_upper": [50.0] * 6}))
    assert est.kalman.wrench_order == 2 and est.kalman.steps == 0
    np.testing.assert_array_equal(est.kalman.x, x)
    est.apply_config(cfg.with_changes({"estimator.kalman.wrench_order": 1}))
    assert est.kalman.wrench_order == 1 and est.kalman.x.shape == (N_WRENCH,) and not est.kalman.x.any()
    assert all(np.isfinite(est.step(s).gamma).all() for s in _samples(5, 6))
