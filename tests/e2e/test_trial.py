"""End to end, processes over Zenoh: a short protocol (two targets, both schemes) with the simulated
person, its recording, the report, and the replay of the recording; every check on exo trial's default
layout (composed-all: the whole stack in one process) and on composed (sensor_io and the recorder in
processes of their own, the layout compose runs)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from exo_analysis.recording import iter_decoded, metadata_of
from exo_ul8 import keys
from exo_ul8.messages import JointReference, SensorSample, TorqueEstimate
from services.replay.main import replay
from services.trial.main import TRIAL_LAYOUT
from services.viewer import core
from tests.services.viewer.foxglove_check import check_viewable

pytestmark = pytest.mark.slow

ARM = "right"


#: the default (None: no --layout) and the compose layout; EXO_TEST_TRIAL_LAYOUT adds another by hand
LAYOUTS = [None, "composed", *filter(None, [os.environ.get("EXO_TEST_TRIAL_LAYOUT")])]


@pytest.fixture(scope="module", params=LAYOUTS, ids=lambda v: v or f"default-{TRIAL_LAYOUT}")
def trial(request, tmp_path_factory):
    out = tmp_path_factory.mktemp("trials")
    cmd = [sys.executable, "-m", "exo_runtime.cli", "trial", "--subjects", "S1", "--schemes", "A,B", "--targets", "2",
           "--speed", "0", "--familiarize-s", "2", "--rest-s", "1", "--out", str(out), "--id", "e2e"]
    if request.param:
        cmd += ["--layout", request.param]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    meta = metadata_of(out / "e2e" / "trial.mcap", "trial") or {}
    assert meta.get("layout") == (request.param or TRIAL_LAYOUT), meta  # the layout that ran is recorded
    return out / "e2e"


def _by_seq(path, key, cls):
    return {m.seq: m for _t, m, _lt in iter_decoded(path, [key]) if isinstance(m, cls)}


def test_every_target_reached_within_2cm(trial):
    moves = json.loads((trial / "moves.json").read_text())
    reaches = [m for m in moves if m["phase"] == "reach"]
    assert {(m["scheme"], m["target"]) for m in reaches} == {("A", 1), ("A", 2), ("B", 1), ("B", 2)}
    for m in moves:
        assert m["touched"], m
        assert m["min_distance_m"] <= 0.02, m


def test_recording_holds_every_seq_of_every_key_without_gap(trial):
    mcap = trial / "trial.mcap"
    sensors = _by_seq(mcap, keys.sensors(ARM), SensorSample)
    torque = _by_seq(mcap, keys.torque(ARM), TorqueEstimate)
    refs = _by_seq(mcap, keys.reference(ARM), JointReference)
    assert len(sensors) > 1000
    for name, d in (("sensors", sensors), ("torque", torque), ("reference", refs)):
        seqs = sorted(d)
        assert seqs == list(range(seqs[0], seqs[-1] + 1)), f"gap in {name}"
    assert set(sensors) == set(torque) == set(refs)
    assert {r.scheme for r in refs.values() if r.mode == "admittance"} == {"A", "B"}


def test_report_has_finite_numbers_for_both_schemes(trial):
    report = json.loads((trial / "report.json").read_text())
    text = (trial / "report.md").read_text()
    assert "Table II" in text or "task-space" in text.lower()
    blob = json.dumps(report)
    assert "NaN" not in blob and "Infinity" not in blob
    pngs = list(trial.glob("*.png")) + list(trial.glob("figures/*.png"))
    assert len(pngs) >= 5


def test_replay_reproduces_live_torques_and_references_exactly(trial, tmp_path):
    live = trial / "trial.mcap"
    out = tmp_path / "replay.mcap"
    written = replay(live, "deploy/config/default.toml", out, progress=False)
    assert written[keys.torque(ARM)] > 1000
    for key, cls, fields in ((keys.torque(ARM), TorqueEstimate, ("gamma", "comfort")),
                             (keys.reference(ARM), JointReference, ("q_ref", "dq_ref", "limited"))):
        a, b = _by_seq(live, key, cls), _by_seq(out, key, cls)
        assert set(a) == set(b), key
        for seq in a:
            assert a[seq].scheme == b[seq].scheme, (key, seq)
            if cls is JointReference:
                assert a[seq].mode == b[seq].mode, (key, seq)
            for f in fields:
                np.testing.assert_array_equal(getattr(a[seq], f), getattr(b[seq], f), err_msg=f"{key} seq {seq} {f}")
            if cls is TorqueEstimate:
                for s in a[seq].contrib:
                    np.testing.assert_array_equal(a[seq].contrib[s], b[seq].contrib[s])


def test_trial_metadata_config_and_urdfs_recorded(trial):
    from mcap.reader import make_reader

    with open(trial / "trial.mcap", "rb") as f:
        r = make_reader(f)
        meta = {m.name for m in r.iter_metadata()}
        att = {a.name for a in r.iter_attachments()}
        topics = {c.topic for c in r.get_summary().channels.values()}
    assert {"config/right", "config/left", "trial"} <= meta
    assert any(m.startswith("live_config/start/") for m in meta)
    assert {"right.urdf", "left.urdf"} <= att
    assert {keys.CUE, "exo/right/status/reference"} <= topics


def test_the_trial_recording_opens_in_foxglove(trial):
    """Every plotted channel decodes as Foxglove decodes it and validates against its schema; the 3D
    channels validate against Foxglove's published schemas; the URDF topic builds with visuals."""
    checked = check_viewable(trial / "trial.mcap")
    n, b = checked["per_topic"], checked["bodies"]
    for t in ("/exo/right/sensors", "/exo/right/torque", "/exo/right/reference", "/exo/trial/cue",
              "/exo/right/status/estimator", core.transforms_topic(ARM), core.scene_topic(ARM),
              core.joint_states_topic(ARM), core.urdf_topic(ARM)):
        assert n[t] > 0, t
    assert n["/exo/right/sensors"] == n["/exo/right/torque"] > 1000  # every sample, not a decimated copy
    assert isinstance(b["/exo/right/torque"]["gamma"][0], float) and len(b["/exo/right/torque"]["comfort"]) == 7
    assert len(b["/exo/right/reference"]["q_ref"]) == 7 and len(b["/exo/right/sensors"]["wrench"]["handle"]) == 6


