"""Repeat statistics (mean, 95 % CI, paired B - A) and the ground-truth torque error."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from exo_analysis.repeats import base_subject, mean_ci, render_markdown, repeat_index, summarize
from exo_analysis.truth import torque_rms_error
from exo_ul8 import keys
from exo_ul8.config import load_config
from exo_ul8.messages import GroundTruth, message_type_for_key
from services.trial.runner import base_subject as runner_base
from services.trial.runner import repeat_label


def test_mean_ci_is_student_t():
    s = mean_ci([1.0, 2.0, 3.0])
    assert s.mean == 2.0 and s.n == 3
    assert math.isclose(s.half_width, 4.302652729911275 * 1.0 / math.sqrt(3), rel_tol=1e-9)
    one = mean_ci([5.0])
    assert one.mean == 5.0 and math.isnan(one.lo) and one.fmt(".1f") == "5.0"


def test_confidence_intervals_shrink_with_more_repeats():
    rng = np.random.default_rng(0)
    draws = rng.normal(10.0, 2.0, 400)
    widths = [mean_ci(draws[:n]).half_width for n in (4, 16, 64, 256)]
    assert all(a > b for a, b in zip(widths, widths[1:], strict=False)), widths


def _block(subject: str, scheme: str, err: float, power: float):
    return SimpleNamespace(
        subject=subject, scheme=scheme, arm="right",
        task_error=SimpleNamespace(rms_m=err, sum_of_segment_ms_m=2 * err),
        power_mw={"upper": power, "forearm": power, "handle": power},
        jerk_summary=lambda: {"median": np.ones(7)}, targets=[], movement_time_s=10.0,
        torque_rms_error_nm=np.full(7, err))


def test_summarize_pairs_schemes_per_repeat():
    assert repeat_label("S1", 2) == "S1#r2" and runner_base("S1#r2") == "S1" == base_subject("S1#r2")
    assert repeat_index("S1#r3") == 3 and repeat_index("S1") == 1
    blocks = []
    for r, (a, b) in enumerate([(0.010, 0.012), (0.020, 0.023), (0.015, 0.016)], start=1):
        blocks += [_block(f"S1#r{r}", "A", a, 100.0), _block(f"S1#r{r}", "B", b, 90.0)]
    s = summarize(blocks)
    g = ("S1", "right")
    assert s.repeats[g] == 3
    assert math.isclose(s.stats[g]["A"]["task_error_rms"].mean, 0.015)
    d = s.paired[g]["task_error_rms"]
    assert math.isclose(d.mean, 0.002, abs_tol=1e-12) and d.lo < d.mean < d.hi
    assert math.isclose(s.paired[g]["power_upper"].mean, -10.0)
    md = "\n".join(render_markdown(s))
    assert "B - A (paired)" in md and "61.0" in md  # the paper's Table II beside


def test_torque_error_matches_samples_by_time():
    t = np.arange(10, dtype=np.int64) * 10_000_000
    truth = np.zeros((10, 7))
    est = np.ones((10, 7))
    est[5:] = 3.0
    err, n = torque_rms_error(t, truth, t[::-1].copy(), est[::-1].copy(), t[:5])
    assert n == 5 and np.allclose(err, 1.0)
    err, n = torque_rms_error(t, truth, t + 1, est, t)
    assert n == 0 and np.isnan(err).all()


def test_ground_truth_message_and_key():
    from services.sensor_io.sim.backend import SimBackend

    assert keys.truth("left") == "exo/left/truth" and message_type_for_key("exo/left/truth") is GroundTruth
    b = SimBackend("right", load_config().arm("right"))
    s = b.read()
    b.write(s.q, np.zeros(7), False)
    s = b.read()
    g = b.truth()
    assert g.seq == s.seq and g.t_ns == s.t_ns
    np.testing.assert_allclose(g.gamma, b.sim.true_joint_torque())
    back = GroundTruth.decode(g.encode())
    np.testing.assert_array_equal(back.gamma, g.gamma)
    # noise-free: differs from the measured wrench by the sensor noise only
    d = np.concatenate([s.wrench[k] - g.wrench[k] for k in s.wrench])
    assert 0 < np.abs(d).max() < 1.0


def _paper_block(subject: str, scheme: str, err: float, powers: tuple, jerk: float, sd_deg: float):
    rng = np.random.default_rng(0)
    q = rng.standard_normal((200, 7))
    q = q / q.std(axis=0) * math.radians(sd_deg)
    return SimpleNamespace(
        subject=subject, scheme=scheme, arm="right",
        task_error=SimpleNamespace(rms_m=err / 4, sum_of_segment_ms_m=err),
        power_mw=dict(zip(("upper", "forearm", "handle"), powers, strict=True)),
        jerk_summary=lambda: {"median": np.full(7, jerk)}, targets=[], movement_time_s=10.0,
        torque_rms_error_nm=None, q_movement_rad=q)


def test_paper_comparison_states_each_finding_and_the_factor_two_cells():
    from exo_analysis.repeats import paper_comparison, within_factor_two

    assert within_factor_two(61.0, 122.0) and within_factor_two(244.0, 122.0) and not within_factor_two(60.0, 122.0)
    assert not within_factor_two(math.nan, 1.0)
    # like the paper: same error and jerk, B evens out forearm/handle, j3/j5 spread more under B
    blocks = []
    for s in ("S1", "S2", "S3"):
        blocks += [_paper_block(s, "A", 0.070, (80.0, 150.0, 300.0), 10.0, 5.0),
                   _paper_block(s, "B", 0.072, (80.0, 220.0, 230.0), 10.5, 8.0)]
    c = paper_comparison(summarize(blocks))
    assert [f["reproduced"] for f in c["findings"]] == [True, True, True, True]
    assert c["within_factor_two"]["table2"] == [6, 6]
    assert c["within_factor_two"]["table2_rms"][0] < 6  # a quarter of the paper's: outside
    assert c["within_factor_two"]["table3_forearm"][1] == 6
    # unlike it: A jerks 2x, A already even, j3/j5 spread less under B
    blocks = []
    for s in ("S1", "S2", "S3"):
        blocks += [_paper_block(s, "A", 0.070, (20.0, 100.0, 100.0), 20.0, 8.0),
                   _paper_block(s, "B", 0.072, (20.0, 100.0, 200.0), 10.0, 5.0)]
    c = paper_comparison(summarize(blocks))
    assert [f["reproduced"] for f in c["findings"]] == [True, False, False, False]
    assert c["within_factor_two"]["table3_upper"] == [0, 6]
    md = "\n".join(render_markdown(summarize(blocks)))
    assert "qualitative findings" in md and "**no**" in md and "Table III 5/18: upper 0/6" in md
    assert all(f["why"] for f in c["findings"][1:]) and not c["findings"][0]["why"]  # a reason for each "no"


def test_paper_comparison_says_partly_when_only_some_subjects_show_it():
    from exo_analysis.repeats import paper_comparison

    blocks = [_paper_block("S1", "A", 0.070, (80.0, 150.0, 300.0), 10.0, 5.0),
              _paper_block("S1", "B", 0.072, (80.0, 220.0, 230.0), 10.5, 8.0),
              _paper_block("S2", "A", 0.070, (80.0, 200.0, 210.0), 10.0, 8.0),
              _paper_block("S2", "B", 0.072, (80.0, 150.0, 300.0), 10.5, 8.1)]
    c = paper_comparison(summarize(blocks))
    assert [f["reproduced"] for f in c["findings"]] == [True, True, "partly", "partly"]
    assert "| partly |" in "\n".join(render_markdown(summarize(blocks)))


def test_paper_comparison_leaves_out_a_subject_held_throughout():
    # a block held from its start has no error and no jerk: the B / A ratio is left out, not a crash
    from exo_analysis.repeats import paper_comparison

    blocks = [_paper_block("S1", "A", 0.070, (80.0, 150.0, 300.0), 10.0, 5.0),
              _paper_block("S1", "B", 0.072, (80.0, 220.0, 230.0), 10.5, 8.0),
              _paper_block("S3", "A", 0.0, (0.0, 0.0, 0.0), 0.0, 5.0),
              _paper_block("S3", "B", 0.0, (0.0, 0.0, 0.0), 0.0, 5.0)]
    c = paper_comparison(summarize(blocks))
    assert [f["reproduced"] for f in c["findings"]][:2] == [True, True]  # from S1 alone
    assert "qualitative findings" in "\n".join(render_markdown(summarize(blocks)))


def test_findings_give_paired_means_with_intervals_over_repeats():
    from exo_analysis.repeats import paper_comparison

    blocks = []
    for r in (1, 2, 3):
        for s in ("S1", "S2"):
            blocks += [_paper_block(f"{s}#r{r}", "A", 0.070, (80.0, 150.0, 300.0), 10.0, 5.0),
                       _paper_block(f"{s}#r{r}", "B", 0.070 * (1.0 + 0.02 * r), (80.0, 220.0, 230.0), 10.0 + r, 8.0)]
    c = paper_comparison(summarize(blocks))
    err = {d["subject"]: d for d in c["per_subject"]["error"]}
    assert err["S1"]["n"] == 3 and err["S1"]["mean"] == pytest.approx(1.04)
    lo, hi = err["S1"]["ci95"]
    assert lo < 1.04 < hi  # the ratio varies over the repeats: a real interval
    jerk = {d["subject"]: d for d in c["per_subject"]["jerk"]}
    assert jerk["S2"]["mean"] == pytest.approx(1.2)
    j3 = {d["subject"]: d for d in c["per_subject"]["j3"]}
    assert j3["S1"]["mean"] == pytest.approx(1.6)
    even = {d["subject"]: d for d in c["per_subject"]["even"]}
    assert even["S1"]["mean"] == pytest.approx(math.log(2.0) - math.log(230 / 220))
    assert "S1 1.04 [" in c["findings"][0]["simulation"]
    assert [f["reproduced"] for f in c["findings"]] == [True, True, True, True]
