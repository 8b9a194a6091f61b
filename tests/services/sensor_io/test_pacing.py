"""sensor_io pacing: absolute monotonic deadlines, stop honoured (no timing assertions)."""

from __future__ import annotations

import threading
import time

import pytest

from services.sensor_io import pacing
from services.sensor_io.pacing import SLIP_MAX_NS, Pacer, SampleSchedule, SharedAnchor


@pytest.mark.parametrize("spin_s", [0.0, 2e-4])
def test_sleep_until_never_returns_before_the_deadline(spin_s):
    p = Pacer(spin_s=spin_s)
    deadline = time.monotonic_ns() + 2_000_000
    for _ in range(20):
        assert p.sleep_until(deadline) is True
        assert time.monotonic_ns() >= deadline
        deadline += 500_000


def test_a_past_deadline_returns_at_once_and_does_not_shift_the_schedule():
    p = Pacer()
    assert p.sleep_until(time.monotonic_ns() - 10_000_000) is True


def test_stop_interrupts_a_long_sleep():
    p = Pacer()
    stop = threading.Event()
    stop.set()
    far = time.monotonic_ns() + 3600 * 1_000_000_000
    assert p.sleep_until(far, stop) is False  # returns (would otherwise sleep an hour)


def test_stop_set_from_another_thread_is_seen_within_the_poll():
    p = Pacer()
    stop = threading.Event()
    result = []
    t = threading.Thread(target=lambda: result.append(p.sleep_until(time.monotonic_ns() + 3600 * 10**9, stop)))
    t.start()
    stop.set()
    t.join(timeout=60)
    assert not t.is_alive() and result == [False]


def test_fallback_without_libc_still_paces(monkeypatch):
    monkeypatch.setattr(pacing, "_LIBC", None)
    p = Pacer()
    assert not p.precise
    deadline = time.monotonic_ns() + 1_000_000
    assert p.sleep_until(deadline) and time.monotonic_ns() >= deadline


def test_timer_slack_is_settable_on_linux():
    import sys

    if not sys.platform.startswith("linux"):
        pytest.skip("prctl is Linux only")
    assert pacing.set_timer_slack_ns(1) is True
    assert Pacer().precise


# ---- SampleSchedule: the wall-clock schedule of unpaced backends (sim, replay), on an injected clock

MS = 1_000_000
P = 10 * MS  # 100 Hz


def _run(sched: SampleSchedule, t0_wall: int, cycle_ns: list[int]) -> tuple[list[int], list[int | None]]:
    """Cycles of the given wall durations; each ends, then sleeps to the returned deadline (as the loop
    does). Returns the wall read time of every sample and the deadlines."""
    now, reads, deadlines = t0_wall, [], []
    for k, d in enumerate(cycle_ns):
        reads.append(now)
        now += d
        dl = sched.after(k * P, now)
        deadlines.append(dl)
        if dl is not None:
            now = max(now, dl)
    return reads, deadlines


def test_on_time_cycles_sleep_to_absolute_deadlines_that_a_late_wakeup_never_shifts():
    s = SampleSchedule(P, 1.0)
    _, dls = _run(s, 0, [MS] * 5)  # anchored at the end of the first cycle (1 ms)
    assert dls[1:] == [MS + k * P for k in range(1, 5)]
    assert s.late == 0 and s.jumps == 0


def test_a_late_cycle_within_a_period_reads_at_once_and_stays_on_the_timeline():
    s = SampleSchedule(P, 1.0)
    reads, dls = _run(s, 0, [MS] * 5 + [15 * MS] + [MS] * 4)  # cycle 5: 5 ms past its due time
    assert dls[5] is None and s.late == 0
    assert dls[-1] == MS + 9 * P  # the original timeline


def test_a_longer_stall_slips_the_shared_timeline_so_the_other_arm_waits_as_long():
    anchor = SharedAnchor()
    a, b = SampleSchedule(P, 1.0, anchor), SampleSchedule(P, 1.0, anchor)
    assert a.after(0, 0) is None and b.after(0, 0) is None
    assert a.after(P, MS) == P and b.after(P, MS) == P
    assert a.after(2 * P, 2 * P + 300 * MS) is None  # arm a stalled 300 ms: no burst of 29 cycles
    assert a.late == 1 and anchor.slip_ns == 300 * MS
    assert a.after(3 * P, 2 * P + 301 * MS) == 3 * P + 300 * MS  # paced again, from where it is
    assert b.after(2 * P, 2 * P + MS) == 2 * P + 300 * MS  # arm b waits: one sample clock for both
    assert b.late == 0 and b.jumps == 0


