"""In-process watchdog of a service process: an *unhealthy* process exits, so the container's
``restart: unless-stopped`` brings it back, as a new producer run, in hold (docs/deploy.md, section 5).

Compose and Docker do not restart an unhealthy container, and a watchdog holding the Docker socket
has more privilege than a control process should give anything. So the process judges itself, on
the host's heartbeat (one beat per round of the ``host-status`` thread, 1 Hz), and a stuck process
is caught by a C thread that needs no interpreter:

============  =====================================================================  ======
unhealthy     what                                                                   exit
============  =====================================================================  ======
stall         no heartbeat for ``stall_s``: the interpreter is stuck (a C call        1
              holding the GIL, a deadlock of the status thread, a process stopped
              and continued). :func:`faulthandler.dump_traceback_later` (armed at
              every beat, a C thread, no GIL needed) writes every thread's stack
              to stderr ("Timeout (0:00:10)!") and ends the process with ``_exit(1)``.
fault         a hosted component latched ``fault`` (a handler bug, Status             3
              ``handler_error``) for ``fault_s``: it holds and gets no input until
              the process restarts, so the process exits (after the fault's Status
              went out) and the restart clears it, in hold
router lost   the session had a router and has none for ``router_s`` (a client       3
              whose link does not come back)
stopped       a process stopped for good (SIGSTOP) runs no thread at all: the         137
              container's healthcheck (:func:`check_heartbeat`, ``python -m
              exo_runtime.watchdog check``) finds its heartbeat file older than
              ``stall_s`` and SIGKILLs it (same uid, no capability)
============  =====================================================================  ======

What is **not** unhealthy: a router that is missing at start (the session is retried with back-off,
one log line per attempt, :func:`exo_runtime.session.connect_with_retry`; no exit, so no restart loop
while the router is down), a router blip shorter than ``router_s`` (Zenoh clients reconnect; the
arm holds on stale inputs meanwhile), rejected input (counted, shown in Status). A process the
watchdog ends logs ONE line naming why (``WARNING``/``ERROR exo_runtime.watchdog: control: watchdog:
...; exit 3``), then closes in order (its liveliness tokens go at once).

After the restart the process is a new producer run (:mod:`exo_ul8.runs`): the reference starts in
``not_armed``, a downstream reference holds on ``estimator_restart``, sensor_io's guard on
``reference_restart``, until an explicit ``exo arm``. A fault that recurs at every start therefore
shows as a hold that never clears, a climbing restart count (``docker compose ps``) and one line per
exit: never as motion.

Options: ``EXO_WATCHDOG="stall_s=10,fault_s=5,router_s=60,heartbeat_file=/tmp/exo-heartbeat"``
in the process's environment (compose sets it for every service); unset or empty: no watchdog (the
local launcher and the tests' own hosts). A value 0 disables that check.
"""

from __future__ import annotations

import faulthandler
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from exo_ul8.errors import ConfigError

log = logging.getLogger(__name__)

ENV = "EXO_WATCHDOG"
EXIT_STALL = 1  #: faulthandler's _exit(1): its code cannot be chosen
EXIT_UNHEALTHY = 3  #: a latched component fault or a lost router
#: how long a process the watchdog (or a signal) stops may take to close before faulthandler ends it
CLOSE_GRACE_S = 120.0
#: the host's heartbeat period (one round of its status thread)
BEAT_S = 1.0


@dataclass(frozen=True)
class WatchdogOptions:
    """``stall_s``: seconds without a heartbeat before faulthandler ends the process (>= 3 beats);
    ``fault_s``: seconds a component may stay faulted; ``router_s``: seconds without a router;
    ``heartbeat_file``: written at every beat for the container's healthcheck ("" = none). 0 disables."""

    stall_s: float = 10.0
    fault_s: float = 5.0
    router_s: float = 60.0
    heartbeat_file: str = ""


