"""The soft joint limit (``reference.soft_limit_margin``, services.reference.core.limits.soft_limit):
within the margin of a position limit the velocity toward it is scaled by room / margin, so a joint
slows down before its range ends and the hard limiter (braking, acceleration) does not have to act."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exo_ul8.config import load_config
from exo_ul8.errors import ConfigError
from services.reference.core import ReferenceGenerator, soft_limit

BASE = load_config(None).arm("right")
LO, HI = BASE["limits.q_min"], BASE["limits.q_max"]
MARGIN = float(BASE["reference.soft_limit_margin"][0])

floats = st.floats(-50.0, 50.0, allow_nan=False)


@st.composite
def cases(draw):
    v = draw(st.lists(floats, min_size=7, max_size=7))
    frac = draw(st.lists(st.floats(0.0, 1.0), min_size=7, max_size=7))
    q = (LO + np.array(frac) * (HI - LO)).tolist()
    margin = draw(st.lists(st.one_of(st.just(0.0), st.floats(1e-4, 0.3)), min_size=7, max_size=7))
    return v, q, margin


@given(cases())
@settings(max_examples=300, deadline=None)
def test_soft_limit_only_slows_toward_a_limit_and_never_reverses(case):
    v, q, margin = case
    inv = [1.0 / m if m > 0.0 else 0.0 for m in margin]
    out, hit = soft_limit(v, q, LO.tolist(), HI.tolist(), inv)
    assert len(out) == 7
    changed = False
    for j in range(7):
        assert abs(out[j]) <= abs(v[j]) and out[j] * v[j] >= 0.0, j  # never faster, never reversed
        room = (HI[j] - q[j]) if v[j] > 0 else (q[j] - LO[j])
        if margin[j] == 0.0 or v[j] == 0.0 or room >= margin[j]:
            assert out[j] == v[j], j  # off, at rest, or outside the zone: untouched
        else:
            expected = v[j] * max(room, 0.0) / margin[j]
            assert out[j] == pytest.approx(expected, rel=1e-12, abs=1e-300), j  # abs: a subnormal v
            changed = True
    assert hit == changed


def test_zero_margin_is_the_identity():
    v = [1.0, -1.0, 2.0, -2.0, 0.5, -0.5, 0.0]
    out, hit = soft_limit(v, HI.tolist(), LO.tolist(), HI.tolist(), [0.0] * 7)
    assert out == v and not hit


def _push(margin: list[float], torque: float, cycles: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[bool]]:
    """Scheme B, the shipped gains, a constant torque toward q_max on every joint from mid-range."""
    gen = ReferenceGenerator(BASE.with_changes({"reference.scheme": "B", "reference.soft_limit_margin": margin}))
    gen.arm((LO + HI) / 2)
    qs, dqs, lims, soft = [], [], [], []
    for _ in range(cycles):
        q, dq, lim, mode = gen.step(np.full(7, torque), (LO + HI) / 2)
        assert mode == "admittance"
        qs.append(q), dqs.append(dq), lims.append(lim), soft.append(gen.soft_limited)
    return np.array(qs), np.array(dqs), np.array(lims), soft


def test_a_push_into_the_range_end_slows_down_and_the_hard_limiter_never_acts():
    # 0.5 N·m toward q_max for 10 s (below every velocity limit): the shipped admittance alone would
    # cross every joint's range several times
    qs, dqs, lims, soft = _push(BASE["reference.soft_limit_margin"].tolist(), 0.5, 1000)
    assert not lims.any(), np.argwhere(lims)[:3]  # no position, braking, velocity or acceleration clip
    assert np.all(qs < HI) and np.all(qs[-1] > HI - math.radians(2.0))  # within 2 deg of q_max, never on it
    assert np.all(np.diff(qs, axis=0) >= 0.0)  # monotone: no bounce off the end of the range
    assert soft[-1] and any(soft)
    # the same push without the soft zone: the hard limiter brakes every joint onto its limit
    qs0, _, lims0, soft0 = _push([0.0] * 7, 0.5, 1000)
    assert lims0.any(axis=0).all() and not any(soft0)
    np.testing.assert_allclose(qs0[-1], HI, rtol=0, atol=1e-12)


def test_leaving_the_zone_is_not_slowed():
    gen = ReferenceGenerator(BASE.with_changes({"reference.scheme": "B"}))
    start = HI - 0.2 * MARGIN  # deep in the upper zones
    gen.arm(start)
    free = ReferenceGenerator(BASE.with_changes({"reference.scheme": "B", "reference.soft_limit_margin": [0.0] * 7}))
    free.arm(start)
    for _ in range(10):  # 0.1 s: stays clear of the lower zones
        a = gen.step(np.full(7, -0.5), start)
        b = free.step(np.full(7, -0.5), start)
        for x, y in zip(a[:3], b[:3], strict=True):
            np.testing.assert_array_equal(x, y)  # away from q_max: the same bits as without the zone
        assert not gen.soft_limited


def test_hold_clears_the_flag():
    gen = ReferenceGenerator(BASE.with_changes({"reference.scheme": "B"}))
    gen.arm(HI - 0.5 * MARGIN)
    gen.step(np.full(7, 1.0), HI)
    assert gen.soft_limited
    gen.hold(HI, "test")
    gen.step(np.full(7, 1.0), HI)
    assert not gen.soft_limited


@pytest.mark.parametrize("bad", [[-0.01] + [0.0] * 6, [math.radians(21.0)] + [0.0] * 6])
def test_margin_outside_its_range_is_refused_naming_the_key(bad):
    with pytest.raises(ConfigError, match="reference.soft_limit_margin"):
        BASE.with_changes({"reference.soft_limit_margin": bad})


def test_zones_that_would_meet_are_refused_naming_the_key():
    # j6's range is 40 deg: a 20 deg margin on both ends leaves nothing free
    with pytest.raises(ConfigError, match=r"reference.soft_limit_margin.*j6"):
        BASE.with_changes({"reference.soft_limit_margin": [0.1] * 5 + [math.radians(20.0), 0.1]})


def test_a_live_margin_at_its_bound_while_deep_in_the_zone_stays_inside_every_hard_limit():
    """The margin raised live to its bound (20° where the range allows it) while joints run toward
    their upper limits from 8° away: the sudden slowing is bounded by the limiter's acceleration
    limit, no reference leaves the range, and the joints crawl toward it, short of it."""
    cfg0 = BASE.with_changes({"reference.scheme": "B", "reference.soft_limit_margin": [0.0] * 7})
    margin = np.where(HI - LO > math.radians(41.0), math.radians(20.0), 0.3 * (HI - LO))  # at / near the bound
    cfg1 = BASE.with_changes({"reference.scheme": "B", "reference.soft_limit_margin": margin.tolist()})
    gen = ReferenceGenerator(cfg0)
    gen.arm(HI - math.radians(8.0))
    dv = cfg1["limits.ddq_max"] * cfg1.dt
    prev = np.zeros(7)
    for k in range(300):
        if k == 3:
            gen.apply_config(cfg1)  # live, the joints a few degrees from q_max and moving toward it
        q, dq, lim, _ = gen.step(np.full(7, 0.4), HI)
        assert np.all(q <= HI) and np.all(q + dq * cfg1.dt <= HI + 1e-12), k
        assert np.all(np.abs(dq - prev) <= dv + 1e-9), k  # no jerk from the change
        assert np.all(np.abs(dq) <= cfg1["limits.dq_max"]), k
        prev = dq
    free = cfg1["reference.first_order.gain"] * 0.4  # the admittance's speed without the zone (rad/s)
    assert np.all(q < HI) and np.all(np.abs(dq) < 0.2 * free)  # short of the limit, crawling toward it
