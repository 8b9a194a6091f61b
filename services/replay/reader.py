"""Replay's recording reader: the records of :func:`exo_analysis.recording.iter_raw` (the same tuples, in
the same order) without the mcap reader's per-message heap and record objects.

The order ``iter_raw`` gives (``mcap``'s ``iter_messages(log_time_order=True)``) is the messages sorted by
log time, ties in file order (chunk offset, then place in the chunk): the heap holds each chunk's index
at its ``message_start_time`` and each message at (log time, chunk offset, index in chunk). That is a
stable sort by log time of the file order, and it splits at every point of the file where all the chunks
before end at or before all the chunks after start (:func:`chunk_groups`): the recorder closes a chunk
every second of log time, so a recording is one group per chunk and the sort is the check that a chunk is
already in order. Chunks whose times do overlap (e.g. a file merged from two recorders) form one group,
sorted as a whole: the same order, and no more memory than the heap, which holds them too.

Each chunk is read with one ``read``, decompressed once and walked with ``struct.unpack_from``; a record
that does not fit its chunk, an unknown compression, a channel the summary lacks or a message outside
its chunk index's time range (an index that lies: the heap order would not be a sort) is a
:class:`~exo_ul8.errors.RecordingError` naming the file and the chunk. A file without a summary or chunk
indexes (cut by a crash) is read by ``iter_raw`` itself (:func:`iter_records`).
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from operator import itemgetter
from pathlib import Path
from typing import Any

from exo_analysis.recording import check_mcap, iter_raw
from exo_ul8.errors import RecordingError

#: (topic, payload, log_time_ns, publish_time_ns), as iter_raw
Record = tuple[str, bytes, int, int]
#: a record and its position in the file (chunk ordinal << 64 | offset in the chunk's records): the
#: order of iter_raw is the order of (log_time_ns, position)
Positioned = tuple[str, bytes, int, int, int]

_CHUNK_OPCODE = 0x06
_MESSAGE_OPCODE = 0x05
_RECORD_HEADER = struct.Struct("<BQ")  # opcode, length
_CHUNK_FIXED = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression length
_U64 = struct.Struct("<Q")
_MESSAGE_FIXED = struct.Struct("<HIQQ")  # channel, sequence, log time, publish time
_MESSAGE_FIXED_B = _MESSAGE_FIXED.size  # 22
_HEADER_B = _RECORD_HEADER.size  # 9
_BY_LOG_TIME = itemgetter(2)


def chunk_groups(spans_ns: list[tuple[int, int]]) -> list[list[int]]:
    """Indices into ``spans_ns`` ((message start, message end) log times in ns of the chunks, in file
    order), split into runs such that every chunk of a run ends at or before every chunk of the later runs
    starts: a run's messages all come before the next run's in log-time order."""
    suffix_min_start_ns = [start for start, _end in spans_ns]
    for i in range(len(spans_ns) - 2, -1, -1):
        suffix_min_start_ns[i] = min(suffix_min_start_ns[i], suffix_min_start_ns[i + 1])
    groups: list[list[int]] = []
    current: list[int] = []
    max_end_ns = 0
    for i, (_start, end_ns) in enumerate(spans_ns):
        if current and max_end_ns <= suffix_min_start_ns[i]:
            groups.append(current)
            current = []
        current.append(i)
        max_end_ns = max(max_end_ns, end_ns)
    if current:
        groups.append(current)
    return groups


def _decompress(where: str, compression: str, data: bytes, uncompressed_size_b: int) -> bytes:
    """The records of a chunk, decompressed (as the mcap reader does it; no CRC check, as iter_raw)."""
    try:
        if compression == "zstd":
            import zstandard

            out = zstandard.decompress(data, uncompressed_size_b)
        elif compression == "lz4":
            import lz4.frame

            out = lz4.frame.decompress(data)
        elif compression == "":
            out = data
        else:
            raise RecordingError(f"{where}: unknown chunk compression {compression!r}")
    except RecordingError:
        raise
    except Exception as e:  # the compression libraries raise their own types on damaged data
        raise RecordingError(f"{where}: cannot decompress its {compression} records ({type(e).__name__}: {e}); "
                             "try `exo recover`") from None
    if len(out) != uncompressed_size_b:
        raise RecordingError(f"{where}: {len(out)} bytes after decompression, the chunk says {uncompressed_size_b}")
    return out


def chunk_records(where: str, chunk: bytes) -> bytes:
    """The decompressed records of one whole Chunk record (opcode included); RecordingError naming
    ``where`` if it is not one."""
    if len(chunk) < _HEADER_B + _CHUNK_FIXED.size:
        raise RecordingError(f"{where}: {len(chunk)} bytes, too short for a chunk record")
    opcode, length_b = _RECORD_HEADER.unpack_from(chunk, 0)
    if opcode != _CHUNK_OPCODE or _HEADER_B + length_b != len(chunk):
        raise RecordingError(f"{where}: not a chunk record (opcode {opcode:#04x}, length {length_b})")
    _start_ns, _end_ns, usize_b, _crc, clen = _CHUNK_FIXED.unpack_from(chunk, _HEADER_B)
    pos = _HEADER_B + _CHUNK_FIXED.size
    if pos + clen + 8 > len(chunk):
        raise RecordingError(f"{where}: the compression name ({clen} bytes) does not fit the chunk")
    try:
        compression = chunk[pos:pos + clen].decode("utf-8")
    except UnicodeDecodeError:
        raise RecordingError(f"{where}: the compression name is not UTF-8") from None
    pos += clen
    (data_b,) = _U64.unpack_from(chunk, pos)
    pos += 8
    if pos + data_b != len(chunk):
        raise RecordingError(f"{where}: {data_b} bytes of records do not fit the chunk ({len(chunk) - pos} left)")
    return _decompress(where, compression, chunk[pos:], usize_b)


def messages_of_chunk(where: str, data: bytes, wanted: dict[int, str], known: frozenset[int] | set[int],
                      ordinal: int, span_ns: tuple[int, int]) -> list[Positioned]:
    """The Message records of the decompressed chunk ``data`` on the channels of ``wanted`` (id -> topic),
    in file order, with their positions (``ordinal`` << 64 | offset). RecordingError naming ``where`` for a
    record that does not fit, a message on a channel outside ``known`` or outside ``span_ns``."""
    out: list[Positioned] = []
    append = out.append
    unpack_header, unpack_message = _RECORD_HEADER.unpack_from, _MESSAGE_FIXED.unpack_from
    lo_ns, hi_ns = span_ns
    base = ordinal << 64
    pos, end = 0, len(data)
    while pos < end:
        if pos + _HEADER_B > end:
            raise RecordingError(f"{where}: a record header is cut at byte {pos} of {end}")
        opcode, length_b = unpack_header(data, pos)
        body = pos + _HEADER_B
        nxt = body + length_b
        if nxt > end:
            raise RecordingError(f"{where}: a record of {length_b} bytes at byte {pos} runs past the chunk ({end})")
        if opcode == _MESSAGE_OPCODE:
            if length_b < _MESSAGE_FIXED_B:
                raise RecordingError(f"{where}: a message record of {length_b} bytes at byte {pos}")
            cid, _seq, log_ns, pub_ns = unpack_message(data, body)
            if cid not in known:
                raise RecordingError(f"{where}: a message on channel {cid}, which the summary does not list")
            if not lo_ns <= log_ns <= hi_ns:
                raise RecordingError(f"{where}: a message at log time {log_ns} ns outside the chunk index's "
                                     f"[{lo_ns}, {hi_ns}] ns; try `exo recover` to rebuild the index")
            topic = wanted.get(cid)
            if topic is not None:
                append((topic, data[body + _MESSAGE_FIXED_B:nxt], log_ns, pub_ns, base | pos))
        pos = nxt
    return out


def _summary(f: Any) -> Any:
    """The mcap summary of the open file ``f``, or None (none, or unreadable: iter_raw then reads it)."""
    from mcap.reader import make_reader

    try:
        return make_reader(f).get_summary()
    except Exception:  # the mcap library raises several types for damaged files
        return None


def indexed(path: str | Path) -> bool:
    """Whether ``path`` has a readable summary with chunk indexes (what :func:`iter_positioned` needs)."""
    with open(check_mcap(path), "rb") as f:
        summary = _summary(f)
    return summary is not None and bool(summary.chunk_indexes)


def iter_positioned(path: str | Path, topics: list[str] | None = None) -> Iterator[Positioned]:
    """The records of ``iter_raw(path, topics)`` in its order, each with its position in the file (last
    item: the same for a record whatever ``topics`` are, so two topic sets' records merge by (log time,
    position) into the order of their union). RecordingError for a file that is not :func:`indexed`."""
    p = check_mcap(path)
    with open(p, "rb") as f:
        summary = _summary(f)
        if summary is None or not summary.chunk_indexes:
            raise RecordingError(f"{str(p)!r} has no chunk index (cut by a crash?): "
                                 f"try `exo recover {p} -o FIXED.mcap`")
        yield from _positioned(p, f, summary, topics)


def _positioned(p: Path, f: Any, summary: Any, topics: list[str] | None) -> Iterator[Positioned]:
    wanted = {cid: ch.topic for cid, ch in summary.channels.items() if topics is None or ch.topic in topics}
    known = frozenset(summary.channels)
    ordered = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    # as the mcap reader: a chunk whose message index names none of the topics is not read (nor grouped)
    chunks = [(i, c) for i, c in enumerate(ordered)
              if not c.message_index_offsets or any(cid in wanted for cid in c.message_index_offsets)]
    for group in chunk_groups([(c.message_start_time, c.message_end_time) for _i, c in chunks]):
        records: list[Positioned] = []
        for j in group:
            ordinal, c = chunks[j]
            where = f"{str(p)!r}: chunk at byte {c.chunk_start_offset}"
            f.seek(c.chunk_start_offset)
            raw = f.read(c.chunk_length)
            if len(raw) != c.chunk_length:
                raise RecordingError(f"{where}: the file ends inside it; try `exo recover {p} -o FIXED.mcap`")
            records += messages_of_chunk(where, chunk_records(where, raw), wanted, known, ordinal,
                                         (c.message_start_time, c.message_end_time))
        records.sort(key=_BY_LOG_TIME)  # stable: ties stay in file order
        yield from records


def iter_records(path: str | Path, topics: list[str] | None = None) -> Iterator[Record]:
    """What :func:`exo_analysis.recording.iter_raw` yields for ``path`` and ``topics``, in the same order
    (a file that is not :func:`indexed`: iter_raw's own records)."""
    p = check_mcap(path)
    with open(p, "rb") as f:
        summary = _summary(f)
        if summary is None or not summary.chunk_indexes:
            yield from iter_raw(p, topics)
            return
        for topic, data, log_ns, pub_ns, _pos in _positioned(p, f, summary, topics):
            yield topic, data, log_ns, pub_ns
