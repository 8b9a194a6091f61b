"""exo_runtime.watchdog: an unhealthy service process exits (stalled: 1, a latched fault or a lost
router: 3) so its container's ``restart: unless-stopped`` brings it back, as a new producer run that
holds until an explicit re-arm. The decision as a pure core; the healthcheck's heartbeat check on a
real stopped process; and the whole path on real processes over Zenoh: the control process
(estimator + reference, ``exo run``) stalls holding the GIL, then faults, each time it exits with the
documented code, and restarted (as compose would) it is a new run whose references hold until the
test re-arms it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from exo_runtime import watchdog
from exo_runtime.watchdog import EXIT_STALL, EXIT_UNHEALTHY, WatchdogCore, WatchdogOptions, check_heartbeat
from exo_ul8.errors import ConfigError

REPO = Path(__file__).resolve().parents[2]
DRIVER = Path(__file__).with_name("watchdog_driver.py")


# --------------------------------------------------------------------------- options and the core
def test_options_parse_and_refuse_naming_the_key():
    opts = watchdog.parse_options("stall_s=10, fault_s=0,router_s=30,heartbeat_file=/tmp/x")
    assert opts == WatchdogOptions(stall_s=10, fault_s=0, router_s=30, heartbeat_file="/tmp/x")
    assert watchdog.options_from_env({}) is None and watchdog.options_from_env({"EXO_WATCHDOG": " "}) is None
    for bad, word in [("stall=3", "stall="), ("fault_s=abc", "fault_s"), ("router_s=-1", "router_s"),
                      ("stall_s=1", "stall_s"), ("fault_s=nan", "fault_s"), ("router_s=inf", "router_s")]:
        with pytest.raises(ConfigError, match=word):
            watchdog.parse_options(bad)


def test_a_fault_exits_only_once_it_lasted_fault_s():
    core = WatchdogCore(WatchdogOptions(fault_s=5, router_s=0))
    assert core.observe(0.0, [], 1) is None
    assert core.observe(1.0, ["reference: boom"], 1) is None
    assert core.observe(5.9, ["reference: boom"], 1) is None
    why = core.observe(6.0, ["reference: boom"], 1)
    assert why is not None and "reference: boom" in why and "5.0 s" in why


def test_the_fault_clock_restarts_when_no_component_is_faulted():
    core = WatchdogCore(WatchdogOptions(fault_s=2, router_s=0))
    assert core.observe(0.0, ["x"], 1) is None
    assert core.observe(1.5, [], 1) is None
    assert core.observe(3.0, ["x"], 1) is None and core.observe(4.9, ["x"], 1) is None
    assert core.observe(5.0, ["x"], 1) is not None


def test_a_router_blip_is_not_unhealthy_a_lasting_loss_is():
    core = WatchdogCore(WatchdogOptions(fault_s=0, router_s=30))
    assert core.observe(0.0, [], 1) is None
    for t in (1.0, 10.0, 29.0):  # a router restart: the client reconnects by itself
        assert core.observe(t, [], 0) is None
    assert core.observe(30.0, [], 1) is None  # back: the clock restarts
    assert core.observe(59.0, [], 0) is None
    assert core.observe(88.9, [], 0) is None
    why = core.observe(89.0, [], 0)
    assert why is not None and "no router for 30.0 s" in why


def test_no_router_check_before_a_router_was_seen_or_when_unknown():
    """A peer session, or one that never had a router (the router is retried before the host runs)."""
    core = WatchdogCore(WatchdogOptions(fault_s=0, router_s=1))
    assert all(core.observe(t, [], 0) is None for t in (0.0, 10.0, 100.0))
    assert all(core.observe(t, [], None) is None for t in (200.0, 300.0))
    off = WatchdogCore(WatchdogOptions(fault_s=0, router_s=0))
    assert off.observe(0.0, [], 1) is None and off.observe(1e4, [], 0) is None


# --------------------------------------------------------------------------- the healthcheck side
def _heartbeat(path: Path, pid: int, ticks: str, stall_s: float, age_s: float) -> None:
    path.write_text(f"{pid} {ticks} {stall_s:g}\n")
    t = time.time() - age_s
    os.utime(path, (t, t))


def test_the_healthcheck_kills_a_stopped_process_and_only_that(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    try:
        os.kill(proc.pid, signal.SIGSTOP)  # a stopped process: none of its threads runs
        ticks = watchdog._process_start_ticks(proc.pid)
        hb = tmp_path / "hb"
        _heartbeat(hb, proc.pid, ticks, 10, age_s=5)
        assert check_heartbeat(str(hb)) is None  # a fresh beat
        _heartbeat(hb, proc.pid, str(int(ticks) + 1), 10, age_s=60)
        assert check_heartbeat(str(hb)) is None  # another process with that pid (a restarted container's)
        _heartbeat(hb, proc.pid, ticks, 0, age_s=60)
        assert check_heartbeat(str(hb)) is None  # stall check off
        assert check_heartbeat(str(tmp_path / "none")) is None  # not started yet (waiting for the router)
        _heartbeat(hb, proc.pid, ticks, 10, age_s=60)
        why = check_heartbeat(str(hb))
        assert why is not None and f"process {proc.pid}" in why
        assert proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)


def test_the_healthcheck_command_runs_the_rest_when_the_beat_is_fresh(tmp_path):
    hb = tmp_path / "hb"
    hb.write_text(f"{os.getpid()} {watchdog._process_start_ticks()} 10\n")
    ok = subprocess.run([sys.executable, "-m", "exo_runtime.watchdog", "check", str(hb), "--", sys.executable, "-c",
                         "raise SystemExit(7)"], cwd=REPO)
    assert ok.returncode == 7  # the liveliness check's own code
    assert subprocess.run([sys.executable, "-m", "exo_runtime.watchdog"], cwd=REPO,
                          capture_output=True).returncode == 2


# --------------------------------------------------------------------------- the whole path, processes
class Control:
    """The control process (estimator + reference of one arm) as the compose file runs it, through
    the driver (SIGUSR1: stall holding the GIL; SIGUSR2: a handler bug in the reference)."""

    def __init__(self, endpoint: str, log_dir: Path, options: str):
        self.endpoint, self.log_dir, self.options = endpoint, log_dir, options
        self.proc: subprocess.Popen | None = None
        self.n = 0

    def start(self) -> None:
        self.n += 1
        self.log = self.log_dir / f"control-{self.n}.log"
        with open(self.log, "wb") as f:
            self.proc = subprocess.Popen(
                [sys.executable, str(DRIVER), "estimator", "reference", "--arm", "right", "--connect", self.endpoint],
                stdout=f, stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True,
                env=dict(os.environ, PYTHONUNBUFFERED="1", EXO_WATCHDOG=self.options))

    def wait_exit(self, timeout_s: float = 120) -> int:
        assert self.proc is not None
        return self.proc.wait(timeout=timeout_s)

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)


def _first_reference(fake, timeout_s: float = 120.0):
    """Cycle until the (re)started process answers (bounded)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ref = fake.cycle(timeout_s=1.0)
        if ref is not None:
            return ref
    raise AssertionError("the control process never answered")


