"""``exo mirror``: a headless simulated bilateral mirror session, recorded, with its report.

    exo mirror [--leader left] [--targets 3] [--speed 1] [--assist 1.0] [--engage-target 2]

Launches the local stack for both arms (sensor_io sim ``--arm both``, estimator, reference ``--arm
both``, mirror, recorder; every service a separate process on a router held by this process) on a
config generated beside the recording (``trials/<id>/mirror_config.toml``: the given or default
config plus ``mirror.leader``, ``[<follower>.reference] mode = "mirror"`` and ``mirror.assist``).
The simulated person moves the leader through reaching targets (cues for the leader arm only; the
follower's person gets no cue and holds its posture, see docs/mirror.md), and the follower mirrors.

Course (sample clock of the leader): arm the leader; the leader reaches ``--engage-target`` (0:
none) while the follower is still held; arm the follower (it ramps to the mirrored pose and reports
``mirror_engaged``); the leader returns to #0; then #0 -> #i -> #0 for i = 1..N, every move cued on
the beat like the trial runner (``--move-s``). Both arms are held at the end.

Writes ``trials/<id>/mirror.mcap``, ``moves.json``, ``mirror_report.md`` / ``.json`` with the figures
(:mod:`services.mirror.report`). ``--connect ENDPOINT`` runs the session against a running stack
(the follower's reference is switched to mirror mode through its config queryable; the running
recorder records); ``--report MCAP`` only writes the report of an existing recording.

The follower joins the leader by sample time (:class:`services.mirror.core.MirrorFollower`), so
the session takes the same course at any ``--speed`` (0 = as fast as the stack answers); each arm's
simulation runs in lockstep with its own references only, so at ``--speed 0`` the leader may run
ahead of the follower in wall time (the follower buffers its targets and catches up).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import time
import tomllib
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from rich.console import Console

from exo_runtime.config_client import query_config
from exo_runtime.discovery import wait_services
from exo_runtime.launcher import LocalStack, default_config_path, default_services
from exo_runtime.session import add_config_identity_arg, add_zenoh_args, open_config_session, open_session, zenoh_config
from exo_ul8 import ARMS, keys
from exo_ul8.config import DeploymentConfig, load_config, parse_config
from exo_ul8.errors import ExoError, RecordingError
from exo_ul8.messages import EStop, JointReference, SensorSample, Status
from services.mirror.core import other_arm
from services.trial.api import REQUIRED, MoveResult, ProtocolTiming, TrialError, TrialRunner

log = logging.getLogger(__name__)

CONFIG_NAME = "mirror_config.toml"
MCAP_NAME = "mirror.mcap"


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None, help="TOML config (default: deploy/config/default.toml if present)")
    p.add_argument("--leader", default=None, choices=ARMS, help="the arm the person moves (default: mirror.leader)")
    p.add_argument("--targets", type=int, default=3, help="the first N of the 8 targets (default 3)")
    p.add_argument("--speed", type=float, default=1.0, help="x real time, 0 = as fast as possible (default 1)")
    p.add_argument("--assist", type=float, default=None, help="mirror.assist in [0, 1] (default: the config's)")
    p.add_argument("--engage-target", type=int, default=2,
                   help="target the leader reaches before the follower is engaged (0: engage at #0; default 2)")
    p.add_argument("--move-s", type=float, default=ProtocolTiming.move_s, help="seconds per move (default 3)")
    p.add_argument("--settle-s", type=float, default=ProtocolTiming.settle_s,
                   help="pause at a target before the return (s, default %(default)s)")
    p.add_argument("--out", default="trials", help="directory for trials/<id>/ (default trials)")
    p.add_argument("--id", default=None, help="session id (default: a timestamp)")
    p.add_argument("--no-report", action="store_true", help="skip the report at the end")
    p.add_argument("--no-view", action="store_true",
                   help="skip adding the Foxglove view channels to the recording at the end")
    p.add_argument("--report", default=None, metavar="MCAP", help="only write the report of this recording")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout (paths, moves, report)")
    add_zenoh_args(p)
    add_config_identity_arg(p)


# ------------------------------------------------------------------------------------------- config
def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    a = np.asarray(v)
    if a.ndim == 2:
        return "[" + ", ".join(_toml_value(r) for r in a) + "]"
    return "[" + ", ".join(repr(float(x)) for x in a.tolist()) + "]"


def _toml_tables(flat: dict[str, Any], prefix: str = "") -> list[str]:
    tables: dict[str, list[str]] = {}
    for k in sorted(flat):
        table, name = k.rsplit(".", 1)
        tables.setdefault(table, []).append(f"{name} = {_toml_value(flat[k])}")
    out = []
    for table, body in tables.items():
        out += [f"[{prefix}{table}]", *body, ""]
    return out


def mirror_config(dep: DeploymentConfig, leader: str, assist: float | None) -> str:
    """TOML text of ``dep`` with the mirror session's overrides; validated before it is returned."""
    follower = other_arm(leader)
    common = {k: v for k, v in dep.common.items() if "." in k}  # free-form sections (can) are not for the sim
    per_arm = {a: {k: v for k, v in dep.per_arm.get(a, {}).items() if "." in k} for a in ARMS}
    for d in per_arm.values():
        for k in ("mirror.leader", "sensor_io.backend"):
            d.pop(k, None)
    common["mirror.leader"] = leader
    common["sensor_io.backend"] = "sim"
    per_arm[follower]["reference.mode"] = "mirror"
    per_arm[leader]["reference.mode"] = "admittance"
    if assist is not None:
        common["mirror.assist"] = float(assist)
        for d in per_arm.values():
            d.pop("mirror.assist", None)
    lines = [f"# generated by `exo mirror` from {dep.source}: {leader} leads, {follower} follows", ""]
    lines += _toml_tables(common)
    for a in ARMS:
        lines += _toml_tables(per_arm[a], f"{a}.")
    text = "\n".join(lines)
    parse_config(tomllib.loads(text), "<mirror session config>")
    return text


