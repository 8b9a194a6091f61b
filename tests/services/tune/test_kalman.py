"""exo tune kalman: ALS recovers known noise covariances; the CLI's errors; determinism."""

from __future__ import annotations

import json

import numpy as np
import pytest

from exo_runtime.cli import main as exo_main
from exo_ul8 import SENSORS, keys
from exo_ul8.messages import FLAG_SATURATED, SensorSample
from exo_ul8.protocol import start_posture
from services.estimator.core import H_MEAS, N_MEAS
from services.recorder.writer import TrialWriter
from services.tune.als import LinearModel, als
from services.tune.kalman import (
    MIN_USABLE_S,
    TuningError,
    channel_model,
    paper_model,
    tune_kalman,
    white_noise_variance,
)

DT = 0.01


def test_als_recovers_q_and_r_of_the_paper_model():
    rng = np.random.default_rng(3)
    q = rng.uniform(0.5, 2.0, 7)
    r = rng.uniform(0.01, 0.05, N_MEAS)
    n = 8000
    x = np.cumsum(np.sqrt(DT * q) * rng.standard_normal((n, 7)), axis=0)
    y = x @ H_MEAS.T + np.sqrt(r) * rng.standard_normal((n, N_MEAS))
    res = als(paper_model(DT), [y], np.concatenate((np.full(7, 400.0), np.full(N_MEAS, 4.0))), lags=10)
    assert np.all(np.abs(res.theta[:7] / q - 1) < 0.2), res.theta[:7] / q
    ratio_r = res.theta[7:] / r
    assert np.median(np.abs(ratio_r - 1)) < 0.1 and np.all(np.abs(ratio_r - 1) < 0.4), ratio_r


def test_channel_als_separates_white_noise_from_a_smooth_signal():
    rng = np.random.default_rng(5)
    t = np.arange(4000) * DT
    signal = 0.3 * np.sin(2 * np.pi * 0.4 * t) + 0.1 * np.sin(2 * np.pi * 1.3 * t + 1.0)
    r = 0.002
    y = (signal + np.sqrt(r) * rng.standard_normal(t.size))[:, None]
    res = als(channel_model(DT), [y], np.array([1.0, 0.01]), lags=10)
    assert abs(res.theta[1] / r - 1) < 0.15


def test_tuning_is_deterministic():
    rng = np.random.default_rng(9)
    z = np.cumsum(0.01 * rng.standard_normal((2500, N_MEAS)), axis=0) + 0.05 * rng.standard_normal((2500, N_MEAS))
    a = tune_kalman([z], DT, np.full(7, 400.0), np.full(N_MEAS, 4.0))
    b = tune_kalman([z.copy()], DT, np.full(7, 400.0), np.full(N_MEAS, 4.0))
    assert np.array_equal(a.q, b.q) and np.array_equal(a.r, b.r) and a.toml() == b.toml()


def test_white_noise_is_separated_from_tremor():
    """The per-channel fit counts a 10 Hz tremor-like component as signal, not as sensor noise."""
    rng = np.random.default_rng(6)
    t = np.arange(6000) * DT
    phase = np.cumsum(2 * np.pi * 10.0 * DT + 0.2 * rng.standard_normal(t.size))
    signal = 0.3 * np.sin(2 * np.pi * 0.4 * t) + 0.03 * np.sin(phase)
    r = 0.0005
    y = signal + np.sqrt(r) * rng.standard_normal(t.size)
    assert abs(white_noise_variance([y[:3000], y[3000:]]) / r - 1) < 0.15


def test_too_short_names_how_much_is_needed():
    z = np.random.default_rng(0).standard_normal((500, N_MEAS))
    with pytest.raises(TuningError, match=f"at least {MIN_USABLE_S:g} s"):
        tune_kalman([z], DT, np.full(7, 400.0), np.full(N_MEAS, 4.0))


def test_linear_model_rejects_nothing_silently():
    m = LinearModel(np.eye(1), np.eye(1), (np.eye(1),), (np.eye(1),))
    assert m.n_params == 2


# ------------------------------------------------------------------------------------------ CLI
SIG = 0.15 * np.array([1, 1, 1, 0.05, 0.05, 0.05])  # the simulator's default sensor noise (sim.sensor_noise)


