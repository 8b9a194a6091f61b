"""``exo tune``: gains from data.

    exo tune kalman REC.mcap [REC2.mcap ...] [--model paper|per_cuff|wrench] [--r-model diagonal|sensor]
                    [--q-adapt-tau S] [--order 1|2] [--imm MODES] [--ml] [--arm right] [--out FILE.toml] [--json]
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

from exo_ul8 import SENSORS
from exo_ul8.config import IMM_MODES_MAX
from exo_ul8.errors import ExoError
from services.estimator.core import KALMAN_MODELS, R_MODELS
from services.tune.kalman import (
    AXES,
    CHANNELS,
    IMM_CONSISTENT,
    IMM_CONSISTENT_WIDER,
    NIS_GOAL,
    WRENCH_CHANNELS,
    FilterCheck,
    KalmanTuning,
    SensorTuning,
    WrenchTuning,
)


def add_args(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="what", metavar="WHAT", required=True)
    k = sub.add_parser("kalman", help="identify scheme B's Q and R from a recording (ALS)")
    k.add_argument("recording", nargs="+",
                   help="MCAP recordings with exo/{arm}/sensors (several: their segments are pooled; the same arm "
                        "and loop rate; the 'before' values are the first recording's config)")
    k.add_argument("--model", choices=KALMAN_MODELS, default="paper",
                   help="scheme B model to tune: paper (eq. 8-17, Q 7 + R 15), per_cuff (Q 15 + R 15) or wrench "
                        "(state = the sensors' wrenches, Q 18 + sensor noise 18); the last two are beyond the paper "
                        "(docs/tuning.md); default paper")
    k.add_argument("--r-model", choices=R_MODELS, default="diagonal",
                   help="per_cuff: diagonal R (r_*) or sensor (R_k = J_s^T Σ_s J_s from the per-axis sensor noise)")
    k.add_argument("--q-adapt-tau", type=float, default=0.0, metavar="S",
                   help="wrench: also check (and write into the snippet) the innovation-adaptive Q with this "
                        "window in s (Mohamed & Schwarz 1999); 0 = fixed Q (default)")
    k.add_argument("--order", type=int, choices=(1, 2), default=1,
                   help="wrench: estimator.kalman.wrench_order, 1 = a random walk per wrench axis (q_wrench_*, "
                        "default), 2 = constant rate per axis (q_wrench_rate_*, a white-noise rate derivative)")
    k.add_argument("--imm", type=int, default=0, metavar="MODES",
                   help="wrench, order 1: also fit (and write into the snippet) an interacting-multiple-model bank "
                        "of MODES random walks around the tuned q (Blom & Bar-Shalom 1988): of 21 candidate rate "
                        "models and q ranges, the most likely of those whose mean NIS / dof is within 1 % of 1 "
                        "(10 modes is the documented choice); 0 = none (default)")
    k.add_argument("--ml", action="store_true",
                   help="per_cuff --r-model sensor: refine Σ_s and q by maximum likelihood of the innovations "
                        "(a diagnostic, slow and biased by the random-walk model: docs/tuning.md)")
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


def _check_row(tab: Table, name: str, c: FilterCheck) -> None:
    tab.add_row(name, f"{c.nis_inside:.3f} of {c.n_windows}", f"{c.nis_mean_per_dof:.4g}",
                f"{c.nis_rest:.3f} / {c.nis_moving:.3f}", f"{c.nis_inside_channel:.3f}",
                f"{c.max_abs_cross_corr:.2f}", f"{c.nis_ceiling:.3f}", f"{c.white_inside:.3f}",
                f"{c.max_abs_autocorr:.3f}")


def _check_table(title: str, rows: list[tuple[str, FilterCheck]]) -> Table:
    tc = Table(title=title)
    for c in ("", "NIS windows inside 95 %", "mean NIS / dof", "rest / moving", "per-channel NIS inside",
              "max |cross-corr|", "ceiling of cross-corr", "autocorr inside 95 %", "max |autocorr|"):
        tc.add_column(c, justify="right")
    for name, c in rows:
        _check_row(tc, name, c)
    return tc


def print_sensor_space(t: SensorTuning | WrenchTuning, injected: np.ndarray | None,
                       injected_sigma: np.ndarray | None, console: Console) -> None:
    """The recovered sensor noise per axis, mapped to the 15 contributions, q and the filter checks."""
    sig0 = t.sigma_before if isinstance(t, WrenchTuning) else None
    title = "sensor noise std per axis (N, N·m), identified in sensor space"
    if isinstance(t, WrenchTuning):
        title += f", from {t.noise_source()}"
    ts = Table(title=title)
    for col in ("sensor.axis", *(("before",) if sig0 is not None else ()), "tuned",
                *(("injected", "tuned/inj") if injected_sigma is not None else ())):
        ts.add_column(col, justify="right")
    for i, s in enumerate(SENSORS):
        for a, ax in enumerate(AXES):
            row = [f"{s}.{ax}", *((f"{sig0[i, a]:.6g}",) if sig0 is not None else ()), f"{t.sigma[i, a]:.6g}"]
            if injected_sigma is not None:
                row += [f"{injected_sigma[i, a]:.6g}", f"{t.sigma[i, a] / injected_sigma[i, a]:.3f}"]
            ts.add_row(*row)
    console.print(ts)
    tm = Table(title="that noise in the 15 contributions, mean diag(J_s^T Σ_s J_s) over the poses, (N·m)^2")
    for col in ("channel", "tuned", *(("injected", "tuned/inj") if injected is not None else ())):
        tm.add_column(col, justify="right")
    for i, ch in enumerate(CHANNELS):
        row = [ch, f"{t.r_mapped[i]:.6g}"]
        if injected is not None:
            row += [f"{injected[i]:.6g}", f"{t.r_mapped[i] / injected[i]:.3f}"]
        tm.add_row(*row)
    console.print(tm)
    names = WRENCH_CHANNELS if isinstance(t, WrenchTuning) else CHANNELS
    order2 = isinstance(t, WrenchTuning) and t.order == 2
    tq = Table(title=(f"scheme B ({t.model}, wrench_order 2) rate-derivative spectral density q_rate, N^2/s^3 force "
                      "axes, (N·m)^2/s^3 torque axes" if order2 else
                      f"scheme B ({t.model}) process noise q, (N·m)^2/s (wrench: N^2/s force axes)"))
    for col in ("channel", "q before", "q tuned", *(("order-1 q, N^2/s",) if order2 else ())):
        tq.add_column(col, justify="right")
    for j, name in enumerate(names):
        extra = (f"{t.q_order1[j]:.6g}",) if order2 and t.q_order1 is not None else ()  # type: ignore[union-attr]
        tq.add_row(name, f"{t.q_before[j]:.6g}", f"{t.q[j]:.6g}", *extra)
    console.print(tq)
    rows = [("before", t.before), ("after", t.after)]
    if isinstance(t, WrenchTuning) and t.after_order1 is not None:
        rows = [("before (order 2)", t.before), ("order 1 tuned, same Σ", t.after_order1), ("after (order 2)", t.after)]
    if isinstance(t, SensorTuning) and t.after_diagonal is not None:
        rows.append(("per_cuff diagonal R, tuned", t.after_diagonal))
    if isinstance(t, WrenchTuning) and t.after_adaptive is not None and t.q_adapt is not None:
        rows.append((f"after, adaptive Q (τ {t.q_adapt[0]:g} s)", t.after_adaptive))
    if isinstance(t, WrenchTuning) and t.after_imm is not None and t.imm is not None:
        wider = ", ".join(f"{x:.0%}" for x in IMM_CONSISTENT_WIDER)
        ti = Table(title=f"IMM bank of {t.imm[0]} modes per candidate: mean NIS / dof, consistent within "
                         f"{IMM_CONSISTENT:.0%} of 1 (or {wider} if none is), and log-likelihood of the innovations, "
                         "nats (chosen: the most likely consistent bank)")
        for col in ("consistent", "rate τ s, share", "q range", "p_stay", "mean NIS / dof", "log-likelihood", "chosen"):
            ti.add_column(col, justify="right")
        for stage, lo, hi, p, tau, share, m, ll in t.imm_candidates:
            chosen = (lo, hi, p, tau, share) == t.imm[1:]
            rate = "none" if tau == 0.0 else f"{tau:g}, {share:g}"
            ti.add_row("yes" if stage else "no", rate, f"[{lo:g}, {hi:g}] x q", f"{p:g}", f"{m:.4f}", f"{ll:.1f}",
                       "*" if chosen else "")
        console.print(ti)
        rate = "" if t.imm[4] == 0.0 else f", rate τ {t.imm[4]:g} s share {t.imm[5]:g}"
        rows.append((f"after, IMM ({t.imm[0]} modes, [{t.imm[1]:g}, {t.imm[2]:g}] x q, p_stay {t.imm[3]:g}{rate})",
                     t.after_imm))
    console.print(_check_table(f"filter check ({t.model}) on {t.duration_s:.1f} s ({t.n_segments} segments), "
                               "1 s windows", rows))
    best = rows[-1][1]
    shape = "a constant rate driven by white noise" if order2 else "a random walk"
    if best.nis_inside < NIS_GOAL:
        console.print(f"NIS inside its 95 % bounds in {best.nis_inside:.0%} of the 1 s windows "
                      f"(goal >= {NIS_GOAL:.0%}); "
                      f"per channel {best.nis_inside_channel:.0%}, rest / moving NIS per dof {best.nis_rest:.2f} / "
                      f"{best.nis_moving:.2f}: the person's force is not {shape} of one constant q "
                      "(docs/tuning.md)", soft_wrap=True)


def sensor_space_dict(t: SensorTuning | WrenchTuning, injected: np.ndarray | None,
                      injected_sigma: np.ndarray | None) -> dict:
    d: dict = {"model": t.model, "q": t.q.tolist(), "q_before": t.q_before.tolist(),
               "sensor_noise": {s: t.sigma[i].tolist() for i, s in enumerate(SENSORS)},
               "r_mapped": t.r_mapped.tolist(), "before": t.before.__dict__, "after": t.after.__dict__,
               "n_samples": t.n_samples, "n_segments": t.n_segments, "duration_s": t.duration_s}
    if isinstance(t, SensorTuning):
        d["r_model"] = "sensor"
        d["sensor_noise_white"] = {s: t.sigma_white[i].tolist() for i, s in enumerate(SENSORS)}
        d["log_likelihood"] = list(t.log_likelihood)
        d["after_diagonal"] = None if t.after_diagonal is None else t.after_diagonal.__dict__
    else:
        d["q_adapt"] = None if t.q_adapt is None else list(t.q_adapt)
        d["noise_calibration_s"] = t.noise_calibration_s
        d["after_adaptive"] = None if t.after_adaptive is None else t.after_adaptive.__dict__
        d["imm"] = None if t.imm is None else {"modes": t.imm[0], "q_range": list(t.imm[1:3]), "p_stay": t.imm[3],
                                               "rate_tau_s": t.imm[4], "rate_share": t.imm[5]}
        d["imm_candidates"] = [{"consistent": bool(st), "q_range": [lo, hi], "p_stay": p, "rate_tau_s": tau,
                                "rate_share": sh, "nis_mean_per_dof": m, "log_likelihood": ll}
                               for st, lo, hi, p, tau, sh, m, ll in t.imm_candidates]
        d["after_imm"] = None if t.after_imm is None else t.after_imm.__dict__
        d["wrench_order"] = t.order
        if t.order == 2:
            d["q_order1"] = None if t.q_order1 is None else t.q_order1.tolist()
            d["after_order1"] = None if t.after_order1 is None else t.after_order1.__dict__
    best = d.get("after_imm") or d.get("after_adaptive") or d["after"]
    d["model_fits"] = bool(best["nis_inside"] >= NIS_GOAL)
    if injected is not None:
        d["r_injected"] = injected.tolist()
        d["r_mapped_over_injected"] = (t.r_mapped / injected).tolist()
    if injected_sigma is not None:
        d["sensor_noise_injected"] = {s: injected_sigma[i].tolist() for i, s in enumerate(SENSORS)}
        d["sensor_noise_over_injected"] = (t.sigma / injected_sigma).tolist()
    return d


def run_kalman(args: argparse.Namespace) -> int:
    from services.tune.kalman import tune_kalman, tune_per_cuff, tune_sensor, tune_wrench
    from services.tune.recording import contributions

    console = Console(stderr=True, width=120)
    t0 = time.monotonic()
    try:
        if args.r_model == "sensor" and args.model != "per_cuff":
            raise ExoError("--r-model sensor is for --model per_cuff (the wrench model's R is the sensor noise "
                           "itself; the paper model's r holds the cuffs' disagreement too)")
        if args.q_adapt_tau < 0.0 or (args.q_adapt_tau > 0.0 and args.model != "wrench"):
            raise ExoError(f"--q-adapt-tau {args.q_adapt_tau:g}: a window > 0 s, for --model wrench only")
        if args.order == 2 and args.model != "wrench":
            raise ExoError("--order 2 (the constant-rate model) is for --model wrench")
        if args.order == 2 and args.q_adapt_tau > 0.0:
            raise ExoError("--q-adapt-tau is for --order 1 (the random walk); --order 2 has a fixed Q")
        if args.imm:
            if args.model != "wrench" or args.order != 1:
                raise ExoError(f"--imm {args.imm}: the IMM bank is of the wrench model's random walks "
                               "(--model wrench, --order 1)")
            if args.q_adapt_tau > 0.0:
                raise ExoError("--imm and --q-adapt-tau are two answers to one problem: choose one")
            if not 2 <= args.imm <= IMM_MODES_MAX:
                raise ExoError(f"--imm {args.imm}: the number of modes must be in [2, {IMM_MODES_MAX}] (0 = none)")
        cs = [contributions(path, args.arm) for path in args.recording]
        c = cs[0]
        for other, path in zip(cs[1:], args.recording[1:], strict=True):
            if other.arm != c.arm or other.dt != c.dt:
                raise ExoError(f"recording {path!r}: arm {other.arm}, Δt {other.dt:g} s differs from the first "
                               f"recording's arm {c.arm}, Δt {c.dt:g} s: pool recordings of one arm and loop rate")
        cfg = c.cfg
        r0 = np.concatenate([cfg[f"estimator.kalman.r_{s}"] for s in SENSORS])
        injected, injected_sigma = _pooled_injection(cs)

        def pooled(field: str, calibration: bool = False) -> list[np.ndarray]:
            """The recordings' segments of ``field`` (z, wrench, jac), every recording's in turn."""
            return [getattr(x, field)[s] for x in cs for s in (x.calibration_slices() if calibration else x.slices())]

        t: KalmanTuning | SensorTuning | WrenchTuning
        if args.model == "paper":
            t = tune_kalman(pooled("z"), c.dt, cfg["estimator.kalman.q"], r0)
        elif args.model == "wrench":
            assert all(x.wrench is not None and x.jac is not None for x in cs)
            key = "q_wrench_rate" if args.order == 2 else "q_wrench"
            q0 = np.concatenate([cfg[f"estimator.kalman.{key}_{s}"] for s in SENSORS])
            sig0 = np.stack([cfg[f"estimator.kalman.sensor_noise_{s}"] for s in SENSORS])
            adapt = None
            if args.q_adapt_tau > 0.0:
                lo, hi = (float(v) for v in cfg["estimator.kalman.q_adapt_bounds"])
                adapt = (float(args.q_adapt_tau), lo, hi)
            t = tune_wrench(pooled("wrench"), pooled("jac"), c.dt, q0, sig0, adapt, args.order,
                            noise_segments=pooled("wrench", calibration=True), imm_modes=args.imm)
        else:
            q0 = np.concatenate([cfg[f"estimator.kalman.q_{s}"] for s in SENSORS])
            if args.r_model == "sensor":
                assert all(x.wrench is not None and x.jac is not None for x in cs)
                t = tune_sensor(pooled("z"), pooled("wrench"), pooled("jac"), c.dt, q0, r0, ml=args.ml)
            else:
                t = tune_per_cuff(pooled("z"), c.dt, q0, r0)
    except ExoError as e:
        console.print(f"[red]exo tune kalman:[/] {e}", soft_wrap=True)
        return 2
    if isinstance(t, KalmanTuning):
        if args.json:
            print(json.dumps(kalman_dict(t, injected), indent=1))
        else:
            print_kalman(t, injected, console)
            print(t.toml())
    elif args.json:
        print(json.dumps(sensor_space_dict(t, injected, injected_sigma), indent=1))
    else:
        print_sensor_space(t, injected, injected_sigma, console)
        print(t.toml())
    if args.out:
        Path(args.out).write_text(t.toml())
        console.print(f"wrote {args.out}")
    held, flagged = sum(x.n_held for x in cs), sum(x.n_flagged for x in cs)
    of = f" from {len(cs)} recordings" if len(cs) > 1 else ""
    console.print(f"arm {c.arm}: {t.n_samples} usable samples{of} ({held} held, {flagged} flagged left out); "
                  f"{time.monotonic() - t0:.1f} s")
    return 0


def _pooled_injection(cs: list) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The simulator's injected noise of pooled recordings (mapped contributions weighted by each recording's
    usable samples, and the per-axis std), or None when a recording is not simulated or they differ."""
    if any(x.injected is None or x.injected_sigma is None for x in cs):
        return None, None
    sig = cs[0].injected_sigma
    if any(not np.array_equal(x.injected_sigma, sig) for x in cs[1:]):
        return None, None
    w = np.array([float(x.usable.sum()) for x in cs])
    mapped = sum(wi * x.injected for wi, x in zip(w, cs, strict=True)) / w.sum()
    return np.asarray(mapped), sig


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
