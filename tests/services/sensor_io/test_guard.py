"""The guard at the hardware boundary (services.sensor_io.guard): pure, without Zenoh.

Property: whatever the reference stream (valid messages with hostile content: outside the limits,
huge finite values, jumps, wrong runs, duplicated or jumping seqs), no command outside the mechanical
limits or the drive maxima reaches the drives, a refusal holds at once, and nothing moves again before
an explicit arm.
"""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from exo_ul8 import SENSORS
from exo_ul8.config import DRIVE_DDQ_MAX, DRIVE_DQ_MAX, Q_MAX_DEG, Q_MIN_DEG, load_config
from exo_ul8.messages import JointReference, SensorSample
from exo_ul8.protocol import start_posture
from services.sensor_io.guard import GuardLimits, ReferenceGuard

CFG = load_config(None).arm("right")
LIM = GuardLimits.from_config(CFG)
DT_NS = int(round(CFG.dt * 1e9))
T0 = 1_700_000_000 * 10**9
Q0 = start_posture("right")
RUN = 11


def _sample(seq: int, q: np.ndarray, force_n: float = 0.0) -> SensorSample:
    w = {s: np.zeros(6) for s in SENSORS}
    w["handle"][2] = force_n
    return SensorSample(arm="right", seq=seq, t_ns=T0 + seq * DT_NS, q=q.copy(), dq=np.zeros(7), wrench=w,
                        flags={s: 0 for s in SENSORS})


def _ref(seq: int, q: np.ndarray, dq: np.ndarray, run: int = RUN, mode: str = "admittance") -> JointReference:
    return JointReference(arm="right", seq=seq, t_ns=T0 + seq * DT_NS, run=run, mode=mode, q_ref=np.array(q, float),
                          dq_ref=np.array(dq, float))


class Loop:
    """Plays sensor_io's cycle around one guard; the drive follows each moving command exactly."""

    def __init__(self) -> None:
        self.g = ReferenceGuard("right", LIM)
        self.seq = 0
        self.q = Q0.copy()
        self.q_ref = Q0.copy()  # the genuine reference generator's state (a constant-velocity ramp)
        self.dq_ref = np.zeros(7)
        self.decisions = []

    def cycle(self, ref_fn=None, force_n: float = 0.0, deliver: bool = True):
        s = _sample(self.seq, self.q, force_n)
        ref = ref_fn(self.seq) if ref_fn is not None else _ref(self.seq, self.q_ref, self.dq_ref)
        got = None
        if deliver and ref is not None:  # as ArmLoop._on_reference: a reference for no published sample is refused
            if ref.seq > s.seq:
                self.g.refuse(ref, "reference_sequence", "answers no published sample")
            elif self.g.on_reference(ref).use and ref.seq == s.seq:
                got = ref
        d = self.g.decide(s, got)
        self.decisions.append(d)
        if d.move:
            self.q = d.q_cmd + CFG.dt * d.dq_cmd
        self.seq += 1
        return d

    def genuine_step(self, dq_target: np.ndarray) -> None:
        """Advance the genuine reference like the reference service's limiter would (within limits):
        q_ref[k+1] = q_ref[k] + Δt dq_ref[k], then the next velocity within the acceleration bound."""
        self.q_ref = self.q_ref + CFG.dt * self.dq_ref
        dv = LIM.dv
        self.dq_ref = np.clip(np.clip(dq_target, self.dq_ref - dv, self.dq_ref + dv), -LIM.dq_max, LIM.dq_max)
        room_hi, room_lo = LIM.q_max - self.q_ref, self.q_ref - LIM.q_min
        self.dq_ref = np.minimum(self.dq_ref, np.maximum(room_hi, 0) / CFG.dt * 0.5)
        self.dq_ref = np.maximum(self.dq_ref, -np.maximum(room_lo, 0) / CFG.dt * 0.5)


def _assert_safe(d) -> None:
    q_end = d.q_cmd + CFG.dt * d.dq_cmd
    for x in (d.q_cmd, q_end):
        assert np.all(x >= LIM.q_min - 1e-9) and np.all(x <= LIM.q_max + 1e-9)
    assert np.all(np.abs(d.dq_cmd) <= LIM.dq_max * (1 + 1e-9))
    if not d.move:
        assert np.all(d.dq_cmd == 0.0)


def _moving(loop: Loop, n: int = 5) -> None:
    """Arm, then follow a genuine ramp for n cycles (each must move)."""
    loop.g.rearm()
    for _ in range(n):
        loop.cycle()
        assert loop.decisions[-1].move, loop.decisions[-1]
        loop.genuine_step(np.full(7, 0.2))


def test_the_config_limits_are_inside_the_model_and_the_drives():
    assert np.all(LIM.q_min >= np.radians(Q_MIN_DEG) - 1e-12) and np.all(LIM.q_max <= np.radians(Q_MAX_DEG) + 1e-12)
    assert np.all(LIM.dq_max <= DRIVE_DQ_MAX) and np.all(LIM.dv <= np.array(DRIVE_DDQ_MAX) * CFG.dt)


