"""``exo replay IN.mcap --config CFG.toml --out OUT.mcap [--scheme A|B]``: run the estimator and
reference cores offline on the ``exo/{arm}/sensors`` samples of a recording and write
``exo/{arm}/torque`` and ``exo/{arm}/reference`` for every input seq.

It runs exactly the live code path (``services.estimator.core.Estimator`` and the reference
service's ``ArmReference`` join/watchdog/hold logic), so a live recording replayed with the same
config reproduces the live torques and references seq by seq. Events that the live run received
from outside (arming, e-stops, scheme switches) are taken from the recording itself: the recorded
reference's ``mode`` and ``scheme`` and the recorded torque's ``scheme`` at each seq. With
``--scheme`` (or a recording without references) the whole file runs one scheme, armed at the
first sample (q_ref starts at the first sample's q).
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections import Counter
from pathlib import Path

import msgpack
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

from exo_analysis.recording import iter_decoded, iter_raw, topics_of
from exo_ul8 import ARMS, keys
from exo_ul8.config import load_config
from exo_ul8.errors import DecodeError, ExoError, RecordingError
from exo_ul8.messages import MODES, SCHEMES, EStop, JointReference, SensorSample, TorqueEstimate
from exo_ul8.model import ArmModel
from services.estimator.core import Estimator
from services.recorder.api import TrialWriter
from services.reference.core.arm import ArmReference

log = logging.getLogger(__name__)


class ArmReplay:
    """One arm's offline pipeline: Estimator -> ArmReference, driven by the recorded schedule."""

    def __init__(self, arm: str, cfg, scheme: str | None, schedule: dict[int, tuple] | None):
        if scheme:
            cfg = cfg.with_changes({"estimator.scheme": scheme, "reference.scheme": scheme})
        self.cfg = cfg
        self.estimator = Estimator(cfg, ArmModel.load(arm))
        self.out: list[JointReference] = []
        self.reference = ArmReference(arm, cfg, self.out.append, lambda *a: None, Counter())
        self.schedule = schedule  # seq -> (torque scheme, reference scheme, reference mode)
        self.armed_once = False

    def step(self, s: SensorSample) -> tuple[TorqueEstimate, JointReference | None]:
        ev = self.schedule.get(s.seq) if self.schedule else None
        if ev is not None:
            t_scheme, r_scheme, mode = ev
            if t_scheme and t_scheme != self.estimator.scheme:
                self.estimator.set_scheme(t_scheme)
            if r_scheme and r_scheme != self.reference.cfg["reference.scheme"]:
                self.reference.apply_config(self.reference.cfg.with_changes({"reference.scheme": r_scheme}))
            if mode in ("admittance", "mirror") and self.reference.core.state == "hold":
                self.reference.on_estop(EStop(arm=s.arm, seq=0, t_ns=s.t_ns, engaged=False, source="replay"))
            elif mode == "hold" and self.reference.core.state != "hold":
                self.reference.on_estop(EStop(arm=s.arm, seq=0, t_ns=s.t_ns, engaged=True, source="replay",
                                              reason="recorded hold"))
        elif self.schedule is None and not self.armed_once:
            self.reference.on_estop(EStop(arm=s.arm, seq=0, t_ns=s.t_ns, engaged=False, source="replay"))
            self.armed_once = True
        torque = self.estimator.step(s)
        self.reference.on_sensors(s)
        self.reference.on_torque(torque)
        ref = self.out.pop() if self.out else None
        self.out.clear()
        return torque, ref


def _light_event(msg_type: type, data: bytes) -> tuple[str, int, str, str | None] | None:
    """(arm, seq, scheme, mode or None) of a recorded torque or reference, read from its msgpack map
    without decoding its vectors (the schedule needs only these fields); None if they are not plainly
    valid (then the full decoder decides, as before)."""
    try:
        d = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception:  # msgpack raises several unrelated types
        return None
    if d.__class__ is not dict or d.get("v") not in (1, 2):
        return None
    arm, seq, scheme = d.get("arm"), d.get("seq"), d.get("scheme")
    if arm not in ARMS or seq.__class__ is not int or seq < 0 or scheme not in SCHEMES:
        return None
    if msg_type is TorqueEstimate:
        return arm, seq, scheme, None
    mode = d.get("mode")
    if mode not in MODES:
        return None
    return arm, seq, scheme, mode


