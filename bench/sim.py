"""The simulated arm's physics per control cycle: ``SimArm.step`` + ``sample`` (what sensor_io's sim
backend runs every cycle), and its parts, CPU µs per cycle of the benchmark thread.

    python bench/sim.py [--cycles 300] [--repeat 7] [--baseline-tree DIR]

With ``--baseline-tree DIR`` (another checkout with its own ``.venv``, e.g. main) the same measurement
runs on that tree's ``exo_sim`` in the same session, interleaved with this tree's (one process each,
alternating per repeat), and the table gives the ratio. The person reaches (a cue) while the drives
follow a smooth reference, S1, 100 Hz (5 physics substeps of 2 ms). This is a script, not a test.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import RESULTS, print_table, save_to  # noqa: E402

#: the measurement, run in a tree's own interpreter (prints one JSON line: {part: µs per call})
PROBE = r"""
import json, sys, time
import numpy as np
sys.path.insert(0, ".")
from exo_sim import SimArm
from exo_ul8.config import load_config
from exo_ul8.protocol import start_posture, target_positions
cycles = int(sys.argv[1])
cfg = load_config(None).arm("right")
sim = SimArm("right", cfg, subject="S1", seed=1)
sim.set_cue(target_positions("right")[3], 3.0, 0)
q_ref = start_posture("right").copy()
def t(fn, n):
    t0 = time.thread_time_ns()
    for _ in range(n):
        fn()
    return (time.thread_time_ns() - t0) / n / 1e3
k = [0]
def cycle():
    dq = 0.05 * np.sin(np.arange(7) + 0.01 * k[0]); k[0] += 1
    sim.step(q_ref + 0.01 * dq, dq, False); sim.sample(k[0])
cycle()
out = {"step+sample": t(cycle, cycles)}
n = max(1, cycles // 3)
out["_kinematics (per substep)"] = t(sim._kinematics, n)
out["_evaluate (per substep)"] = t(lambda: sim._evaluate(False), n)
out["_measure (per cycle)"] = t(lambda: sim._measure(True), n)
out["intent.update (per cycle)"] = t(lambda: sim.intent.update(sim.t_s, sim.dt_s, sim.tip_position()), n)
out["substeps"] = sim.n_sub
print(json.dumps(out))
"""


def probe(python: str, cwd: Path, cycles: int) -> dict:
    r = subprocess.run([python, "-c", PROBE, str(cycles)], cwd=cwd, check=True, capture_output=True, text=True)
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cycles", type=int, default=300)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--baseline-tree", default=None, metavar="DIR")
    ap.add_argument("--out", default=str(RESULTS / "sim.json"))
    args = ap.parse_args()
    trees = {"this tree": (sys.executable, ROOT)}
    if args.baseline_tree:
        base = Path(args.baseline_tree).resolve()
        trees["baseline tree"] = (str(base / ".venv" / "bin" / "python"), base)
    runs: dict[str, list[dict]] = {k: [] for k in trees}
    for _ in range(max(1, args.repeat)):
        for k, (py, cwd) in trees.items():
            runs[k].append(probe(py, cwd, args.cycles))
    parts = [p for p in runs["this tree"][0] if p != "substeps"]
    rows = []
    for p in parts:
        row: dict = {"part": p, "this_tree_us": statistics.median(r[p] for r in runs["this tree"])}
        if "baseline tree" in runs:
            row["baseline_tree_us"] = statistics.median(r[p] for r in runs["baseline tree"])
            row["ratio"] = row["this_tree_us"] / row["baseline_tree_us"]
        rows.append(row)
    print_table(f"SimArm CPU µs (medians of {args.repeat} interleaved runs, {runs['this tree'][0]['substeps']} "
                f"substeps per cycle)", rows, ["part", "this_tree_us", "baseline_tree_us", "ratio"])
    save_to("sim", {"rows": rows, "runs": runs, "baseline_tree": args.baseline_tree}, args.out)


if __name__ == "__main__":
    main()
