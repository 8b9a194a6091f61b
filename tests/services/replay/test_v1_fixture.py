"""A committed recording of wire version 1 (tests/fixtures/v1_trial.mcap: a live 50 Hz trial, S1, scheme
A, one target; how it was made: tests/fixtures/make_v1_recording.py) stays readable by replay, report
and recover after v2 became the wire format.

It was computed where OpenBLAS chose its ``Haswell`` kernel (it predates the recordings' ``numerics``
metadata: :mod:`exo_runtime.numerics`). Replayed with another kernel (an AVX-512 machine picks
``SkylakeX``) a few torques differ in the last bit, so the in-process replay is held to the recording
within a few units in the last place of each vector, and bit for bit where the kernel is the same; a replay
pinned to the fixture's kernel (``OPENBLAS_CORETYPE=Haswell``, the recipe replay's warning gives) is bit
for bit on any machine that can run it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader

from exo_analysis.recording import iter_decoded, metadata_of
from exo_runtime.numerics import kernel_mismatch, numerics
from exo_ul8 import keys
from exo_ul8.messages import JointReference, SensorSample, TorqueEstimate
from services.replay.main import replay

FIXTURES = Path(__file__).resolve().parents[2] / "fixtures"
V1 = FIXTURES / "v1_trial.mcap"
CFG = FIXTURES / "v1_trial.toml"
ARM = "right"
FIXTURE_KERNEL = "Haswell"  # the OpenBLAS kernel the fixture was computed with
REPO = Path(__file__).resolve().parents[3]


def _by_seq(path, key, cls):
    return {m.seq: m for _t, m, _lt in iter_decoded(path, [key]) if isinstance(m, cls)}


def test_the_fixture_is_v1_and_small():
    assert V1.stat().st_size < 400_000
    with open(V1, "rb") as f:
        versions = {msgpack.unpackb(m.data, raw=False)["v"] for _s, ch, m in make_reader(f).iter_messages()
                    if ch.topic.startswith("exo/")}
    assert versions == {1}


def _assert_same(got, want, exact: bool, what: str) -> None:
    got, want = np.asarray(got, dtype=float), np.asarray(want, dtype=float)
    if exact:
        np.testing.assert_array_equal(got, want, err_msg=what)
    else:  # another kernel: a few units in the last place of the vector's largest entry
        ulp = np.spacing(max(float(np.max(np.abs(want), initial=0.0)), np.finfo(float).tiny))
        np.testing.assert_allclose(got, want, rtol=0.0, atol=8 * ulp, err_msg=what)
        assert np.array_equal(np.isnan(got), np.isnan(want)), what


def _assert_replay_matches(out: Path, exact: bool) -> None:
    with open(out, "rb") as f:  # what replay writes is v2 now
        assert {msgpack.unpackb(m.data, raw=False)["v"] for _s, _c, m in make_reader(f).iter_messages()} == {2}
    for key, cls, fields in ((keys.torque(ARM), TorqueEstimate, ("gamma", "comfort")),
                             (keys.reference(ARM), JointReference, ("q_ref", "dq_ref", "limited"))):
        live, again = _by_seq(V1, key, cls), _by_seq(out, key, cls)
        assert set(live) == set(again) and len(live) > 300, key
        for seq in live:
            assert live[seq].scheme == again[seq].scheme, (key, seq)
            if cls is JointReference:
                assert live[seq].mode == again[seq].mode, (key, seq)
            for f in fields:
                _assert_same(getattr(again[seq], f), getattr(live[seq], f), exact, f"{key} seq {seq} {f}")
            if cls is TorqueEstimate:
                for s in live[seq].contrib:
                    _assert_same(again[seq].contrib[s], live[seq].contrib[s], exact, f"{key} seq {seq} {s}")
    modes = {r.mode for r in _by_seq(V1, keys.reference(ARM), JointReference).values()}
    assert "admittance" in modes  # the recording holds real admittance cycles, not only holds


def test_replay_of_the_v1_recording_reproduces_its_torques_and_references(tmp_path):
    out = tmp_path / "replay.mcap"
    written = replay(V1, CFG, out, progress=False)
    assert written[keys.torque(ARM)] > 300
    here = numerics()
    assert metadata_of(out, "numerics") == here  # the replay says what it computed with
    _assert_replay_matches(out, exact=here["blas_kernel"] == FIXTURE_KERNEL)


def test_replay_pinned_to_the_recordings_kernel_is_bit_for_bit(tmp_path):
    env = {**os.environ, "OPENBLAS_CORETYPE": FIXTURE_KERNEL}
    probe = subprocess.run([sys.executable, "-c", "import json; from exo_runtime.numerics import numerics; "
                            "print(json.dumps(numerics()))"], capture_output=True, text=True, env=env, cwd=REPO,
                           timeout=60)
    assert probe.returncode == 0, probe.stderr
    if json.loads(probe.stdout)["blas_kernel"] != FIXTURE_KERNEL:
        pytest.skip(f"this CPU cannot run OpenBLAS's {FIXTURE_KERNEL} kernel (or BLAS is not OpenBLAS)")
    out = tmp_path / "replay.mcap"
    p = subprocess.run([sys.executable, "-m", "exo_runtime.cli", "replay", str(V1), "--config", str(CFG),
                        "--out", str(out)], capture_output=True, text=True, env=env, cwd=REPO, timeout=120)
    assert p.returncode == 0, p.stderr
    assert metadata_of(out, "numerics")["blas_kernel"] == FIXTURE_KERNEL
    _assert_replay_matches(out, exact=True)


def test_replay_warns_when_the_recordings_kernel_is_not_this_one(tmp_path, caplog):
    """A recording that says which kernel computed it: replay names both and gives the recipe."""
    here = numerics()
    if not here["blas_kernel"]:
        pytest.skip("BLAS kernel unknown here")
    other = "Sandybridge" if here["blas_kernel"] != "Sandybridge" else "Haswell"
    why = kernel_mismatch({"blas": "openblas 0.3", "blas_kernel": other}, here)
    assert why is not None and other in why and here["blas_kernel"] in why and f"OPENBLAS_CORETYPE={other}" in why
    assert kernel_mismatch({"blas_kernel": here["blas_kernel"]}, here) is None
    assert kernel_mismatch({}, here) is None  # older recordings say nothing: no warning
    # the fixture's records with another kernel's name in its metadata: replay logs the sentence
    from mcap.writer import Writer

    tagged = tmp_path / "tagged.mcap"
    with open(V1, "rb") as f, open(tagged, "wb") as g:
        r = make_reader(f)
        w = Writer(g)
        w.start()
        w.add_metadata("numerics", {**here, "blas_kernel": other})
        sids, cids = {}, {}
        for schema, channel, message in r.iter_messages():
            if schema is not None and schema.id not in sids:
                sids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in cids:
                cids[channel.id] = w.register_channel(channel.topic, channel.message_encoding,
                                                      sids.get(channel.schema_id, 0), dict(channel.metadata))
            w.add_message(cids[channel.id], message.log_time, message.data, message.publish_time, message.sequence)
        w.finish()
    with caplog.at_level("WARNING", logger="services.replay.main"):
        replay(tagged, CFG, tmp_path / "again.mcap", progress=False, jobs=1)
    assert any(f"OPENBLAS_CORETYPE={other}" in r.getMessage() for r in caplog.records), caplog.text


def test_report_of_the_v1_recording(tmp_path):
    from exo_analysis import compute_report, load_trial, write_report

    trial = load_trial(V1)
    assert len(trial.sensors[ARM]) > 300 and trial.cues
    rep = compute_report(trial)
    (blk,) = rep.blocks
    assert blk.key == ("S1", "A", ARM)
    assert all(t.reached for t in blk.targets)
    assert 0.0 < blk.task_error.rms_m < 0.05
    md = write_report(trial, tmp_path / "report")
    assert "Table II" in md.read_text() or "task-space" in md.read_text().lower()


def test_recover_of_a_cut_v1_recording(tmp_path):
    from services.recorder.recover import recover

    cut = tmp_path / "cut.mcap"
    data = V1.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.8)])  # a killed recorder: no summary, no footer, a torn chunk
    fixed = tmp_path / "fixed.mcap"
    info = recover(cut, fixed)
    assert not info["input_was_finished"] and info["messages"] > 0
    got = _by_seq(fixed, keys.sensors(ARM), SensorSample)
    full = _by_seq(V1, keys.sensors(ARM), SensorSample)
    assert got and set(got) <= set(full)
    for seq, m in got.items():
        np.testing.assert_array_equal(m.q, full[seq].q)


@pytest.mark.parametrize("key,cls", [(keys.sensors(ARM), SensorSample), (keys.torque(ARM), TorqueEstimate),
                                     (keys.reference(ARM), JointReference)])
def test_every_v1_record_decodes(key, cls):
    assert len(_by_seq(V1, key, cls)) > 300
