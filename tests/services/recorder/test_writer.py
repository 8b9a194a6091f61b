"""TrialWriter: real MCAP files in tmp_path, read back with mcap's indexed reader."""

from __future__ import annotations

import json

import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader

from exo_ul8 import SENSORS, keys
from exo_ul8.config import load_config
from exo_ul8.errors import RecordingError
from exo_ul8.messages import (
    Cue,
    EStop,
    JointReference,
    MirrorTarget,
    SensorSample,
    Status,
    TorqueEstimate,
    message_type_for_key,
)
from exo_ul8.model import ArmModel
from services.recorder import schemas
from services.recorder.recover import recover
from services.recorder.writer import TrialWriter, publish_time_of

LOG0 = 1_700_000_000_000_000_000
DT = 10_000_000  # 100 Hz


def _sensor(arm: str, k: int, q: np.ndarray | None = None) -> SensorSample:
    q = np.full(7, 0.3) + 0.01 * k if q is None else q
    return SensorSample(arm=arm, seq=k, t_ns=k * DT, q=q, dq=np.full(7, 0.1),
                        wrench={s: np.arange(6.0) + k for s in SENSORS}, flags={s: 0 for s in SENSORS})


def _read(path):
    with open(path, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        msgs = [(s, c, m) for s, c, m in r.iter_messages(log_time_order=False)]
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
        att = {a.name: (a.media_type, bytes(a.data)) for a in r.iter_attachments()}
    return summary, msgs, meta, att


@pytest.fixture(scope="module")
def models():
    return {a: ArmModel.load(a) for a in ("right", "left")}


def test_round_trip_every_sample_verbatim(tmp_path, models):
    path = tmp_path / "trial.mcap"
    written = []  # (key, payload, log, publish)
    with TrialWriter(path, models=models) as w:
        cfg = load_config(None)
        for arm in ("right", "left"):
            w.add_config(arm, cfg.arm(arm).to_dict(), source="<defaults>")
        w.add_metadata("trial", {"trial": "t1", "subject": "S2"})
        w.add_urdfs()
        for k in range(40):
            for arm in ("right", "left"):
                s = _sensor(arm, k)
                written.append((keys.sensors(arm), s.encode(), LOG0 + k * DT + 7, s.t_ns))
                t = TorqueEstimate(arm=arm, seq=k, t_ns=k * DT, scheme="B")
                written.append((keys.torque(arm), t.encode(), LOG0 + k * DT + 9, t.t_ns))
                for key, payload, log, pub in written[-2:]:
                    w.write_sample(key, payload, log, pub)
        others = [
            (keys.reference("right"), JointReference(arm="right", seq=1, t_ns=5 * DT).encode()),
            (keys.mirror("left"), MirrorTarget(arm="left", seq=1, t_ns=6 * DT, source_arm="right").encode()),
            (keys.status("right", "estimator"), Status(arm="right", seq=3, t_ns=123, service="estimator").encode()),
            (keys.CUE, Cue(arm="right", seq=1, t_ns=8 * DT, phase="reach", target=1).encode()),
            (keys.ESTOP, EStop(arm="both", seq=1, t_ns=9 * DT).encode()),
            ("exo/right/sensors", b"\x93garbage"),  # malformed: stored verbatim anyway
            ("exo/some/other", msgpack.packb({"x": 1})),  # outside the contract: no schema
        ]
        for i, (key, payload) in enumerate(others):
            log = LOG0 + 50 * DT + i
            written.append((key, payload, log, log))
            w.write_sample(key, payload, log)  # publish time = log time: the payload is never unpacked
    summary, msgs, meta, att = _read(path)
    assert summary is not None and summary.chunk_indexes  # indexed, finished file
    raw = [(c.topic, bytes(m.data), m.log_time, m.publish_time) for _s, c, m in msgs]
    assert sorted(raw) == sorted(written)
    # encoding, schema per message type, per-channel sequence numbers
    seqs: dict[str, list[int]] = {}
    for sch, ch, m in msgs:
        assert ch.message_encoding == "msgpack"
        cls = message_type_for_key(ch.topic)
        if cls is None:
            assert sch is None
        else:
            assert sch.encoding == "jsonschema" and sch.name == f"exo_ul8.{cls.__name__}"
            assert json.loads(sch.data)["type"] == "object"
        seqs.setdefault(ch.topic, []).append(m.sequence)
    for topic, s in seqs.items():
        assert s == list(range(len(s))), topic
    # (a tool may still read the sample clock of a raw record)
    assert publish_time_of(Status(arm="right", seq=3, t_ns=123).encode(), 5) == 123
    assert publish_time_of(b"\x93garbage", 5) == 5
    # metadata and attachments
    assert meta["trial"] == {"trial": "t1", "subject": "S2"}
    assert json.loads(meta["config/right"]["json"]) == json.loads(json.dumps(cfg.arm("right").to_dict()))
    assert meta["config/left"]["arm"] == "left"
    assert att["right.urdf"] == ("application/xml", models["right"].urdf.encode())
    assert att["left.urdf"][1] == models["left"].urdf.encode()


def test_the_writer_never_unpacks_a_payload_and_keeps_each_channel_monotonic(tmp_path, monkeypatch):
    import services.recorder.writer as writer_mod

    def boom(*_a, **_k):
        raise AssertionError("the recording path unpacked a payload")

    monkeypatch.setattr(writer_mod.msgpack, "unpackb", boom)
    clock = iter([LOG0 + 5, LOG0 + 3, LOG0 + 9])  # the wall clock steps back once
    path = tmp_path / "mono.mcap"
    with TrialWriter(path, clock_ns=lambda: next(clock)) as w:
        for _ in range(3):
            w.write_sample(keys.sensors("right"), _sensor("right", 1).encode())  # log time from the writer's clock
        n = w.write_batch([(keys.torque("right"), b"\x81\xa1v\x01", LOG0 + 20), (keys.torque("right"), b"x", LOG0 + 10),
                           (keys.torque("left"), b"y", LOG0 + 1)])
        assert n == 3 and w.stats["clock_clamped"] == 2
    _s, msgs, _m, _a = _read(path)
    times: dict[str, list[tuple[int, int]]] = {}
    for _sch, ch, m in sorted(msgs, key=lambda x: (x[1].topic, x[2].sequence)):
        times.setdefault(ch.topic, []).append((m.log_time, m.publish_time))
    assert times[keys.sensors("right")] == [(LOG0 + 5,) * 2, (LOG0 + 5,) * 2, (LOG0 + 9,) * 2]
    assert times[keys.torque("right")] == [(LOG0 + 20,) * 2, (LOG0 + 20,) * 2]  # clamped, never back in time
    assert times[keys.torque("left")] == [(LOG0 + 1,) * 2]  # per channel: another channel may be earlier


def test_unfinished_file_holds_everything_up_to_the_last_flush(tmp_path, models):
    path = tmp_path / "open.mcap"
    w = TrialWriter(path, models=models, flush_interval_s=1.0)
    for k in range(150):  # 0 .. 1.49 s of log time
        w.write_sample(keys.sensors("right"), _sensor("right", k).encode(), LOG0 + k * DT)
    # the sample at 1.00 s closed the first chunk: 101 samples are on disk, the rest is in memory
    s = recover(path, tmp_path / "r1.mcap")
    assert s["per_topic"] == {keys.sensors("right"): 101}
    assert s["last_log_time_ns"] == LOG0 + 100 * DT
    assert w.flush_if_due(LOG0 + 200 * DT) is False  # the chunk in memory started at 1.01 s
    assert w.flush_if_due(LOG0 + 201 * DT) is True  # a timer flushes the data of a pause
    s = recover(path, tmp_path / "r2.mcap")
    assert s["per_topic"] == {keys.sensors("right"): 150}
    assert w.flush_if_due(LOG0 + 900 * DT) is False  # nothing pending
    w.close()


def test_byte_budget_closes_chunks(tmp_path):
    path = tmp_path / "bytes.mcap"
    w = TrialWriter(path, chunk_size=4096, flush_interval_s=100.0)
    payload = b"\x81\xa1x" + b"\x00" * 1000  # 1 KB payloads, all at the same log time
    for _ in range(20):
        w.write_sample("exo/right/blob", payload, LOG0, LOG0)
    s = recover(path, tmp_path / "r.mcap")
    assert s["messages"] >= 16  # at most one byte budget (4 KB) is still in memory
    assert w.stats["flushes"] >= 4
    w.close()


def test_schemas_describe_every_field_of_the_contract():
    for cls in (SensorSample, TorqueEstimate, JointReference, MirrorTarget, Status, Cue, EStop):
        sch = schemas.message_json_schema(cls)
        encoded = msgpack.unpackb(cls(arm="right", seq=0, t_ns=0, run=1).encode())
        assert set(sch["properties"]) == set(encoded), cls.__name__
        assert set(sch["required"]) == set(encoded) - {"run"}  # run: optional (recordings before it)


@pytest.mark.parametrize("bad", [
    dict(log_time_ns=-1), dict(log_time_ns=1.5), dict(log_time_ns=True), dict(publish_time_ns=2**64),
])
def test_bad_times_are_typed_errors(tmp_path, bad):
    args = dict(key="exo/right/sensors", payload=b"x", log_time_ns=1, publish_time_ns=1) | bad
    with TrialWriter(tmp_path / "e.mcap") as w, pytest.raises(RecordingError) as e:
        w.write_sample(**args)
    assert next(iter(bad)) in str(e.value)


def test_misuse_is_a_typed_error(tmp_path):
    w = TrialWriter(tmp_path / "x.mcap")
    with pytest.raises(RecordingError, match="payload"):
        w.write_sample("exo/right/sensors", "text", 1, 1)
    with pytest.raises(RecordingError, match="not str -> str"):
        w.add_metadata("trial", {"n": 3})
    w.close()
    with pytest.raises(RecordingError, match="closed"):
        w.write_sample("exo/right/sensors", b"x", 1, 1)
    with pytest.raises(RecordingError, match="cannot create"):
        TrialWriter(tmp_path / "no" / "such" / "dir.mcap")
    with pytest.raises(RecordingError, match="compression"):
        TrialWriter(tmp_path / "y.mcap", compression="gzip")


@pytest.mark.parametrize("chunk_size", [1024, 512 * 1024])
def test_lean_message_records_write_the_bytes_of_mcap_add_message(tmp_path, chunk_size):
    """The writer's lean message path (_LeanMessages) gives the file the mcap library's own
    Writer.add_message gives, byte for byte: records, chunk indexes, statistics, summary. Small chunks
    make many chunk boundaries; a clock step back and out-of-order publish times are included."""
    from services.recorder.writer import _LeanMessages

    rng = np.random.default_rng(5)
    samples = []
    t = 1_700_000_000_000_000_000
    for k in range(3000):
        key = [keys.sensors("right"), keys.torque("left"), keys.reference("right"), "exo/right/status/x"][k % 4]
        t += int(rng.integers(-2_000, 1_000_000))  # occasionally backwards: clamped per channel
        samples.append((key, bytes(rng.integers(0, 256, int(rng.integers(0, 600)), dtype=np.uint8)), t,
                        int(rng.integers(0, 2**63))))
    paths = {}
    for lean in (True, False):
        p = paths[lean] = tmp_path / f"lean_{lean}.mcap"
        w = TrialWriter(p, chunk_size=chunk_size, lean_messages=lean)
        assert (w._add_message.__self__.__class__ is _LeanMessages) is lean
        for i, (key, payload, log_t, pub) in enumerate(samples):
            if i % 3:
                w.write_sample(key, payload, log_t, pub)
            else:
                w.write_records([(key, payload, log_t, pub)])
            if i % 997 == 0:
                w.flush()
        w.add_metadata("trial", {"id": "x"})
        w.close()
    assert paths[True].read_bytes() == paths[False].read_bytes()
    with open(paths[True], "rb") as f:
        assert sum(1 for _ in make_reader(f).iter_messages()) == len(samples)
