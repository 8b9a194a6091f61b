"""exo tune hyper: the parameter space, the constraints, determinism given the seed, resuming from the
state file, recovery of known gains on a synthetic closed loop, the held-out validation over seeds
(the closed loop is replaced by cheap known functions here; the real one is exo_sim.offline, tested
there and in test_hyper_closed_loop below, marked slow)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import services.tune.hyper as H
from exo_ul8.config import load_config
from exo_ul8.errors import ExoError

CFG = load_config().arm("right")
G0 = H.Gains(np.asarray(CFG["estimator.hyper_gains.alpha"], dtype=float), np.asarray(CFG["reference.pd.kd"]),
             float(CFG["reference.pd.filter_hz"]), np.asarray(CFG["reference.pd.kp"], dtype=float))
SPACE = H.Space(G0, pd=True)
#: the known good point of the synthetic closed loop (log factors on the shipped gains)
X_STAR = np.array([0.3, -0.2, 0.25, 0.5, 0.3, 0.2, -1.0, -0.3])


def _coords(g: H.Gains) -> np.ndarray:
    """The log factors of ``g`` on the shipped gains (inverse of Space.gains for the tests)."""
    a, a0 = g.alpha, G0.alpha
    return np.array([math.log(a[0, 1] / a[0, 0] / (a0[0, 1] / a0[0, 0])),
                     math.log(a[0, 2] / a[0, 0] / (a0[0, 2] / a0[0, 0])),
                     math.log(a[3, 2] / a[3, 1] / (a0[3, 2] / a0[3, 1])),
                     math.log(g.kp[0] / G0.kp[0]), math.log(g.kp[3] / G0.kp[3]), math.log(g.kp[5] / G0.kp[5]),
                     math.log(g.kd[0] / G0.kd[0]), math.log(g.filter_hz / G0.filter_hz)])


def _quadratic_loop(calls: list, x_star: np.ndarray = X_STAR):
    """Power is lowest at ``x_star`` (40 % below the shipped gains); error, jerk, targets as shipped,
    slightly better the closer to x_star (so the shipped gains are outside the tightened search bounds
    and the optimum inside them); the subject and seed shift the power a little (common random numbers)."""
    def evaluate(cfg, gains, subject, targets, seed, arm="right", settle_s=2.0):
        calls.append((subject, tuple(targets), seed, settle_s))
        d2 = float(np.sum((_coords(gains) - x_star) ** 2))
        p0 = 100.0 * (1.0 + 0.01 * (seed % 7)) * (1.2 if subject == "S2" else 1.0)
        better = 0.9 + 0.1 * min(d2 / float(np.sum(x_star ** 2)), 1.5)
        return H.Evaluation(power_mw=p0 * (0.6 + 0.4 * d2 / float(np.sum(x_star ** 2))),
                            power_per_sensor_mw={"upper": 1.0, "forearm": 2.0, "handle": 3.0},
                            task_error_m=0.02 * better, touched=len(targets), n_moves=len(targets),
                            jerk_median=10.0 * better, n_hold=0)
    return evaluate


def test_space_origin_is_the_shipped_gains_and_rows_keep_their_sum():
    g = SPACE.gains(np.zeros(SPACE.dim))
    assert np.allclose(g.alpha, G0.alpha) and np.allclose(g.kp, G0.kp) and np.allclose(g.kd, G0.kd)
    assert g.filter_hz == pytest.approx(G0.filter_hz)
    g = SPACE.gains(X_STAR)
    assert np.allclose(g.alpha.sum(axis=1), G0.alpha.sum(axis=1))  # Γ̂ stays a torque estimate
    assert np.all(g.alpha[3:, 0] == 0) and np.all(g.alpha[5:, 1] == 0)  # a sensor cannot feel these
    assert np.allclose(_coords(g), X_STAR)
    # the trust region: at most 2x / half the shipped admittance, kd at most 2x, filter within 1/3..3x
    far = SPACE.gains(np.array([9.0, -9.0, 9.0, 9.0, -9.0, 9.0, 9.0, 9.0]))
    assert np.allclose(far.kp[[0, 5]], 2 * G0.kp[[0, 5]]) and np.allclose(far.kp[3], G0.kp[3] / 2)
    assert np.allclose(far.kd, 2 * G0.kd) and far.filter_hz == pytest.approx(3 * G0.filter_hz)
    assert np.all(far.alpha > 0) == np.all(G0.alpha > 0)
    # without --pd only alpha moves; the admittance factors then scale alpha's rows
    nopd = H.Space(G0, pd=False)
    assert nopd.dim == 6
    g = nopd.gains(X_STAR[:6])
    assert np.array_equal(g.kp, G0.kp) and np.array_equal(g.kd, G0.kd) and g.filter_hz == G0.filter_hz
    assert g.alpha[0].sum() == pytest.approx(G0.alpha[0].sum() * math.exp(0.5))


def test_violations_name_every_broken_constraint():
    ref = H.Evaluation(10.0, {}, 0.010, 4, 4, 5.0, 0)
    assert H.feasible(ref, ref) == (True, "")
    assert "hold" in H.feasible(H.Evaluation(1.0, {}, 0.010, 4, 4, 5.0, 3), ref)[1]
    assert "limit" in H.feasible(H.Evaluation(1.0, {}, 0.010, 4, 4, 5.0, 0, n_limited=2), ref)[1]
    assert "not touched" in H.feasible(H.Evaluation(1.0, {}, 0.010, 3, 4, 5.0, 0), ref)[1]
    assert "task error" in H.feasible(H.Evaluation(1.0, {}, 0.0111, 4, 4, 5.0, 0), ref)[1]
    assert H.feasible(H.Evaluation(1.0, {}, 0.0109, 4, 4, 5.0, 0), ref)[0]
    assert "jerk" in H.feasible(H.Evaluation(1.0, {}, 0.010, 4, 4, 5.01, 0), ref)[1]
    assert len(H.violations(H.Evaluation(1.0, {}, 0.02, 3, 4, 6.0, 1), ref)) == 4
    # the tightened search bounds
    assert H.violations(H.Evaluation(1.0, {}, 0.0106, 4, 4, 5.0, 0), ref, 0.05, 0.05)
    assert not H.violations(H.Evaluation(1.0, {}, 0.0104, 4, 4, 4.7, 0), ref, 0.05, 0.05)
    # a short search block the shipped gains do not finish either: no fewer touched than shipped
    short = H.Evaluation(10.0, {}, 0.010, 3, 4, 5.0, 0)
    assert not H.violations(H.Evaluation(1.0, {}, 0.010, 3, 4, 5.0, 0), short)
    assert H.violations(H.Evaluation(1.0, {}, 0.010, 2, 4, 5.0, 0), short)


def test_synthetic_loop_recovers_the_known_gains_and_validates_on_fresh_seeds(monkeypatch):
    calls: list = []
    monkeypatch.setattr(H, "evaluate", _quadratic_loop(calls))
    res = H.fit_hyper(CFG, ["S1", "S2"], "S3", seed=3, budget=700, repeats=4)
    assert np.allclose(_coords(res["gains"]), X_STAR, atol=0.05), _coords(res["gains"])
    assert res["train_power_ratio"] == pytest.approx(0.6, abs=0.01)
    v = res["validation"]
    assert v["within_constraints"] and v["goal_met"]
    assert v["power_change"]["mean"] == pytest.approx(-0.4, abs=0.01)
    pc = v["power_change"]
    assert pc["n"] == 4 and pc["lo"] <= pc["mean"] <= pc["hi"]
    # training on the short blocks with the training seed only; validation on 8 targets, full settle,
    # seeds the search never saw
    train_seeds = {sd for s, _, sd, _ in calls if s != "S3"}
    ho = [c for c in calls if c[0] == "S3"]
    assert train_seeds == {3}
    assert {sd for _, _, sd, _ in ho} == set(v["seeds"]) and not train_seeds & set(v["seeds"])
    assert all(tg == tuple(range(1, 9)) and st == H.FULL_SETTLE_S for _, tg, _, st in ho)
    # every candidate is reported with its verdict
    assert len(res["history"]) == res["n_candidates"] <= 700
    assert all({"objective", "power_ratio", "feasible", "why", "per_subject"} <= set(c) for c in res["history"])
    assert not res["history"][0]["feasible"] and "jerk" in res["history"][0]["why"]  # shipped: tightened bound


def test_constraints_bound_the_answer_and_limits_are_never_crossed(monkeypatch):
    """Power falls with the shoulder admittance without end; the jerk rises with it and with kd, so
    only a lower kd leaves room below the tightened jerk bound (0.95 x shipped): exp(a) + 0.5 kd/kd0 <=
    1.425, i.e. a <= 0.35; a safety limit latches hold above a = 0.8."""
    def evaluate(cfg, gains, subject, targets, seed, arm="right", settle_s=2.0):
        a, k = math.log(gains.kp[0] / G0.kp[0]), gains.kd[0] / G0.kd[0]
        return H.Evaluation(power_mw=100.0 * math.exp(-a), power_per_sensor_mw={"upper": 1.0},
                            task_error_m=0.02, touched=len(targets), n_moves=len(targets),
                            jerk_median=10.0 * (math.exp(a) + 0.5 * k) / 1.5, n_hold=int(a > 0.8))
    monkeypatch.setattr(H, "evaluate", evaluate)
    res = H.fit_hyper(CFG, ["S1"], "S3", seed=1, budget=150, repeats=2)
    g = res["gains"]
    a = math.log(g.kp[0] / G0.kp[0])
    assert 0.2 < a and math.exp(a) + 0.5 * g.kd[0] / G0.kd[0] <= 1.425 + 1e-9
    for c in res["history"]:  # a hold (safety limit) is a rejection, never an answer
        if c["per_subject"]["S1"]["n_hold"]:
            assert c["objective"] >= H.REJECTED and not c["feasible"]
    assert res["validation"]["hold_cycles_tuned"] == 0 and res["validation"]["within_constraints"]


def test_acceleration_headroom_bounds_the_search(monkeypatch):
    """Power falls with the shoulder admittance a and the peak acceleration rises with a and the filter
    frequency f (log factors): accel = 0.3 exp(a + f). With the headroom bound (default: at most the
    shipped gains' peak) the answer keeps a + f <= 0, so it lowers the filter to buy admittance; with
    the bound off (None) it takes the trust region's admittance at the shipped filter or above. (The
    jerk is lower away from the shipped gains, so only the headroom binds.)"""
    def evaluate(cfg, gains, subject, targets, seed, arm="right", settle_s=2.0):
        a, f = math.log(gains.kp[0] / G0.kp[0]), math.log(gains.filter_hz / G0.filter_hz)
        return H.Evaluation(power_mw=100.0 * math.exp(-a) * (1.0 + 0.05 * f * f), power_per_sensor_mw={"upper": 1.0},
                            task_error_m=0.02, touched=len(targets), n_moves=len(targets),
                            jerk_median=5.0 * (1.0 - 0.1 * min(1.0, 10.0 * (a * a + f * f))), n_hold=0,
                            accel_peak=0.3 * math.exp(a + f))
    monkeypatch.setattr(H, "evaluate", evaluate)
    res = H.fit_hyper(CFG, ["S1"], "S3", seed=1, budget=150, repeats=2)
    g = res["gains"]
    a, f = math.log(g.kp[0] / G0.kp[0]), math.log(g.filter_hz / G0.filter_hz)
    assert a > 0.3 and a + f <= 1e-6, (a, f)
    assert res["validation"]["accel_ratio"]["max"] <= 1.0 + 1e-6
    for c in res["history"]:  # every candidate above the shipped peak is reported as not feasible
        if c["per_subject"]["S1"]["accel_ratio"] > 1.0 + 1e-9:
            assert not c["feasible"] and "peak acceleration" in c["why"]
    free = H.fit_hyper(CFG, ["S1"], "S3", seed=1, budget=150, repeats=2, accel_ratio_max=None)
    a2, f2 = math.log(free["gains"].kp[0] / G0.kp[0]), math.log(free["gains"].filter_hz / G0.filter_hz)
    assert a2 + f2 > 0.3 and free["validation"]["accel_ratio"]["max"] > 1.3


def test_search_is_deterministic_given_the_seed_and_resumes(tmp_path, monkeypatch):
    calls: list = []
    monkeypatch.setattr(H, "evaluate", _quadratic_loop(calls))
    state = tmp_path / "state.json"
    kw = dict(seed=5, budget=25, repeats=2)
    a = H.fit_hyper(CFG, ["S1", "S2"], "S3", state_path=state, **kw)
    n_first = len(calls)
    b = H.fit_hyper(CFG, ["S1", "S2"], "S3", state_path=state, **kw)  # resumed: nothing re-evaluated
    assert len(calls) == n_first
    assert np.array_equal(a["gains"].alpha, b["gains"].alpha) and a["history"] == b["history"]
    # an interrupted run: keep only the first half of the state file, the rest is evaluated again
    d = json.loads(state.read_text())
    keys = list(d["evals"])
    d["evals"] = {k: d["evals"][k] for k in keys[: len(keys) // 2]}
    state.write_text(json.dumps(d))
    calls.clear()
    c = H.fit_hyper(CFG, ["S1", "S2"], "S3", state_path=state, **kw)
    assert 0 < len(calls) < n_first and c["history"] == a["history"]
    # same seed without a state file: same answer; another seed: another path
    calls.clear()
    assert H.fit_hyper(CFG, ["S1", "S2"], "S3", **kw)["history"] == a["history"]
    other = H.fit_hyper(CFG, ["S1", "S2"], "S3", seed=6, budget=25, repeats=2)
    assert other["history"] != a["history"]
    snippet = H.toml_snippet(a["gains"], "test")
    assert "[estimator.hyper_gains]" in snippet and "[reference.pd]" in snippet and "kp = [" in snippet


def test_state_of_another_run_is_refused(tmp_path, monkeypatch):
    monkeypatch.setattr(H, "evaluate", _quadratic_loop([]))
    state = tmp_path / "state.json"
    H.fit_hyper(CFG, ["S1"], "S3", seed=1, budget=2, repeats=1, state_path=state)
    assert json.loads(state.read_text())["meta"]["seed"] == 1
    with pytest.raises(ExoError, match="another run"):
        H.fit_hyper(CFG, ["S1"], "S3", seed=2, budget=2, repeats=1, state_path=state)
    # the same arguments with another config (here the soft joint limit off): its evaluations are not reused
    other = CFG.with_changes({"reference.soft_limit_margin": [0.0] * 7})
    with pytest.raises(ExoError, match="another run"):
        H.fit_hyper(other, ["S1"], "S3", seed=1, budget=2, repeats=1, state_path=state)
    H.fit_hyper(CFG, ["S1"], "S3", seed=1, budget=2, repeats=1, state_path=state)  # its own config: resumes


def test_cli_errors(capsys, tmp_path):
    from exo_runtime.cli import main

    st = str(tmp_path / "s.json")
    assert main(["tune", "hyper", "--subjects", "S1,S3", "--holdout", "S3", "--state", st]) == 2
    assert "also a training subject" in capsys.readouterr().err
    assert main(["tune", "hyper", "--subjects", "S9", "--state", st]) == 2
    assert "sim.subject" in capsys.readouterr().err
    assert main(["tune", "hyper", "--targets", "0,9", "--state", st]) == 2
    assert "1..8" in capsys.readouterr().err
    assert main(["tune", "hyper", "--budget", "0", "--state", st]) == 2
    assert "--budget" in capsys.readouterr().err


def test_cli_prints_candidates_and_the_validation(capsys, tmp_path, monkeypatch):
    from exo_runtime.cli import main

    monkeypatch.setattr(H, "evaluate", _quadratic_loop([]))
    out = tmp_path / "gains.toml"
    assert main(["tune", "hyper", "--budget", "12", "--repeats", "3", "--state", str(tmp_path / "s.json"),
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "candidates" in text and "validation on the held-out subject" in text and "95 % CI" in text
    assert "[reference.pd]" in out.read_text()
    assert main(["tune", "hyper", "--budget", "12", "--repeats", "3", "--state", str(tmp_path / "s.json"),
                 "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["validation"]["power_change"]["n"] == 3 and len(d["history"]) == d["n_candidates"]


def _admittance_loop(train_hit_above: float, holdout_hit_above: float, hit_seed: int, kind: str = "n_limited"):
    """Power and jerk fall with the shoulder admittance a = ln(kp1 / kp1 shipped); a safety limit acts
    (``kind``: limiter, wrench or hold cycles) above ``train_hit_above`` on training seed 2 only, and
    above ``holdout_hit_above`` on held-out seed ``hit_seed`` only."""
    def evaluate(cfg, gains, subject, targets, seed, arm="right", settle_s=2.0):
        a = math.log(gains.kp[0] / G0.kp[0])
        bound = train_hit_above if seed == 2 else (holdout_hit_above if seed == hit_seed else math.inf)
        hits = {kind: 7 if a > bound + 1e-9 else 0}
        return H.Evaluation(power_mw=100.0 * math.exp(-a), power_per_sensor_mw={"upper": 1.0},
                            task_error_m=0.02, touched=len(targets), n_moves=len(targets),
                            jerk_median=10.0 * math.exp(-a), **{"n_hold": 0, **hits})
    return evaluate


@pytest.mark.parametrize("kind", ["n_limited", "n_wrench", "n_hold"])
def test_a_limit_acting_on_any_training_seed_is_infeasible(monkeypatch, kind):
    monkeypatch.setattr(H, "evaluate", _admittance_loop(0.3, math.inf, -1, kind))
    one = H.fit_hyper(CFG, ["S1"], "S3", seed=1, budget=40, repeats=2, train_seeds=1)
    two = H.fit_hyper(CFG, ["S1"], "S3", seed=1, budget=40, repeats=2, train_seeds=2)
    a1, a2 = (math.log(r["gains"].kp[0] / G0.kp[0]) for r in (one, two))
    assert a1 > 0.5  # seed 1 alone never hits: the search goes to the trust region's edge
    assert 0.05 < a2 <= 0.3 + 1e-9  # a hit on seed 2 alone makes the candidate infeasible
    assert two["train_seeds"] == [1, 2]
    short = {"n_limited": "limiter", "n_wrench": "wrench", "n_hold": "hold"}[kind]
    for c in two["history"]:
        rows = c["per_subject"]["S1"]["per_seed"]
        if any(r[short] for r in rows):
            assert not c["feasible"] and c["objective"] >= H.REJECTED and "seed 2" in c["why"]
    v = two["validation"]
    assert v["within_constraints"] and not v["best_hit_limits"] and v["backoff_factor"] == 1.0
    assert [h["seed"] for h in v["limit_hits_per_seed_tuned"]] == v["seeds"]
    assert all(h["hold"] == h["limiter"] == h["wrench"] == 0 for h in v["limit_hits_per_seed_tuned"])


def test_a_limit_acting_on_a_held_out_seed_backs_off_until_it_does_not(monkeypatch, capsys, tmp_path):
    monkeypatch.setattr(H, "evaluate", _admittance_loop(math.inf, 0.3, 1002))
    res = H.fit_hyper(CFG, ["S1"], "S3", seed=1, budget=40, repeats=3)
    v = res["validation"]
    a_best = math.log(H.Space(G0).gains(np.array(res["best"]["x"])).kp[0] / G0.kp[0])
    a_out = math.log(res["gains"].kp[0] / G0.kp[0])
    assert a_best > 0.4 and v["best_hit_limits"]
    first = v["backoff"][0]
    assert first["factor"] == 1.0 and first["limit_hit_cycles"] == 7
    assert [h["limiter"] for h in first["limit_hits_per_seed"]] == [0, 7, 0]  # seed 1002 only
    # backed off along the line to the shipped gains until no held-out seed hits
    assert v["backoff"][-1]["limit_hit_cycles"] == 0 and v["backoff_factor"] < 1.0
    assert a_out == pytest.approx(v["backoff_factor"] * a_best) and a_out <= 0.3 + 1e-9
    assert all(b["limit_hit_cycles"] > 0 for b in v["backoff"][:-1])
    assert v["limited_cycles_tuned"] == 0 and v["within_constraints"]
    assert v["power_change"]["mean"] == pytest.approx(math.exp(-a_out) - 1.0)
    # the CLI says so and prints the hits per seed
    from exo_runtime.cli import main

    monkeypatch.setattr(H, "evaluate", _admittance_loop(math.inf, 0.3, 1002))
    assert main(["tune", "hyper", "--subjects", "S1", "--budget", "40", "--repeats", "3",
                 "--state", str(tmp_path / "s.json")]) == 0
    cap = capsys.readouterr()
    assert "seed 1002: hold / limiter / wrench" in cap.out and "0 / 7 / 0" in cap.out
    assert "backed off" in cap.err


def test_an_error_bound_broken_on_the_held_out_subject_backs_off_too(monkeypatch):
    """No safety limit ever acts; the held-out subject's task error grows with the shoulder admittance
    a (1 + 0.4 a: above 1.10 for a > 0.25) while the training subject's stays flat, so the best candidate
    breaks the validation's error bound and the output backs off until the mean error ratio is within."""
    def evaluate(cfg, gains, subject, targets, seed, arm="right", settle_s=2.0):
        a = math.log(gains.kp[0] / G0.kp[0])
        err = 0.02 * (1.0 + 0.4 * max(a, 0.0)) if subject == "S3" else 0.02
        return H.Evaluation(power_mw=100.0 * math.exp(-a), power_per_sensor_mw={"upper": 1.0},
                            task_error_m=err, touched=len(targets), n_moves=len(targets),
                            jerk_median=10.0 * math.exp(-a), n_hold=0)
    monkeypatch.setattr(H, "evaluate", evaluate)
    res = H.fit_hyper(CFG, ["S1"], "S3", seed=1, budget=40, repeats=2)
    v = res["validation"]
    a_best = math.log(H.Space(G0).gains(np.array(res["best"]["x"])).kp[0] / G0.kp[0])
    assert a_best > 0.5 and v["backed_off"] and not v["best_hit_limits"]
    assert "mean task error ratio" in v["backoff"][0]["why"][0]
    assert v["backoff"][-1]["why"] == [] and 0.0 < v["backoff_factor"] < 1.0
    assert v["within_constraints"] and v["error_ratio"]["mean"] <= 1.10
    a_out = math.log(res["gains"].kp[0] / G0.kp[0])
    assert a_out == pytest.approx(v["backoff_factor"] * a_best) and 0.0 < a_out <= 0.25 + 1e-9