def test_exo_report_piped_keeps_every_number_of_report_json(trial, tmp_path):
    p = subprocess.run([sys.executable, "-m", "exo_runtime.cli", "report", str(trial / "trial.mcap"), "--out",
                        str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    report = json.loads((tmp_path / "report.json").read_text())
    cells = [c for t in report["tables"] for row in t["rows"] for c in row]
    assert len(cells) > 20
    for c in cells:
        assert f" {c} |" in p.stdout, c  # the full cell, not squeezed to the terminal width
    assert "…" not in p.stdout
    assert p.stdout.rstrip().splitlines()[-1] == str(tmp_path / "report.md")  # the path on its own line
    j = subprocess.run([sys.executable, "-m", "exo_runtime.cli", "report", str(trial / "trial.mcap"), "--out",
                        str(tmp_path), "--json"], capture_output=True, text=True, timeout=300)
    assert j.returncode == 0, j.stderr
    assert json.loads(j.stdout)["tables"] == report["tables"]


def test_every_block_starts_with_a_held_sensor_calibration(trial):
    """exo trial holds each block for ProtocolTiming.calibrate_s (5 s) under a "rest" cue before arming:
    the loop open, for exo tune kalman's sensor noise (docs/tuning.md); both blocks' samples are found."""
    from services.trial.protocol import ProtocolTiming
    from services.tune.recording import contributions

    c = contributions(trial / "trial.mcap", ARM)
    runs = c.calibration_slices()
    assert len(runs) == 2, runs  # schemes A and B
    for sl in runs:
        assert (sl.stop - sl.start) * c.dt >= ProtocolTiming.calibrate_s - 0.1, sl
