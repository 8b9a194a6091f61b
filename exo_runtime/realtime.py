"""Real-time options of a service process (``realtime.*`` in the config; docs/realtime.md).

Applied once at process start, before the Zenoh session opens, so every thread the process creates
afterwards (Zenoh's I/O threads, the service's loops) inherits the scheduling policy and the CPU
affinity. Each option is used where the OS permits it and skipped where it does not, with one log
line naming the option and the missing permission; a skipped option never stops a service.

* ``realtime.cpus``: CPU affinity (``os.sched_setaffinity``), e.g. ``"1"`` or ``"0,2-3"``.
* ``realtime.policy = "fifo"``: ``SCHED_FIFO`` at ``realtime.priority`` (needs CAP_SYS_NICE or an
  ``rtprio`` limit); ``"other"``: the normal scheduler at ``realtime.nice`` (lowering it below 0 needs
  CAP_SYS_NICE).
* ``realtime.switch_interval_us``: the interpreter's GIL switch interval (``sys.setswitchinterval``):
  a thread that wants the GIL while another runs Python code waits up to this long (CPython: 5 ms,
  five cycles of a 1 kHz loop).
* ``realtime.lock_memory``: ``mlockall(MCL_CURRENT | MCL_FUTURE)``, only with an unlimited memlock limit
  or as root (with a small limit, MCL_FUTURE would make later allocations fail: skipped instead).

``EXO_REALTIME`` (environment, e.g. ``policy=fifo,priority=80,cpus=1``) overrides the file's values for
one process: the compose file sets it per service. It is validated by the same config SPEC.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import resource
import sys
import threading
from typing import Any

from exo_ul8.config import ArmConfig
from exo_ul8.errors import ConfigError

log = logging.getLogger(__name__)

ENV = "EXO_REALTIME"
KEYS = ("policy", "priority", "nice", "cpus", "lock_memory", "spin_us", "switch_interval_us")
_MCL_CURRENT, _MCL_FUTURE = 1, 2


def parse_env(text: str) -> dict[str, Any]:
    """``"policy=fifo,priority=80,cpus=0,2-3"`` -> ``{"realtime.policy": "fifo", ...}`` (values typed:
    true/false, integers, floats, else strings). Items are separated by commas, spaces or semicolons;
    ``cpus`` may itself hold commas, so the text is split at the key names. Raises ConfigError naming a
    bad item."""
    pos = []
    for k in KEYS:
        i = text.find(f"{k}=")
        while i != -1:
            if i == 0 or text[i - 1] in ", ;":
                pos.append((i, k))
            i = text.find(f"{k}=", i + 1)
    pos.sort()
    if text.strip() and (not pos or text[: pos[0][0]].strip(" ,;")):
        raise ConfigError(f"{ENV}={text!r}: expected key=value items with keys {list(KEYS)}")
    out: dict[str, Any] = {}
    for n, (i, k) in enumerate(pos):
        end = pos[n + 1][0] if n + 1 < len(pos) else len(text)
        raw = text[i + len(k) + 1:end].strip(" ,;")
        out[f"realtime.{k}"] = raw if k == "cpus" else _typed(raw)
    return out


def _typed(raw: str) -> Any:
    if raw in ("true", "false"):
        return raw == "true"
    for conv in (int, float):
        try:
            return conv(raw)
        except ValueError:
            pass
    return raw


def effective(cfg: ArmConfig, env: str | None = None) -> ArmConfig:
    """``cfg`` with the ``EXO_REALTIME`` override applied (validated; ConfigError names the key)."""
    text = os.environ.get(ENV, "") if env is None else env
    if not text.strip():
        return cfg
    try:
        return cfg.with_changes(parse_env(text))
    except ConfigError as e:
        raise ConfigError(f"{ENV}: {e}") from None


def parse_cpus(spec: str) -> set[int]:
    """``"0,2-3"`` -> {0, 2, 3}."""
    cpus: set[int] = set()
    for part in filter(None, spec.split(",")):
        lo, _, hi = part.partition("-")
        cpus.update(range(int(lo), int(hi or lo) + 1))
    return cpus


def apply(cfg: ArmConfig, service: str) -> dict[str, str]:
    """Apply ``cfg``'s ``realtime.*`` to this process. Returns {option: "applied" | "skipped: why" |
    "default"}; logs one line per skipped option and one summary line."""
    res: dict[str, str] = {}
    cpus = cfg["realtime.cpus"]
    if cpus:
        want = parse_cpus(cpus)
        try:
            os.sched_setaffinity(0, want)
            res["cpus"] = "applied"
        except (OSError, AttributeError) as e:
            res["cpus"] = f"skipped: {e}"
    policy = cfg["realtime.policy"]
    if policy == "fifo":
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(cfg["realtime.priority"]))
            res["policy"] = "applied"
        except (OSError, AttributeError) as e:
            res["policy"] = f"skipped: {e} (SCHED_FIFO needs CAP_SYS_NICE or an rtprio limit)"
    nice = cfg["realtime.nice"]
    if policy == "other" and nice != 0:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, nice)
            res["nice"] = "applied"
        except (OSError, AttributeError) as e:
            res["nice"] = f"skipped: {e} (a negative nice value needs CAP_SYS_NICE)"
    if cfg["realtime.lock_memory"]:
        soft, _hard = resource.getrlimit(resource.RLIMIT_MEMLOCK)
        if soft != resource.RLIM_INFINITY and os.geteuid() != 0:
            res["lock_memory"] = (f"skipped: the memlock limit is {soft} bytes; locking future allocations needs "
                                  "an unlimited one (ulimit -l unlimited) or CAP_IPC_LOCK")
        else:
            err = _mlockall()
            res["lock_memory"] = "applied" if err == 0 else f"skipped: mlockall failed ({os.strerror(err)})"
    switch_us = round(float(cfg["realtime.switch_interval_us"]))
    if switch_us != round(sys.getswitchinterval() * 1e6):
        # always permitted (an interpreter setting); CPython keeps whole µs, truncated: +0.5 rounds
        sys.setswitchinterval((switch_us + 0.5) * 1e-6)
        res["switch_interval_us"] = "applied"
    for k, v in res.items():
        if v.startswith("skipped"):
            log.warning("%s: real-time option realtime.%s %s", service, k, v)
    if res:
        log.info("%s: real-time options: %s", service, ", ".join(f"{k} {v.split(':')[0]}" for k, v in res.items()))
    return res


def _mlockall() -> int:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            return 0
        return ctypes.get_errno()
    except (OSError, AttributeError):
        return 38  # ENOSYS


def apply_from_config(cfg: ArmConfig, service: str) -> dict[str, str]:
    """:func:`effective` then :func:`apply`: what a service calls at start."""
    return apply(effective(cfg), service)


#: how much nicer than its process a background thread of a control process runs (the recorder's writer)
BACKGROUND_NICE_STEP = 10


def demote_this_thread(what: str, step: int = BACKGROUND_NICE_STEP) -> str:
    """Run the calling thread below the control loop: SCHED_OTHER if the process runs SCHED_FIFO or
    SCHED_RR, and its nice value raised by ``step`` (Linux: per thread). Both are always permitted (a
    thread may lower its own priority). For the recorder's writer hosted with the loop (composed-all):
    a chunk close (zstd, CRC, the message index) runs ~2 ms at a time, and a woken arm thread queued
    behind it on the same core for 1.6 ms while the other core idled (``perf sched timehist``, stop 21).
    Returns what was done ("nice N" or "skipped: why")."""
    if not sys.platform.startswith("linux"):
        return "skipped: per-thread priorities are Linux only"
    tid = threading.get_native_id()
    try:
        if os.sched_getscheduler(tid) in (os.SCHED_FIFO, os.SCHED_RR):
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        nice = min(19, os.getpriority(os.PRIO_PROCESS, tid) + int(step))
        os.setpriority(os.PRIO_PROCESS, tid, nice)
    except (OSError, AttributeError) as e:
        log.info("%s: background priority skipped: %s", what, e)
        return f"skipped: {e}"
    log.debug("%s: background thread at nice %d", what, nice)
    return f"nice {nice}"