def parse_options(text: str) -> WatchdogOptions:
    """``"stall_s=10,fault_s=5"`` -> options; an unknown key or a bad value raises ConfigError naming it."""
    opts = WatchdogOptions()
    known = {f.name: f.type for f in fields(WatchdogOptions)}
    for item in filter(None, (part.strip() for part in text.split(","))):
        key, sep, value = item.partition("=")
        key, value = key.strip(), value.strip()
        if not sep or key not in known:
            raise ConfigError(f"{ENV}: unknown option {item!r}; known: {', '.join(known)}")
        if key == "heartbeat_file":
            opts = replace(opts, heartbeat_file=value)
            continue
        try:
            seconds = float(value)
        except ValueError:
            raise ConfigError(f"{ENV}: {key}={value!r} is not a number of seconds") from None
        if not (seconds == 0 or 0 < seconds <= 3600):
            raise ConfigError(f"{ENV}: {key}={value!r} must be 0 (off) or in (0, 3600] s")
        if key == "stall_s" and 0 < seconds < 3 * BEAT_S:
            raise ConfigError(f"{ENV}: stall_s={value!r} must be at least {3 * BEAT_S:g} s "
                              f"(the heartbeat is {BEAT_S:g} s)")
        opts = replace(opts, stall_s=seconds) if key == "stall_s" else (
            replace(opts, fault_s=seconds) if key == "fault_s" else replace(opts, router_s=seconds))
    return opts


class WatchdogCore:
    """The decision, without threads or Zenoh: fed one observation per heartbeat, it says why the
    process must exit (or None). ``faulted``: "service: detail" of every faulted component;
    ``routers``: routers the session is linked to (None: unknown / not a client)."""

    def __init__(self, opts: WatchdogOptions):
        self.opts = opts
        self._fault_since: float | None = None
        self._lost_since: float | None = None
        self._had_router = False

    def observe(self, t_s: float, faulted: list[str], routers: int | None) -> str | None:
        if faulted:
            if self._fault_since is None:
                self._fault_since = t_s
            held = t_s - self._fault_since
            if self.opts.fault_s > 0 and held >= self.opts.fault_s:
                return (f"component fault latched for {held:.1f} s ({faulted[0]}); exiting so that the restart "
                        "clears it, in hold")
        else:
            self._fault_since = None
        if routers is None:
            return None
        if routers > 0:
            self._had_router, self._lost_since = True, None
            return None
        if not self._had_router:
            return None
        if self._lost_since is None:
            self._lost_since = t_s
        lost = t_s - self._lost_since
        if self.opts.router_s > 0 and lost >= self.opts.router_s:
            return (f"no router for {lost:.1f} s (the link did not come back); exiting so that the restart "
                    "reconnects, in hold")
        return None


def _process_start_ticks(pid: int | str = "self") -> str:
    """The start time of a process (field 22 of /proc/PID/stat): with the pid, it names one process
    (a pid reused by a restarted container's process has another start time)."""
    stat = Path(f"/proc/{pid}/stat").read_text()
    return stat.rsplit(")", 1)[1].split()[19]


