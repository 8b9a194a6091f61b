"""``exo trial``: the paper's reaching protocol (Algorithm 1) on the whole distributed stack,
headless, recorded to ``trials/<id>/trial.mcap``, with the report at the end."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import zenoh
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from exo_runtime.discovery import wait_services
from exo_runtime.launcher import LAYOUTS, LocalStack, can_trial_services, default_config_path, default_services
from exo_runtime.session import add_config_identity_arg, add_zenoh_args, open_config_session, open_session, zenoh_config
from exo_ul8.config import load_config
from exo_ul8.errors import ExoError
from services.trial.protocol import MAX_CALIBRATE_S, ProtocolTiming
from services.trial.runner import REQUIRED, TrialError, TrialRunner

#: the layout exo trial starts: composed-all, the whole local stack in one process (sensor_io's put runs the
#: chain; every reference still passes sensor_io's own decode and guard). It is the layout that meets the loop
#: goals (bench/loop.py: 0.76 core-ms per dual-arm cycle at 1 kHz against 1.78 composed) and the main job's own
#: speed (8x: 54.8 s against 89.4 s composed for 3 subjects x A, B; bench/trial.py --speeds 0: 8.7x against
#: 4.4x). composed and separate stay tested with the same checks (tests/e2e/test_trial.py); compose keeps
#: sensor_io in its own container (docs/deploy.md: its own identity and ACL at the hardware boundary).
TRIAL_LAYOUT = "composed-all"
log = logging.getLogger(__name__)


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None, help="TOML config (default: deploy/config/default.toml if present)")
    p.add_argument("--schemes", default="A,B", help="comma list, in order (default A,B)")
    p.add_argument("--subjects", default="S1,S2,S3", help="simulated subjects (default S1,S2,S3)")
    p.add_argument("--targets", type=int, default=8, help="the first N of the 8 targets (default 8)")
    p.add_argument("--speed", type=float, default=None,
                   help="multiple of real time, 0 = as fast as the stack answers (default: 8 for sim, 0 for can)")
    p.add_argument("--backend", choices=("sim", "can"), default="sim",
                   help="sensor_io backend of the local stack: sim, or can = the real CAN protocol code against "
                        "device simulators on interface-local udp_multicast buses (default config can_sim.toml)")
    p.add_argument("--arm", default="right", choices=("right", "left"), help="the trained (dominant) arm")
    p.add_argument("--both-arms", action="store_true", help="run the other arm too (idle, in hold)")
    p.add_argument("--out", default="trials", help="directory for trials/<id>/ (default trials)")
    p.add_argument("--id", default=None, help="trial id (default: a timestamp)")
    p.add_argument("--calibrate-s", type=float, default=ProtocolTiming.calibrate_s,
                   help="before each block, this long in hold (the loop open) for the sensor-noise calibration of "
                        "`exo tune kalman` (default %(default)s s; 0 = none)")
    p.add_argument("--familiarize-s", type=float, default=ProtocolTiming.familiarize_s)
    p.add_argument("--rest-s", type=float, default=ProtocolTiming.rest_s)
    p.add_argument("--move-s", type=float, default=ProtocolTiming.move_s)
    p.add_argument("--seed", type=int, default=None,
                   help="sim.seed of the simulated person (repeat k uses seed + k - 1; default: the config's)")
    p.add_argument("--repeats", type=int, default=1,
                   help="run every subject K times (paired schemes per repeat); the report gives mean and 95 %% CI")
    p.add_argument("--layout", choices=LAYOUTS, default=TRIAL_LAYOUT,
                   help=f"composed-all: sensor_io, estimator, reference and recorder in one process (the default, "
                        f"chosen by bench/loop.py and bench/trial.py); composed: estimator and reference in one "
                        f"process (exo run estimator reference); composed-io: that with sensor_io; separate: one "
                        f"process per service; composed-per-arm: one composed process per arm (default {TRIAL_LAYOUT})")
    p.add_argument("--no-report", action="store_true", help="skip the report at the end")
    p.add_argument("--no-view", action="store_true",
                   help="skip adding the Foxglove view channels to trial.mcap at the end (exo view --export later)")
    p.add_argument("--json", action="store_true",
                   help="print a JSON summary on stdout (paths, moves touched, wall time, report tables) and no tables")
    add_zenoh_args(p)
    add_config_identity_arg(p)


def local_services(args: argparse.Namespace, config: str | None, arms: str, mcap_path: Path, meta: dict) -> list:
    """The local stack's processes for ``--backend``."""
    if args.backend == "can":
        return can_trial_services(config, arms, args.speed, mcap_path, dict(meta, backend="can"), layout=args.layout)
    return default_services(config, arms, args.speed, mcap_path, meta, layout=args.layout)