def _held_until_rearm(fake, run: int, n: int = 25) -> None:
    """``n`` references of the new run, every one a hold: nothing moves before the explicit arm."""
    got = 0
    for _ in range(10 * n):
        ref = fake.cycle(timeout_s=2.0)
        if ref is None or ref.run != run:
            continue
        assert ref.mode == "hold", ref
        got += 1
        if got == n:
            return
    raise AssertionError(f"only {got} references of run {run}")


@pytest.mark.slow
def test_a_stalled_or_faulted_control_process_exits_and_comes_back_held(router, session_factory, tmp_path):
    from tests.e2e.helpers import FakeSensorIO

    control = Control(router, tmp_path, "stall_s=8,fault_s=1,router_s=0")
    fake = FakeSensorIO(session_factory(), "right")
    try:
        control.start()
        first = _first_reference(fake)
        assert first.mode == "hold"  # starts not armed
        run1 = fake.arm_and_wait().run
        assert run1 != 0

        # ---- stalled holding the GIL: faulthandler's C thread ends it, exit 1, every thread's stack dumped
        control.proc.send_signal(signal.SIGUSR1)
        assert control.wait_exit() == EXIT_STALL
        text = control.text()
        assert "Timeout (0:00:08)!" in text and "_stall" in text, text[-3000:]

        control.start()  # what restart: unless-stopped does
        ref = _first_reference(fake)
        run2 = ref.run
        assert run2 not in (0, run1)  # a new producer run
        _held_until_rearm(fake, run2)
        assert fake.arm_and_wait().run == run2

        # ---- a handler bug latched as a fault: the watchdog ends it after fault_s, exit 3, one line why
        control.proc.send_signal(signal.SIGUSR2)
        deadline = time.monotonic() + 120
        while control.proc.poll() is None and time.monotonic() < deadline:
            fake.cycle(timeout_s=0.5)  # samples reach the faulty handler; a faulted reference answers nothing
        assert control.wait_exit() == EXIT_UNHEALTHY
        lines = [ln for ln in control.text().splitlines() if "ERROR exo_runtime.watchdog" in ln]
        assert len(lines) == 1 and "component fault latched" in lines[0] and "reference" in lines[0], lines
        assert "exit 3" in lines[0]

        control.start()
        run3 = _first_reference(fake).run
        assert run3 not in (0, run1, run2)
        _held_until_rearm(fake, run3)
        assert fake.arm_and_wait().run == run3
    finally:
        control.stop()
        fake.close()
