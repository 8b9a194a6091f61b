"""Scheme B's torque-estimate error against the simulated ground truth: the paper model with the
shipped covariances (the baseline), the per_cuff model with the shipped covariances, and every
``exo tune kalman`` snippet given (any model: per_cuff, wrench, ...), each in the in-process
closed loop (``exo_sim.offline.run_offline``: simulated arm and person, the estimator and reference
cores, no Zenoh) on the same subjects, seed and targets.

    .venv/bin/python bench/kalman_truth.py --tuned [NAME=]TUNED.toml [--tuned ...] [--subjects S1,S2,S3] [--seed 2]
        [--targets 8] [--out bench/results/kalman_truth.json]

Prints the RMS of Γ̂ - Γ per joint (N·m, armed cycles) and the mean power exchange per cycle and
targets touched of every run, and writes JSON. A script, not a test: nothing is asserted.
"""

from __future__ import annotations

import argparse
import sys
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.common import save_to  # noqa: E402
from exo_sim.offline import run_offline  # noqa: E402
from exo_ul8 import SENSORS  # noqa: E402
from exo_ul8.config import load_config  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tuned", required=True, action="append",
                   help="TOML snippet with [estimator.kalman] (any model); NAME=PATH names the variant (default "
                        "'<model> tuned'); repeatable; {subject} in PATH is replaced by the subject")
    p.add_argument("--subjects", default="S1,S2,S3")
    p.add_argument("--seed", type=int, default=2, help="sim.seed of the runs (the tuning recording's was 1)")
    p.add_argument("--targets", type=int, default=8, help="the first N targets")
    p.add_argument("--out", default=str(ROOT / "bench" / "results" / "kalman_truth.json"))
    a = p.parse_args(argv)
    base = load_config().arm("right")
    rows, out = [], {"seed": a.seed, "targets": a.targets, "tuned": a.tuned, "runs": []}
    for subject in a.subjects.split(","):
        variants = {"paper shipped": {"estimator.kalman.model": "paper"},
                    "per_cuff shipped": {"estimator.kalman.model": "per_cuff"}}
        for item in a.tuned:
            name, path = item.split("=", 1) if "=" in item else ("", item)
            tuned = tomllib.loads(Path(path.format(subject=subject)).read_text())["estimator"]["kalman"]
            variants[name or f"{tuned.get('model', 'paper')} tuned"] = {f"estimator.kalman.{k}": v
                                                                         for k, v in tuned.items()}
        for name, changes in variants.items():
            cfg = base.with_changes(changes)
            o = run_offline(cfg, "right", subject, targets=list(range(1, a.targets + 1)), scheme="B", seed=a.seed)
            armed = o["mode"] != "hold"
            err = o["gamma"][armed] - o["gamma_true"][armed]
            rms = np.sqrt(np.mean(err * err, axis=0))
            power_mw = 1e3 * sum(o["mean_power_W"][s] for s in SENSORS)
            touched = int(np.isfinite(o["touch_time_s"]).sum())
            rows.append((subject, name, rms, power_mw, touched, len(o["touch_time_s"])))
            out["runs"].append({"subject": subject, "variant": name, "rms_nm": rms.tolist(), "power_mW": power_mw,
                                "touched": touched, "moves": len(o["touch_time_s"]), "n_hold": o["n_hold"]})
            print(f"{subject} {name}: done", file=sys.stderr, flush=True)
    print("| subject | scheme B | " + " | ".join(f"j{j + 1}" for j in range(7)) + " | mean | power mW | touched |")
    print("|---|---|" + "---|" * 10)
    for subject, name, rms, power_mw, touched, moves in rows:
        print(f"| {subject} | {name} | " + " | ".join(f"{x:.4f}" for x in rms) +
              f" | {rms.mean():.4f} | {power_mw:.1f} | {touched}/{moves} |")
    save_to("kalman_truth", out, a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
