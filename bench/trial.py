"""A whole simulated trial on the distributed stack: which --speed it sustains with no missed
cycle, and each service's memory over time (peak RSS; growth after the first minute).

    python bench/trial.py [--speeds 2,4,8] [--subjects S1] [--targets 8]      # sustained speed
    python bench/trial.py --memory --speeds 1 --minutes 10                   # RSS over a 10-min trial
    python bench/trial.py --speeds 0,8 --layouts composed,separate           # both process layouts

The stack is the one ``exo trial`` starts (layout ``composed`` by default, as ``exo trial``).

A cycle is missed when sensor_io had no reference for it within its lockstep timeout
(``missed_reference``) or fell more than one period behind the wall-clock schedule of --speed
(``late_cycles``); both are sensor_io Status counters.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import threading
import time
from pathlib import Path

import psutil
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import RESULTS, print_table, save  # noqa: E402
from exo_runtime.discovery import wait_services  # noqa: E402
from exo_runtime.launcher import LocalStack, default_services  # noqa: E402
from exo_runtime.session import zenoh_config  # noqa: E402
from exo_ul8 import keys  # noqa: E402
from exo_ul8.errors import DecodeError  # noqa: E402
from exo_ul8.messages import Status  # noqa: E402
from services.trial.main import TRIAL_LAYOUT  # noqa: E402
from services.trial.protocol import ProtocolTiming  # noqa: E402
from services.trial.runner import REQUIRED, TrialRunner  # noqa: E402

CONFIG = str(Path(__file__).resolve().parents[1] / "deploy" / "config" / "default.toml")


def run_once(speed: float, subjects: list[str], targets: int, timing: ProtocolTiming, sample_rss: bool,
             layout: str = TRIAL_LAYOUT) -> dict:
    out = RESULTS / f"trial_speed{speed:g}_{layout}"
    mcap = out / "trial.mcap"
    counters: dict[str, dict] = {}
    rss: dict[str, list[tuple[float, int]]] = {}
    stop = threading.Event()
    with LocalStack(out / "logs") as st:
        for name, module, args in default_services(CONFIG, "right", speed, mcap, layout=layout):
            st.spawn(name, module, args)
        s = zenoh.open(zenoh_config(mode="peer", connect=[st.endpoint]))

        def on_status(sample) -> None:
            try:
                m = Status.decode(sample.payload.to_bytes())
            except DecodeError:
                return
            counters[m.service] = m.counters

        sub = s.declare_subscriber(keys.ALL_STATUS, on_status)
        t0 = time.monotonic()

        def sampler() -> None:
            procs = {n: psutil.Process(p.pid) for n, p in st.procs.items()}
            while not stop.wait(1.0):
                for n, p in procs.items():
                    try:
                        rss.setdefault(n, []).append((time.monotonic() - t0, p.memory_info().rss))
                    except psutil.Error:
                        pass

        th = threading.Thread(target=sampler, daemon=True)
        if sample_rss:
            th.start()
        try:
            wait_services(s, ["right"], (*REQUIRED, "recorder"), timeout_s=60)
            before = dict(counters.get("sensor_io", {}))
            runner = TrialRunner(s, "right", "bench", timing)
            t_start, sim0 = time.monotonic(), runner.now_ns()
            result = runner.run(subjects, ["A", "B"], targets)
            wall = time.monotonic() - t_start
            sim_s = (runner.now_ns() - sim0) / 1e9
            runner.close()
            time.sleep(1.5)  # one more Status period, so the counters are the final ones
            after = counters.get("sensor_io", {})
        finally:
            stop.set()
            sub.undeclare()
            s.close()
    missed = after.get("missed_reference", 0) - before.get("missed_reference", 0)
    late = after.get("late_cycles", 0) - before.get("late_cycles", 0)
    r = {"speed": speed, "layout": layout, "wall_s": wall, "sim_s": sim_s,
         "achieved_speed": sim_s / wall if wall else 0,
         "missed_reference": missed, "late_cycles": late, "moves": len(result.moves),
         "touched": sum(m.touched for m in result.moves)}
    if sample_rss:
        r["rss"] = {}
        for n, series in rss.items():
            peak = max(v for _, v in series)
            first = [v for t, v in series if t <= 60.0]
            after_1min = [v for t, v in series if t > 60.0]
            r["rss"][n] = {"peak_mb": peak / 2**20, "peak_first_min_mb": max(first) / 2**20 if first else None,
                           "peak_after_first_min_mb": max(after_1min) / 2**20 if after_1min else None,
                           "end_mb": series[-1][1] / 2**20, "samples": len(series)}
    return r


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--speeds", default="2,4,8")
    ap.add_argument("--subjects", default="S1")
    ap.add_argument("--targets", type=int, default=8)
    ap.add_argument("--layouts", default=TRIAL_LAYOUT, help=f"process layouts, comma-separated (default "
                    f"{TRIAL_LAYOUT}, as exo trial); every speed runs once per layout, interleaved per repeat")
    ap.add_argument("--repeat", type=int, default=1, help="runs of every (speed, layout); the table shows medians")
    ap.add_argument("--memory", action="store_true", help="sample each service's RSS every second")
    ap.add_argument("--minutes", type=float, default=None,
                    help="with --memory: stretch familiarisation so the trial lasts about this long in sim time")
    args = ap.parse_args()
    subjects = args.subjects.split(",")
    timing = ProtocolTiming()
    if args.minutes:
        blocks = len(subjects) * 2
        per_block_moves = args.targets * 2 * 3.9 + timing.rest_s
        fam = max(timing.familiarize_s, args.minutes * 60 / blocks - per_block_moves)
        timing = ProtocolTiming(familiarize_s=fam)
    runs = [run_once(float(sp), subjects, args.targets, timing, args.memory, layout)
            for _ in range(max(1, args.repeat)) for sp in args.speeds.split(",") for layout in args.layouts.split(",")]
    rows = []
    for sp in args.speeds.split(","):
        for layout in args.layouts.split(","):
            rs = [r for r in runs if r["speed"] == float(sp) and r["layout"] == layout]
            row = {k: statistics.median(r[k] for r in rs) for k in ("achieved_speed", "wall_s", "sim_s",
                                                                   "missed_reference", "late_cycles", "touched")}
            row.update(speed=float(sp), layout=layout, moves=rs[0]["moves"], runs=len(rs),
                       achieved_each=" ".join(f"{r['achieved_speed']:.2f}" for r in rs))
            rows.append(row)
    print_table(f"simulated trial on the distributed stack (medians of {max(1, args.repeat)} interleaved runs)", rows,
                ["speed", "layout", "achieved_speed", "achieved_each", "wall_s", "sim_s", "missed_reference",
                 "late_cycles", "touched", "moves"])
    if args.memory:
        rss_rows = [dict(service=n, **v) for r in runs for n, v in r["rss"].items()]
        print_table("peak RSS per service (MB)", rss_rows,
                    ["service", "peak_first_min_mb", "peak_after_first_min_mb", "end_mb", "samples"])
    save("trial_memory" if args.memory else "trial_speed", {"rows": rows, "runs": runs})


if __name__ == "__main__":
    main()