def run(args: argparse.Namespace) -> int:
    console = Console(stderr=True)
    if args.speed is None:
        args.speed = 0.0 if args.backend == "can" else 8.0
    config = args.config or default_config_path(args.backend)
    load_config(config)  # fail early, with the key named
    if args.repeats < 1:
        console.print(f"[red]exo trial:[/] --repeats must be >= 1, got {args.repeats}")
        return 2
    if not 0.0 <= args.calibrate_s <= MAX_CALIBRATE_S:  # (NaN too)
        console.print(f"[red]exo trial:[/] --calibrate-s must be within [0, {MAX_CALIBRATE_S:g}] s, "
                      f"got {args.calibrate_s:g}")
        return 2
    trial_id = args.id or datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    out_dir = Path(args.out) / trial_id
    out_dir.mkdir(parents=True, exist_ok=True)
    mcap_path = out_dir / "trial.mcap"
    schemes = [s.strip().upper() for s in args.schemes.split(",") if s.strip()]
    subjects = [s.strip().upper() for s in args.subjects.split(",") if s.strip()]
    timing = ProtocolTiming(calibrate_s=args.calibrate_s, familiarize_s=args.familiarize_s, rest_s=args.rest_s,
                            move_s=args.move_s)
    arms = "both" if args.both_arms else args.arm
    meta = {"trial": trial_id, "arm": args.arm, "schemes": ",".join(schemes), "subjects": ",".join(subjects),
            "targets": str(args.targets), "speed": str(args.speed), "config": config or "<defaults>",
            "seed": str(args.seed), "repeats": str(args.repeats),
            "timing": json.dumps(timing.__dict__), "layout": args.layout}
    t_wall = time.monotonic()
    stack = session = runner = config_session = None
    try:
        if args.connect and not args.listen:
            session = open_session(args)
            config_session = open_config_session(args, session)
        else:
            stack = LocalStack(out_dir / "logs").__enter__()
            for name, module, sargs in local_services(args, config, arms, mcap_path, meta):
                stack.spawn(name, module, sargs)
            session = zenoh.open(zenoh_config(mode="peer", connect=[stack.endpoint]))

        def check_children() -> None:
            if stack is not None and (dead := stack.check_alive()):
                raise TrialError(f"service(s) exited during start-up: {dead}; see {out_dir / 'logs'}")

        need = (*REQUIRED, "recorder") if stack is not None else REQUIRED
        wait_services(session, [args.arm], need, timeout_s=60.0, check=check_children)
        console.print(f"[bold]trial {trial_id}[/]: stack alive; subjects {subjects}, schemes {schemes}, "
                      f"{args.targets} targets, speed {args.speed}x")
        with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
                      TimeElapsedColumn(), console=console, transient=False) as progress:
            task = progress.add_task("starting", total=1.0)

            def on_progress(text: str, frac: float) -> None:
                check_children()
                progress.update(task, description=text, completed=frac)

            runner = TrialRunner(session, args.arm, trial_id, timing, progress=on_progress,
                                 config_session=config_session)
            result = runner.run(subjects, schemes, args.targets, seed=args.seed, repeats=args.repeats)
    except ExoError as e:
        dead = stack.check_alive() if stack is not None else []
        why = f" (exited: {', '.join(dead)}; logs in {out_dir / 'logs'})" if dead else ""
        console.print(f"[red]trial failed:[/] {e}{why}")
        return 2
    finally:
        # close our own session before the stack: a session left open can hang the interpreter's exit
        if runner is not None:
            runner.close()
        if config_session is not None and config_session is not session:
            config_session.close()
        if session is not None:
            session.close()
        if stack is not None:
            stack.stop()
    touched = sum(m.touched for m in result.moves)
    wall_s = time.monotonic() - t_wall
    console.print(f"{touched}/{len(result.moves)} moves touched their target; wall time {wall_s:.1f} s")
    (out_dir / "moves.json").write_text(json.dumps([m.__dict__ for m in result.moves], indent=1))
    summary: dict = {"trial": trial_id, "dir": str(out_dir), "moves": len(result.moves), "touched": touched,
                     "wall_time_s": round(wall_s, 3), "recording": str(mcap_path) if stack is not None else None,
                     "moves_json": str(out_dir / "moves.json")}
    if stack is not None and not args.no_view:
        from services.viewer.api import export

        try:  # in place: every raw record is kept byte for byte, the view channels are added
            view = export(mcap_path, mcap_path)
            summary["view"] = {"channels": len(view["view_messages"]), "cpu_s": view["cpu_s"]}
        except (ExoError, OSError) as e:
            console.print(f"[yellow]no Foxglove view channels added:[/] {e} (the recording is unchanged)")
    report = None
    if stack is not None and not args.no_report:
        from exo_analysis import compute_report, load_trial, print_tables, write_report

        trial = load_trial(mcap_path)
        rep = compute_report(trial)
        report = write_report(trial, out_dir, report=rep)
        summary["report"] = str(report)
        summary["tables"] = rep.to_dict()["tables"]
        if not args.json:
            print_tables(rep)
    if args.json:
        from exo_runtime.cli import print_json

        print_json(summary)
        return 0
    if stack is not None:
        console.print("recording:")
        print(mcap_path, flush=True)
    else:
        console.print("recording: kept by the running stack's recorder")
    if report is not None:
        console.print("report:")
        print(report, flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="exo trial", description=__doc__)
    add_args(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    return run(args)
