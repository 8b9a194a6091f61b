"""The machine's own floor for a paced loop: sensor_io's pacer doing no work.

    python bench/floor.py [--rate 1000] [--seconds 20] [--config FILE] [--json]

One thread paces at the loop's rate with sensor_io's pacer (``services.sensor_io.pacing.Pacer``:
``clock_nanosleep`` to absolute deadlines, timer slack 1 ns, ``realtime.spin_us``) under the real-time
options a service applies at start (the config's ``realtime.*``, ``EXO_REALTIME`` over them), and does
nothing else: no Zenoh, no numpy, no other thread. What it measures is what the machine (its scheduler,
its timers, the hypervisor, kernel threads) does to a thread that only wants to run once a period.

* ``lateness``: each wake-up - its deadline (p50 / p99 / max, µs).
* ``stall_fraction``: the share of periods in which the thread woke more than one period late. After
  such a stall the deadlines re-anchor at the wake-up, as ``SampleSchedule`` does, so a stall counts
  once however long it was. A loop whose every cycle finishes within a period on time still misses
  these: it is the floor of bench/loop.py's ``missed_fraction`` on this machine (a lower bound: the
  loop's cycle also misses when a shorter stall lands while it works).
* ``half_fraction``: the share of periods woken more than half a period late.

bench/loop.py and bench/mirror.py run it as their third same-run baseline, in its own process before
the stack starts (``floor_stall_fraction``, ``floor_p99_us`` in their rows). A benchmark, not a test.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

#: default seconds of the floor baseline that bench/loop.py and bench/mirror.py run before each run
FLOOR_S = 15.0


def measure_floor(rate_hz: float, seconds: float, spin_s: float = 0.0) -> dict:
    """Pace this thread at ``rate_hz`` for ``seconds`` with sensor_io's pacer; the figures of the module
    docstring (lateness in µs, fractions of the periods)."""
    from services.sensor_io.pacing import Pacer

    period_ns = int(round(1e9 / rate_hz))
    n = max(1, int(seconds * rate_hz))
    pacer = Pacer(spin_s=spin_s)
    late_ns = [0] * n
    stalls = half = 0
    deadline = time.monotonic_ns() + period_ns
    for k in range(n):
        pacer.sleep_until(deadline)
        now = time.monotonic_ns()
        late = now - deadline
        late_ns[k] = late
        if late > period_ns:
            stalls += 1
            deadline = now + period_ns  # re-anchor: one stall, one count
        else:
            half += late > period_ns // 2
            deadline += period_ns
    late_ns.sort()
    return {"rate_hz": rate_hz, "seconds": seconds, "periods": n, "precise": pacer.precise,
            "p50_us": late_ns[n // 2] / 1e3, "p99_us": late_ns[min(n - 1, int(n * 0.99))] / 1e3,
            "max_us": late_ns[-1] / 1e3, "stall_fraction": stalls / n, "half_fraction": (half + stalls) / n}


def run_floor(rate_hz: float, seconds: float, config: str | None = None) -> dict:
    """:func:`measure_floor` in a fresh process with the service real-time options (what a bench calls
    before it starts its stack; the child inherits ``EXO_REALTIME``). ``{"skipped": True}`` for
    ``seconds`` <= 0."""
    if seconds <= 0:
        return {"skipped": True}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--rate", str(rate_hz), "--seconds", str(seconds), "--json"]
    if config:
        cmd += ["--config", config]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=seconds * 3 + 60)
    return json.loads(out.stdout)


def floor_columns(floor: dict) -> dict:
    """The floor's columns of a benchmark row (None where the baseline was skipped)."""
    return {"floor_stall_fraction": floor.get("stall_fraction"), "floor_p99_us": floor.get("p99_us")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 epilog="\n\n".join(__doc__.split("\n\n")[1:]),
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rate", type=float, default=1000.0, help="pacing rate, Hz")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--config", default=None, help="a config file (its realtime.*); default: the shipped defaults")
    ap.add_argument("--json", action="store_true", help="one JSON object on stdout")
    args = ap.parse_args(argv)

    from exo_runtime import realtime
    from exo_ul8.config import load_config

    cfg = realtime.effective(load_config(args.config).arm("right"))
    applied = realtime.apply(cfg, "floor(bench)")
    r = measure_floor(args.rate, args.seconds, spin_s=float(cfg["realtime.spin_us"]) * 1e-6)
    r["realtime"] = applied
    if args.json:
        print(json.dumps(r))
    else:
        opts = ", ".join(f"{k} {v}" for k, v in applied.items()) or "default scheduling"
        print(f"pacer floor at {args.rate:g} Hz over {r['periods']} periods ({opts}): lateness p50 "
              f"{r['p50_us']:.1f} / p99 {r['p99_us']:.1f} / max {r['max_us']:.1f} µs; woken more than one period "
              f"late: {r['stall_fraction'] * 100:.4f} %, more than half: {r['half_fraction'] * 100:.4f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
