"""Offline replay throughput: ``exo replay`` of a recording of N sensor samples (both arms), start-up
included, as users run it (a fresh process), against reading and decoding the same file alone and
against the bare interpreter start-up, measured in the same run.

    python bench/replay.py [--samples 30000] [--repeat 3] [--file EXISTING.mcap] [--baseline-tree DIR] [--recorded]

Cases, interleaved in every repeat: the bare interpreter, read + decode alone, ``exo replay`` as users
run it (``--jobs`` default: one process per arm when a core is spare), ``--jobs 1`` (both arms in one
process), ``--jobs 2`` (a process per arm) and, with ``--baseline-tree DIR`` (another checkout with
its own ``.venv``, e.g. main), that tree's ``exo replay`` of the same file; the outputs of every case
are compared byte for byte. Wall time and CPU time (user + system of the child and its workers) are
both reported: on a shared machine the CPU time is the steadier figure. Goal: >= 20,000 samples/s
for 30,000 samples, start-up included. The generated example holds sensor samples only; with
``--recorded`` it also holds the torques and references a live run records (a replay's own, merged in
log-time order), so that replay reads a recorded schedule as it does for a live recording.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import RESULTS, print_table, save_to  # noqa: E402

READ_ONLY = ("import sys; from exo_analysis.recording import iter_decoded; from exo_ul8 import keys; "
             "print(sum(1 for _ in iter_decoded(sys.argv[1], [keys.sensors('right'), keys.sensors('left')])))")


def timed(argv: list[str], cwd: Path = ROOT) -> tuple[float, float]:
    """(wall s, child CPU s) of one subprocess run (its own children, the replay workers, included)."""
    before = os.times()
    t = time.perf_counter()
    subprocess.run(argv, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=cwd)
    wall = time.perf_counter() - t
    after = os.times()
    return wall, (after.children_user - before.children_user) + (after.children_system - before.children_system)


def add_recorded_outputs(src: Path, dst: Path, work: Path) -> None:
    """``dst``: the records of ``src`` and those of a replay of it (torques, references) in log-time order,
    as a live recording holds them."""
    from exo_analysis.recording import iter_raw
    from services.recorder.api import TrialWriter
    from services.replay.main import replay

    outputs = work / "outputs.mcap"
    replay(src, None, outputs, progress=False, jobs=1)
    records = sorted([(lt, 0, i, t, data, pub) for i, (t, data, lt, pub) in enumerate(iter_raw(src))]
                     + [(lt, 1, i, t, data, pub) for i, (t, data, lt, pub) in enumerate(iter_raw(outputs))])
    with TrialWriter(dst) as w:
        w.write_records([(t, data, lt, pub) for lt, _src, _i, t, data, pub in records])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=30_000, help="sensor samples in the example (both arms)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--file", default=None, help="replay this recording instead of a generated example")
    ap.add_argument("--baseline-tree", default=None, metavar="DIR",
                    help="also time DIR/.venv/bin/python -m exo_runtime.cli replay (run in DIR), same file, same run")
    ap.add_argument("--recorded", action="store_true",
                    help="the example also holds recorded torques and references (a live recording's schedule)")
    ap.add_argument("--out", default=str(RESULTS / "replay.json"))
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        if args.file:
            src = Path(args.file)
        else:
            from services.replay.example import make_example_recording

            src = Path(d) / "example.mcap"
            print(f"writing an example of {args.samples} samples (simulated physics, takes a while) ...", flush=True)
            make_example_recording(src, args.samples / 2 / 100.0)
        if args.recorded:
            print("adding the torques and references of a replay of it, as a live recording holds them ...", flush=True)
            live = Path(d) / "recorded.mcap"
            add_recorded_outputs(src, live, Path(d))
            src = live
        n = int(subprocess.run([sys.executable, "-c", READ_ONLY, str(src)], check=True, capture_output=True,
                               text=True, cwd=ROOT).stdout)
        outs = {"exo replay (recorded schedule)": Path(d) / "out.mcap",
                "exo replay --jobs 1": Path(d) / "out_jobs1.mcap", "exo replay --jobs 2": Path(d) / "out_jobs2.mcap"}
        cases: dict[str, tuple[list[str], Path]] = {
            "python start-up (baseline)": ([sys.executable, "-c", "pass"], ROOT),
            "read + decode only (baseline)": ([sys.executable, "-c", READ_ONLY, str(src)], ROOT),
            "exo replay (recorded schedule)": ([sys.executable, "-m", "exo_runtime.cli", "replay", str(src),
                                                "--out", str(outs["exo replay (recorded schedule)"])], ROOT),
            "exo replay --jobs 1": ([sys.executable, "-m", "exo_runtime.cli", "replay", str(src), "--out",
                                     str(outs["exo replay --jobs 1"]), "--jobs", "1"], ROOT),
            "exo replay --jobs 2": ([sys.executable, "-m", "exo_runtime.cli", "replay", str(src), "--out",
                                     str(outs["exo replay --jobs 2"]), "--jobs", "2"], ROOT),
        }
        if args.baseline_tree:
            base = Path(args.baseline_tree).resolve()
            key = "exo replay (baseline tree)"
            outs[key] = Path(d) / "out_base.mcap"
            cases[key] = ([str(base / ".venv" / "bin" / "python"), "-m", "exo_runtime.cli", "replay", str(src),
                           "--out", str(outs[key])], base)
        runs: dict[str, list[tuple[float, float]]] = {k: [] for k in cases}
        for _ in range(max(1, args.repeat)):
            for k, (argv, cwd) in cases.items():
                runs[k].append(timed(argv, cwd))
        data = {k: p.read_bytes() for k, p in outs.items()}
        first = data["exo replay (recorded schedule)"]
        identical = {k: v == first for k, v in data.items()}
    rows = []
    for k, rs in runs.items():
        wall, cpu = statistics.median(r[0] for r in rs), statistics.median(r[1] for r in rs)
        row = {"case": k, "samples": n, "wall_s": wall, "cpu_s": cpu}
        if "start-up" not in k:
            row.update(samples_per_s=n / wall, samples_per_cpu_s=n / cpu)
        if k in identical:
            row["output_identical"] = identical[k]
        rows.append(row)
    ref = next(r for r in rows if r["case"] == "exo replay (recorded schedule)")
    for r in rows:
        if "samples_per_s" in r:
            r["wall_ratio_to_exo_replay"] = r["wall_s"] / ref["wall_s"]
    print_table(f"replay of {n} sensor samples, start-up included (medians of {args.repeat} runs)", rows,
                ["case", "samples", "wall_s", "cpu_s", "samples_per_s", "samples_per_cpu_s",
                 "wall_ratio_to_exo_replay", "output_identical"])
    save_to("replay", {"rows": rows, "runs": runs, "goal_samples_per_s": 20_000,
                       "baseline_tree": args.baseline_tree, "recorded": args.recorded}, args.out)


if __name__ == "__main__":
    main()
