"""``exo tune``: gains from data.

    exo tune kalman REC.mcap [--model paper|per_cuff] [--arm right] [--out FILE.toml] [--json]
    exo tune hyper [--subjects S1,S2] [--holdout S3] [--out FILE.toml] [--seed N] [--state FILE]
                   [--budget N] [--targets 2,5,7] [--settle S] [--repeats K] [--pd | --no-pd] [--json]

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
from services.estimator.core import KALMAN_MODELS
from services.tune.kalman import CHANNELS, NIS_GOAL, KalmanTuning


def add_args(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="what", metavar="WHAT", required=True)
    k = sub.add_parser("kalman", help="identify scheme B's Q and R from a recording (ALS)")
    k.add_argument("recording", help="an MCAP recording with exo/{arm}/sensors")
    k.add_argument("--model", choices=KALMAN_MODELS, default="paper",
                   help="scheme B model to tune: paper (eq. 8-17, Q 7 + R 15) or per_cuff (Q 15 + R 15; "
                        "beyond the paper, docs/tuning.md); default paper")
    k.add_argument("--arm", default=None, help="arm to tune (default: the first arm with sensor samples)")
    k.add_argument("--out", default=None, help="write the [estimator.kalman] TOML snippet here")
    k.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    h = sub.add_parser("hyper", help="fit scheme A's hyper gains in the simulated closed loop")
    from services.tune.hyper import add_hyper_args

    add_hyper_args(h)


def kalman_dict(t: KalmanTuning, injected: np.ndarray | None) -> dict:
    q = t.q.tolist() if t.model == "paper" else {s: v.tolist() for s, v in t.r_split(t.q).items()}
    q_before = (t.q_before.tolist() if t.model == "paper"
                else {s: v.tolist() for s, v in t.r_split(t.q_before).items()})
    d = {
        "model": t.model, "model_fits": t.after.consistent,
        "q": q, "r": {s: v.tolist() for s, v in t.r_split().items()},
        "r_sensor": {s: v.tolist() for s, v in t.r_split(t.r_sensor).items()},
        "q_before": q_before, "r_before": {s: v.tolist() for s, v in t.r_split(t.r_before).items()},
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
    names = [f"j{j + 1}" for j in range(7)] if t.model == "paper" else list(CHANNELS)
    tq = Table(title=f"scheme B ({t.model}) process noise q, (N·m)^2/s")
    tq.add_column("joint" if t.model == "paper" else "channel")
    tq.add_column("q before", justify="right")
    tq.add_column("q tuned", justify="right")
    for j, name in enumerate(names):
        tq.add_row(name, f"{t.q_before[j]:.6g}", f"{t.q[j]:.6g}")
    console.print(tq)
    tc = Table(title=f"filter check ({t.model}) on {t.duration_s:.1f} s ({t.n_segments} segments), 1 s windows")
    for c in ("", "NIS windows inside 95 %", "mean NIS / dof", "rest / moving", "per-channel NIS inside",
              "max |cross-corr|", "ceiling of cross-corr", "autocorr inside 95 %", "max |autocorr|"):
        tc.add_column(c, justify="right")
    for name, c in (("before", t.before), ("after", t.after)):
        tc.add_row(name, f"{c.nis_inside:.3f} of {c.n_windows}", f"{c.nis_mean_per_dof:.4g}",
                   f"{c.nis_rest:.3f} / {c.nis_moving:.3f}", f"{c.nis_inside_channel:.3f}",
                   f"{c.max_abs_cross_corr:.2f}", f"{c.nis_ceiling:.3f}", f"{c.white_inside:.3f}",
                   f"{c.max_abs_autocorr:.3f}")
    console.print(tc)
    if not t.after.consistent:
        if t.model == "paper":
            console.print(f"the paper's model does not fit this data: the tuned filter's NIS is inside its 95 % bounds "
                          f"in {t.after.nis_inside:.0%} of the 1 s windows (a consistent filter: >= {NIS_GOAL:.0%}); "
                          "each cuff carries only its share of the torque. Recommended: --model per_cuff "
                          "(docs/tuning.md)", soft_wrap=True)
        else:
            console.print(f"NIS inside its 95 % bounds in {t.after.nis_inside:.0%} of the 1 s windows (goal >= "
                          f"{NIS_GOAL:.0%}); per channel {t.after.nis_inside_channel:.0%}, rest / moving NIS per dof "
                          f"{t.after.nis_rest:.2f} / {t.after.nis_moving:.2f} (a random walk's q is one number for "
                          f"both); the channels' innovations are correlated up to {t.after.max_abs_cross_corr:.2f} "
                          "(the same sensor's noise in several joints), which a diagonal R cannot express and which "
                          f"alone caps the windows inside at {t.after.nis_ceiling:.0%} (docs/tuning.md)",
                          soft_wrap=True)


def run_kalman(args: argparse.Namespace) -> int:
    from services.tune.kalman import tune_kalman, tune_per_cuff
    from services.tune.recording import contributions

    console = Console(stderr=True, width=120)
    t0 = time.monotonic()
    try:
        c = contributions(args.recording, args.arm)
        cfg = c.cfg
        r0 = np.concatenate([cfg[f"estimator.kalman.r_{s}"] for s in ("upper", "forearm", "handle")])
        if args.model == "paper":
            t = tune_kalman(c.segments(), c.dt, cfg["estimator.kalman.q"], r0)
        else:
            q0 = np.concatenate([cfg[f"estimator.kalman.q_{s}"] for s in ("upper", "forearm", "handle")])
            t = tune_per_cuff(c.segments(), c.dt, q0, r0)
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