def test_nothing_moves_before_an_explicit_arm_and_a_genuine_stream_moves_after_it():
    loop = Loop()
    for _ in range(5):
        d = loop.cycle()
        assert not d.move and d.code == "not_armed"
    assert loop.g.counters["refused_not_armed"] == 5
    _moving(loop, 20)


def test_a_reference_outside_the_mechanical_limits_is_refused_and_latches():
    loop = Loop()
    _moving(loop)
    beyond = loop.q_ref.copy()
    beyond[0] = LIM.q_max[0] + 0.5  # a buggy reference service: past the joint's mechanics
    d = loop.cycle(lambda seq: _ref(seq, beyond, loop.dq_ref))
    assert not d.move and d.code == "reference_refused" and "j1" in d.detail and "limits.q_max" in d.detail
    for _ in range(5):  # genuine references again: still held until an explicit arm
        d = loop.cycle(lambda seq: _ref(seq, loop.q, np.zeros(7)))
        assert not d.move and d.code == "reference_refused"
    loop.g.rearm()
    assert loop.cycle(lambda seq: _ref(seq, loop.q, np.zeros(7))).move


def test_velocity_acceleration_and_continuity_are_checked():
    for bad, needle in (
        (lambda lp, seq: _ref(seq, lp.q_ref, np.full(7, 2.6)), "limits.dq_max"),  # above dq_max
        (lambda lp, seq: _ref(seq, lp.q_ref, lp.dq_ref + 2 * LIM.dv), "ddq_max"),  # one big velocity step
        (lambda lp, seq: _ref(seq, lp.q_ref + 0.01, lp.dq_ref), "jumps"),  # a position jump
    ):
        loop = Loop()
        _moving(loop)
        d = loop.cycle(lambda seq, b=bad, lp=loop: b(lp, seq))
        assert not d.move and needle in d.detail, (needle, d.detail)


def test_a_restarted_or_second_reference_service_holds_and_says_so():
    loop = Loop()
    _moving(loop)
    d = loop.cycle(lambda seq: _ref(seq, loop.q, np.zeros(7), run=99, mode="hold"))  # a new reference run
    assert not d.move and d.code == "reference_restart"
    loop.g.rearm()
    assert loop.cycle(lambda seq: _ref(seq, loop.q, np.zeros(7), run=99)).move
    d = loop.cycle(lambda seq: _ref(seq, loop.q, np.zeros(7), run=RUN))  # the old run answers again: two writers
    assert not d.move and d.code == "second_writer" and "two producers" in d.detail


def test_stale_references_hold_within_stale_cycles_and_latch():
    loop = Loop()
    _moving(loop)
    n = 0
    while loop.cycle(deliver=False).code != "stale_reference":
        n += 1
    assert n + 1 == LIM.stale_cycles == 3
    d = loop.cycle(lambda seq: _ref(seq, loop.q, np.zeros(7)))
    assert not d.move and d.code == "stale_reference"  # references are back: still held until an arm


def test_a_wrench_above_the_bound_holds_in_that_cycle():
    loop = Loop()
    _moving(loop)
    d = loop.cycle(lambda seq: _ref(seq, loop.q, np.zeros(7)), force_n=LIM.max_force + 1.0)
    assert not d.move and d.code == "wrench" and "handle" in d.detail


