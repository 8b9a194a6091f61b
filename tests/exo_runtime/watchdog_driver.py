"""``python tests/exo_runtime/watchdog_driver.py COMPONENT ... [options]``: ``exo run`` as the image
runs it (:func:`exo_runtime.run.cli`), with two test-only ways to make the process unhealthy:

- SIGUSR1: the process stalls *holding the GIL* (libc ``sleep`` through :class:`ctypes.PyDLL`, which
  keeps the GIL during the call): no Python thread runs any more, only faulthandler's C thread;
- SIGUSR2: the next call of any handler of the component named by ``EXO_TEST_FAULT`` (default
  ``reference``) raises a bug (RuntimeError), which the host latches as a fault.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from exo_runtime import host as host_mod  # noqa: E402
from exo_runtime.run import cli  # noqa: E402

FAULT_COMPONENT = os.environ.get("EXO_TEST_FAULT", "reference")
_inject = {"fault": False}


def _stall(_signum: int, _frame: object) -> None:
    ctypes.PyDLL(None).sleep(3600)


def _arm_fault(_signum: int, _frame: object) -> None:
    _inject["fault"] = True


_reads = host_mod.ComponentHost.reads


def _reads_with_fault(self, key, msg_type, handler, arm=None):  # type: ignore[no-untyped-def]
    if self.service != FAULT_COMPONENT:
        return _reads(self, key, msg_type, handler, arm)

    def wrapped(msg):  # type: ignore[no-untyped-def]
        if _inject["fault"]:
            raise RuntimeError("injected bug (watchdog test)")
        handler(msg)

    return _reads(self, key, msg_type, wrapped, arm)


if __name__ == "__main__":
    host_mod.ComponentHost.reads = _reads_with_fault  # type: ignore[method-assign]
    signal.signal(signal.SIGUSR1, _stall)
    signal.signal(signal.SIGUSR2, _arm_fault)
    raise SystemExit(cli())