def _recording(path, seconds: float, flags: int = 0, sensors: bool = True, seed: int = 1, arm: str = "right") -> None:
    """Synthetic recording: the start posture, smooth cuff wrenches plus white noise of the simulator's
    default level (so the injected noise the tuner computes from the default config is the truth)."""
    rng = np.random.default_rng(seed)
    n = int(seconds / DT)
    q = start_posture(arm)
    with TrialWriter(path, transforms=False) as w:
        for k in range(n):
            t = k * DT
            wrench = {}
            for i, s in enumerate(SENSORS):
                smooth = np.array([2.0, -1.0, 3.0, 0.1, 0.05, -0.1]) * np.sin(2 * np.pi * (0.3 + 0.1 * i) * t + i)
                wrench[s] = smooth + SIG * rng.standard_normal(6)
            msg = SensorSample(arm=arm, seq=k, t_ns=int(t * 1e9), q=q, dq=np.zeros(7), wrench=wrench,
                               flags={s: flags for s in SENSORS})
            key = keys.sensors(arm) if sensors else f"exo/{arm}/other"
            w.write_sample(key, msg.encode(), 1_000_000_000 + int(t * 1e9), msg.t_ns)


def _run(capsys, *argv) -> tuple[int, str, str]:
    rc = exo_main(["tune", "kalman", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _snippet_run(tmp_path, capsys, rec, *argv) -> tuple[dict, object]:
    """``exo tune kalman REC ARGV --json --out F.toml``: its JSON, and the snippet loaded as the right arm's config."""
    import tomllib

    from exo_ul8.config import parse_config

    out_toml = tmp_path / "snippet.toml"
    rc, out, err = _run(capsys, str(rec), *argv, "--json", "--out", str(out_toml))
    assert rc == 0, err
    return json.loads(out), parse_config(tomllib.loads(out_toml.read_text()), str(out_toml)).arm("right")


def test_cli_recovers_the_injected_noise_and_is_deterministic(tmp_path, capsys):
    rec = tmp_path / "rec.mcap"
    _recording(rec, 24.0)
    rc, out, err = _run(capsys, str(rec), "--json", "--out", str(tmp_path / "k.toml"))
    assert rc == 0, err
    d = json.loads(out)
    ratio = np.array(d["r_sensor_over_injected"])
    assert np.all(np.abs(ratio - 1) < 0.25), ratio
    toml = (tmp_path / "k.toml").read_text()
    assert toml.startswith("[estimator.kalman]") and "r_handle = [" in toml


def test_cli_without_sensor_samples(tmp_path, capsys):
    rec = tmp_path / "none.mcap"
    _recording(rec, 1.0, sensors=False)
    rc, _, err = _run(capsys, str(rec))
    assert rc == 2 and "no valid sensor samples" in err


def test_cli_flagged_only(tmp_path, capsys):
    rec = tmp_path / "flagged.mcap"
    _recording(rec, 3.0, flags=FLAG_SATURATED)
    rc, _, err = _run(capsys, str(rec))
    assert rc == 2 and "flagged" in err and "nothing to identify" in err


def test_cli_too_short(tmp_path, capsys):
    rec = tmp_path / "short.mcap"
    _recording(rec, 5.0)
    rc, _, err = _run(capsys, str(rec))
    assert rc == 2 and "at least" in err and "samples at 100 Hz" in err


def test_cli_missing_file(tmp_path, capsys):
    rc, _, err = _run(capsys, str(tmp_path / "missing.mcap"))
    assert rc == 2 and "missing.mcap" in err


# ------------------------------------------------------------------------------------------ per_cuff
def test_per_cuff_recovers_q_and_r_of_15_random_walks():
    from services.tune.kalman import tune_per_cuff

    rng = np.random.default_rng(12)
    # per-step signal variance at most the noise (Δt q / r <= 1), as in a recording (0.02-1)
    r = rng.uniform(1e-3, 5e-3, N_MEAS)
    q = r / DT * rng.uniform(0.05, 1.0, N_MEAS)
    n = 9000
    x = np.cumsum(np.sqrt(DT * q) * rng.standard_normal((n, N_MEAS)), axis=0)
    z = x + np.sqrt(r) * rng.standard_normal((n, N_MEAS))
    t = tune_per_cuff([z[:4500], z[4500:]], DT, np.full(N_MEAS, 400.0), np.full(N_MEAS, 4.0))
    assert t.model == "per_cuff" and t.q.shape == (N_MEAS,)
    # the sensor-noise fit assumes a smooth signal; a random walk's white increments bias it up a little
    assert np.all(np.abs(t.r / r - 1) < 0.25), t.r / r
    assert np.all(np.abs(t.q / q - 1) < 0.35), t.q / q
    # the model is right here: the tuned filter is consistent and its channels uncorrelated
    assert t.after.consistent and t.after.nis_inside >= 0.9 and abs(t.after.nis_mean_per_dof - 1) < 0.03
    assert t.after.max_abs_cross_corr < 0.1 and t.after.nis_inside_channel > 0.9
    assert abs(t.after.nis_ceiling - 0.95) < 0.02  # uncorrelated channels: only the 5 % of the test itself
    assert not t.before.consistent
    again = tune_per_cuff([z[:4500].copy(), z[4500:].copy()], DT, np.full(N_MEAS, 400.0), np.full(N_MEAS, 4.0))
    assert np.array_equal(again.q, t.q) and again.toml() == t.toml()


def test_nis_ceiling_of_correlated_channels():
    """Channels sharing one noise source: each is consistent on its own, the 15-channel NIS sum is not,
    and the ceiling the cross-correlation sets is below 90 %."""
    from services.tune.kalman import check_filter

    rng = np.random.default_rng(4)
    n = 6000
    common = rng.standard_normal((n, 1))
    noise = 0.05 * (0.8 * common + 0.6 * rng.standard_normal((n, N_MEAS)))
    c = check_filter([noise], np.full(N_MEAS, 1e-6), np.full(N_MEAS, 0.05 ** 2), DT, "per_cuff")
    assert c.max_abs_cross_corr > 0.5 and c.nis_inside_channel > 0.85
    assert c.nis_ceiling < 0.7 and c.nis_inside < 0.7 and abs(c.nis_inside - c.nis_ceiling) < 0.15


def test_per_cuff_snippet_loads_as_config():
    from exo_ul8.config import parse_config
    from services.estimator.core import kalman_args
    from services.tune.kalman import tune_per_cuff

    rng = np.random.default_rng(2)
    z = np.cumsum(0.01 * rng.standard_normal((2500, N_MEAS)), axis=0) + 0.05 * rng.standard_normal((2500, N_MEAS))
    t = tune_per_cuff([z], DT, np.full(N_MEAS, 400.0), np.full(N_MEAS, 4.0))
    import tomllib

    cfg = parse_config(tomllib.loads(t.toml()), "snippet").arm("right")
    model, (q, r_u, r_f, r_h, _dt) = kalman_args(cfg)
    assert model == "per_cuff"
    np.testing.assert_allclose(q, t.q, rtol=1e-5)
    np.testing.assert_allclose(np.concatenate((r_u, r_f, r_h)), t.r, rtol=1e-5)
    paper = parse_config(tomllib.loads(tune_kalman([z], DT, np.full(7, 400.0), np.full(N_MEAS, 4.0)).toml()),
                         "snippet").arm("right")
    assert paper["estimator.kalman.model"] == "paper"


def test_cli_per_cuff_recovers_the_injected_noise_and_writes_a_loadable_snippet(tmp_path, capsys):
    rec = tmp_path / "rec.mcap"
    _recording(rec, 24.0)
    d, cfg = _snippet_run(tmp_path, capsys, rec, "--model", "per_cuff")
    assert d["model"] == "per_cuff" and set(d["q"]) == {"upper", "forearm", "handle"}
    ratio = np.array(d["r_sensor_over_injected"])
    assert np.all(np.abs(ratio - 1) < 0.25), ratio
    assert cfg["estimator.kalman.model"] == "per_cuff"
    np.testing.assert_allclose(cfg["estimator.kalman.q_handle"], d["q"]["handle"], rtol=1e-5)


def test_cli_paper_model_says_when_it_does_not_fit(tmp_path, capsys):
    rec = tmp_path / "rec.mcap"
    _recording(rec, 24.0)
    rc, _out, err = _run(capsys, str(rec))
    assert rc == 0, err
    assert "does not fit" in err and "--model per_cuff" in err


def test_cli_rejects_an_unknown_model(tmp_path, capsys):
    rec = tmp_path / "rec.mcap"
    _recording(rec, 1.0)
    with pytest.raises(SystemExit) as e:
        exo_main(["tune", "kalman", str(rec), "--model", "cuffs"])
    assert e.value.code == 2 and "per_cuff" in capsys.readouterr().err


# ------------------------------------------------------------------ sensor-space noise (wrench model, r_model sensor)
def _poses_and_jacobians(n: int) -> np.ndarray:
    """(n, 3, 6, 7) sensor Jacobians along a slow reach around the start posture (the model's, at 40 poses
    held 1/40 of the time each: the Jacobians vary with the pose as in a trial)."""
    from exo_ul8.model import ArmModel

    model = ArmModel.load("right")
    q0 = start_posture("right")
    poses = [q0 + 0.15 * np.sin(0.3 * k + np.arange(7)) for k in range(40)]
    Js = np.array([[model.sensor_jacobians(q)[s] for s in SENSORS] for q in poses])
    return Js[np.minimum(np.arange(n) * 40 // n, 39)]


def _smooth_wrenches(rng: np.random.Generator, n: int, sigma: np.ndarray) -> np.ndarray:
    t = np.arange(n) * DT
    amp = np.array([2.0, -1.0, 3.0, 0.1, 0.05, -0.1])
    smooth = np.stack([amp * np.sin(2 * np.pi * (0.3 + 0.1 * i) * t[:, None] + i + np.arange(6)) for i in range(3)],
                      axis=1)
    return smooth + sigma[None] * rng.standard_normal((n, 3, 6))


def test_wrench_tuning_recovers_a_known_sensor_noise_per_axis_and_through_jt():
    from services.tune.kalman import mapped_noise, tune_wrench

    rng = np.random.default_rng(21)
    sigma = np.array([[0.1, 0.2, 0.15, 0.01, 0.005, 0.008], [0.3, 0.1, 0.2, 0.02, 0.01, 0.004],
                      [0.15, 0.15, 0.4, 0.006, 0.012, 0.009]])
    n = 2400
    w, jac = _smooth_wrenches(rng, n, sigma), _poses_and_jacobians(n)
    t = tune_wrench([w], [jac], DT, np.full(18, 100.0), np.full((3, 6), 0.15))
    assert np.all(np.abs(t.sigma / sigma - 1) < 0.1), t.sigma / sigma
    truth = mapped_noise(jac, sigma)
    assert np.all(np.abs(t.r_mapped / truth - 1) < 0.2), t.r_mapped / truth
    assert t.after.nis_mean_per_dof == pytest.approx(1.0, abs=0.1)
    assert "model = \"wrench\"" in t.toml() and "sensor_noise_handle = [" in t.toml()
    t2 = tune_wrench([w.copy()], [jac], DT, np.full(18, 100.0), np.full((3, 6), 0.15))
    assert t2.toml() == t.toml()  # deterministic


def test_cli_wrench_recovers_the_injected_noise(tmp_path, capsys):
    rec = tmp_path / "rec.mcap"
    _recording(rec, 21.0)
    d, cfg = _snippet_run(tmp_path, capsys, rec, "--model", "wrench", "--q-adapt-tau", "0.5")
    assert np.all(np.abs(np.array(d["sensor_noise_over_injected"]) - 1) < 0.25), d["sensor_noise_over_injected"]
    assert np.all(np.abs(np.array(d["r_mapped_over_injected"]) - 1) < 0.25), d["r_mapped_over_injected"]
    assert d["after_adaptive"]["n_windows"] > 0 and d["q_adapt"] == [0.5, 0.1, 10.0]
    assert cfg["estimator.kalman.model"] == "wrench" and cfg["estimator.kalman.q_adapt_tau_s"] == 0.5


def test_cli_per_cuff_sensor_r_writes_a_loadable_snippet(tmp_path, capsys):
    import tomllib

    from exo_ul8.config import parse_config

    rec = tmp_path / "rec.mcap"
    _recording(rec, 21.0)
    rc, out, err = _run(capsys, str(rec), "--model", "per_cuff", "--r-model", "sensor")
    assert rc == 0, err
    assert "tuned/inj" in err and 'r_model = "sensor"' in out
    cfg = parse_config(tomllib.loads(out[out.index("[estimator.kalman]"):]), "stdout").arm("right")
    assert cfg["estimator.kalman.r_model"] == "sensor"


def test_cli_sensor_options_need_their_model(tmp_path, capsys):
    rec = tmp_path / "rec.mcap"
    _recording(rec, 1.0)
    rc, _out, err = _run(capsys, str(rec), "--r-model", "sensor")
    assert rc == 2 and "--model per_cuff" in err
    rc, _out, err = _run(capsys, str(rec), "--model", "per_cuff", "--q-adapt-tau", "0.5")
    assert rc == 2 and "--model wrench" in err


# ------------------------------------------------------------------ the constant-rate wrench model (wrench_order 2)
#: the synthetic truth: the rate derivative's spectral density per axis (N^2/s^3, (N·m)^2/s^3)
Q_RATE = np.array([[800.0, 2000.0, 400.0, 2.0, 5.0, 1.0], [1500.0, 600.0, 3000.0, 4.0, 1.5, 8.0],
                   [300.0, 1000.0, 2500.0, 0.8, 3.0, 6.0]])
SIGMA_RATE = np.array([[0.1, 0.2, 0.15, 0.01, 0.005, 0.008], [0.3, 0.1, 0.2, 0.02, 0.01, 0.004],
                       [0.15, 0.15, 0.4, 0.006, 0.012, 0.009]])


def _integrated_random_walk(rng: np.random.Generator, n: int, q_rate: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """(n, 3, 6) wrenches: per axis the exact discrete constant-rate model (state [F, dF/dt] driven by
    N(0, q [[Δt^3/3, Δt^2/2], [Δt^2/2, Δt]])) plus white noise of std ``sigma``."""
    Q1 = np.array([[DT ** 3 / 3, DT ** 2 / 2], [DT ** 2 / 2, DT]])
    L = np.linalg.cholesky(Q1)
    w = rng.standard_normal((n, 2, 18)) * np.sqrt(q_rate.ravel())
    x = np.zeros((2, 18))
    out = np.empty((n, 18))
    for k in range(n):
        x = np.array([x[0] + DT * x[1], x[1]]) + L @ w[k]
        out[k] = x[0]
    return (out + sigma.ravel() * rng.standard_normal((n, 18))).reshape(n, 3, 6)


def test_order_2_tuning_recovers_q_rate_and_r_of_a_known_integrated_random_walk():
    """On the model's own data (an integrated random walk per axis + white noise, 120 s) the tuner
    recovers σ per axis within 10 % and q_rate within 30 % (this seed: σ 0.98-1.03, q_rate 0.73-1.30;
    seeds 1-3: σ 0.97-1.03, q_rate 0.83-1.65: the lag-0 equation pins q_rate loosely on an axis whose
    rate adds little to the innovations against r), the tuned filter's mean NIS is 1 and 97 % of its
    windows are inside (the random walk's: 13 %); deterministic."""
    from services.tune.kalman import tune_wrench

    rng = np.random.default_rng(31)
    n = 12000
    w = _integrated_random_walk(rng, n, Q_RATE, SIGMA_RATE)
    jac = _poses_and_jacobians(n)
    t = tune_wrench([w], [jac], DT, np.full(18, 1000.0), np.full((3, 6), 0.15), order=2)
    assert t.order == 2 and t.q_order1 is not None and t.after_order1 is not None
    assert np.all(np.abs(t.sigma / SIGMA_RATE - 1) < 0.1), t.sigma / SIGMA_RATE
    ratio = t.q.reshape(3, 6) / Q_RATE
    assert np.all(np.abs(ratio - 1) < 0.3), ratio
    assert t.after.nis_mean_per_dof == pytest.approx(1.0, abs=0.05)
    assert t.after.nis_inside >= 0.85  # the right model: 95 % expected, one finite sample
    assert t.after.nis_inside > t.after_order1.nis_inside  # and better than the random walk on this data
    snippet = t.toml()
    assert "wrench_order = 2" in snippet and "q_wrench_rate_handle = [" in snippet and "q_wrench_upper" not in snippet
    t2 = tune_wrench([w.copy()], [jac], DT, np.full(18, 1000.0), np.full((3, 6), 0.15), order=2)
    assert t2.toml() == snippet  # deterministic


def test_cli_order_2_writes_a_loadable_snippet_and_refuses_other_models(tmp_path, capsys):
    rec = tmp_path / "rec.mcap"
    _recording(rec, 21.0)
    d, cfg = _snippet_run(tmp_path, capsys, rec, "--model", "wrench", "--order", "2")
    assert d["wrench_order"] == 2 and d["after_order1"]["n_windows"] > 0 and len(d["q_order1"]) == 18
    assert np.all(np.abs(np.array(d["sensor_noise_over_injected"]) - 1) < 0.25)
    assert cfg["estimator.kalman.model"] == "wrench" and cfg["estimator.kalman.wrench_order"] == 2
    np.testing.assert_allclose(np.concatenate([cfg[f"estimator.kalman.q_wrench_rate_{s}"] for s in SENSORS]),
                               d["q"], rtol=1e-5)
    rc, out, err = _run(capsys, str(rec), "--model", "wrench", "--order", "2")
    assert rc == 0 and "q_rate" in err and "order 1" in err, err
    rc, _out, err = _run(capsys, str(rec), "--model", "per_cuff", "--order", "2")
    assert rc == 2 and "--model wrench" in err
    rc, _out, err = _run(capsys, str(rec), "--model", "wrench", "--order", "2", "--q-adapt-tau", "0.5")
    assert rc == 2 and "--order 1" in err


# ------------------------------------------------------------------ the sensor calibration in hold (loop open)
def _feedback(noise: np.ndarray, c: float) -> np.ndarray:
    """The closed loop's copy of the previous sample's noise in the true force: c n[k-1] (0 at k = 0)."""
    out = np.zeros_like(noise)
    out[1:] = c * noise[:-1]
    return out


def test_wrench_noise_from_the_held_calibration_is_not_biased_by_the_loop():
    """In admittance the true force answers the previous sample's noise (c = -0.3 here, the size seen
    at S1's stiff handle): a fit on the armed samples reads more noise; the held calibration (the loop
    open) gives the sensor's own, and is used only when there are at least CALIBRATION_MIN_S of it."""
    from services.tune.kalman import CALIBRATION_MIN_S, tune_wrench

    rng = np.random.default_rng(5)
    sigma = np.full((3, 6), 0.15)
    n = 3000
    noise = sigma[None] * rng.standard_normal((n, 3, 6))
    armed = _smooth_wrenches(rng, n, np.zeros((3, 6))) + noise + _feedback(noise, -0.3)
    jac = _poses_and_jacobians(n)
    held = _smooth_wrenches(np.random.default_rng(6), 600, sigma)  # 6 s held: no feedback
    loop = tune_wrench([armed], [jac], DT, np.full(18, 100.0), sigma)
    assert loop.noise_calibration_s == 0.0 and np.all(loop.sigma / sigma > 1.12), loop.sigma / sigma  # biased
    cal = tune_wrench([armed], [jac], DT, np.full(18, 100.0), sigma, noise_segments=[held])
    assert cal.noise_calibration_s == pytest.approx(6.0)
    assert np.all(np.abs(cal.sigma / sigma - 1) < 0.12), cal.sigma / sigma
    assert "held calibration" in cal.toml() and "armed samples" in loop.toml()
    short = tune_wrench([armed], [jac], DT, np.full(18, 100.0), sigma,
                        noise_segments=[held[: int((CALIBRATION_MIN_S - 0.5) / DT)]])
    assert short.noise_calibration_s == 0.0 and np.array_equal(short.sigma, loop.sigma)  # too little: not used
    with pytest.raises(TuningError, match="calibration segment"):
        tune_wrench([armed], [jac], DT, np.full(18, 100.0), sigma, noise_segments=[np.full((600, 3, 6), np.nan)])


def test_cli_uses_the_recorded_calibration_hold(tmp_path, capsys):
    """A recording as `exo trial` writes it: 6 s held under a "rest" cue, then admittance whose loop
    feeds the noise back; the CLI identifies the noise from the hold and says so; without the cue (a
    hold that is not the calibration) it falls back to the armed samples."""
    from exo_ul8.messages import Cue, JointReference

    def write(path, with_cue: bool) -> None:
        rng = np.random.default_rng(9)
        q = start_posture("right")
        n_hold, n = 600, 3000
        noise = {s: SIG * rng.standard_normal((n, 6)) for s in SENSORS}
        with TrialWriter(path, transforms=False) as w:
            # a valid cue far ahead of the samples' clock with a huge duration: it marks no sample, breaks nothing
            far = Cue(arm="right", seq=10, t_ns=2**62, trial="t", scheme="B", phase="rest", target=0,
                      from_target=0, duration_s=1e300, position=np.zeros(3), subject="S1")
            w.write_sample(keys.CUE, far.encode(), 1_000_000_000, 0)
            if with_cue:
                cue = Cue(arm="right", seq=1, t_ns=0, trial="t", scheme="B", phase="rest", target=0, from_target=0,
                          duration_s=n_hold * DT, position=np.zeros(3), subject="S1")
                w.write_sample(keys.CUE, cue.encode(), 1_000_000_000, 0)
            for k in range(n):
                t = k * DT
                wrench = {}
                for i, s in enumerate(SENSORS):
                    smooth = np.array([2.0, -1.0, 3.0, 0.1, 0.05, -0.1]) * np.sin(2 * np.pi * (0.3 + 0.1 * i) * t + i)
                    fb = -0.3 * noise[s][k - 1] if k > n_hold else 0.0
                    wrench[s] = smooth + noise[s][k] + fb
                t_ns = int(t * 1e9)
                msg = SensorSample(arm="right", seq=k, t_ns=t_ns, q=q, dq=np.zeros(7), wrench=wrench,
                                   flags={s: 0 for s in SENSORS})
                w.write_sample(keys.sensors("right"), msg.encode(), 1_000_000_000 + t_ns, t_ns)
                ref = JointReference(arm="right", seq=k, t_ns=t_ns, scheme="B",
                                     mode="hold" if k < n_hold else "admittance", q_ref=q, dq_ref=np.zeros(7),
                                     limited=np.zeros(7, bool))
                w.write_sample(keys.reference("right"), ref.encode(), 1_000_000_000 + t_ns, t_ns)

    out = {}
    for with_cue in (True, False):
        rec = tmp_path / f"cal{int(with_cue)}.mcap"
        write(rec, with_cue)
        rc, stdout, err = _run(capsys, str(rec), "--model", "wrench", "--json")
        assert rc == 0, err
        out[with_cue] = json.loads(stdout)
    ratio_cal = np.array(out[True]["sensor_noise_over_injected"])
    ratio_loop = np.array(out[False]["sensor_noise_over_injected"])
    assert out[True]["noise_calibration_s"] == pytest.approx(6.0, abs=0.05)
    assert np.all(np.abs(ratio_cal[:, :3] - 1) < 0.12), ratio_cal  # force axes: the sensor's own noise
    assert out[False]["noise_calibration_s"] == 0.0 and np.all(ratio_loop[:, :3] > 1.1), ratio_loop


# ------------------------------------------------------------------ the IMM bank (rest and reach regimes)
def _switching_walk(rng: np.random.Generator, n: int, sigma: np.ndarray) -> np.ndarray:
    """(n, 3, 6) wrenches: random walks whose per-step std switches between rest (0.01 N, 0.0005 N·m) for
    2 s and reaching (10 x that) for 1 s, all axes together, plus white sensor noise ``sigma``."""
    step = np.tile([0.01, 0.01, 0.01, 0.0005, 0.0005, 0.0005], 3)
    moving = (np.arange(n) % 300) >= 200
    scale = np.where(moving, 10.0, 1.0)[:, None] * step[None]
    w = np.cumsum(scale * rng.standard_normal((n, 18)), axis=0)
    return w.reshape(n, 3, 6) + sigma[None] * rng.standard_normal((n, 3, 6))


def test_imm_bank_fits_a_force_that_switches_between_rest_and_reach():
    """One fixed q cannot fit both regimes (its NIS windows fall outside their bounds); the IMM bank chosen
    (the most likely of the consistent ones) is consistent (mean NIS / dof near 1, most windows inside) and
    deterministic."""
    from services.tune.kalman import IMM_CONSISTENT, IMM_P_STAY, IMM_Q_RANGES, IMM_RATES, tune_wrench

    rng = np.random.default_rng(8)
    sigma = np.full((3, 6), 0.1) * np.array([1, 1, 1, 0.05, 0.05, 0.05])
    n = 6000
    w, jac = _switching_walk(rng, n, sigma), _poses_and_jacobians(n)
    t = tune_wrench([w], [jac], DT, np.full(18, 100.0), np.full((3, 6), 0.15), imm_modes=8)
    assert t.imm is not None and t.after_imm is not None
    assert len(t.imm_candidates) == len(IMM_RATES) * len(IMM_Q_RANGES) * len(IMM_P_STAY)
    assert t.after.nis_inside < 0.3, t.after
    # the bank chosen (here the most likely consistent one carries a rate: 61 %; the random-walk bank alone
    # reached 78 %) is far inside where one fixed q is not
    assert t.after_imm.nis_inside >= 0.55, t.after_imm
    assert t.after_imm.nis_mean_per_dof == pytest.approx(1.0, abs=0.05)
    consistent = [c for c in t.imm_candidates if abs(np.log(c[6])) <= np.log1p(IMM_CONSISTENT)]
    assert consistent and all(c[0] == 1 for c in consistent)
    chosen = max(consistent, key=lambda c: c[7])  # the most likely of the consistent banks
    assert t.imm == (8, *chosen[1:6])
    snippet = t.toml()
    assert "imm_modes = 8\n" in snippet and f"imm_p_stay = {t.imm[3]:g}\n" in snippet
    assert f"imm_rate_tau_s = {t.imm[4]:g}\n" in snippet and f"imm_rate_share = {t.imm[5]:g}\n" in snippet
    t2 = tune_wrench([w.copy()], [jac], DT, np.full(18, 100.0), np.full((3, 6), 0.15), imm_modes=8)
    assert t2.toml() == snippet and t2.imm_candidates == t.imm_candidates
    with pytest.raises(TuningError, match="IMM"):
        tune_wrench([w], [jac], DT, np.full(18, 100.0), np.full((3, 6), 0.15), imm_modes=1)


def test_cli_imm_writes_a_loadable_snippet_and_refuses_what_it_cannot_fit(tmp_path, capsys):
    rec = tmp_path / "rec.mcap"
    _recording(rec, 21.0)
    d, cfg = _snippet_run(tmp_path, capsys, rec, "--model", "wrench", "--imm", "4")
    assert d["imm"]["modes"] == 4 and d["after_imm"]["n_windows"] > 0 and len(d["imm_candidates"]) == 21
    assert cfg["estimator.kalman.imm_modes"] == 4
    assert list(cfg["estimator.kalman.imm_q_range"]) == d["imm"]["q_range"]
    assert cfg["estimator.kalman.imm_p_stay"] == d["imm"]["p_stay"]
    assert cfg["estimator.kalman.imm_rate_tau_s"] == d["imm"]["rate_tau_s"]
    assert cfg["estimator.kalman.imm_rate_share"] == d["imm"]["rate_share"]
    rc, _out, err = _run(capsys, str(rec), "--model", "wrench", "--imm", "4")
    assert rc == 0 and "IMM bank of 4 modes" in err and "after, IMM" in err, err
    for argv, says in [(("--model", "per_cuff", "--imm", "4"), "--model wrench"),
                       (("--model", "wrench", "--order", "2", "--imm", "4"), "--order 1"),
                       (("--model", "wrench", "--imm", "4", "--q-adapt-tau", "0.5"), "choose one"),
                       (("--model", "wrench", "--imm", "1"), "[2, 16]"),
                       (("--model", "wrench", "--imm", "99"), "[2, 16]")]:
        rc, _out, err = _run(capsys, str(rec), *argv)
        assert rc == 2 and says in err, (argv, err)


def test_cli_pools_several_recordings_and_refuses_two_arms(tmp_path, capsys):
    a, b, left = tmp_path / "a.mcap", tmp_path / "b.mcap", tmp_path / "left.mcap"
    _recording(a, 21.0, seed=1)
    _recording(b, 21.0, seed=2)
    _recording(left, 21.0, seed=3, arm="left")
    counts = []
    for argv in ([str(a)], [str(b)], [str(a), str(b)]):
        rc, out, err = _run(capsys, *argv, "--model", "wrench", "--json")
        assert rc == 0, err
        counts.append(json.loads(out)["n_samples"])
    assert counts[2] == counts[0] + counts[1] and "from 2 recordings" in err
    d = json.loads(out)
    assert d["n_segments"] >= 2
    assert np.all(np.abs(np.array(d["sensor_noise_over_injected"]) - 1) < 0.2), d["sensor_noise_over_injected"]
    rc, out2, _err = _run(capsys, str(a), str(b), "--model", "wrench", "--json")
    assert rc == 0 and json.loads(out2) == d  # deterministic
    rc, _out, err = _run(capsys, str(a), str(left), "--model", "wrench")
    assert rc == 2 and "pool recordings of one arm" in err and "left.mcap" in err, err


@pytest.mark.parametrize("means, lls, chosen", [
    ([1.005, 0.995, 1.2], [5.0, 9.0, 99.0], 1),  # the most likely of the banks within 1 %
    ([1.015, 1.03, 0.985, 1.2], [5.0, 9.0, 7.0, 99.0], 2),  # none within 1 %: the most likely within 2 %
    ([1.04, 1.3, 0.7], [1.0, 9.0, 9.0], 0),  # none within 2 %: within 5 %
    ([1.3, 0.8, 1.2], [1.0, 2.0, 3.0], 2),  # none within 5 %: the nearest to 1
])
def test_imm_rule_is_the_most_likely_consistent_bank(monkeypatch, means, lls, chosen):
    """select_imm's rule on known (mean NIS / dof, likelihood) per candidate: consistency first (1 %, then
    2 %, then 5 %), likelihood among the consistent, the nearest when none is."""
    from services.tune import kalman as K

    grid = [(float(i), 0.0) for i in range(len(means))]  # one candidate per rate entry (tau = index)
    monkeypatch.setattr(K, "IMM_RATES", tuple((0.0, 0.0) if i == 0 else (0.01 * i, 0.5) for i, _ in enumerate(grid)))
    monkeypatch.setattr(K, "IMM_Q_RANGES", ((0.01, 10.0),))
    monkeypatch.setattr(K, "IMM_P_STAY", (0.97,))
    table = {K.IMM_RATES[i]: (m, ll) for i, (m, ll) in enumerate(zip(means, lls, strict=True))}
    monkeypatch.setattr(K, "imm_fit", lambda segments, q, r, dt, imm: table[(imm[4], imm[5])])
    imm, cands = K.select_imm([np.zeros((10, 18))], np.ones(18), np.ones(18), DT, 6)
    assert imm == (6, 0.01, 10.0, 0.97, *K.IMM_RATES[chosen])
    assert [c[6] for c in cands] == means and [c[7] for c in cands] == lls