class Watchdog:
    """The watchdog of one host process (see the module docstring); :meth:`beat` runs on the host's
    heartbeat, :meth:`close` before the host closes."""

    def __init__(self, host: Any, opts: WatchdogOptions, label: str,
                 clock: Callable[[], float] = time.monotonic):
        self.host, self.opts, self.label, self.clock = host, opts, label, clock
        self.core = WatchdogCore(opts)
        self.reason: str | None = None  #: why the watchdog ended the process (then it exits EXIT_UNHEALTHY)
        self._lock = threading.Lock()
        self._start_ticks = ""
        self._closed = False

    def start(self) -> None:
        if self.opts.heartbeat_file:
            try:
                self._start_ticks = _process_start_ticks()
            except OSError:
                self._start_ticks = ""
        self._arm_stall(self.opts.stall_s)
        self.beat()
        self.host.heartbeat_hooks.append(self.beat)
        log.info("%s: watchdog on (stall %g s, fault %g s, router %g s%s)", self.label, self.opts.stall_s,
                 self.opts.fault_s, self.opts.router_s,
                 f", heartbeat {self.opts.heartbeat_file}" if self.opts.heartbeat_file else "")

    def _arm_stall(self, seconds: float) -> None:
        if seconds > 0:
            faulthandler.dump_traceback_later(seconds, repeat=False, file=sys.stderr, exit=True)

    def beat(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._arm_stall(self.opts.stall_s)
            self._write_heartbeat()
            if self.reason is not None:
                return
            faulted = [f"{ch.service}: {ch.faulted[1]} on {ch.faulted[0]}"
                       for ch in list(self.host.components.values()) if ch.faulted is not None]
            reason = self.core.observe(self.clock(), faulted, self._routers())
            if reason is None:
                return
            self.reason = reason
        log.error("%s: watchdog: %s; exit %d", self.label, reason, EXIT_UNHEALTHY)
        self.host.stop.set()

    def _routers(self) -> int | None:
        try:
            return len(self.host.session.info.routers_zid())
        except Exception:  # a closing session, or a session kind without routers
            return None

    def _write_heartbeat(self) -> None:
        path = self.opts.heartbeat_file
        if not path:
            return
        try:
            tmp = f"{path}.tmp"
            with open(tmp, "w") as f:
                f.write(f"{os.getpid()} {self._start_ticks} {self.opts.stall_s:g}\n")
            os.replace(tmp, path)
        except OSError as e:  # a read-only file system: the in-process checks still work
            log.debug("heartbeat file %s: %s", path, e)

    def close(self) -> None:
        """Before the host closes: no more verdicts; faulthandler stays armed with a long grace, so a
        close that hangs still ends the process."""
        with self._lock:
            self._closed = True
        self._arm_stall(max(self.opts.stall_s, CLOSE_GRACE_S) if self.opts.stall_s > 0 else 0)

    def finished(self) -> None:
        """The host is closed: the process is about to exit normally."""
        faulthandler.cancel_dump_traceback_later()
        if self.opts.heartbeat_file:
            try:
                os.unlink(self.opts.heartbeat_file)
            except OSError:
                pass


def options_from_env(environ: dict[str, str] | None = None) -> WatchdogOptions | None:
    """The options of ``EXO_WATCHDOG`` (ConfigError on a bad value), None if unset or empty."""
    text = (os.environ if environ is None else environ).get(ENV, "").strip()
    return parse_options(text) if text else None


def start(host: Any, opts: WatchdogOptions | None, label: str) -> Watchdog | None:
    """The hook of :func:`exo_runtime.host._run` once the host runs: a started :class:`Watchdog`, or
    None without options."""
    if opts is None:
        return None
    dog = Watchdog(host, opts, label)
    dog.start()
    return dog


# --------------------------------------------------------------------------- the healthcheck side
def check_heartbeat(path: str, now: float | None = None, kill: Callable[[int, int], None] = os.kill) -> str | None:
    """Called by the container's healthcheck: if the heartbeat file names a live process (pid and
    start time) whose last beat is older than its ``stall_s`` (plus two beats), that process is stuck
    beyond what its own watchdog can catch (stopped): SIGKILL it and say why. No file, a file of an
    earlier process (a restarted container keeps its /tmp), or a fresh beat: None."""
    try:
        text = Path(path).read_text().split()
        age = (time.time() if now is None else now) - os.stat(path).st_mtime
    except OSError:
        return None
    if len(text) != 3:
        return None
    pid_s, ticks, stall_s = text
    try:
        pid, stall = int(pid_s), float(stall_s)
        if not ticks or _process_start_ticks(pid) != ticks:
            return None
    except (ValueError, OSError):
        return None
    if stall <= 0 or age <= stall + 2 * BEAT_S:
        return None
    kill(pid, signal.SIGKILL)
    return (f"process {pid} gave no heartbeat for {age:.0f} s (stall_s {stall:g}): killed, the container "
            "restarts it in hold")


def main(argv: list[str] | None = None) -> int:
    """``python -m exo_runtime.watchdog check HEARTBEAT_FILE [-- COMMAND ...]``: the heartbeat check,
    then (if it passed) the rest of the healthcheck, e.g. ``exo status --check ...``: its exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if len(argv) < 2 or argv[0] != "check":
        print("usage: python -m exo_runtime.watchdog check HEARTBEAT_FILE [-- COMMAND ...]", file=sys.stderr)
        return 2
    path, rest = argv[1], argv[2:]
    why = check_heartbeat(path)
    if why is not None:
        print(f"unhealthy: {why}", file=sys.stderr)
        return 1
    if rest[:1] == ["--"]:
        rest = rest[1:]
    if not rest:
        return 0
    os.execvp(rest[0], rest)
    return 127  # not reached


if __name__ == "__main__":
    sys.exit(main())
