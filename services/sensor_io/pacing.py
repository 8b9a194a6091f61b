"""Pacing of sensor_io's control cycle: sleep until an absolute deadline on the monotonic clock.

``Event.wait(delay)`` overshoots a deadline by the kernel's timer slack (50 µs by default for a
normal thread) plus the wake-up latency (74-92 µs at p50 measured on the 2-core bench machine), and a
relative delay computed after the cycle's work drifts. :class:`Pacer` instead

* sleeps with ``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`` (through ctypes, which releases the
  GIL) to an absolute deadline, so a late wake-up never shifts the next deadline;
* sets the calling thread's timer slack to 1 ns (``prctl(PR_SET_TIMERSLACK)``, permitted to every
  process) when it is created, which removes the 50 µs slack (p50 overshoot ~15-20 µs instead of ~70);
* optionally spins the last ``spin_s`` before the deadline (``realtime.spin_us``), which brings the
  overshoot to about 1 µs at the cost of that much CPU per cycle;
* wakes at least every ``STOP_POLL_S`` to honour a stop event.

Where ctypes, ``clock_nanosleep`` or ``prctl`` are missing (not Linux), it falls back to
``time.sleep`` (which is itself a monotonic sleep), and logs that once.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import sys
import threading
import time
from collections.abc import Callable

log = logging.getLogger(__name__)

STOP_POLL_S = 0.05  #: longest single sleep, so a stop is seen within this
_CLOCK_MONOTONIC = 1
_TIMER_ABSTIME = 1
_PR_SET_TIMERSLACK = 29


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def _load_libc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.clock_nanosleep.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.c_void_p]
        libc.clock_nanosleep.restype = ctypes.c_int
        return libc
    except (OSError, AttributeError):
        return None


_LIBC = _load_libc()
_warned = False


def set_timer_slack_ns(ns: int = 1) -> bool:
    """Set the calling thread's timer slack (Linux). Returns False where it is not available."""
    if _LIBC is None:
        return False
    try:
        return _LIBC.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0) == 0
    except AttributeError:
        return False


class Pacer:
    """Sleep until absolute monotonic deadlines (ns). Create it in the thread that paces (the timer
    slack is per thread). ``spin_s``: busy-wait this long before each deadline (0 = never)."""

    def __init__(self, spin_s: float = 0.0):
        global _warned
        self.spin_ns = max(0, int(spin_s * 1e9))
        self.precise = _LIBC is not None and set_timer_slack_ns(1)
        if not self.precise and not _warned:
            _warned = True
            log.info("pacing: clock_nanosleep/prctl not available here: time.sleep pacing (coarser)")
        self._libc: ctypes.CDLL | None = _LIBC if self.precise else None
        self._ts = _Timespec()

    def sleep_until(self, deadline_ns: int, stop: threading.Event | None = None) -> bool:
        """Return once ``time.monotonic_ns() >= deadline_ns`` (True) or ``stop`` is set (False)."""
        wake_ns = deadline_ns - self.spin_ns
        while True:
            if stop is not None and stop.is_set():
                return False
            now = time.monotonic_ns()
            if now >= wake_ns:
                break
            chunk_end = min(wake_ns, now + int(STOP_POLL_S * 1e9))
            if self._libc is not None:
                self._ts.tv_sec, self._ts.tv_nsec = divmod(chunk_end, 1_000_000_000)
                self._libc.clock_nanosleep(_CLOCK_MONOTONIC, _TIMER_ABSTIME, ctypes.byref(self._ts), None)
            else:
                time.sleep((chunk_end - now) / 1e9)
        while time.monotonic_ns() < deadline_ns:  # the spin (only when spin_ns > 0 or a wake-up was early)
            pass
        return True


#: a loop whose first sample is due this far from now on the shared timeline (the other arm's sample clock
#: started elsewhere, e.g. replayed recordings) anchors on its own
START_MISMATCH_NS = 1_000_000_000
#: the longest stall (ns) that slips the shared timeline; a loop further behind re-anchors alone, so no
#: loop ever waits longer than this for the other arm
SLIP_MAX_NS = 1_000_000_000


class SharedAnchor:
    """The timeline of the arm loops of one sensor_io process: the wall-clock anchor of the first sample
    of any of them (monotonic ns when it was taken, that sample's t_ns) and a slip (ns) that every loop
    adds, so the two arms' samples of one sample time stay due at one wall-clock instant (mirror mode
    joins the arms in sample time) whichever arm stalled."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._anchor: tuple[int, int] | None = None
        self.slip_ns = 0  #: how much later than the anchor says the timeline now runs (ns)

    def take(self, t_ns: int, now_ns: int) -> tuple[int, int]:
        """The anchor (wall ns, sample t_ns); the first call sets it to (``now_ns``, ``t_ns``)."""
        with self._lock:
            if self._anchor is None:
                self._anchor = (now_ns, t_ns)
            return self._anchor

    def slip(self, ns: int) -> None:
        """Every loop's schedule runs ``ns`` later from now on (a loop stalled more than a period)."""
        with self._lock:
            self.slip_ns += int(ns)


