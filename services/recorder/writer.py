"""Trial recording to MCAP (docs/recording.md).

:class:`TrialWriter` stores every Zenoh sample verbatim on a channel per key expression
(``message_encoding = "msgpack"``, a JSON schema per contract message type), log time = receive time
(wall clock, ns, monotonic per channel), publish time = the same time unless the caller gives one
(one clock in a file; the message's own ``t_ns`` is inside the payload), sequence = a per-channel
counter. Nothing is decoded: the cost per sample is the MCAP record. It adds the effective config and
trial metadata as MCAP Metadata records and the URDFs as attachments. What Foxglove shows (JSON
channels, transforms, the arms' URDFs, wrench arrows) is derived offline from this file by
:func:`services.viewer.export.export` (``exo trial`` does it at the end; ``exo view --export``).

Crash safety: the chunk in progress is closed and the file flushed to the OS (``flush()``, no
``fsync``) once it holds ``flush_interval_s`` of log time or ``chunk_size`` bytes, and on
:meth:`flush_if_due` (call it from a timer so a pause in the data still gets written). A SIGKILLed
recorder therefore loses at most about ``flush_interval_s`` of data; the file it leaves has no summary
or footer and is rebuilt by :func:`services.recorder.recover.recover` (``exo recover``).

Thread safety: every public method takes one lock (Zenoh delivers samples on its own threads).
"""

from __future__ import annotations

import json
import logging
import numbers
import struct
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from itertools import chain
from pathlib import Path
from typing import IO, Any, Protocol

import msgpack
from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import CompressionType, Writer

from exo_ul8 import ARMS
from exo_ul8.errors import ExoError, RecordingError
from exo_ul8.messages import Message, message_type_for_key
from services.recorder import schemas

log = logging.getLogger(__name__)

MESSAGE_ENCODING = "msgpack"
#: MCAP sequence numbers are uint32
_SEQ_MOD = 2**32
_U64 = 2**64
#: rough per-message overhead of a Message record inside a chunk (opcode, length, ids, times)
_MSG_OVERHEAD_B = 31


class Kinematics(Protocol):
    """What the recorder needs of an arm model (:class:`exo_ul8.model.ArmModel` fits): its URDF."""

    urdf: str


def _load_model(arm: str) -> Kinematics:
    from exo_ul8.model import ArmModel

    return ArmModel.load(arm)


def publish_time_of(payload: bytes, default_ns: int) -> int:
    """The ``t_ns`` of a contract payload, read without full validation; ``default_ns`` if the payload is
    not a msgpack map with a non-negative integer ``t_ns``. (Not used on the recording path, which never
    unpacks a payload; kept for tools that want the sample clock of a raw record.)"""
    try:
        d = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:  # msgpack raises several unrelated types on garbage
        return default_ns
    t = d.get("t_ns") if isinstance(d, dict) else None
    if isinstance(t, int) and not isinstance(t, bool) and 0 <= t < _U64:
        return t
    return default_ns


def config_metadata(arm: str, config_dict: Mapping[str, Any], source: str = "") -> dict[str, str]:
    """MCAP metadata of one arm's effective config: ``{"arm", "source", "json"}`` (JSON text of
    :meth:`exo_ul8.config.ArmConfig.to_dict`)."""
    return {"arm": arm, "source": source, "json": json.dumps(config_dict, sort_keys=True)}


def _check_time(name: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, numbers.Integral) or not (0 <= int(v) < _U64):
        raise RecordingError(f"{name} must be an integer number of ns in [0, 2^64), got {v!r:.40}")
    return int(v)


_MESSAGE_HEADER = struct.Struct("<BQHIQQ")  # MCAP Message record: opcode, length, channel, sequence, log, publish
_INDEX_HEAD = struct.Struct("<HI")  # MCAP MessageIndex record after its header: channel, length of the pairs
_MESSAGE_OPCODE = 0x05
_MESSAGE_FIXED_B = 2 + 4 + 8 + 8  # the record's fields before the data


