"""load_trial / compute_report / write_report / print_tables on real MCAP recordings in tmp_path."""

from __future__ import annotations

import io
import json
import math

import numpy as np
import pytest
from rich.console import Console

from exo_analysis import compute_report, load_trial, print_tables, write_report
from exo_analysis.cli import main as report_main
from exo_ul8 import SENSORS, keys
from exo_ul8.errors import RecordingError
from exo_ul8.messages import Cue, JointReference, SensorSample, TorqueEstimate
from services.recorder.writer import TrialWriter
from tests.exo_analysis.synthetic import write_synthetic_trial

LOG0 = 1_700_000_000_000_000_000
DT = 10_000_000
P0 = np.array([0.5, -0.2, -0.2])
TARGETS = {1: P0 + [0, 0, 0.08], 2: P0 + [0, -0.08, 0.0]}


class PointKinematics:
    """Stand-in arm: the tip is q[:3] and every sensor's twist is dq[:6]."""

    def tip_position(self, q):
        return np.asarray(q[:3], dtype=float)

    def sensor_jacobians(self, q):
        J = np.zeros((6, 7))
        J[:, :6] = np.eye(6)
        return {s: J.copy() for s in SENSORS}


def _known_trial(path, offset_m=0.01, schemes=("A", "B"), hold_in=None, config_right=None):
    """Reach/return along the reference segments with a constant perpendicular offset; known wrench and
    velocity during the movements, very different numbers during rest (which must not count)."""
    t = 0
    seq = 0
    with TrialWriter(path, transforms=False) as w:
        w.add_metadata("trial", {"trial": "known", "timing": json.dumps({"touch_radius_m": 0.015})})
        if config_right is not None:
            w.add_metadata("config/right", {"json": json.dumps(config_right)})

        def cue(phase, target, frm, scheme):
            pos = P0 if target == 0 else TARGETS[target]
            c = Cue(arm="right", seq=seq, t_ns=t, trial="known", scheme=scheme, phase=phase, target=target,
                    from_target=frm, duration_s=1.0, position=pos, subject="S7")
            w.write_sample(keys.CUE, c.encode(), LOG0 + t - 200_000_000)

        def sample(q, dq, wrench, comfort, scheme, mode="admittance"):
            nonlocal t, seq
            m = SensorSample(arm="right", seq=seq, t_ns=t, q=q, dq=dq, wrench=wrench)
            w.write_sample(keys.sensors("right"), m.encode(), LOG0 + t + 500_000)
            ref = JointReference(arm="right", seq=seq, t_ns=t, scheme=scheme, mode=mode)
            w.write_sample(keys.reference("right"), ref.encode(), LOG0 + t + 700_000)
            te = TorqueEstimate(arm="right", seq=seq, t_ns=t, scheme=scheme, comfort=np.full(7, comfort))
            w.write_sample(keys.torque("right"), te.encode(), LOG0 + t + 900_000)
            t += DT
            seq += 1

        move_dq = np.array([0.1, 0, 0, 0, 0, 0.05, 0])
        move_wrench = {"upper": np.array([2.0, 0, 0, 0, 0, 0]), "forearm": np.array([0, 0, 0, 0, 0, 1.0]),
                       "handle": np.zeros(6)}
        rest_wrench = {s: np.full(6, 50.0) for s in SENSORS}
        for scheme in schemes:
            cue("rest", 0, 0, scheme)
            for _ in range(30):
                sample(np.r_[P0 + [0.5, 0, 0], np.zeros(4)], np.ones(7), rest_wrench, 0.1, scheme)
            for i, p in TARGETS.items():
                for phase, a, b, tgt, frm in (("reach", P0, p, i, 0), ("return", p, P0, 0, i)):
                    cue(phase, tgt, frm, scheme)
                    d = (b - a) / np.linalg.norm(b - a)
                    perp = np.cross(d, [1.0, 0, 0])
                    perp /= np.linalg.norm(perp)
                    held = hold_in == (scheme, phase, i)
                    for k, s in enumerate(np.linspace(0, 1, 100)):
                        tip = a + s * (b - a) + offset_m * perp
                        mode = "hold" if held and k >= 25 else "admittance"
                        sample(np.r_[tip, np.zeros(4)], move_dq, move_wrench, 0.8, scheme, mode)
        cue("done", 0, 0, schemes[-1])
        w.write_sample(keys.sensors("right"), b"\xa3bad", LOG0 + t)  # malformed: left out, counted


