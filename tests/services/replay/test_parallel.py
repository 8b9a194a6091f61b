"""``exo replay --jobs 2`` (one forked process per arm) writes the same bytes as ``--jobs 1``, including
samples the decoder refuses and recordings whose chunks overlap in time, and gives way to ``--jobs 1`` for a
sample on the other arm's topic; the replay's imports stay lean (no report, matplotlib or rich at start-up)."""

from __future__ import annotations

import logging
import subprocess
import sys

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from exo_analysis.recording import iter_decoded, iter_raw
from exo_ul8 import keys
from exo_ul8.messages import JointReference, SensorSample, TorqueEstimate
from services.recorder.writer import TrialWriter
from services.replay.example import make_example_recording
from services.replay.main import replay


@pytest.fixture(scope="module")
def example(tmp_path_factory):
    p = tmp_path_factory.mktemp("par") / "example.mcap"
    make_example_recording(p, seconds=0.6)
    return p


def _rewrite(src, dst, edit) -> None:
    """Copy ``src`` record by record to ``dst``, ``edit(i, topic, data)`` giving the payloads to write."""
    with TrialWriter(dst, transforms=False) as w:
        for i, (topic, data, log_time, pub) in enumerate(iter_raw(src)):
            for payload in edit(i, topic, data):
                w.write_sample(topic, payload, log_time, pub)


def _both(src, tmp_path, scheme="A"):
    a, b = tmp_path / "serial.mcap", tmp_path / "parallel.mcap"
    wa = replay(src, None, a, scheme=scheme, progress=False, jobs=1)
    wb = replay(src, None, b, scheme=scheme, progress=False, jobs=2)
    return a.read_bytes(), b.read_bytes(), wa, wb


def test_parallel_output_is_byte_identical_to_serial(example, tmp_path):
    a, b, wa, wb = _both(example, tmp_path, scheme="B")
    assert a == b and wa == wb and wa[keys.reference("left")] == wa[keys.reference("right")] > 50


def test_refused_samples_are_skipped_the_same_way(example, tmp_path):
    bad = tmp_path / "bad.mcap"
    # garbage on each arm's topic at different places, and a truncated payload
    _rewrite(example, bad, lambda i, topic, data: [data] + ([b"\xc1garbage"] if i in (7, 40) else [])
             + ([data[:-3]] if i == 23 and topic == keys.sensors("left") else []))
    a, b, wa, wb = _both(bad, tmp_path)
    assert a == b and wa == wb


def test_a_sample_on_the_other_arms_topic_falls_back_to_serial(example, tmp_path, caplog):
    odd = tmp_path / "odd.mcap"

    def edit(i, topic, data):
        if i == 30 and topic == keys.sensors("right"):
            s = SensorSample.decode(data)
            return [data, SensorSample(arm="left", seq=s.seq, t_ns=s.t_ns, q=s.q, dq=s.dq, wrench=s.wrench,
                                       flags=s.flags).encode()]
        return [data]

    _rewrite(example, odd, edit)
    with caplog.at_level(logging.WARNING, logger="services.replay.main"):
        a, b, wa, wb = _both(odd, tmp_path)
    assert a == b and wa == wb
    assert "says arm 'left': running both arms in one process" in caplog.text


