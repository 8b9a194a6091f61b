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

Both arms' pipelines are independent, so with ``--jobs 2`` (the default where a recording holds both
arms, ``fork`` exists and the machine has 2+ cores: :func:`_jobs`) each arm runs in its own process,
forked after the imports: a worker reads its arm's schedule and samples and returns the encoded
torques and references with each sample's log time and file position; the parent merges them by (log time,
position), the order ``--jobs 1`` reads the samples in (:mod:`services.replay.reader`), and writes the same
records in the same order (the output file is byte-identical; tested) without reading the file again. A
sample whose ``arm`` field is not its topic's arm (which ``--jobs 1`` would feed to the other arm's
pipeline), a recorded torque or reference on one arm's topic about the other arm, or a file without a
chunk index makes the parallel pass give way to a ``--jobs 1`` pass.
"""

from __future__ import annotations

import argparse
import contextlib
import heapq
import logging
import multiprocessing
import os
import sys
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgpack

from exo_analysis.recording import metadata_of, topics_of
from exo_runtime.numerics import METADATA_NAME as NUMERICS
from exo_runtime.numerics import kernel_mismatch, numerics
from exo_ul8 import ARMS, keys
from exo_ul8.config import load_config
from exo_ul8.errors import DecodeError, ExoError, RecordingError
from exo_ul8.messages import MODES, SCHEMES, EStop, JointReference, SensorSample, TorqueEstimate
from exo_ul8.model import ArmModel
from services.estimator.core import Estimator
from services.reference.core.arm import ArmReference
from services.replay.reader import indexed, iter_positioned, iter_records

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


def _schedule(in_path: str | Path, counts: dict[str, int], arms: tuple[str, ...] = ARMS) -> dict[str, dict[int, list]]:
    """seq -> [torque scheme, reference scheme, reference mode] per arm (every arm of ARMS, by the records'
    own ``arm``), from the recorded torques and references on the topics of ``arms`` (a light read of the
    fields it needs; a payload that is not plainly valid goes through the full decoder and is skipped if
    that refuses it)."""
    schedule: dict[str, dict[int, list]] = {a: {} for a in ARMS}
    kinds = {keys.torque(a): TorqueEstimate for a in arms} | {keys.reference(a): JointReference for a in arms}
    for topic, data, _log, _pub in iter_records(in_path, [t for t in kinds if t in counts]):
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
#: results per message from a worker process
_RESULT_BATCH = 512
#: (log time ns, file position, arm, torque payload, torque t_ns, reference payload or None, reference t_ns)
#: of one sample: the pipelines' results, in the order of (log time, position) (:mod:`services.replay.reader`)
_Result = tuple[int, int, str, bytes, int, bytes | None, int]


class _ArmMismatch(Exception):
    """A sample's ``arm`` field is not its topic's arm: the parallel pass gives way to the serial one."""


def _progress(n_sensors: int, enabled: bool) -> Any:
    """A rich progress bar on stderr when it is a terminal and the file is long (rich imported only then)."""
    if not (enabled and n_sensors >= 20000 and sys.stderr.isatty()):
        return None
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(TextColumn("replay"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                    TimeRemainingColumn(), console=Console(stderr=True))


def _step_one(a: ArmReplay, s: SensorSample) -> tuple[bytes, int, bytes | None, int]:
    torque, ref = a.step(s)
    if ref is None:
        return torque.encode(), torque.t_ns, None, 0
    return torque.encode(), torque.t_ns, ref.encode(), ref.t_ns


def _arm_results(in_path: str | Path, arm: str, a: ArmReplay) -> Iterator[_Result]:
    """The pipeline ``a`` of ``arm`` over its topic's samples in log-time order, each result with its log
    time and file position (a payload the decoder refuses is skipped, as ``--jobs 1`` skips it);
    _ArmMismatch for a sample whose ``arm`` is another arm."""
    for _topic, data, log_time, _pub, pos in iter_positioned(in_path, [keys.sensors(arm)]):
        try:
            s = SensorSample.decode(data)
        except DecodeError:
            continue
        if s.arm != arm:
            raise _ArmMismatch(f"a sample on {keys.sensors(arm)} says arm {s.arm!r}")
        yield (log_time, pos, arm, *_step_one(a, s))


def _arm_worker(conn: Any, in_path: str, arm: str, make: Callable[[], ArmReplay]) -> None:
    """A forked worker: :func:`_arm_results` of ``arm`` in batches on ``conn``; ("error", exception) on
    failure, ("mismatch", detail) for a sample of another arm, ("done", None) at the end."""
    try:
        batch: list[_Result] = []
        for r in _arm_results(in_path, arm, make()):
            batch.append(r)
            if len(batch) >= _RESULT_BATCH:
                conn.send(("results", batch))
                batch = []
        conn.send(("results", batch))
        conn.send(("done", None))
    except _ArmMismatch as e:
        conn.send(("mismatch", str(e)))
    except BaseException as e:  # everything goes back to the parent, which raises it
        try:
            conn.send(("error", e))
        except Exception:
            conn.send(("error", RuntimeError(f"{type(e).__name__}: {e}")))
    finally:
        conn.close()


def _results(conn: Any, arm: str) -> Iterator[_Result]:
    """The results of one worker, in its topic's order."""
    while True:
        try:
            kind, value = conn.recv()
        except EOFError:
            raise ExoError(f"exo replay: the {arm} arm's worker process ended without its results") from None
        if kind == "results":
            yield from value
        elif kind == "done":
            return
        elif kind == "mismatch":
            raise _ArmMismatch(value)
        else:
            raise value