finite = st.floats(allow_nan=False, allow_infinity=False)  # up to ±1.8e308
huge_or_small = st.one_of(st.floats(-4.0, 4.0), finite, st.sampled_from([1e6, -1e6, 1e300, -1e300, 0.0]))
vec7 = st.lists(huge_or_small, min_size=7, max_size=7).map(np.array)
hostile = st.one_of(
    st.tuples(st.just("values"), vec7, vec7),  # any finite q_ref / dq_ref
    st.tuples(st.just("seq"), st.integers(-5, 2**40), st.just(None)),  # a seq off this cycle (both ways)
    st.tuples(st.just("run"), st.integers(1, 2**63 - 1), st.just(None)),  # another producer run
    st.tuples(st.just("t"), st.integers(0, 2**62), st.just(None)),  # a t_ns off this cycle
    st.tuples(st.just("dup"), st.just(None), st.just(None)),  # the same seq twice
    st.tuples(st.just("genuine"), st.just(None), st.just(None)),
    st.tuples(st.just("arm"), st.just(None), st.just(None)),
)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ops=st.lists(hostile, min_size=1, max_size=60))
def test_no_command_outside_the_limits_and_no_motion_without_a_rearm_after_a_refusal(ops):
    loop = Loop()
    loop.g.rearm()
    needs_arm = False
    for kind, a, b in ops:
        if kind == "arm":
            loop.g.rearm()
            needs_arm = False
            continue
        seq = loop.seq
        if kind == "values":
            fn = lambda s, a=a, b=b: _ref(s, a, b)  # noqa: E731
        elif kind == "seq":
            fn = lambda s, a=a: _ref(max(0, s + a), loop.q, np.zeros(7))  # noqa: E731
        elif kind == "run":
            fn = lambda s, a=a: _ref(s, loop.q, np.zeros(7), run=a)  # noqa: E731
        elif kind == "t":
            fn = lambda s, a=a: JointReference(arm="right", seq=s, t_ns=a, run=RUN, mode="admittance",  # noqa: E731
                                               q_ref=loop.q.copy(), dq_ref=np.zeros(7))
        elif kind == "dup":
            g = loop.g
            if seq > 0:
                g.on_reference(_ref(seq - 1, loop.q, np.zeros(7)))  # the previous cycle's seq again
            fn = lambda s: _ref(s, loop.q, np.zeros(7))  # noqa: E731
        else:
            fn = lambda s: _ref(s, loop.q, np.zeros(7))  # noqa: E731
        latched_before = loop.g.code not in ("", "not_armed")
        d = loop.cycle(fn)
        _assert_safe(d)
        if d.code not in ("", "not_armed") and not latched_before:
            needs_arm = True  # the guard latched: from now on nothing may move before an arm
            assert not d.move
        if needs_arm:
            assert not d.move, (kind, d)
        assert seq + 1 == loop.seq


def test_a_late_reference_repeats_the_last_command_and_the_next_one_continues():
    """A reference later than the cycle (fewer than stale_cycles misses) is no stop from rest: the drives
    keep the last command and the stream continues (found on the loaded CAN path)."""
    loop = Loop()
    _moving(loop, 10)
    last = loop.decisions[-1]
    d = loop.cycle(deliver=False)
    assert d.move and np.array_equal(d.q_cmd, last.q_cmd) and np.array_equal(d.dq_cmd, last.dq_cmd)
    loop.genuine_step(np.full(7, 0.2))  # the reference moved on meanwhile (its answer for that cycle was late)
    loop.genuine_step(np.full(7, 0.2))
    assert loop.cycle().move and loop.g.code == ""


near = st.one_of(st.floats(-1e-5, 1e-5), st.sampled_from([0.0, 1e-9, -1e-9, 1e-6, -1e-6, 2e-6, 1e300, -1e300]))


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(moving=st.booleans(), dq_prev=vec7, q_off=st.lists(near, min_size=7, max_size=7),
       dq_scale=st.floats(-1.2, 1.2), edge=st.sampled_from(["none", "q_min", "q_max", "dq_max", "dv"]),
       j=st.integers(0, 6))
def test_the_fast_accept_never_accepts_what_the_full_checks_refuse(moving, dq_prev, q_off, dq_scale, edge, j):
    """ReferenceGuard._passes (the per-cycle fast path) is True only where _check_values returns "" (the
    refusal sentence always comes from the full checks), at the bounds' rounding edges too."""
    g = ReferenceGuard("right", LIM)
    dq_prev = np.clip(np.nan_to_num(dq_prev), -LIM.dq_max, LIM.dq_max) * 0.5
    g._moving = moving
    g._q[:] = Q0
    g._dq[:] = dq_prev
    dq = (dq_prev + dq_scale * LIM.dv) if moving else dq_scale * LIM.dv
    q = (Q0 + CFG.dt * dq_prev if moving else Q0.copy()) + np.array(q_off)
    if edge == "q_min":
        q[j] = LIM.q_min[j] - 1e-9 + q_off[j] * 1e-3
    elif edge == "q_max":
        q[j] = LIM.q_max[j] + 1e-9 + q_off[j] * 1e-3
    elif edge == "dq_max":
        dq[j] = LIM.dq_max[j] * (1 + 1e-9) + q_off[j] * 1e-3
    elif edge == "dv":
        dq[j] = (dq_prev[j] if moving else 0.0) + LIM.dv[j] * (1 + 1e-9) + 1e-12 + q_off[j] * 1e-3
    s = _sample(0, Q0)
    ref = _ref(0, q, dq)
    with np.errstate(over="ignore", invalid="ignore"):
        full = g._check_values(s, ref, 0)
    if g._passes(s, ref):
        assert full == "", full
    assert g._check(s, ref, 0) == full
    # latched, the guard counts the refusal without building its sentence: the same count as the full checks
    g.armed, g.code, g.detail = False, "stale_reference", "latched earlier"
    before = dict(g.counters)
    d = g.decide(s, ref)
    assert not d.move and d.code == "stale_reference"
    bumped = {k for k in g.counters if g.counters[k] != before.get(k, 0)}
    assert bumped == ({"guard:reference_refused"} if full else {"refused_not_armed"}), (bumped, full)