# ------------------------------------------------------------------------------------------- session
class MirrorSession:
    """The session's course on a running stack (module docstring), over ``session``."""

    def __init__(self, session: zenoh.Session, leader: str, session_id: str, timing: ProtocolTiming,
                 subject: str = "S1", scheme: str = "A", progress=None):
        self.leader, self.follower = leader, other_arm(leader)
        self.subject, self.scheme = subject, scheme
        self.progress = progress or (lambda text, frac: None)
        self.runner = TrialRunner(session, leader, session_id, timing, progress=self.progress)
        self.timing = timing
        self.cond = threading.Condition()
        self.f_status: Status | None = None
        #: the follower's sensor_io Status since the last re-arm (its guard checks every command on its
        #: own: a refusal holds the drives while the reference may still run in mirror mode)
        self.io_status: Status | None = None
        self.f_mode: str | None = None
        self._estop = session.declare_publisher(keys.ESTOP)
        self._seq = 10_000
        self.engaged = False
        self.failure: str | None = None  #: set by the sample thread, raised by the session's thread
        self._subs = [session.declare_subscriber(keys.status(self.follower, "reference"), self._on_status),
                      session.declare_subscriber(keys.status(self.follower, "sensor_io"), self._on_io_status),
                      session.declare_subscriber(keys.reference(self.follower), self._on_reference)]

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._estop.undeclare()
        self.runner.close()

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            st = Status.decode(sample.payload.to_bytes())
        except ExoError:
            return
        with self.cond:
            self.f_status = st
            self.cond.notify_all()

    def _on_io_status(self, sample: zenoh.Sample) -> None:
        try:
            st = Status.decode(sample.payload.to_bytes())
        except ExoError:
            return
        if st.arm != self.follower:
            return
        with self.cond:
            self.io_status = st
            self.cond.notify_all()

    def _io_refused(self) -> str | None:
        """Why the follower's sensor_io holds on its own (its guard refused a command, a stale stream, a
        wrench...), or None. ``reference_hold`` (it follows the reference's hold) and ``not_armed`` are
        the reference's business, seen in its own Status."""
        st = self.io_status
        if st is not None and st.state in ("hold", "fault") and st.code not in ("reference_hold", "not_armed"):
            return f"{st.code} {st.detail}".strip()
        return None

    def _on_reference(self, sample: zenoh.Sample) -> None:
        try:
            self.f_mode = JointReference.decode(sample.payload.to_bytes()).mode
        except ExoError:
            return

    def _put_estop(self, arm: str, engaged: bool, reason: str) -> None:
        self._seq += 1
        self._estop.put(EStop(arm=arm, seq=self._seq, t_ns=self.runner.now_ns(), engaged=engaged,
                              source="mirror-session", reason=reason).encode())

    def arm_follower(self, attempts: int = 20) -> None:
        """Re-arm the follower and wait (sample clock) until its reference reports ``mirror_engaged`` and
        its sensor_io moves the drives (Status ``ok``). If sensor_io's guard refuses the engagement (e.g.
        a ramp command that came too late for its cycle, then the next one is more than one cycle's
        acceleration from rest), the follower is held and armed again: the session is the operator here,
        and every attempt is its explicit re-arm."""
        engage_wait_ns = int(8e9)
        for attempt in range(attempts):
            with self.cond:
                self.f_status = None
                self.io_status = None
            self._put_estop(self.follower, False, "mirror session: engage the follower")
            t_end = self.runner.now_ns() + int(0.2e9)

            def answered(_s: SensorSample) -> bool:
                st = self.f_status
                return st is not None and st.code in ("mirror_engaging", "mirror_engaged", "arm_refused")

            self.runner.wait_until(t_end, every=answered)
            st = self.f_status
            if st is None or st.code not in ("mirror_engaging", "mirror_engaged"):
                continue  # refused, or only a periodic Status of the hold before the arm: ask again
            t_end = self.runner.now_ns() + engage_wait_ns

            def settled(_s: SensorSample) -> bool:
                st, io = self.f_status, self.io_status
                if self._io_refused() is not None or (st is not None and st.state == "hold"):
                    return True
                return st is not None and st.code == "mirror_engaged" and io is not None and io.state == "ok"

            self.runner.wait_until(t_end, every=settled)
            st = self.f_status
            refused = self._io_refused()
            if refused is not None:
                log.warning("%s sensor_io refused the engagement (attempt %d): %s; holding and arming again",
                            self.follower, attempt + 1, refused)
                self._put_estop(self.follower, True, f"mirror session: sensor_io refused the engagement: {refused}")
                continue
            if st is not None and st.code == "mirror_engaged":
                self.engaged = True
                return
            raise TrialError(f"the {self.follower} arm did not engage: "
                             f"{st.state + ' ' + st.code + ' ' + st.detail if st else 'no status'}")
        st = self.f_status
        raise TrialError(f"the {self.follower} arm refused to arm: {st.detail if st else 'no status'}")

    def move(self, phase: str, target: int, from_target: int, moves: list[MoveResult]) -> None:
        """One cued move of the leader (like the trial runner: touch detection, timeout, settle)."""
        r, timing = self.runner, self.timing
        t0 = r.now_ns()
        beat = t0 + int(0.2e9)
        r.cue(phase, target, from_target, timing.move_s, beat, self.subject, self.scheme)
        end = beat + int(timing.move_s * 1e9)
        goal = r.targets[target]
        best: list[Any] = [np.inf, None]

        def touched(s: SensorSample) -> bool:
            d = float(np.linalg.norm(r.model.tip_position(s.q) - goal))
            best[0] = min(best[0], d)
            if d <= timing.touch_radius_m and best[1] is None:
                best[1] = (s.t_ns - beat) / 1e9
            return self._follower_failed()

        r.wait_until(end, every=touched)
        if best[1] is None and self.failure is None:
            r.wait_until(end + int(timing.touch_timeout_s * 1e9), every=lambda s: touched(s) or best[1] is not None)
        if self.failure is None:
            r.wait_until(r.now_ns() + int(timing.settle_s * 1e9), every=touched)
        if self.failure is not None:
            raise TrialError(self.failure)
        moves.append(MoveResult(self.subject, self.scheme, phase, target, from_target, best[1] is not None,
                                best[0], best[1]))

    def _follower_failed(self) -> bool:
        """(sample thread) True once the engaged follower holds, in its reference or in its sensor_io;
        the reason goes to :attr:`failure`."""
        if not self.engaged:
            return False
        st = self.f_status
        if st is not None and st.state == "hold":
            self.failure = f"the {self.follower} arm holds: {st.code} {st.detail}"
            return True
        refused = self._io_refused()
        if refused is not None:
            self.failure = f"the {self.follower} arm's sensor_io holds: {refused}"
            return True
        return False

    def run(self, n_targets: int, engage_target: int) -> list[MoveResult]:
        if not 1 <= n_targets <= 8:
            raise ExoError(f"--targets must be between 1 and 8, got {n_targets}")
        if not 0 <= engage_target <= 8:
            raise ExoError(f"--engage-target must be between 0 and 8, got {engage_target}")
        moves: list[MoveResult] = []
        steps = 2 * n_targets + (2 if engage_target else 0) + 3
        done = [0]

        def tick(text: str) -> None:
            done[0] += 1
            self.progress(text, done[0] / steps)

        self._put_estop("both", True, "mirror session: start")
        self.runner.arm_reference()
        tick(f"{self.leader} armed")
        if engage_target:
            self.move("reach", engage_target, 0, moves)
            tick(f"leader at #{engage_target}")
        self.arm_follower()
        tick(f"{self.follower} engaged")
        if engage_target:
            self.move("return", 0, engage_target, moves)
            tick("leader back at #0")
        for i in range(1, n_targets + 1):
            self.move("reach", i, 0, moves)
            tick(f"#0 -> #{i}")
            self.move("return", 0, i, moves)
            tick(f"#{i} -> #0")
        self.runner.cue("done", 0, 0, 0.0, self.runner.now_ns(), self.subject, self.scheme)
        self._put_estop("both", True, "end of mirror session")
        tick("done")
        return moves


