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


#: an unpaced backend's loop (sim, replay) up to this far behind its schedule (wall clock, s) runs its next
#: cycles at once until it is on time again; further behind (a long stall) it re-anchors its schedule
CATCH_UP_S = 0.25


class SharedAnchor:
    """The wall-clock anchor of the first sample of any arm loop of one sensor_io process: (monotonic ns
    when it was taken, that sample's t_ns). Shared, the two arms' samples of one sample time are due at
    one wall-clock instant (mirror mode joins the arms in sample time)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._anchor: tuple[int, int] | None = None

    def take(self, t_ns: int, now_ns: int) -> tuple[int, int]:
        """The anchor (wall ns, sample t_ns); the first call sets it to (``now_ns``, ``t_ns``)."""
        with self._lock:
            if self._anchor is None:
                self._anchor = (now_ns, t_ns)
            return self._anchor


class SampleSchedule:
    """When an unpaced backend's next cycle is due: sample time ``t`` (ns) maps to the wall time
    ``wall0 + (t - t0) / speed`` (monotonic ns). :meth:`after` is called after each cycle with its
    sample's t_ns and returns the deadline to sleep until before the next read, or None to read at once.

    - Ahead by at most two periods: sleep until the sample's due time (an absolute deadline: a late
      wake-up never shifts the next one).
    - Behind by more than one period (a stall: counted once in :attr:`late`): no sleep, so the loop
      catches up with the wall clock in cycles run at once, and both arms stay on one timeline. Behind
      by more than :data:`CATCH_UP_S`: re-anchor at this sample instead (the loop's sample time then
      lags the wall clock for good; it never runs a long burst).
    - ``phase_ns`` offsets this loop on the shared timeline: sensor_io reads the mirror leader's arm at
      phase 0 and the other half a period later, so in one process the two arms' cycles do not start
      at the same instant (and the follower's sample finds the leader's target of the same sample time).
    - Ahead by more than two periods (sample time jumped, e.g. a replayed gap or a reset): re-anchor,
      counted in :attr:`jumps`, so a clock jump never makes the loop sleep for long."""

    def __init__(self, period_ns: int, speed: float, anchor: SharedAnchor | None = None,
                 catch_up_s: float = CATCH_UP_S, phase_ns: int = 0):
        self.period_ns, self.speed = int(period_ns), float(speed)
        self.phase_ns = int(phase_ns)  #: this loop's offset on the shared timeline (wall ns, < one period)
        self.catch_up_ns = int(catch_up_s * 1e9)
        self._shared = anchor
        self.wall0_ns: int | None = None
        self.t0_ns = 0
        self.behind = False
        self.late = 0   #: stalls: cycles that found the loop more than one period behind (once per stall)
        self.jumps = 0  #: re-anchors on a sample time ahead of the wall clock by more than two periods

    def after(self, t_ns: int, now_ns: int) -> int | None:
        """The monotonic ns to sleep until after the cycle of the sample at ``t_ns`` (or None: at once)."""
        if self.wall0_ns is None:
            self.wall0_ns, self.t0_ns = (self._shared.take(t_ns, now_ns) if self._shared is not None
                                         else (now_ns, t_ns))
        target = self.wall0_ns + self.phase_ns + int((t_ns - self.t0_ns) / self.speed)
        delay = target - now_ns
        if delay > 2 * self.period_ns:
            self.jumps += 1
            self.wall0_ns, self.t0_ns, self.behind = now_ns - self.phase_ns, t_ns, False
            return None
        if delay > 0:
            self.behind = False
            return target
        if delay >= -self.period_ns:
            self.behind = False
            return None
        if not self.behind:
            self.late += 1
            self.behind = True
        if delay < -self.catch_up_ns:
            self.wall0_ns, self.t0_ns, self.behind = now_ns - self.phase_ns, t_ns, False
        return None
