"""The recorder component: every sample under ``exo/**`` stored verbatim in one MCAP (docs/recording.md).

Topic = key expression, log time = publish time = receive time (wall clock, ns, monotonic per channel).
Metadata: the effective config of every arm (from ``--config``), the effective config each live
service reports on its read queryable ``exo/{arm}/{service}/config`` (queried at the first cue and
again at the last), and the trial metadata (``--meta`` JSON). Attachments: both URDFs. Nothing is
derived live unless ``--view``: the Foxglove view of a recording is written offline
(:mod:`services.viewer.export`). Hosted with other components, it gets their publications directly
(the encoded bytes that go out on Zenoh), so the recording is the same in both layouts.

Off the critical path: the receive handler only stamps the receive time and appends the payload to a
bounded queue (no decoding, no lock shared with the file); a writer thread drains it in batches. If the
disk cannot keep up, what does not fit (``MAX_QUEUE`` samples) is dropped and counted (``dropped``), so
the recorder never pushes back on a control publisher. ``--rx ring`` (experimental): Zenoh queues the
samples in a bounded ring without Python on its receive thread and the writer thread pops them (its
own Zenoh subscriber, of any locality, instead of the host's raw input). Chunks are flushed at least
every second, so a killed recorder loses at most about one second (``exo recover`` rebuilds the index
of an unfinished file). A recording that holds nothing but the recorder's own Status is removed on close.
"""

from __future__ import annotations

import argparse
import json
import logging
import threading
import time
from collections import deque
from pathlib import Path

import msgpack
import zenoh

from exo_runtime import realtime
from exo_runtime.host import Component, ComponentHost
from exo_runtime.numerics import METADATA_NAME as NUMERICS
from exo_runtime.numerics import numerics
from exo_ul8 import ARMS, keys
from exo_ul8.errors import DecodeError, RecordingError
from exo_ul8.messages import Cue
from services.recorder.writer import TrialWriter

log = logging.getLogger(__name__)


#: samples the writer thread may lag behind (about 30 s of 1 kHz dual-arm traffic)
MAX_QUEUE = 200_000
_BATCH = 512
#: the read queryables of every service; a single-chunk ``*`` never matches the change keys ``.../config/set``
LIVE_CONFIGS = "exo/*/*/config"


class LiveView:
    """``--view``: the Foxglove view channels written live into the recording, in the writer thread
    (the layout "both in one file"; costs CPU per sample, see docs/foxglove.md for the measurement)."""

    def __init__(self, writer: TrialWriter, tf_rate_hz: float = 50.0):
        from services.viewer.api import core

        self.core, self.writer = core, writer
        self.period_ns = int(1e9 / tf_rate_hz)
        self.views: dict[str, object] = {}
        self.last: dict[str, int] = {}

    def write(self, batch: list[tuple[str, bytes, int]]) -> None:
        core = self.core
        for key, payload, t in batch:
            try:
                msg, body = core.decode_view(key, payload)
                self.writer.write_json(core.view_topic(key), core.schema_for_key(key), core.dumps(body), t)
                arm, kind = core.route(key)
                if kind != "sensors" or arm not in ARMS or msg is None:
                    continue
                if arm in self.last and 0 <= t - self.last[arm] < self.period_ns:
                    continue
                self.last[arm] = t
                view = self.views.get(arm)
                if view is None:
                    view = self.views[arm] = core.ArmView(arm)
                    self.writer.write_json(core.urdf_topic(arm), (core.URDF_SCHEMA_NAME, core.dumps(core.URDF_SCHEMA)),
                                           core.dumps({"data": core.arm_urdf(arm)}), t)
                    topic, name, vbody = view.targets(t)  # type: ignore[attr-defined]
                    self.writer.write_json(topic, (name, core.foxglove_schema("SceneUpdate")), core.dumps(vbody), t)
                for topic, name, vbody in view.on_sensors(msg, t):  # type: ignore[attr-defined]
                    self.writer.write_json(topic, (name, core.foxglove_schema(name.removeprefix("foxglove."))),
                                           core.dumps(vbody), t)
            except Exception as e:  # the raw sample is recorded; a view that fails is skipped
                log.debug("no live view of %s: %s", key, e)