def _schedule(in_path: str | Path, counts: dict[str, int]) -> dict[str, dict[int, list]]:
    """seq -> [torque scheme, reference scheme, reference mode] per arm, from the recorded torques and
    references (a light read of the fields it needs; a payload that is not plainly valid goes through the
    full decoder and is skipped if that refuses it)."""
    schedule: dict[str, dict[int, list]] = {a: {} for a in ARMS}
    kinds = {keys.torque(a): TorqueEstimate for a in ARMS} | {keys.reference(a): JointReference for a in ARMS}
    for topic, data, _log, _pub in iter_raw(in_path, [t for t in kinds if t in counts]):
        cls = kinds[topic]
        ev = _light_event(cls, data)
        if ev is None:
            try:
                msg = cls.decode(data)
            except DecodeError:
                continue
            ev = (msg.arm, msg.seq, msg.scheme, getattr(msg, "mode", None))
        arm, seq, scheme, mode = ev
        e = schedule[arm].setdefault(seq, [None, None, None])
        if cls is TorqueEstimate:
            e[0] = scheme
        else:
            e[1], e[2] = scheme, mode
    return schedule


_WRITE_BATCH = 1024


def replay(in_path: str | Path, config_path: str | Path | None, out_path: str | Path, scheme: str | None = None,
           progress: bool = True) -> dict[str, int]:
    """Replay ``in_path`` into ``out_path``; returns counts per written key."""
    dep = load_config(config_path)
    counts = topics_of(in_path)
    n_sensors = sum(counts.get(keys.sensors(a), 0) for a in ARMS)
    if n_sensors == 0:
        raise RecordingError(f"{str(in_path)!r} holds no sensor samples (no exo/right/sensors or exo/left/sensors)")
    schedule: dict[str, dict[int, list]] = {a: {} for a in ARMS} if scheme is not None else _schedule(in_path, counts)
    arms: dict[str, ArmReplay] = {}
    written: Counter = Counter()
    writer = TrialWriter(str(out_path))
    console = Console(stderr=True)
    pending: list[tuple[str, bytes, int, int]] = []
    torque_key, reference_key = {a: keys.torque(a) for a in ARMS}, {a: keys.reference(a) for a in ARMS}
    try:
        with Progress(TextColumn("replay"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                      TimeRemainingColumn(), console=console, disable=not progress or n_sensors < 20000) as bar:
            task = bar.add_task("replay", total=n_sensors)
            topics = [keys.sensors(a) for a in ARMS if keys.sensors(a) in counts]
            for i, (_topic, s, log_time) in enumerate(iter_decoded(in_path, topics)):
                a = arms.get(s.arm)
                if a is None:
                    sch = {k: tuple(v) for k, v in schedule[s.arm].items()} or None
                    a = arms[s.arm] = ArmReplay(s.arm, dep.arm(s.arm), scheme, sch)
                torque, ref = a.step(s)
                pending.append((torque_key[s.arm], torque.encode(), log_time, torque.t_ns))
                written[torque_key[s.arm]] += 1
                if ref is not None:
                    pending.append((reference_key[s.arm], ref.encode(), log_time, ref.t_ns))
                    written[reference_key[s.arm]] += 1
                if len(pending) >= _WRITE_BATCH:
                    writer.write_records(pending)  # the same records write_sample would write, in one lock
                    pending.clear()
                if i % 2000 == 0:
                    bar.update(task, completed=i)
            writer.write_records(pending)
            bar.update(task, completed=n_sensors)
    finally:
        writer.close()
    return dict(written)


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", metavar="IN.mcap")
    p.add_argument("--config", default=None, help="TOML config (default: built-in defaults)")
    p.add_argument("--out", required=True, metavar="OUT.mcap")
    p.add_argument("--scheme", choices=("A", "B"), default=None,
                   help="run one scheme for the whole file instead of the recorded schedule")


def run(args: argparse.Namespace) -> int:
    try:
        written = replay(args.input, args.config, args.out, args.scheme)
    except ExoError as e:
        print(f"exo replay: {e}", file=sys.stderr)
        return 2
    for k, n in sorted(written.items()):
        print(f"{k}: {n} samples")
    print(f"wrote {args.out}")
    return 0