def test_a_stall_of_seconds_re_anchors_that_loop_alone_so_the_other_never_waits_long():
    anchor = SharedAnchor()
    a, b = SampleSchedule(P, 1.0, anchor), SampleSchedule(P, 1.0, anchor)
    assert a.after(0, 0) is None and b.after(0, 0) is None
    assert a.after(P, P + 5_000 * MS) is None  # a backend call of arm a blocked 5 s
    assert a.late == 1 and anchor.slip_ns == 0
    assert a.after(2 * P, P + 5_001 * MS) == P + 5_000 * MS + P  # a paced again from where it is
    assert b.after(P, 2 * MS) == P  # b keeps its own timeline


def test_an_arm_without_references_delays_the_other_by_at_most_slip_max():
    """One arm's references stop for 3 s (network, a dead estimator): each of its simulated cycles waits
    the lockstep timeout (0.25 s). Its consecutive late cycles slip the shared timeline by at most
    SLIP_MAX_NS in all, then that arm re-anchors alone: the other arm is delayed by at most 1 s, not
    slowed to 4 Hz for as long as the outage lasts. After it, a single stall slips both arms again."""
    anchor = SharedAnchor()
    events: list[str] = []
    a = SampleSchedule(P, 1.0, anchor, on_event=events.append)
    b = SampleSchedule(P, 1.0, anchor)
    now = 0
    assert a.after(0, now) is None and b.after(0, now) is None
    for k in range(1, 13):  # arm a: twelve cycles of 250 ms each
        now += 250 * MS
        assert a.after(k * P, now) is None
    assert events == ["late_cycles"] * 12 and a.late == 12
    slipped = anchor.slip_ns
    assert 0 < slipped <= SLIP_MAX_NS
    assert b.after(P, 2 * MS) == P + slipped  # b waited once, by the bounded slip
    dl = a.after(13 * P, now + MS)
    assert dl is not None and dl > now  # arm a paced again from where it is
    assert a.after(14 * P, dl + 30 * MS) is None  # a later single stall of 30 ms...
    assert anchor.slip_ns == slipped + 30 * MS - P  # ...slips both again (the episode had ended)


def test_a_sample_time_jump_re_anchors_that_loop_alone():
    anchor = SharedAnchor()
    s, other = SampleSchedule(P, 1.0, anchor), SampleSchedule(P, 1.0, anchor)
    assert s.after(0, 0) is None and other.after(0, 0) is None
    assert s.after(P, MS) == P
    assert s.after(10**12, 2 * MS) is None and s.jumps == 1  # far ahead: no sleep of 1000 s
    assert s.after(10**12 + P, 3 * MS) == 2 * MS + P
    assert s.after(5 * P, 4 * MS) is None and s.jumps == 2  # back (a reset): re-anchored, not "behind"
    assert s.late == 0 and anchor.slip_ns == 0
    assert other.after(P, MS) == P  # the other arm's schedule is unchanged


def test_two_arms_share_one_timeline_and_the_second_runs_at_its_phase():
    anchor = SharedAnchor()
    lead = SampleSchedule(P, 1.0, anchor)
    follow = SampleSchedule(P, 1.0, anchor, phase_ns=3 * MS)
    assert lead.after(0, 100) is None
    assert follow.after(0, 100 + 7 * MS) is None  # started 7 ms later: within a period, at once
    for k in range(1, 4):  # the samples of one sample time are due at the same instant plus the phase
        assert lead.after(k * P, 100 + k * P - 5 * MS) == 100 + k * P
        assert follow.after(k * P, 100 + k * P - 5 * MS) == 100 + k * P + 3 * MS


def test_speed_scales_the_schedule():
    s = SampleSchedule(P // 4, 4.0)
    assert s.after(0, 0) is None
    assert s.after(P, MS) == P // 4


def test_the_mirror_leader_runs_at_phase_zero_and_the_other_arm_later():
    from exo_ul8.config import load_config
    from services.sensor_io.component import arm_phase

    cfg = load_config(None)
    leader = cfg.arm("right")["mirror.leader"]
    other = "left" if leader == "right" else "right"
    assert arm_phase(leader, ["right", "left"], cfg.arm(leader)) == 0.0
    dt = cfg.arm(other).dt  # 10 ms
    assert arm_phase(other, ["right", "left"], cfg.arm(other)) * dt == pytest.approx(1e-3)  # capped at 1 ms
    assert arm_phase(other, ["right", "left"], cfg.arm(other), speed=10.0) == pytest.approx(0.3)  # 0.3 of 1 ms
    assert arm_phase(other, [other], cfg.arm(other)) == 0.0  # one arm alone: nothing to offset