class _LeanMessageIndex(MessageIndex):
    """A chunk's MessageIndex record written with one ``struct.pack`` of all its (log time, offset)
    pairs instead of two ``write8`` calls per message: the same bytes. The writer writes the indexes
    of a chunk when it closes the chunk, holding the GIL: at 1 kHz dual-arm (~1,700 messages per 512 kB
    chunk, ~8 chunks a second) mcap's loop held it ~0.8 ms per chunk, long enough to make a control
    cycle hosted in the same process miss its deadline."""

    def write(self, stream: Any) -> None:
        stream.start_record(Opcode.MESSAGE_INDEX)
        n = len(self.records)
        stream.write(_INDEX_HEAD.pack(self.channel_id, n * 16))
        stream.write(struct.pack(f"<{2 * n}Q", *chain.from_iterable(self.records)))
        stream.finish_record()


class _LeanMessages:
    """``mcap.writer.Writer.add_message`` for chunked files in a few operations: the same statistics,
    chunk message index and Message record bytes (one ``struct.pack`` instead of seven writes and two
    seeks), then the writer's own chunk-size check. It uses the writer's private state, so it is only
    built when that state looks as this code expects (:meth:`of`); the test suite checks that a file
    written through it is byte for byte the file ``Writer.add_message`` writes."""

    def __init__(self, w: Writer):
        self._w = w  # its private state is read at every call (never a stale reference)

    @classmethod
    def of(cls, w: Writer) -> _LeanMessages | None:
        try:
            lean = cls(w)
            cb, st = w._Writer__chunk_builder, w._Writer__statistics  # type: ignore[attr-defined]
            w._Writer__maybe_finalize_chunk  # type: ignore[attr-defined]  # noqa: B018
            ok = (cb is not None and isinstance(cb.message_indices, dict) and hasattr(cb, "num_messages")
                  and hasattr(cb.record_writer, "write") and hasattr(st, "channel_message_counts")
                  and hasattr(st, "message_count"))
        except AttributeError:
            return None
        return lean if ok else None

    def add(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        w = self._w
        st, cb = w._Writer__statistics, w._Writer__chunk_builder  # type: ignore[attr-defined]
        if st.message_count == 0:
            st.message_start_time = log_time
        elif log_time < st.message_start_time:
            st.message_start_time = log_time
        if log_time > st.message_end_time:
            st.message_end_time = log_time
        st.channel_message_counts[channel_id] += 1
        st.message_count += 1
        if cb.num_messages == 0:
            cb.message_start_time = log_time
        elif log_time < cb.message_start_time:
            cb.message_start_time = log_time
        if log_time > cb.message_end_time:
            cb.message_end_time = log_time
        rb = cb.record_writer
        index = cb.message_indices.get(channel_id)
        if not index:
            index = cb.message_indices[channel_id] = _LeanMessageIndex(channel_id=channel_id, records=[])
        index.records.append((log_time, rb.count))
        cb.num_messages += 1
        rb.write(_MESSAGE_HEADER.pack(_MESSAGE_OPCODE, _MESSAGE_FIXED_B + len(data), channel_id, sequence, log_time,
                                      publish_time))
        rb.write(data)
        w._Writer__maybe_finalize_chunk()  # type: ignore[attr-defined]


class TrialWriter:
    """One MCAP file per trial.

    ``chunk_size`` (bytes) and ``flush_interval_s`` (s of log time) bound what a crash can lose.
    ``models`` maps arm -> model whose URDF :meth:`add_urdfs` attaches (default: loaded lazily with
    :meth:`exo_ul8.model.ArmModel.load`). ``compression``: "zstd" | "lz4" | "none". ``transforms``,
    ``tf_rate_hz`` and ``shoulder_offsets_m`` are accepted for old callers and ignored: the writer no
    longer derives anything live (see :mod:`services.viewer.export`). ``lean_messages`` (default):
    message records through :class:`_LeanMessages` (the same bytes as ``Writer.add_message``, a third
    of its cost); False: the mcap library's own ``add_message``.
    """

    def __init__(self, path: str | Path, *, chunk_size: int = 512 * 1024, flush_interval_s: float = 1.0,
                 compression: str = "zstd", transforms: bool = False, tf_rate_hz: float | None = None,
                 models: Mapping[str, Kinematics] | None = None,
                 shoulder_offsets_m: Mapping[str, tuple[float, float, float]] | None = None,
                 profile: str = "exo_ul8",
                 clock_ns: Callable[[], int] = time.time_ns, lean_messages: bool = True):
        if not isinstance(chunk_size, int) or chunk_size < 1024:
            raise RecordingError(f"chunk_size must be an integer >= 1024 bytes, got {chunk_size!r}")
        if not (flush_interval_s > 0.0):
            raise RecordingError(f"flush_interval_s must be > 0 s, got {flush_interval_s!r}")
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in comp:
            raise RecordingError(f"compression must be one of {list(comp)}, got {compression!r}")
        self.path = Path(path)
        self.chunk_size = chunk_size
        self.flush_interval_ns = int(flush_interval_s * 1e9)
        self._lock = threading.Lock()
        self._clock_ns = clock_ns
        try:
            self._file: IO[bytes] = open(self.path, "wb")  # closed in close()
        except OSError as e:
            raise RecordingError(f"cannot create recording {str(self.path)!r}: {e}") from None
        # the Writer's own chunk limit is a backstop: our byte budget closes chunks first
        self._w = Writer(self._file, chunk_size=2 * chunk_size, compression=comp[compression])
        self._w.start(profile=profile, library=f"exo_ul8 recorder / {_mcap_library()}")
        self._file.flush()
        lean = _LeanMessages.of(self._w) if lean_messages else None
        self._add_message = lean.add if lean is not None else self._w.add_message
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._last_log: dict[int, int] = {}
        self._chunk_first_log_ns: int | None = None
        self._chunk_bytes = 0
        self._closed = False
        self._models: dict[str, Kinematics | None] = dict(models or {})
        self.stats: dict[str, int] = {"messages": 0, "bytes": 0, "flushes": 0, "metadata": 0, "attachments": 0,
                                      "clock_clamped": 0}

    # ------------------------------------------------------------------ channels
    def _schema_id(self, msg_type: type[Message] | None) -> int:
        if msg_type is None:
            return 0  # msgpack is self-describing: no schema for keys outside the contract
        name = schemas.schema_name(msg_type)
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._w.register_schema(name, "jsonschema", schemas.schema_bytes(msg_type))
            self._schemas[name] = sid
        return sid

    def _channel_id(self, key: str) -> int:
        cid = self._channels.get(key)
        if cid is None:
            msg_type = message_type_for_key(key)
            meta = {"key_expr": key, "message_type": msg_type.__name__ if msg_type else ""}
            cid = self._w.register_channel(key, MESSAGE_ENCODING, self._schema_id(msg_type), meta)
            self._channels[key] = cid
            self._seq[cid] = 0
        return cid

    def _add(self, cid: int, payload: bytes, log_time_ns: int, publish_time_ns: int | None) -> None:
        last = self._last_log.get(cid, 0)
        if log_time_ns < last:  # a wall-clock step back, or two receive threads racing: keep the channel monotonic
            log_time_ns = last
            self.stats["clock_clamped"] += 1
        self._last_log[cid] = log_time_ns
        if publish_time_ns is None:
            publish_time_ns = log_time_ns
        seq = self._seq[cid]
        self._seq[cid] = (seq + 1) % _SEQ_MOD
        self._add_message(cid, log_time_ns, payload, publish_time_ns, seq)
        self.stats["messages"] += 1
        self.stats["bytes"] += len(payload)
        if self._chunk_first_log_ns is None:
            self._chunk_first_log_ns = log_time_ns
        self._chunk_bytes += len(payload) + _MSG_OVERHEAD_B

    # ------------------------------------------------------------------ public API
    def write_sample(self, key: str, payload: bytes, log_time_ns: int | None = None,
                     publish_time_ns: int | None = None) -> None:
        """Store one Zenoh sample verbatim on the channel of ``key``; the payload is never unpacked.

        ``log_time_ns``: receive time (``None``: the writer's clock now, taken under the lock); it is
        clamped to be monotonic per channel. ``publish_time_ns``: ``None`` (default) = the log time.
        """
        if not isinstance(key, str) or not key:
            raise RecordingError(f"key must be a non-empty string, got {key!r:.60}")
        if not isinstance(payload, (bytes, bytearray, memoryview)):
            raise RecordingError(f"payload of {key!r} must be bytes, got {type(payload).__name__}")
        payload = bytes(payload)
        if log_time_ns is not None:
            log_time_ns = _check_time("log_time_ns", log_time_ns)
        if publish_time_ns is not None:
            publish_time_ns = _check_time("publish_time_ns", publish_time_ns)
        with self._lock:
            self._check_open()
            t = self._clock_ns() if log_time_ns is None else log_time_ns
            self._add(self._channel_id(key), payload, t, publish_time_ns)
            self._maybe_flush(t)

    def write_batch(self, samples: Iterable[tuple[str, bytes, int]]) -> int:
        """Store ``(key, payload bytes, log_time_ns)`` samples under one lock (the recorder's writer thread);
        publish time = log time. Returns how many were written."""
        n = 0
        with self._lock:
            self._check_open()
            for key, payload, t in samples:
                self._add(self._channel_id(key), payload, t, None)
                self._maybe_flush(t)
                n += 1
        return n

    def write_records(self, records: Iterable[tuple[str, bytes, int, int]]) -> int:
        """Store ``(key, payload bytes, log_time_ns, publish_time_ns)`` records under one lock, exactly as
        :meth:`write_sample` with both times given would one by one, without its per-call argument checks:
        for a caller writing its own freshly encoded messages (``exo replay``). Returns how many."""
        n = 0
        with self._lock:
            self._check_open()
            for key, payload, t, pub in records:
                self._add(self._channel_id(key), payload, t, pub)
                self._maybe_flush(t)
                n += 1
        return n

    def write_json(self, topic: str, schema: tuple[str, bytes] | None, data: bytes, log_time_ns: int) -> None:
        """One JSON message on ``topic`` (channel registered with ``schema`` = (name, JSON schema bytes), or
        schemaless) at ``log_time_ns`` (also its publish time): the live view layout (``exo-recorder --view``)."""
        with self._lock:
            self._check_open()
            cid = self._channels.get(topic)
            if cid is None:
                sid = 0
                if schema is not None:
                    sid = self._schemas.get(schema[0]) or self._w.register_schema(schema[0], "jsonschema", schema[1])
                    self._schemas[schema[0]] = sid
                cid = self._w.register_channel(topic, "json", sid, {})
                self._channels[topic] = cid
                self._seq[cid] = 0
            self._add(cid, data, log_time_ns, None)
            self._maybe_flush(log_time_ns)

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """An MCAP Metadata record (e.g. ``config/right`` with :func:`config_metadata`, ``trial``)."""
        if not isinstance(name, str) or not name:
            raise RecordingError(f"metadata name must be a non-empty string, got {name!r:.60}")
        for k, v in data.items():
            if not isinstance(k, str) or not isinstance(v, str):
                raise RecordingError(f"metadata {name!r}: key {k!r:.40} -> {v!r:.40} is not str -> str")
        with self._lock:
            self._check_open()
            self._w.add_metadata(name, dict(data))
            self._file.flush()
            self.stats["metadata"] += 1

    def add_config(self, arm: str, config_dict: Mapping[str, Any], source: str = "") -> None:
        """Metadata ``config/{arm}``: the arm's effective config as JSON text."""
        self.add_metadata(f"config/{arm}", config_metadata(arm, config_dict, source))

    def add_attachment(self, name: str, media_type: str, data: bytes, log_time_ns: int | None = None) -> None:
        """An MCAP Attachment (e.g. ``right.urdf``, media type ``application/xml``)."""
        if not isinstance(name, str) or not name:
            raise RecordingError(f"attachment name must be a non-empty string, got {name!r:.60}")
        if not isinstance(data, (bytes, bytearray)):
            raise RecordingError(f"attachment {name!r}: data must be bytes, got {type(data).__name__}")
        now = time.time_ns()
        with self._lock:
            self._check_open()
            self._w.add_attachment(create_time=now, log_time=now if log_time_ns is None else log_time_ns,
                                   name=name, media_type=media_type, data=bytes(data))
            self._file.flush()
            self.stats["attachments"] += 1

    def add_urdfs(self, arms: tuple[str, ...] = ARMS) -> None:
        """Attach ``{arm}.urdf`` for every arm (what ``exo report`` and the viewer export build their model from)."""
        for arm in arms:
            model = self._model(arm)
            if model is not None:
                self.add_attachment(f"{arm}.urdf", "application/xml", model.urdf.encode())

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the OS (no fsync)."""
        with self._lock:
            self._check_open()
            self._flush_locked()

    def flush_if_due(self, now_log_time_ns: int) -> bool:
        """Flush if the chunk in progress holds data older than ``flush_interval_s`` at
        ``now_log_time_ns`` (same clock as the log times). Returns whether it flushed."""
        with self._lock:
            if self._closed or self._chunk_first_log_ns is None:
                return False
            if now_log_time_ns - self._chunk_first_log_ns >= self.flush_interval_ns:
                self._flush_locked()
                return True
            return False

    def close(self) -> None:
        """Finish the file: last chunk, summary (schemas, channels, statistics, indexes), footer."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._w.finish()
                self._file.flush()
            except OSError as e:
                raise RecordingError(f"cannot finish {str(self.path)!r} (disk full?): {e}; the data written so far "
                                     "can be rebuilt with `exo recover`") from None
            finally:
                self._file.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> TrialWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ internals
    def _check_open(self) -> None:
        if self._closed:
            raise RecordingError(f"recording {str(self.path)!r} is closed")

    def _flush_locked(self) -> None:
        try:
            self._w.flush()  # finalises the chunk in progress (if any) and flushes the stream
        except OSError as e:
            raise RecordingError(f"cannot write to {str(self.path)!r} (disk full?): {e}") from None
        self._chunk_first_log_ns = None
        self._chunk_bytes = 0
        self.stats["flushes"] += 1

    def _maybe_flush(self, log_time_ns: int) -> None:
        first = self._chunk_first_log_ns
        if first is None:
            return
        if self._chunk_bytes >= self.chunk_size or log_time_ns - first >= self.flush_interval_ns:
            self._flush_locked()

    def _model(self, arm: str) -> Kinematics | None:
        if arm not in self._models:
            try:
                self._models[arm] = _load_model(arm)
            except ExoError as e:
                log.warning("no arm model for %s (%s): no FrameTransforms for this arm", arm, e)
                self._models[arm] = None  # type: ignore[assignment]
        return self._models[arm]


def _mcap_library() -> str:
    from mcap.writer import LIBRARY_IDENTIFIER

    return LIBRARY_IDENTIFIER


def default_trial_path(directory: str | Path, trial: str, now_s: float | None = None) -> Path:
    """``{directory}/{trial}_{YYYYmmdd-HHMMSS}.mcap`` (the directory is created)."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(time.time() if now_s is None else now_s))
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in trial) or "trial"
    return d / f"{safe}_{stamp}.mcap"


__all__ = ["TrialWriter", "config_metadata", "publish_time_of", "default_trial_path", "MESSAGE_ENCODING"]
