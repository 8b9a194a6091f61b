"""services.replay.reader yields exactly what exo_analysis.recording.iter_raw yields (records and order),
also for chunks that overlap in time, messages out of order inside a chunk, ties, every compression and
topic subsets; its positions merge two topic sets into their union's order; damaged chunks are typed
errors naming the chunk."""

from __future__ import annotations

import heapq
import random
import struct

import pytest
from mcap.writer import CompressionType, Writer

from exo_analysis.recording import iter_raw
from exo_ul8.errors import RecordingError
from services.replay.example import make_example_recording
from services.replay.reader import chunk_groups, indexed, iter_positioned, iter_records, messages_of_chunk

TOPICS = ("exo/right/sensors", "exo/left/sensors", "exo/right/torque", "exo/trial/cue")


def _write(path, messages, chunk_size_b: int, compression: CompressionType, chunked: bool = True) -> None:
    """``messages``: (topic, log time ns, payload) written in this (file) order."""
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=chunk_size_b, compression=compression, use_chunking=chunked)
        w.start()
        cids = {t: w.register_channel(t, "msgpack", 0) for t in TOPICS}
        for i, (topic, t_ns, data) in enumerate(messages):
            w.add_message(cids[topic], t_ns, data, t_ns + 1, i)
        w.finish()


def _messages(rng: random.Random, n: int, spread_ns: int) -> list[tuple[str, int, bytes]]:
    """``n`` messages whose log times go up on the whole but jump back by up to ``spread_ns`` (ties
    included): chunks overlap in time and a chunk is not sorted inside."""
    out = []
    for i in range(n):
        t = 1_000_000 + 10 * i + rng.randrange(-spread_ns, spread_ns + 1)
        out.append((rng.choice(TOPICS), max(t, 0), f"m{i}".encode() * rng.randrange(1, 20)))
    return out


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE])
@pytest.mark.parametrize("spread_ns", [0, 30, 5000])
def test_records_and_order_are_iter_raws(tmp_path, compression, spread_ns):
    rng = random.Random(spread_ns)
    p = tmp_path / "m.mcap"
    _write(p, _messages(rng, 3000, spread_ns), chunk_size_b=2048, compression=compression)
    for topics in (None, list(TOPICS[:2]), [TOPICS[1]], [TOPICS[3], TOPICS[0]], ["exo/nobody"]):
        assert list(iter_records(p, topics)) == list(iter_raw(p, topics)), topics


def test_overlapping_chunks_are_one_group_and_a_recording_splits_per_chunk(tmp_path):
    assert chunk_groups([(0, 10), (10, 20), (20, 20), (21, 30)]) == [[0], [1], [2], [3]]
    assert chunk_groups([(0, 10), (5, 20), (21, 30)]) == [[0, 1], [2]]
    assert chunk_groups([(0, 10), (20, 30), (3, 4), (40, 50)]) == [[0, 1, 2], [3]]  # a late chunk of early times
    assert chunk_groups([]) == []


def test_positions_merge_two_topic_sets_into_their_unions_order(tmp_path):
    rng = random.Random(7)
    p = tmp_path / "m.mcap"
    _write(p, _messages(rng, 2000, 40), chunk_size_b=1500, compression=CompressionType.ZSTD)
    a, b = list(iter_positioned(p, [TOPICS[0]])), list(iter_positioned(p, [TOPICS[1], TOPICS[3]]))
    merged = [(r[2], r[4], r) for r in heapq.merge(a, b, key=lambda r: (r[2], r[4]))]
    assert [r[:4] for _t, _p, r in merged] == list(iter_raw(p, [TOPICS[0], TOPICS[1], TOPICS[3]]))


def test_a_file_without_chunk_index_is_read_by_iter_raw(tmp_path):
    p = tmp_path / "flat.mcap"
    _write(p, _messages(random.Random(1), 200, 0), chunk_size_b=2048, compression=CompressionType.NONE,
           chunked=False)
    assert not indexed(p)
    assert list(iter_records(p, [TOPICS[0]])) == list(iter_raw(p, [TOPICS[0]]))
    with pytest.raises(RecordingError, match="no chunk index"):
        next(iter_positioned(p))


def test_the_example_recording_reads_as_iter_raw(tmp_path):
    p = tmp_path / "ex.mcap"
    make_example_recording(p, seconds=0.3)
    assert indexed(p)
    assert list(iter_records(p)) == list(iter_raw(p))


def test_a_damaged_chunk_is_a_recording_error_naming_the_chunk(tmp_path):
    p = tmp_path / "m.mcap"
    _write(p, _messages(random.Random(2), 500, 0), chunk_size_b=100_000, compression=CompressionType.ZSTD)
    raw = bytearray(p.read_bytes())
    middle = len(raw) // 3  # inside the first chunk's compressed records
    raw[middle:middle + 64] = bytes(64)
    p.write_bytes(bytes(raw))
    with pytest.raises(RecordingError, match="chunk at byte"):
        list(iter_records(p))


def _message_record(cid: int, log_ns: int, data: bytes) -> bytes:
    return struct.pack("<BQHIQQ", 0x05, 22 + len(data), cid, 0, log_ns, log_ns) + data


def test_records_that_do_not_fit_or_lie_about_their_times_are_named():
    ok = _message_record(1, 50, b"abc")
    assert messages_of_chunk("c", ok, {1: "t"}, {1}, 0, (50, 50)) == [("t", b"abc", 50, 50, 0)]
    with pytest.raises(RecordingError, match="runs past the chunk"):
        messages_of_chunk("c", ok[:-1], {1: "t"}, {1}, 0, (50, 50))
    with pytest.raises(RecordingError, match="record header is cut"):
        messages_of_chunk("c", ok + b"\x05", {1: "t"}, {1}, 0, (50, 50))
    with pytest.raises(RecordingError, match="outside the chunk index"):
        messages_of_chunk("c", ok, {1: "t"}, {1}, 0, (60, 70))
    with pytest.raises(RecordingError, match="channel 2"):
        messages_of_chunk("c", _message_record(2, 50, b""), {1: "t"}, {1}, 0, (50, 50))
    with pytest.raises(RecordingError, match="message record of 3 bytes"):
        messages_of_chunk("c", struct.pack("<BQ", 0x05, 3) + b"abc", {1: "t"}, {1}, 0, (50, 50))