class SampleSchedule:
    """When an unpaced backend's next cycle is due: sample time ``t`` (ns) maps to the wall time
    ``wall0 + slip + phase + (t - t0) / speed`` (monotonic ns) on a timeline shared by the process's arm
    loops (:class:`SharedAnchor`; without one, the loop's own). :meth:`after` is called after each cycle
    with its sample's t_ns and returns the deadline to sleep until before the next read, or None to read
    at once.

    - Due later: sleep until the sample's due time (an absolute deadline: a late wake-up never shifts
      the next one).
    - Behind by at most one period: the next read at once (no sleep), still on the timeline.
    - Behind by more than one period (a stall, counted in :attr:`late`): the whole timeline slips by the
      lateness, so the other arm waits as long and the two arms' sample clocks never drift apart (before,
      each loop re-anchored on its own and the arms drifted apart by their stalls). No burst of cycles
      to catch up: in one process the arm that catches up would feed the other arm's mirror old samples.
      A loop whose consecutive late cycles would slip it by more than :data:`SLIP_MAX_NS` in all (its
      references time out, so each simulated cycle waits the lockstep timeout; or a backend call blocked
      for seconds) re-anchors alone instead, so one arm's outage delays the other by at most that.
    - ``phase_ns`` offsets this loop on the timeline: sensor_io reads the mirror leader's arm at phase 0
      and the other arm a little later, so in one process the two arms' cycles do not start at the same
      instant and the follower's sample finds the leader's target of the same sample time.
    - A sample time that steps back, or ahead by more than two periods (a replayed gap, a reset): this
      loop alone re-anchors there, counted in :attr:`jumps`, so a jump never makes the loop sleep long."""

    def __init__(self, period_ns: int, speed: float, anchor: SharedAnchor | None = None, phase_ns: int = 0,
                 on_event: Callable[[str], None] | None = None):
        self.period_ns, self.speed = int(period_ns), float(speed)
        #: called with "late_cycles" or "clock_jumps" at each stall or jump (sensor_io counts them in Status)
        self._on_event = on_event if on_event is not None else (lambda _name: None)
        self.phase_ns = int(phase_ns)  #: this loop's offset on the shared timeline (wall ns, < one period)
        self._shared = anchor if anchor is not None else SharedAnchor()
        self._step_max_ns = 2 * self.period_ns * self.speed  # a sample-time step beyond this is a jump
        self.wall0_ns: int | None = None
        self.t0_ns = 0
        self.own_ns = 0  #: this loop's own re-anchoring after sample-time jumps (ns)
        self._t_prev: int | None = None
        self.late = 0   #: stalls: cycles that found the loop more than one period behind
        self._episode_slip_ns = 0  # how far this loop's current run of late cycles slipped the timeline (ns)
        self.jumps = 0  #: re-anchors on a sample time that stepped back or far ahead

    def _due(self, t_ns: int) -> int:
        assert self.wall0_ns is not None
        return (self.wall0_ns + self._shared.slip_ns + self.own_ns + self.phase_ns
                + int((t_ns - self.t0_ns) / self.speed))

    def after(self, t_ns: int, now_ns: int) -> int | None:
        """The monotonic ns to sleep until after the cycle of the sample at ``t_ns`` (or None: at once)."""
        if self.wall0_ns is None:
            self.wall0_ns, self.t0_ns = self._shared.take(t_ns, now_ns)
            if abs(self._due(t_ns) - now_ns) > START_MISMATCH_NS:  # another time base than the other arm's
                self.own_ns = now_ns - self._due(t_ns)
        prev, self._t_prev = self._t_prev, t_ns
        if prev is not None and not 0 <= t_ns - prev <= self._step_max_ns:
            self.jumps += 1
            self._on_event("clock_jumps")
            self.own_ns += now_ns - self._due(t_ns)
            return None
        target = self._due(t_ns)
        delay = target - now_ns
        if delay >= -self.period_ns:  # on time (or within a period): the late episode, if any, is over
            self._episode_slip_ns = 0
            return target if delay > 0 else None
        self.late += 1
        self._on_event("late_cycles")
        if self._episode_slip_ns - delay > SLIP_MAX_NS:
            # late cycle after cycle for more than SLIP_MAX_NS in all (its references time out: each
            # simulated cycle waits the lockstep timeout), or stood still that long at once: this loop
            # re-anchors alone, the other arm goes on
            self.own_ns -= delay
        else:
            self._episode_slip_ns -= delay
            self._shared.slip(-delay)
        return None