def test_known_answers_through_the_whole_pipeline(tmp_path):
    path = tmp_path / "known.mcap"
    _known_trial(path)
    trial = load_trial(path)
    assert trial.rejected == {keys.sensors("right"): 1}
    assert len(trial.sensors["right"]) == 2 * (30 + 4 * 100)
    rep = compute_report(trial, kinematics={"right": PointKinematics()})
    assert [b.key for b in rep.blocks] == [("S7", "A", "right"), ("S7", "B", "right")]
    for b in rep.blocks:
        assert b.task_error.rms_m == pytest.approx(0.01, rel=1e-6)  # Table II: the 1 cm offset
        assert b.n_movement_samples == 400  # rest samples (far away, 50 N) are not counted
        assert b.power_mw["upper"] == pytest.approx(200.0)  # 2 N x 0.1 m/s
        assert b.power_mw["forearm"] == pytest.approx(50.0)  # 1 N·m x 0.05 rad/s
        assert b.power_mw["handle"] == pytest.approx(0.0)
        np.testing.assert_allclose(b.comfort["mean"], 0.8)
        assert b.torque_scheme_mismatch == 0.0
        # the tip passes 1 cm beside each target: reached within the recorded 1.5 cm touch radius
        assert [(x.phase, x.target, x.reached) for x in b.targets] == [
            ("reach", 1, True), ("return", 0, True), ("reach", 2, True), ("return", 0, True)]
        assert all(x.min_distance_m == pytest.approx(0.01, rel=1e-6) for x in b.targets)
    assert rep.reach_tolerance_m == 0.015


def test_scheme_b_blocks_name_the_kalman_model_of_the_recorded_config(tmp_path):
    path = tmp_path / "model.mcap"
    _known_trial(path, config_right={"estimator": {"kalman": {"model": "per_cuff"}}})
    rep = compute_report(load_trial(path), kinematics={"right": PointKinematics()})
    assert [(b.scheme, b.kalman_model) for b in rep.blocks] == [("A", None), ("B", "per_cuff")]
    assert [b.to_dict()["kalman_model"] for b in rep.blocks] == [None, "per_cuff"]
    path2 = tmp_path / "noconfig.mcap"
    _known_trial(path2)  # no config recorded: the model is not guessed
    assert [b.kalman_model for b in compute_report(load_trial(path2), kinematics={"right": PointKinematics()}
                                                   ).blocks] == [None, None]
    for kal, name in [({"model": "wrench", "imm_modes": 10}, "wrench (IMM 10 modes)"),
                      ({"model": "wrench", "imm_modes": 10, "imm_rate_tau_s": 0.045, "imm_rate_share": 0.6},
                       "wrench (IMM 10 modes, rate)"),
                      ({"model": "wrench", "q_adapt_tau_s": 0.5}, "wrench (adaptive Q)"),
                      ({"model": "wrench", "wrench_order": 2}, "wrench (order 2)"),
                      ({"model": "wrench", "imm_modes": 0, "wrench_order": 1}, "wrench")]:
        p3 = tmp_path / f"{name.replace(' ', '_')}.mcap"
        _known_trial(p3, config_right={"estimator": {"kalman": kal}})
        assert [b.kalman_model for b in compute_report(load_trial(p3), kinematics={"right": PointKinematics()}
                                                       ).blocks] == [None, name]


def test_holds_during_a_move_are_reported(tmp_path):
    path = tmp_path / "held.mcap"
    _known_trial(path, schemes=("A",), hold_in=("A", "return", 2))
    rep = compute_report(load_trial(path), kinematics={"right": PointKinematics()})
    (b,) = rep.blocks
    assert [t.hold_fraction for t in b.targets] == [0.0, 0.0, 0.0, 0.75]
    assert any("hold during 75% of return #2->#0" in w for w in rep.warnings)