# ------------------------------------------------------------------------------------------- command
def _prepare_connected(session: zenoh.Session, leader: str, assist: float | None,
                       config_session: zenoh.Session | None = None) -> None:
    """Against a running stack: check the mirror service's leader (a read), switch the follower to
    mirror mode (changes, through ``config_session``: on a lab router the operator's)."""
    changer = config_session or session
    follower = other_arm(leader)
    mcfg = query_config(session, follower, "mirror")
    running = mcfg.get("mirror", {}).get("leader")
    if running != leader:
        raise TrialError(f"the running mirror service leads with {running!r}, not {leader!r}: restart it with "
                         f"mirror.leader = {leader!r}")
    for arm in ARMS:
        query_config(changer, arm, "reference", {"mirror.leader": leader})
    change: dict[str, Any] = {"reference.mode": "mirror"}
    if assist is not None:
        change["mirror.assist"] = float(assist)
    query_config(changer, follower, "reference", change)
    query_config(changer, leader, "reference", {"reference.mode": "admittance"})


def run(args: argparse.Namespace) -> int:
    console = Console(stderr=True)
    if args.report:
        from services.mirror.report import load_mirror_recording, write_mirror_report

        try:
            md = write_mirror_report(load_mirror_recording(args.report), Path(args.report).parent)
        except (ExoError, RecordingError) as e:
            console.print(f"[red]report failed:[/] {e}")
            return 2
        if args.json:
            from exo_runtime.cli import print_json

            print_json({"report": str(md)})
        else:
            console.print("report:")
            print(md, flush=True)
        return 0
    if not args.speed >= 0:
        console.print(f"[red]--speed must be >= 0, got {args.speed}[/]")
        return 2
    if args.assist is not None and not 0.0 <= args.assist <= 1.0:
        console.print(f"[red]--assist must be in [0, 1], got {args.assist}[/]")
        return 2
    try:
        base = args.config or default_config_path()
        dep = load_config(base)
        leader = args.leader or dep.arm("right")["mirror.leader"]
        follower = other_arm(leader)
        sid = args.id or datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
        out_dir = Path(args.out) / sid
        out_dir.mkdir(parents=True, exist_ok=True)
        cfg_path = out_dir / CONFIG_NAME
        cfg_path.write_text(mirror_config(dep, leader, args.assist))
        eff = load_config(cfg_path).arm(leader)
    except ExoError as e:
        console.print(f"[red]mirror session failed:[/] {e}")
        return 2
    mcap_path = out_dir / MCAP_NAME
    timing = ProtocolTiming(move_s=args.move_s, settle_s=args.settle_s)
    info = {"session": sid, "kind": "mirror", "leader": leader, "follower": follower, "targets": str(args.targets),
            "engage_target": str(args.engage_target), "speed": str(args.speed),
            "assist": str(load_config(cfg_path).arm(follower)["mirror.assist"]), "config": str(cfg_path),
            "timing": json.dumps(timing.__dict__)}
    t_wall = time.monotonic()
    stack = None
    moves: list[MoveResult] = []
    try:
        if args.connect and not args.listen:
            session = open_session(args)
        else:
            stack = LocalStack(out_dir / "logs").__enter__()
            for name, module, sargs in default_services(str(cfg_path), "both", args.speed, mcap_path,
                                                        {**info, "trial": sid}, mirror=True):
                stack.spawn(name, module, sargs)
            session = zenoh.open(zenoh_config(mode="peer", connect=[stack.endpoint]))

        def check_children() -> None:
            if stack is not None and (dead := stack.check_alive()):
                raise TrialError(f"service(s) exited: {dead}; see {out_dir / 'logs'}")

        need = (*REQUIRED, "mirror", "recorder") if stack is not None else (*REQUIRED, "mirror")
        wait_services(session, list(ARMS), need, timeout_s=90.0, check=check_children)
        if stack is None:
            config_session = open_config_session(args, session)
            try:
                _prepare_connected(session, leader, args.assist, config_session)
            finally:
                if config_session is not session:
                    config_session.close()
        pace = f"speed {args.speed}x" if stack is not None else "the running stack's pace"
        console.print(f"[bold]mirror session {sid}[/]: {leader} leads, {follower} follows; {args.targets} targets, "
                      f"{pace}, assist {info['assist']}")

        def progress(text: str, frac: float) -> None:
            check_children()
            console.print(f"  [{100 * frac:3.0f}%] {text}")

        ms = MirrorSession(session, leader, sid, timing, subject=eff["sim.subject"],
                           scheme=eff["reference.scheme"], progress=progress)
        try:
            moves = ms.run(args.targets, args.engage_target)
        finally:
            ms.close()
        session.close()
    except ExoError as e:
        console.print(f"[red]mirror session failed:[/] {e}")
        return 2
    finally:
        if stack is not None:
            stack.stop()
    (out_dir / "moves.json").write_text(json.dumps([m.__dict__ for m in moves], indent=1))
    touched = sum(m.touched for m in moves)
    wall_s = time.monotonic() - t_wall
    console.print(f"{touched}/{len(moves)} leader moves touched their target; wall time {wall_s:.1f} s")
    summary: dict = {"session": sid, "dir": str(out_dir), "leader": leader, "follower": follower,
                     "moves": len(moves), "touched": touched, "wall_time_s": round(wall_s, 3),
                     "recording": str(mcap_path) if stack is not None else None}

    def done() -> int:
        if args.json:
            from exo_runtime.cli import print_json

            print_json(summary)
        elif summary["recording"] is not None:
            console.print("recording:")
            print(mcap_path, flush=True)
            if "report" in summary:
                console.print("report:")
                print(summary["report"], flush=True)
        return 0

    if stack is None:
        console.print("recorded by the running stack's recorder: `exo mirror --report <that .mcap>` for the report")
        return done()
    if not args.no_view:
        from services.viewer.api import export

        try:  # in place: every raw record kept byte for byte, the Foxglove view channels added
            export(mcap_path, mcap_path)
        except (ExoError, OSError) as e:
            console.print(f"[yellow]no Foxglove view channels added:[/] {e} (the recording is unchanged)")
    if not args.no_report:
        from services.mirror.report import load_mirror_recording, write_mirror_report

        try:
            md = write_mirror_report(load_mirror_recording(mcap_path, leader), out_dir, session=info)
        except (ExoError, RecordingError) as e:
            console.print(f"[red]report failed:[/] {e}")
            return 2
        rep = json.loads((out_dir / "mirror_report.json").read_text())
        t, lat = rep["tracking"], rep["latency_ms"]
        console.print(f"tip RMS {t['tip_rms_mm']:.2f} mm, joint RMS {t['joint_rms_all_deg']:.3f} deg; "
                      f"latency p50 {lat['p50']:.2f} ms p99 {lat['p99']:.2f} ms; limits ok {rep['limits']['all_ok']}")
        summary["report"] = str(md)
        summary["tracking"], summary["latency_ms"], summary["limits"] = t, lat, rep["limits"]
    return done()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="exo mirror", description=__doc__.split("\n\n")[0])
    add_args(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    return run(args)


if __name__ == "__main__":
    raise SystemExit(main())
