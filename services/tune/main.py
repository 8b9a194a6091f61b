"""``exo tune``: gains from data.

    exo tune kalman REC.mcap [--arm right] [--out FILE.toml] [--json]
    exo tune hyper [--subjects S1,S2] [--holdout S3] [--out FILE.toml] [--seed N] [--state FILE]

``kalman`` identifies scheme B's Q and R from a recording by autocovariance least squares
(:mod:`services.tune.kalman`); ``hyper`` fits scheme A's hyper gains in the in-process closed loop on
the simulated subjects (:mod:`services.tune.hyper`). See docs/tuning.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from exo_ul8.errors import ExoError
from services.tune.kalman import CHANNELS, KalmanTuning


def add_args(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="what", metavar="WHAT", required=True)
    k = sub.add_parser("kalman", help="identify scheme B's Q (7) and R (15) from a recording (ALS)")
    k.add_argument("recording", help="an MCAP recording with exo/{arm}/sensors")
    k.add_argument("--arm", default=None, help="arm to tune (default: the first arm with sensor samples)")
    k.add_argument("--out", default=None, help="write the [estimator.kalman] TOML snippet here")
    k.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    h = sub.add_parser("hyper", help="fit scheme A's hyper gains in the simulated closed loop")
    from services.tune.hyper import add_hyper_args

    add_hyper_args(h)


def kalman_dict(t: KalmanTuning, injected: np.ndarray | None) -> dict:
    d = {
        "q": t.q.tolist(), "r": {s: v.tolist() for s, v in t.r_split().items()},
        "r_sensor": {s: v.tolist() for s, v in t.r_split(t.r_sensor).items()},
        "q_before": t.q_before.tolist(), "r_before": {s: v.tolist() for s, v in t.r_split(t.r_before).items()},
        "before": t.before.__dict__, "after": t.after.__dict__,
        "n_samples": t.n_samples, "n_segments": t.n_segments, "duration_s": t.duration_s, "als_residual": t.residual,
    }
    if injected is not None:
        d["r_injected"] = {s: v.tolist() for s, v in t.r_split(injected).items()}
        d["r_sensor_over_injected"] = (t.r_sensor / injected).tolist()
    return d


def print_kalman(t: KalmanTuning, injected: np.ndarray | None, console: Console) -> None:
    tab = Table(title="scheme B measurement noise r per contribution, (N·m)^2 (white = the sensor-noise part)")
    for c in ("channel", "r before", "r tuned", "white", *(("injected", "white/inj")
                                                       if injected is not None else ())):
        tab.add_column(c, justify="right")
    for i, ch in enumerate(CHANNELS):
        row = [ch, f"{t.r_before[i]:.6g}", f"{t.r[i]:.6g}", f"{t.r_sensor[i]:.6g}"]
        if injected is not None:
            row += [f"{injected[i]:.6g}", f"{t.r_sensor[i] / injected[i]:.3f}"]
        tab.add_row(*row)
    console.print(tab)
    tq = Table(title="scheme B process noise q, (N·m)^2/s")
    tq.add_column("joint")
    tq.add_column("q before", justify="right")
    tq.add_column("q tuned", justify="right")
    for j in range(7):
        tq.add_row(f"j{j + 1}", f"{t.q_before[j]:.6g}", f"{t.q[j]:.6g}")
    console.print(tq)
    tc = Table(title=f"filter check on {t.duration_s:.1f} s ({t.n_segments} segments)")
    for c in ("", "NIS windows inside 95 %", "mean NIS / dof", "autocorr inside 95 %", "max |autocorr|"):
        tc.add_column(c, justify="right")
    for name, c in (("before", t.before), ("after", t.after)):
        tc.add_row(name, f"{c.nis_inside:.3f} of {c.n_windows}", f"{c.nis_mean_per_dof:.4g}", f"{c.white_inside:.3f}",
                   f"{c.max_abs_autocorr:.3f}")
    console.print(tc)


def run_kalman(args: argparse.Namespace) -> int:
    from services.tune.kalman import tune_kalman
    from services.tune.recording import contributions

    console = Console(stderr=True, width=120)
    t0 = time.monotonic()
    try:
        c = contributions(args.recording, args.arm)
        cfg = c.cfg
        r0 = np.concatenate([cfg[f"estimator.kalman.r_{s}"] for s in ("upper", "forearm", "handle")])
        t = tune_kalman(c.segments(), c.dt, cfg["estimator.kalman.q"], r0)
    except ExoError as e:
        console.print(f"[red]exo tune kalman:[/] {e}", soft_wrap=True)
        return 2
    if args.json:
        print(json.dumps(kalman_dict(t, c.injected), indent=1))
    else:
        print_kalman(t, c.injected, console)
        print(t.toml())
    if args.out:
        Path(args.out).write_text(t.toml())
        console.print(f"wrote {args.out}")
    console.print(f"arm {c.arm}: {t.n_samples} usable samples ({c.n_held} held, {c.n_flagged} flagged left out); "
                  f"{time.monotonic() - t0:.1f} s")
    return 0


def run(args: argparse.Namespace) -> int:
    if args.what == "kalman":
        return run_kalman(args)
    from services.tune.hyper import run_hyper

    return run_hyper(args)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="exo tune", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_args(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