def test_replay_start_up_imports_no_report_matplotlib_or_rich():
    code = ("import sys, exo_runtime.cli, services.replay.main; "
            "print(sorted(m for m in ('matplotlib', 'exo_analysis.report', 'rich', 'scipy', 'filterpy') "
            "if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert r.stdout.strip() == "[]", r.stdout


def _shuffled_chunks(src, dst, block: int = 40) -> None:
    """``src``'s messages rewritten so that chunks overlap in time and none is sorted inside: blocks of
    ``block`` messages (whole right/left pairs) swapped two by two, each in its own chunk, its pairs in
    reverse order. The log-time order (ties in file order) is the same as ``src``'s."""
    with open(src, "rb") as f:
        items = list(make_reader(f).iter_messages())
    blocks = [items[i:i + block] for i in range(0, len(items), block)]
    order = []
    for k in range(0, len(blocks), 2):
        for b in reversed(blocks[k:k + 2]):
            pairs = [b[i:i + 2] for i in range(0, len(b), 2)]
            order.append([m for p in reversed(pairs) for m in p])
    with open(dst, "wb") as g:
        w = Writer(g)
        w.start()
        sids, cids = {}, {}
        for chunk in order:
            for schema, channel, message in chunk:
                if schema is not None and schema.id not in sids:
                    sids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
                if channel.id not in cids:
                    cids[channel.id] = w.register_channel(channel.topic, channel.message_encoding,
                                                          sids.get(channel.schema_id, 0), dict(channel.metadata))
                w.add_message(cids[channel.id], message.log_time, message.data, message.publish_time,
                              message.sequence)
            w.flush()  # one chunk per block
        w.finish()


def test_a_recording_with_overlapping_unsorted_chunks_replays_as_the_sorted_one(example, tmp_path):
    src = tmp_path / "shuffled.mcap"
    _shuffled_chunks(example, src)
    with open(src, "rb") as f:
        spans = [(c.chunk_start_offset, c.message_start_time) for c in make_reader(f).get_summary().chunk_indexes]
    starts = [t for _off, t in sorted(spans)]
    assert starts != sorted(starts)  # the chunks really are out of time order
    assert list(iter_raw(src)) == list(iter_raw(example))
    a, b, wa, wb = _both(src, tmp_path)
    ref = tmp_path / "sorted.mcap"
    assert replay(example, None, ref, scheme="A", progress=False, jobs=1) == wa
    assert a == b == ref.read_bytes() and wa == wb


@pytest.fixture(scope="module")
def recorded(example, tmp_path_factory):
    """The example with torques and references as a live run records them: a replay's (scheme B), a
    stretch of references in hold, then scheme A for torques and references."""
    d = tmp_path_factory.mktemp("recorded")
    outputs = d / "outputs.mcap"
    replay(example, None, outputs, scheme="B", progress=False, jobs=1)
    first = min(SensorSample.decode(data).seq for _t, data, _l, _p in iter_raw(example, [keys.sensors("right")]))

    def edited(topic, data):
        cls = TorqueEstimate if "/torque" in topic else JointReference
        m = cls.decode(data)
        if cls is JointReference and first + 15 <= m.seq < first + 25:
            m.mode = "hold"
        if m.seq >= first + 35:
            m.scheme = "A"
        return m.encode()

    p = d / "recorded.mcap"
    records = sorted([(lt, 0, i, t, data, pub) for i, (t, data, lt, pub) in enumerate(iter_raw(example))]
                     + [(lt, 1, i, t, edited(t, data), pub) for i, (t, data, lt, pub) in enumerate(iter_raw(outputs))])
    with TrialWriter(p, transforms=False) as w:
        for lt, _src, _i, topic, data, pub in records:
            w.write_sample(topic, data, lt, pub)
    return p, first


def test_the_recorded_schedule_is_read_in_the_workers_and_gives_the_serial_bytes(recorded, tmp_path, caplog):
    src, first = recorded
    with caplog.at_level(logging.WARNING, logger="services.replay.main"):
        a, b, wa, wb = _both(src, tmp_path, scheme=None)
    assert "one process" not in caplog.text  # the parallel pass ran
    assert a == b and wa == wb
    refs = {m.seq: m for _t, m, _l in iter_decoded(tmp_path / "parallel.mcap", [keys.reference("left")])}
    assert refs[first + 20].mode == "hold" and refs[first + 10].mode == "admittance"
    assert refs[first + 10].scheme == "B" and refs[first + 40].scheme == "A"


def test_a_recorded_torque_about_the_other_arm_falls_back_to_serial(recorded, tmp_path, caplog):
    src, first = recorded
    odd = tmp_path / "odd.mcap"

    def edit(i, topic, data):
        if topic == keys.torque("right"):
            m = TorqueEstimate.decode(data)
            if m.seq == first + 30:
                m.arm = "left"
                return [m.encode()]
        return [data]

    _rewrite(src, odd, edit)
    with caplog.at_level(logging.WARNING, logger="services.replay.main"):
        a, b, wa, wb = _both(odd, tmp_path, scheme=None)
    assert a == b and wa == wb
    assert "says arm 'left': running both arms in one process" in caplog.text
