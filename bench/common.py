"""Shared helpers of the benchmarks: statistics, tables, JSON results."""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"


def stats_us(values_ns) -> dict:
    a = np.asarray(values_ns, dtype=float) / 1e3
    if a.size == 0:
        return {"n": 0}
    return {"n": int(a.size), "p50_us": float(np.percentile(a, 50)), "p99_us": float(np.percentile(a, 99)),
            "max_us": float(a.max()), "mean_us": float(a.mean())}


def print_table(title: str, rows: list[dict], cols: list[str]) -> None:
    print(f"\n{title}")
    widths = [max(len(c), *(len(_fmt(r.get(c))) for r in rows)) for c in cols]
    print("  ".join(c.rjust(w) for c, w in zip(cols, widths, strict=True)))
    for r in rows:
        print("  ".join(_fmt(r.get(c)).rjust(w) for c, w in zip(cols, widths, strict=True)))


def _fmt(v) -> str:
    """Floats: one decimal from 10 up, else four significant digits (a missed fraction of 0.00187 stays
    0.001870, not 0.002)."""
    if isinstance(v, float):
        if abs(v) >= 10:
            return f"{v:.1f}"
        return "0" if v == 0 else f"{v:#.4g}"
    return "" if v is None else str(v)


def save_to(name: str, data: dict, out: str | Path) -> Path:
    """``save(name, data)`` when ``out`` is the default ``bench/results/<name>.json``; else ``data`` as JSON
    to ``out`` (the ``--out FILE`` of a benchmark)."""
    out = Path(out)
    if out.resolve() == (RESULTS / f"{name}.json").resolve():
        return save(name, data)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(data, indent=1, default=float))
    print(f"\nwrote {out}")
    return out


def save(name: str, data: dict) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    data = dict(data, machine={"python": platform.python_version(), "cpu": platform.processor() or platform.machine(),
                               "when": time.strftime("%Y-%m-%dT%H:%M:%S")})
    p = RESULTS / f"{name}.json"
    p.write_text(json.dumps(data, indent=1))
    print(f"\nwrote {p}")
    return p


# ------------------------------------------------------------------ a stack of processes (loop.py, mirror.py)
def wait_port(endpoint: str, timeout_s: float = 30.0) -> None:
    """Wait until ``tcp/HOST:PORT`` accepts connections (polling a process-level condition)."""
    import socket

    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((host, int(port)), timeout=0.5):
                return
        except OSError:
            time.sleep(0.05)
    raise RuntimeError(f"router not listening on {endpoint}")


def start_stack(log_dir: Path, services: list[tuple[str, str, list[str]]]):
    """A ``LocalStack`` whose router is a process of its own (``bench.router``, so its CPU is counted),
    with ``services`` ((name, module, args) as the launcher's) spawned; the caller stops it."""
    from exo_runtime.launcher import LocalStack

    st = LocalStack(log_dir)
    st.log_dir.mkdir(parents=True, exist_ok=True)
    try:
        st.spawn("router", "bench.router", [st.endpoint], connect=False)
        wait_port(st.endpoint)
        for name, module, args in services:
            st.spawn(name, module, args)
    except BaseException:
        st.stop()
        raise
    return st


def hop_baseline(stack, s, n: int = 2000, period_s: float | None = None) -> list[int]:
    """One Zenoh hop (half an echo round trip through ``bench.echo``), ns: back to back, or paced every
    ``period_s`` (the hop after an idle gap, as a control loop sees it)."""
    import threading

    import zenoh

    from exo_runtime.discovery import wait_services
    from exo_ul8.messages import SensorSample
    from services.sensor_io.pacing import Pacer

    if "echo" not in stack.procs:
        stack.spawn("echo", "bench.echo", [stack.endpoint], connect=False)
        wait_services(s, ["right"], ("bench_echo",), timeout_s=30)
    got = threading.Event()
    lat: list[int] = []
    t0 = [0]

    def on_pong(_sample) -> None:
        lat.append((time.perf_counter_ns() - t0[0]) // 2)
        got.set()

    sub = s.declare_subscriber("bench/pong", on_pong)
    pub = s.declare_publisher("bench/ping", congestion_control=zenoh.CongestionControl.BLOCK,
                              priority=zenoh.Priority.REAL_TIME, express=True)
    payload = SensorSample(arm="right", seq=0, t_ns=0).encode()
    pacer = Pacer()
    deadline = time.monotonic_ns()
    for i in range(200 + n):
        if i == 200:
            lat.clear()
        got.clear()
        t0[0] = time.perf_counter_ns()
        pub.put(payload)
        got.wait(1)
        if period_s is not None:
            deadline = max(deadline + int(period_s * 1e9), time.monotonic_ns())
            pacer.sleep_until(deadline)
    sub.undeclare()
    pub.undeclare()
    return lat


def hop_baselines(stack, s, rate_hz: float) -> tuple[dict, dict]:
    """The two same-run baselines of a loop benchmark (stats in µs): one hop back to back, and one hop
    after an idle period of the loop's rate; the echo process is stopped afterwards."""
    hop = stats_us(hop_baseline(stack, s))
    hop_idle = stats_us(hop_baseline(stack, s, n=min(2000, int(rate_hz * 5)), period_s=1.0 / rate_hz))
    stack.terminate("echo")
    return hop, hop_idle
