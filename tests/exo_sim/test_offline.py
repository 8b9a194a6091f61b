"""Closed loop sim + estimator + reference (no Zenoh): the person reaches the protocol targets."""

from __future__ import annotations

import numpy as np
import pytest

from exo_sim.offline import run_offline
from exo_ul8 import SENSORS
from exo_ul8.config import load_config
from exo_ul8.protocol import target_positions


def _check(out: dict, cfg) -> None:
    assert (out["final_error_m"] < 0.02).all(), out["final_error_m"]
    assert np.isfinite(out["touch_time_s"]).all()
    assert out["n_hold"] == 0
    assert isinstance(out["n_limited"], int) and out["n_limited"] == 0  # no reference limiter clipping
    assert (np.abs(out["dq"]) <= cfg["limits.dq_max"] + 1e-9).all()
    # the person does (net positive) work on the exoskeleton through the cuffs
    assert sum(np.sum(out["power"][s]) for s in SENSORS) > 0
    # and leads it with forces clear of the wrench limit (the person's comfortable effort)
    assert max(out["max_force_N"].values()) < 0.8 * cfg["safety.max_wrench_force"], out["max_force_N"]


@pytest.mark.parametrize("scheme", ["A", "B"])
def test_right_arm_reaches_targets_with_default_config(scheme):
    cfg = load_config().arm("right")
    out = run_offline(cfg, "right", "S1", targets=[2, 6], scheme=scheme)
    _check(out, cfg)
    assert list(out["seg_to"]) == [2, 0, 6, 0]
    # the exo really moved there (not a trivially small target)
    far = [np.linalg.norm(target_positions("right")[i] - target_positions("right")[0]) for i in (2, 6)]
    assert min(far) > 0.1
    np.testing.assert_allclose(out["tip"][-1], target_positions("right")[0], atol=0.02)


def test_left_arm_reaches_a_target_scheme_b_subject_s2():
    cfg = load_config().arm("left")
    out = run_offline(cfg, "left", "S2", targets=[3], scheme="B")
    _check(out, cfg)


@pytest.mark.slow
# both schemes, the least and the most variable subject (about 19 s each; S2 runs in the e2e trials)
@pytest.mark.parametrize(("subject", "scheme"), [("S1", "A"), ("S3", "B")])
def test_full_protocol_every_subject(subject, scheme):
    cfg = load_config().arm("right")
    out = run_offline(cfg, "right", subject, targets=None, scheme=scheme)
    assert len(out["final_error_m"]) == 16
    _check(out, cfg)


def test_limited_cycles_are_counted_when_the_velocity_limit_clips():
    """A very high admittance (kp x 40) drives the reference into its velocity limit: counted."""
    cfg = load_config().arm("right")
    cfg = cfg.with_changes({"reference.pd.kp": (np.asarray(cfg["reference.pd.kp"]) * 40).tolist()})
    out = run_offline(cfg, "right", "S1", targets=[2], scheme="A", settle_s=0.5)
    assert out["n_limited"] > 0
