"""The IMM bank of the wrench model (``estimator.kalman.imm_modes``): on one axis it is filterpy's own
``IMMEstimator`` (Blom & Bar-Shalom 1988) to rounding, with and without the rate state; on 18 axes the
random-walk bank's estimates stay inside the range of their measurements (convex combinations only) and the
rate bank's overshoot of a step is bounded, the mode probabilities stay a distribution, the config is
validated naming the key, and the live Estimator runs the same filter as the offline tools."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exo_ul8 import SENSORS
from exo_ul8.config import IMM_MODES_MAX, load_config
from exo_ul8.errors import ConfigError
from exo_ul8.model import ArmModel
from services.estimator.core import Estimator, KalmanEstimator, kalman_from_config, kalman_imm
from services.estimator.imm import WrenchIMM
from tests.services.estimator.test_sensor_noise import SIG, _samples

DT = 0.01
R = SIG.ravel() ** 2
Q = np.concatenate([[100.0, 100.0, 100.0, 1.0, 1.0, 1.0]] * 3)


@pytest.mark.parametrize("tau, share", [(0.0, 0.0), (0.045, 0.6), (0.015, 0.9)])
def test_one_axis_is_filterpys_imm_estimator(tau, share):
    from filterpy.kalman import IMMEstimator, KalmanFilter

    modes, lo, hi, p = 4, 0.01, 10.0, 0.97
    q, r = np.array([30.0]), np.array([0.02])
    bank = WrenchIMM(q, r, DT, modes, (lo, hi), p, tau, share)
    filters = []
    for s in np.geomspace(lo, hi, modes):
        if tau == 0.0:
            f = KalmanFilter(dim_x=1, dim_z=1)
            f.F = f.H = np.eye(1)
            f.Q = np.array([[s * DT * q[0]]])
        else:  # [F, dF/dt]: F += Δt dF/dt, dF/dt *= a; the documented split of s q
            a = np.exp(-DT / tau)
            f = KalmanFilter(dim_x=2, dim_z=1)
            f.F = np.array([[1.0, DT], [0.0, a]])
            f.H = np.array([[1.0, 0.0]])
            f.Q = np.diag([(1 - share) * DT * s * q[0], share * s * q[0] * (1 - a * a) / DT])
        f.R = np.array([[r[0]]])
        f.x = np.zeros((f.dim_x, 1))
        f.P = f.Q.copy()  # eq. 13 in every mode
        filters.append(f)
    M = np.full((modes, modes), (1 - p) / (modes - 1))
    np.fill_diagonal(M, p)
    imm = IMMEstimator(filters, np.full(modes, 1 / modes), M)
    rng = np.random.default_rng(3)
    z = np.concatenate([np.zeros(100), np.linspace(0, 20, 60), np.full(100, 20.0)]) + 0.14 * rng.standard_normal(260)
    for zk in z:
        imm.predict()
        imm.update(np.array([[zk]]))
        bank.step(np.array([zk]))
        np.testing.assert_allclose(bank.x, imm.x[:1, 0], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(bank.mu, imm.mu, rtol=1e-7, atol=1e-12)
        np.testing.assert_allclose(bank.P, imm.P[:1, :1], rtol=1e-8, atol=1e-15)
        if tau:
            np.testing.assert_allclose(bank.rate, imm.x[1:, 0], rtol=1e-8, atol=1e-10)


def test_the_modes_follow_a_reach_within_a_few_samples():
    """At rest the low-q modes carry the probability; a force ramp moves it to the high-q modes within
    ten samples, and back after the ramp."""
    rng = np.random.default_rng(5)
    bank = WrenchIMM(Q / 100.0, R, DT, 10, (0.01, 10.0), 0.97)  # nominal step std 0.1 N: the ramp is ~4x that
    rest = np.zeros((200, 18))
    ramp = np.linspace(0, 1, 40)[:, None] * np.tile([15.0, -10.0, 20.0, 0.5, 0.3, -0.4], 3)[None]
    z = np.concatenate([rest, ramp, np.repeat(ramp[-1:], 200, axis=0)]) + np.sqrt(R) * rng.standard_normal((440, 18))
    bank.reset(z[0])
    mean_scale = []
    for zk in z:
        bank.step(zk)
        mean_scale.append(float(bank.mu @ bank.scales))
    mean_scale = np.array(mean_scale)
    assert mean_scale[150:200].max() < 1.0  # at rest: below the nominal q
    assert mean_scale[210:240].min() > 3.0  # within 10 samples of the ramp's start: well above it
    assert mean_scale[400:440].max() < 1.0  # at rest again


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), modes=st.integers(2, IMM_MODES_MAX),
       lo=st.floats(1e-4, 1.0), ratio=st.floats(1.01, 1e6), p=st.floats(0.5, 0.9999),
       scale=st.sampled_from([1e-3, 1.0, 1e3, 1e12]))
def test_estimates_stay_inside_their_measurements_and_mu_is_a_distribution(seed, modes, lo, ratio, p, scale):
    """Without a rate each axis's estimate is a convex combination of its measurements (and the reset
    state): it never leaves their range, whatever the data (steps, spikes, huge values) or the bank."""
    rng = np.random.default_rng(seed)
    bank = WrenchIMM(Q, R, DT, modes, (lo, lo * ratio), p)
    z = scale * rng.standard_normal((120, 18)) * (rng.random((120, 1)) < 0.3)
    z[60] = scale * 50.0  # a spike on every axis
    x0 = z[0]
    bank.reset(x0)
    lo_z, hi_z = x0.copy(), x0.copy()
    for zk in z:
        x = bank.step(zk)
        lo_z, hi_z = np.minimum(lo_z, zk), np.maximum(hi_z, zk)
        tol = 1e-9 * np.maximum(np.abs(lo_z), np.abs(hi_z)) + 1e-300
        assert np.all(np.isfinite(x)) and np.all(x >= lo_z - tol) and np.all(x <= hi_z + tol)
        assert np.all(bank.mu >= 0) and bank.mu.sum() == pytest.approx(1.0, abs=1e-12)
        assert np.isfinite(bank.log_likelihood)
        S = bank.innovation_cov
        assert np.all(np.isfinite(S)) and np.all(np.diag(S) > 0)


#: the worst overshoot of a noise-free unit step from eq. 13, over rate τ 5 ms-1 s, share 0.1-0.99, q/r
#: 1e-2..1e6 /s, banks up to [1e-4, 1e4] and p_stay 0.5-0.9999, at 100 Hz and 1 kHz (computed: 0.282)
RATE_STEP_OVERSHOOT = 0.30


@pytest.mark.parametrize("tau", [0.005, 0.045, 1.0])
@pytest.mark.parametrize("share", [0.1, 0.6, 0.99])
def test_a_step_of_force_overshoots_by_a_bounded_amount_with_a_rate(tau, share):
    worst = 0.0
    for qr in (1e-2, 1e2, 1e6):
        for lo, hi, p in ((0.003, 30.0, 0.97), (1e-4, 1e4, 0.5), (0.01, 10.0, 0.9999)):
            bank = WrenchIMM(np.full(18, qr), np.ones(18), DT, 10, (lo, hi), p, tau, share)
            bank.reset(np.zeros(18))
            for _ in range(300):
                x = bank.step(np.ones(18))
                assert np.all(np.isfinite(x)) and np.all(x >= -RATE_STEP_OVERSHOOT)
                worst = max(worst, float(x.max()) - 1.0)
    assert worst <= RATE_STEP_OVERSHOOT


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), tau=st.floats(1e-3, 1.0), share=st.floats(1e-3, 0.99),
       p=st.floats(0.5, 0.9999), scale=st.sampled_from([1e-3, 1.0, 1e3, 1e12]))
def test_rate_bank_estimates_stay_finite_and_bounded(seed, tau, share, p, scale):
    """With a rate the estimate can overshoot its measurements, never past twice their largest magnitude,
    and stays finite on any data."""
    rng = np.random.default_rng(seed)
    bank = WrenchIMM(Q, R, DT, 10, (0.003, 30.0), p, tau, share)
    z = scale * rng.standard_normal((150, 18)) * (rng.random((150, 1)) < 0.3)
    z[70] = scale * 50.0
    bank.reset(z[0])
    big = np.abs(z[0])
    for zk in z:
        x = bank.step(zk)
        big = np.maximum(big, np.abs(zk))
        assert np.all(np.isfinite(x)) and np.all(np.isfinite(bank.rate))
        assert np.all(np.abs(x) <= 2.0 * big + 1e-300)
        assert np.all(bank.mu >= 0) and bank.mu.sum() == pytest.approx(1.0, abs=1e-12)


def test_config_is_validated_naming_the_key():
    cfg = load_config().arm("right")
    assert kalman_imm(cfg) is None  # shipped: off
    wrench = {"estimator.kalman.model": "wrench"}
    bad = [
        ({**wrench, "estimator.kalman.imm_modes": 1}, "imm_modes"),
        ({**wrench, "estimator.kalman.imm_modes": IMM_MODES_MAX + 1}, "imm_modes"),
        ({"estimator.kalman.imm_modes": 4}, "imm_modes"),  # the paper model
        ({**wrench, "estimator.kalman.imm_modes": 4, "estimator.kalman.wrench_order": 2}, "imm_modes"),
        ({**wrench, "estimator.kalman.imm_modes": 4, "estimator.kalman.q_adapt_tau_s": 0.5}, "imm_modes"),
        ({**wrench, "estimator.kalman.imm_modes": 4, "estimator.kalman.imm_q_range": [2.0, 1.0]}, "imm_q_range"),
        ({**wrench, "estimator.kalman.imm_modes": 4, "estimator.kalman.imm_p_stay": 1.0}, "imm_p_stay"),
        ({**wrench, "estimator.kalman.imm_modes": 4, "estimator.kalman.imm_p_stay": 0.2}, "imm_p_stay"),
        ({**wrench, "estimator.kalman.imm_modes": 4, "estimator.kalman.imm_rate_tau_s": 0.05}, "imm_rate_share"),
        ({**wrench, "estimator.kalman.imm_modes": 4, "estimator.kalman.imm_rate_share": 0.5}, "imm_rate_share"),
        ({**wrench, "estimator.kalman.imm_modes": 4, "estimator.kalman.imm_rate_tau_s": 2.0,
          "estimator.kalman.imm_rate_share": 0.5}, "imm_rate_tau_s"),
        ({**wrench, "estimator.kalman.imm_modes": 4, "estimator.kalman.imm_rate_tau_s": 0.05,
          "estimator.kalman.imm_rate_share": 1.0}, "imm_rate_share"),
    ]
    for changes, key in bad:
        with pytest.raises(ConfigError, match=key):
            cfg.with_changes(changes)
    for kw, key in [({"model": "paper"}, "imm_modes"), ({"model": "wrench", "wrench_order": 2}, "imm_modes"),
                    ({"model": "wrench", "q_adapt": (0.5, 0.1, 10.0)}, "imm_modes")]:
        q = np.ones(7) if kw["model"] == "paper" else Q
        args = (np.ones(3), np.ones(5), np.ones(7)) if kw["model"] == "paper" else (R[:6], R[6:12], R[12:])
        with pytest.raises(ConfigError, match=key):
            KalmanEstimator(q, *args, DT, imm=(4, 0.01, 10.0, 0.97), **kw)
    for imm, key in [((1, 0.01, 10.0, 0.97), "imm_modes"), ((4, 10.0, 1.0, 0.97), "imm_q_range"),
                     ((4, 0.01, float("inf"), 0.97), "imm_q_range"), ((4, 0.01, 10.0, float("nan")), "imm_p_stay"),
                     ((4, 0.01, 10.0, 0.97, 0.05, 0.0), "imm_rate_share"),
                     ((4, 0.01, 10.0, 0.97, float("nan"), 0.5), "imm_rate_tau_s"),
                     ((4, 0.01, 10.0, 0.97, 0.05, 1.5), "imm_rate_share")]:
        with pytest.raises(ConfigError, match=key):
            KalmanEstimator(Q, R[:6], R[6:12], R[12:], DT, model="wrench", imm=imm)
    ok = cfg.with_changes({**wrench, "estimator.kalman.imm_modes": 6})
    assert kalman_imm(ok) == (6, 0.01, 10.0, 0.97, 0.0, 0.0) and kalman_from_config(ok).imm == kalman_imm(ok)
    rate = ok.with_changes({"estimator.kalman.imm_rate_tau_s": 0.045, "estimator.kalman.imm_rate_share": 0.6})
    assert kalman_from_config(rate).imm == (6, 0.01, 10.0, 0.97, 0.045, 0.6)


def _imm_cfg(**extra):
    sig = {f"estimator.kalman.sensor_noise_{s}": SIG[i].tolist() for i, s in enumerate(SENSORS)}
    return load_config().arm("right").with_changes({"estimator.scheme": "B", "estimator.kalman.model": "wrench",
                                                    "estimator.kalman.imm_modes": 8, **sig, **extra})


@pytest.mark.parametrize("rate", [{}, {"estimator.kalman.imm_rate_tau_s": 0.045,
                                       "estimator.kalman.imm_rate_share": 0.6}])
def test_live_estimator_and_offline_filter_are_bit_exact(rate):
    """Estimator.step on SensorSamples and KalmanEstimator on the same wrenches and Jacobians (the offline
    tools' path) give the same Γ̂ bits, and Γ̂ = Σ_s J_s^T x̂_s of the bank."""
    cfg = _imm_cfg(**rate)
    model = ArmModel.load("right")
    est = Estimator(cfg, model)
    kf = kalman_from_config(cfg)
    for smp in _samples(300, 11):
        g_live = est.step(smp).gamma
        J = model.sensor_jacobians(smp.q)
        kf.input_buffer[:] = np.stack([smp.wrench[s] for s in SENSORS])
        g_off = kf.step_buffer([J[s] for s in SENSORS])
        assert np.array_equal(g_live, g_off)
        bank = kf.imm_bank
        assert bank is not None
        manual = sum(J[s].T @ bank.x[6 * i:6 * i + 6] for i, s in enumerate(SENSORS))
        np.testing.assert_allclose(g_off, manual, rtol=1e-12, atol=1e-12)


def test_apply_config_switches_the_bank_and_retunes_it_bumplessly():
    model = ArmModel.load("right")
    plain = _imm_cfg(**{"estimator.kalman.imm_modes": 0})
    est = Estimator(plain, model)
    samples = _samples(120, 4)
    for smp in samples[:60]:
        est.step(smp)
    assert est.kalman.imm is None
    est.apply_config(_imm_cfg())  # the bank switched on: a new filter from eq. 13
    assert est.kalman.imm == (8, 0.01, 10.0, 0.97, 0.0, 0.0) and est.kalman.steps == 0
    for smp in samples[60:90]:
        est.step(smp)
    x_before, mu_before = est.kalman.x, est.kalman.imm_bank.mu.copy()
    est.apply_config(_imm_cfg(**{"estimator.kalman.q_wrench_handle": [300.0, 300.0, 300.0, 2.0, 2.0, 2.0]}))
    assert np.array_equal(est.kalman.x, x_before)  # bumpless: state and mode probabilities kept
    assert np.array_equal(est.kalman.imm_bank.mu, mu_before)
    assert est.kalman.imm_bank.q[12] == 300.0
    for smp in samples[90:]:
        out = est.step(smp)
        assert np.all(np.isfinite(out.gamma))
    est.apply_config(_imm_cfg(**{"estimator.kalman.imm_p_stay": 0.99}))  # another bank: a new filter
    assert est.kalman.imm == (8, 0.01, 10.0, 0.99, 0.0, 0.0) and est.kalman.steps == 0
    est.apply_config(_imm_cfg(**{"estimator.kalman.imm_rate_tau_s": 0.045, "estimator.kalman.imm_rate_share": 0.6}))
    assert est.kalman.imm == (8, 0.01, 10.0, 0.97, 0.045, 0.6) and est.kalman.steps == 0


@pytest.mark.parametrize("bounds", [
    {},  # the defaults
    {"estimator.kalman.imm_modes": 16, "estimator.kalman.imm_q_range": [1e-4, 1e4],
     "estimator.kalman.imm_p_stay": 0.9999, "estimator.kalman.imm_rate_tau_s": 1.0,
     "estimator.kalman.imm_rate_share": 0.99},  # every imm_* key at its upper bound
    {"estimator.kalman.imm_modes": 2, "estimator.kalman.imm_p_stay": 0.5, "estimator.kalman.imm_rate_tau_s": 1e-9,
     "estimator.kalman.imm_rate_share": 1e-9},  # at (or next to) the lower ones
])
def test_reset_returns_to_a_fresh_filter_and_bounds_stay_finite(bounds):
    """After any history, Estimator.reset() (eq. 13) gives the same bits as a new Estimator, at the config's
    bounds too; a sample whose seq and time jump far ahead is just another sample to the estimator (the
    reference and sensor_io hold on it) and leaves Γ̂ finite."""
    cfg = _imm_cfg(**bounds)
    model = ArmModel.load("right")
    used = Estimator(cfg, model)
    samples = _samples(80, 9)
    for smp in samples:
        used.step(smp)
    far = samples[-1]
    far.seq, far.t_ns = far.seq + 10**9, far.t_ns + 10**18
    assert np.all(np.isfinite(used.step(far).gamma))
    used.reset()
    fresh = Estimator(cfg, model)
    for smp in _samples(40, 10):
        assert np.array_equal(used.step(smp).gamma, fresh.step(smp).gamma)