def test_reach_tolerance_decides_reached(tmp_path):
    path = tmp_path / "known.mcap"
    _known_trial(path, offset_m=0.03, schemes=("A",))
    rep = compute_report(load_trial(path), kinematics={"right": PointKinematics()})
    (b,) = rep.blocks
    assert b.task_error.rms_m == pytest.approx(0.03, rel=1e-6)
    assert [x.reached for x in b.targets] == [False] * 4


def test_report_on_a_synthetic_recording_writes_figures_and_tables(tmp_path):
    path = tmp_path / "syn.mcap"
    info = write_synthetic_trial(path)
    trial = load_trial(path)
    assert len(trial.sensors["right"]) == info["counts"]["sensors"]
    assert set(trial.attachments) == {"right.urdf"} and len(trial.cues) == info["counts"]["cue"]
    md = write_report(trial, tmp_path / "out")
    out = md.parent
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == sorted(f"{k}_S1_right.png" for k in (
        "fig6_joint_trajectories", "fig7a_joint_positions", "fig7b_joint_jerk", "fig8_task_space", "fig9_tip_path"))
    for p in out.glob("*.png"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000
    text = md.read_text()
    for name in pngs:
        assert f"]({name})" in text
    assert "Table II" in text and "Table III" in text
    d = json.loads((out / "report.json").read_text())
    for b in d["blocks"]:
        assert 0.0 <= b["task_space_error_m"] < 0.01  # joint-space straight lines stay near the segments
        assert all(math.isfinite(v) for v in b["power_mean_abs_mw"].values())
        assert b["power_mean_abs_mw"]["handle"] > 0 and b["power_mean_abs_mw"]["upper"] == 0.0
        assert all(t["reached"] for t in b["targets"])
        assert b["comfort"]["mean"] == pytest.approx([0.9] * 7)
    buf = io.StringIO()
    print_tables(md, console=Console(file=buf, width=200))  # from report.json
    printed = buf.getvalue()
    assert "Table II" in printed and "Table III" in printed and "S1" in printed
    buf2 = io.StringIO()
    print_tables(compute_report(trial), console=Console(file=buf2, width=200))  # from a Report
    assert buf2.getvalue().splitlines()[:8] == printed.splitlines()[:8]


def test_recording_without_cues_still_reports_power(tmp_path):
    path = tmp_path / "nocue.mcap"
    write_synthetic_trial(path, cues=False, schemes=("B",))
    rep = compute_report(load_trial(path))
    (b,) = rep.blocks
    assert b.scheme == "B" and math.isnan(b.task_error.rms_m) and b.targets == []
    assert b.power_mw["handle"] > 0
    assert any("no protocol cues" in w for w in rep.warnings)


def test_recording_errors(tmp_path):
    with pytest.raises(RecordingError, match="does not exist"):
        load_trial(tmp_path / "missing.mcap")
    (tmp_path / "text.mcap").write_text("not an mcap")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        load_trial(tmp_path / "text.mcap")
    only_cues = tmp_path / "cues.mcap"
    with TrialWriter(only_cues, transforms=False) as w:
        w.write_sample(keys.CUE, Cue(arm="right", seq=0, t_ns=0).encode(), LOG0)
        w.write_sample(keys.sensors("right"), b"\x00garbage", LOG0)
    with pytest.raises(RecordingError, match="no valid sensor samples"):
        load_trial(only_cues)
    unfinished = tmp_path / "unfinished.mcap"
    w = TrialWriter(unfinished, transforms=False)
    for k in range(300):
        w.write_sample(keys.sensors("right"), SensorSample(arm="right", seq=k, t_ns=k * DT).encode(), LOG0 + k * DT)
    with pytest.raises(RecordingError, match="exo recover"):
        load_trial(unfinished)  # the writer has not finished the file
    w.close()
    assert len(load_trial(unfinished).sensors["right"]) == 300


def test_report_cli(tmp_path, capsys):
    path = tmp_path / "syn.mcap"
    write_synthetic_trial(path, schemes=("A",), n_targets=3)
    assert report_main([str(path), "--out", str(tmp_path / "rep")]) == 0
    out = capsys.readouterr().out
    assert "Table II" in out and (tmp_path / "rep" / "report.md").is_file()
    assert report_main([str(tmp_path / "nope.mcap")]) == 1
    err = capsys.readouterr().err
    assert "does not exist" in err and "Traceback" not in err