class RecorderComponent(Component):
    """Every sample under ``exo/**`` into one MCAP file (raw payloads, receive time), off the receive
    path: a bounded queue and a writer thread (``--rx callback``, default) or a Zenoh ring (``--rx ring``)."""

    service = "recorder"
    description = "Record every sample to MCAP"

    def __init__(self, host: ComponentHost, dep, arms: list[str], args: argparse.Namespace):
        super().__init__(host, dep, arms, args)
        self.rx = getattr(args, "rx", None) or "callback"
        if self.rx not in ("ring", "callback"):
            raise RecordingError(f"rx must be 'ring' or 'callback', got {self.rx!r}")
        others = [h for h in getattr(args, "hosted", ()) if h != self.service]
        if self.rx == "ring" and others:
            # the ring is a Zenoh subscriber of this session: the publications of the components hosted here
            # never reach it (they are published for other processes only): they would be missing
            raise RecordingError(f"--rx ring records only what arrives over Zenoh; hosted with {', '.join(others)} "
                                 "use --rx callback (their messages are handed to the recorder directly)")
        self.out = output_path(args.out)
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.writer = writer = TrialWriter(self.out)
        try:
            for arm in ARMS:
                writer.add_config(arm, dep.arm(arm).to_dict(), source=getattr(args, "config", None) or "<defaults>")
            writer.add_metadata(NUMERICS, numerics())  # which BLAS kernel this host computes with
            if getattr(args, "meta", None):
                writer.add_metadata("trial", {str(k): str(v) for k, v in json.loads(args.meta).items()})
            writer.add_urdfs()
            self.view = LiveView(writer) if getattr(args, "view", False) else None
        except BaseException:
            # a recorder that fails before recording anything leaves no file behind (a crash-looping
            # container would otherwise add one empty session file to the trials volume per restart)
            writer.close()
            self.out.unlink(missing_ok=True)
            raise
        self.stop = threading.Event()
        self._snapshots: set[str] = set()
        self._own_status = {keys.status(a, self.service) for a in ARMS}
        self._others = 0  #: samples recorded that are not this recorder's own Status
        self._queue: deque[tuple[str, bytes, int]] = deque()
        self._wake = threading.Event()
        self._ring = None
        if self.rx == "ring":
            self._ring = host.session.declare_subscriber(keys.ALL_DATA, zenoh.handlers.RingChannel(MAX_QUEUE))
            loop = self._ring_loop
        else:
            host.reads_raw(keys.ALL_DATA, self._on_sample)
            loop = self._write_loop
        self.writer_thread = threading.Thread(target=loop, name="recorder-writer", daemon=True)
        self.flusher = threading.Thread(target=self._flush_loop, name="recorder-flush", daemon=True)
        log.info("recording to %s", self.out)

    @classmethod
    def add_args(cls, p: argparse.ArgumentParser) -> None:
        p.add_argument("--out", required=True,
                       help="the MCAP file to write, or a directory: then a new file session-<UTC time>.mcap per "
                            "start (an existing recording is never overwritten)")
        p.add_argument("--meta", default=None, help="trial metadata as a JSON object of strings")
        p.add_argument("--rx", choices=("ring", "callback"), default="callback",
                       help="how samples reach the writer thread (default %(default)s; ring is experimental: "
                            "see docs/recording.md)")
        p.add_argument("--view", action="store_true",
                       help="also write the Foxglove view channels live (costs CPU per sample; default: raw only, "
                            "the view is added offline by exo trial / exo view --export)")

    def start(self, stop: threading.Event) -> None:
        self.writer_thread.start()
        self.flusher.start()

    def _on_sample(self, key: str, payload: bytes) -> None:
        # the hot path: no decode, no file lock; O(1) append
        t = time.time_ns()
        if key.startswith(keys.ALIVE_PREFIX):
            return
        if len(self._queue) >= MAX_QUEUE:
            self.host.counters["dropped"] += 1
            return
        self._queue.append((key, payload, t))
        if key == keys.CUE:
            self._on_cue(payload)
            self._wake.set()

    def _drain(self) -> int:
        q, n = self._queue, 0
        while q:
            batch = []
            while q and len(batch) < _BATCH:
                batch.append(q.popleft())
            try:
                n += self.writer.write_batch(batch)
                self._others += sum(k not in self._own_status for k, _p, _t in batch)
                if self.view is not None:
                    self.view.write(batch)
            except Exception as e:  # a closed writer at shutdown, or a full disk
                self.host.counters["write_errors"] += len(batch)
                log.debug("cannot record %d samples: %s", len(batch), e)
        self.host.counters["recorded"] += n
        return n

    def _ring_loop(self) -> None:
        """Pop what Zenoh has queued, stamp the receive time, write in batches; idle 2 ms when empty."""
        sub, alive, cue = self._ring, keys.ALIVE_PREFIX, keys.CUE
        assert sub is not None
        realtime.demote_this_thread("recorder-writer")
        batch: list[tuple[str, bytes, int]] = []
        while True:
            sample = sub.try_recv()
            if sample is not None:
                key = str(sample.key_expr)
                if not key.startswith(alive):
                    payload = sample.payload.to_bytes()
                    batch.append((key, payload, time.time_ns()))
                    if key == cue:
                        self._on_cue(payload)
                if len(batch) < _BATCH:
                    continue
            if batch:
                self._queue.extend(batch)
                batch = []
                self._drain()
                if self.stop.is_set():  # under a flood the ring never empties: stop at a batch boundary
                    return
            elif self.stop.is_set():
                return
            else:
                self.stop.wait(0.002)

    def _write_loop(self) -> None:
        realtime.demote_this_thread("recorder-writer")  # hosted with the loop, it must never keep it waiting
        while not self.stop.is_set():
            self._wake.wait(0.005)
            self._wake.clear()
            self._drain()
        self._drain()

    def _on_cue(self, payload: bytes) -> None:
        """Snapshot every live service's effective config when a trial starts and when it ends
        (in a thread: a query must not run inside a subscriber callback)."""
        try:
            phase = Cue.decode(payload).phase
        except DecodeError:
            return
        tag = "start" if not self._snapshots else ("end" if phase == "done" else None)
        if tag is not None and tag not in self._snapshots:
            self._snapshots.add(tag)
            threading.Thread(target=self.record_live_configs, args=(tag,), daemon=True).start()

    def _flush_loop(self) -> None:
        realtime.demote_this_thread("recorder-flush")
        while not self.stop.wait(0.25):
            try:
                if self.writer.flush_if_due(time.time_ns()):
                    self.host.counters["flushes"] += 1
            except Exception:
                return

    def record_live_configs(self, tag: str) -> int:
        """Read every live service's effective config (plain gets on the read keys, never a change) into
        the metadata ``live_config/<tag>/<arm>/<service>``; the number of configs recorded."""
        n = 0
        try:
            for reply in self.host.session.get(LIVE_CONFIGS, timeout=2.0):
                if reply.ok is None:
                    continue
                key = str(reply.ok.key_expr)
                if not key.endswith("/config"):  # defensive: only the read keys' replies
                    continue
                body = msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
                if body.get("ok"):
                    name = key.removeprefix("exo/").removesuffix("/config")
                    self.writer.add_metadata(f"live_config/{tag}/{name}", {"json": json.dumps(body["config"])})
                    n += 1
        except Exception as e:
            log.warning("could not query live configs: %s", e)
        return n

    def close(self) -> None:
        self.stop.set()
        self._wake.set()
        if self.writer_thread.is_alive():
            self.writer_thread.join(timeout=10)
        else:
            self._drain()  # never started (closed before start): what was queued still goes in
        if self._ring is not None:
            try:
                self._ring.undeclare()
            except Exception as e:  # a session already closed
                log.debug("ring subscriber: %s", e)
        if self.flusher.is_alive():
            self.flusher.join(timeout=2)
        self.writer.close()
        n = self.host.counters["recorded"]
        if self._others == 0:
            # nothing recorded but the recorder's own Status (a recorder that fails or is stopped before
            # any sample: a crash-looping container would otherwise add one empty session file to the
            # trials volume per restart)
            self.out.unlink(missing_ok=True)
            log.info("nothing recorded: %s removed", self.out)
            return
        log.info("recording finished: %s (%d samples)", self.out, n)


def output_path(out: str, now: float | None = None) -> Path:
    """``--out`` as given if it names an .mcap file that does not exist yet; in a directory (or a file
    that exists: a restarted recorder), a new ``session-<UTC time>[-n].mcap`` beside it."""
    p = Path(out)
    if p.suffix == ".mcap" and not p.exists():
        return p
    directory = p.parent if p.suffix == ".mcap" else p
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(now))
    for n in range(1000):
        cand = directory / (f"session-{stamp}.mcap" if n == 0 else f"session-{stamp}-{n}.mcap")
        if not cand.exists():
            return cand
    raise RecordingError(f"cannot find a free file name in {str(directory)!r}")