def _jobs(jobs: int | None, arms_present: list[str]) -> int:
    """2 (a process per arm) or 1. Automatic (``jobs`` None): 2 with both arms, ``fork`` and 2+ cores,
    whatever the load: the parallel pass costs ~5 % more CPU than the serial one (the results cross a
    pipe; the parent no longer reads the file), and was faster or as fast in wall time at every load
    measured (30,000 samples on 2 cores with 0, 2, 4 and 10 busy loops beside it: 1.2 vs 2.0 s,
    2.3 vs 2.8-4.3 s, 3.4-6.5 vs 4.9-6.5 s, 11.5-12.9 vs 12.1-20.7 s). Before, with the file read
    again in the parent (+15 % CPU), it needed a core free (measured at load 12: 14.9 s vs 13.4 s)."""
    if jobs is None:
        cores = os.cpu_count() or 1
        fork = "fork" in multiprocessing.get_all_start_methods()
        jobs = 2 if fork and cores > 1 else 1
    return 2 if jobs >= 2 and len(arms_present) == 2 else 1


def replay(in_path: str | Path, config_path: str | Path | None, out_path: str | Path, scheme: str | None = None,
           progress: bool = True, jobs: int | None = None) -> dict[str, int]:
    """Replay ``in_path`` into ``out_path``; returns counts per written key. ``jobs``: 1 = in this process,
    2 = one forked process per arm (the same output bytes), None = 2 where it can help (module docstring)."""
    dep = load_config(config_path)
    counts = topics_of(in_path)
    n_sensors = sum(counts.get(keys.sensors(a), 0) for a in ARMS)
    if n_sensors == 0:
        raise RecordingError(f"{str(in_path)!r} holds no sensor samples (no exo/right/sensors or exo/left/sensors)")
    present = [a for a in ARMS if keys.sensors(a) in counts]
    here = numerics()
    why = kernel_mismatch(metadata_of(in_path, NUMERICS) or {}, here)
    if why:
        log.warning("replay: %s", why)

    def make_alone(arm: str) -> ArmReplay:
        """In a worker: the pipeline of ``arm`` on the schedule of its own topics' records (read there,
        both arms at once); _ArmMismatch if one of them is about the other arm."""
        sch = {a: {} for a in ARMS} if scheme is not None else _schedule(in_path, counts, (arm,))
        other = next((a for a in ARMS if a != arm and sch[a]), None)
        if other is not None:
            raise _ArmMismatch(f"a recorded torque or reference on {arm}'s topics says arm {other!r}")
        return ArmReplay(arm, dep.arm(arm), scheme, _arm_schedule(sch[arm]))

    if _jobs(jobs, present) == 2 and indexed(in_path):  # the merge needs the file positions of the index
        try:
            return _replay_parallel(in_path, out_path, present, make_alone, n_sensors, progress, here)
        except _ArmMismatch as e:
            log.warning("replay: %s: running both arms in one process", e)
    schedule = {a: {} for a in ARMS} if scheme is not None else _schedule(in_path, counts)

    def make(arm: str) -> ArmReplay:
        return ArmReplay(arm, dep.arm(arm), scheme, _arm_schedule(schedule[arm]))

    return _replay_serial(in_path, out_path, present, make, n_sensors, progress, here)


def _arm_schedule(seq_events: dict[int, list]) -> dict[int, tuple] | None:
    """An arm's schedule as ArmReplay takes it (None: nothing recorded, armed at the first sample)."""
    return {k: tuple(v) for k, v in seq_events.items()} or None


class _Out:
    """The output file and the per-key counts; records go out in batches, in the order they are added."""

    def __init__(self, out_path: str | Path, numerics_here: dict[str, str]):
        # imported here: with --jobs 2 the parent imports the writer (mcap.writer, ~25 ms) while the workers run
        from services.recorder.api import TrialWriter

        self.writer = TrialWriter(str(out_path))
        self.writer.add_metadata(NUMERICS, numerics_here)  # what this replay computed with
        self.written: Counter = Counter()
        self.pending: list[tuple[str, bytes, int, int]] = []
        self.torque_key, self.reference_key = {a: keys.torque(a) for a in ARMS}, {a: keys.reference(a) for a in ARMS}

    def add(self, arm: str, log_time: int, tq: bytes, tq_t: int, ref: bytes | None, ref_t: int) -> None:
        pending = self.pending
        pending.append((self.torque_key[arm], tq, log_time, tq_t))
        self.written[self.torque_key[arm]] += 1
        if ref is not None:
            pending.append((self.reference_key[arm], ref, log_time, ref_t))
            self.written[self.reference_key[arm]] += 1
        if len(pending) >= _WRITE_BATCH:
            self.writer.write_records(pending)  # the same records write_sample would write, in one lock
            pending.clear()

    def finish(self) -> None:
        self.writer.write_records(self.pending)
        self.pending.clear()


def _samples(in_path: str | Path, present: list[str]) -> Iterator[tuple[int, SensorSample, int]]:
    """(index, sample, log time ns) of every decodable sample of the ``present`` arms' sensor topics in
    log-time order (what ``iter_decoded`` gives: a payload the decoder refuses is skipped)."""
    for i, (_topic, data, log_time, _pub) in enumerate(iter_records(in_path, [keys.sensors(a) for a in present])):
        try:
            yield i, SensorSample.decode(data), log_time
        except DecodeError:
            continue


def _replay_serial(in_path: str | Path, out_path: str | Path, present: list[str], make: Callable[[str], ArmReplay],
                   n_sensors: int, progress: bool, numerics_here: dict[str, str]) -> dict[str, int]:
    arms: dict[str, ArmReplay] = {}
    out = _Out(out_path, numerics_here)
    bar = _progress(n_sensors, progress)
    try:
        with bar if bar is not None else contextlib.nullcontext():
            task = bar.add_task("replay", total=n_sensors) if bar is not None else None
            for i, s, log_time in _samples(in_path, present):
                a = arms.get(s.arm)
                if a is None:
                    a = arms[s.arm] = make(s.arm)
                out.add(s.arm, log_time, *_step_one(a, s))
                if bar is not None and i % 2000 == 0:
                    bar.update(task, completed=i)
            out.finish()
            if bar is not None:
                bar.update(task, completed=n_sensors)
    finally:
        out.writer.close()
    return dict(out.written)


def _replay_parallel(in_path: str | Path, out_path: str | Path, present: list[str],
                     make: Callable[[str], ArmReplay], n_sensors: int, progress: bool,
                     numerics_here: dict[str, str]) -> dict[str, int]:
    """Each arm's pipeline in a forked worker; the results merge by (log time, file position), which is
    the order ``--jobs 1`` reads the samples in, so the parent writes the same records in the same order
    without reading the file again."""
    ctx = multiprocessing.get_context("fork")
    procs, streams, conns = [], [], []
    for arm in present:
        recv, send = ctx.Pipe(duplex=False)
        p = ctx.Process(target=_arm_worker, args=(send, str(in_path), arm, lambda arm=arm: make(arm)),
                        name=f"replay-{arm}", daemon=True)
        p.start()
        send.close()
        procs.append(p)
        conns.append(recv)
        streams.append(_results(recv, arm))
    out = _Out(out_path, numerics_here)
    bar = _progress(n_sensors, progress)
    try:
        with bar if bar is not None else contextlib.nullcontext():
            task = bar.add_task("replay", total=n_sensors) if bar is not None else None
            add = out.add
            # (log time, position) is unique in a file: the tuples never compare past their second item
            for i, (log_time, _pos, arm, tq, tq_t, ref, ref_t) in enumerate(heapq.merge(*streams)):
                add(arm, log_time, tq, tq_t, ref, ref_t)
                if bar is not None and i % 2000 == 0:
                    bar.update(task, completed=i)
            out.finish()
            if bar is not None:
                bar.update(task, completed=n_sensors)
    finally:
        out.writer.close()
        for conn in conns:
            conn.close()
        for p in procs:
            p.join(timeout=5.0)
            if p.is_alive():
                p.terminate()
                p.join()
    return dict(out.written)


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", metavar="IN.mcap")
    p.add_argument("--config", default=None, help="TOML config (default: built-in defaults)")
    p.add_argument("--out", required=True, metavar="OUT.mcap")
    p.add_argument("--scheme", choices=("A", "B"), default=None,
                   help="run one scheme for the whole file instead of the recorded schedule")
    p.add_argument("--jobs", type=int, choices=(1, 2), default=None,
                   help="1: both arms in this process; 2: one process per arm (the same output bytes); "
                        "default 2 where the recording holds both arms and the machine has 2+ cores")


def run(args: argparse.Namespace) -> int:
    try:
        written = replay(args.input, args.config, args.out, args.scheme, jobs=args.jobs)
    except ExoError as e:
        print(f"exo replay: {e}", file=sys.stderr)
        return 2
    for k, n in sorted(written.items()):
        print(f"{k}: {n} samples")
    print(f"wrote {args.out}")
    return 0
