"""Mirror mode end to end, separate processes over Zenoh.

* A whole simulated session (``exo mirror``: sensor_io sim for both arms, estimator, reference, mirror,
  recorder): the follower's tip tracks the mirrored leader tip, no follower limit is ever exceeded,
  the engagement ramp stays within the velocity limit.
* The estimator, reference and mirror as processes with the test playing sensor_io for both arms:
  a killed mirror service makes the follower hold within ``watchdog.stale_cycles`` cycles; malformed
  payloads on ``exo/{follower}/mirror`` change nothing.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import msgpack
import numpy as np
import pytest
import zenoh

from exo_analysis.recording import iter_decoded
from exo_runtime.discovery import wait_services
from exo_runtime.launcher import LocalStack
from exo_runtime.session import zenoh_config
from exo_ul8 import SAGITTAL_M, SENSORS, keys
from exo_ul8.config import load_config
from exo_ul8.errors import DecodeError
from exo_ul8.messages import EStop, JointReference, MirrorTarget, SensorSample
from exo_ul8.model import ArmModel
from exo_ul8.protocol import start_posture
from services.mirror.report import compute_mirror_report, load_mirror_recording
from tests.e2e.helpers import ReferenceWatch

pytestmark = pytest.mark.slow

LEADER, FOLLOWER = "left", "right"


# ------------------------------------------------------------------------------------------- whole session
@pytest.fixture(scope="module")
def session(tmp_path_factory):
    out = tmp_path_factory.mktemp("mirror")
    cmd = [sys.executable, "-m", "exo_runtime.cli", "mirror", "--leader", LEADER, "--targets", "3", "--speed", "0",
           "--out", str(out), "--id", "e2e"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    d = out / "e2e"
    cfg = load_config(d / "mirror_config.toml").arm(FOLLOWER)
    refs = {m.seq: m for _t, m, _l in iter_decoded(d / "mirror.mcap", [keys.reference(FOLLOWER)])}
    ref_log = {m.seq: lt for _t, m, lt in iter_decoded(d / "mirror.mcap", [keys.reference(FOLLOWER)])}
    sensors = {a: {m.seq: m for _t, m, _l in iter_decoded(d / "mirror.mcap", [keys.sensors(a)])}
               for a in (LEADER, FOLLOWER)}
    statuses = [(lt, m) for _t, m, lt in iter_decoded(d / "mirror.mcap", [keys.status(FOLLOWER, "reference")])]
    # the engagement that stood: the session holds and re-arms one that the follower's sensor_io refused
    # (Status repeats every second: an engagement is a change to mirror_engaged)
    engaged = [lt for (lt, st), (_l0, prev) in zip(statuses[1:], statuses[:-1], strict=True)
               if st.code == "mirror_engaged" and prev.code != "mirror_engaged"]
    assert engaged, "the follower never reported mirror_engaged"
    engaged_seq = min(s for s, lt in ref_log.items() if lt >= engaged[-1])
    return d, cfg, refs, sensors, statuses, engaged_seq


def test_leader_visited_three_targets_and_the_follower_mirrored_them(session):
    d, _cfg, refs, _sensors, _st, _eng = session
    moves = json.loads((d / "moves.json").read_text())
    assert {m["target"] for m in moves if m["phase"] == "reach"} >= {1, 2, 3}
    assert all(m["touched"] for m in moves), moves
    assert sum(r.mode == "mirror" for r in refs.values()) > 2000  # > 20 s of mirroring at 100 Hz


def test_follower_tip_tracks_the_mirrored_leader_tip_within_1cm_rms(session):
    d, _cfg, refs, sensors, _st, engaged_seq = session
    # independent of the report: sample k of both arms has the same sample time in the simulation
    models = {a: ArmModel.load(a) for a in (LEADER, FOLLOWER)}
    seqs = [s for s, r in sorted(refs.items()) if s >= engaged_seq and r.mode == "mirror"
            and s in sensors[LEADER] and s in sensors[FOLLOWER]]
    assert len(seqs) > 2000
    err = np.array([np.linalg.norm(SAGITTAL_M @ models[FOLLOWER].tip_position(sensors[FOLLOWER][s].q)
                                   - models[LEADER].tip_position(sensors[LEADER][s].q)) for s in seqs])
    assert math.sqrt(float(np.mean(err**2))) < 0.01
    rep = compute_mirror_report(load_mirror_recording(d / "mirror.mcap"))
    assert rep["tracking"]["tip_rms_mm"] < 10.0
    assert rep["cycles"]["tracking_samples"] > 2000


def test_no_follower_limit_is_ever_exceeded(session):
    _d, cfg, refs, _s, _st, _eng = session
    q_min, q_max = cfg["limits.q_min"], cfg["limits.q_max"]
    dq_max, dv = cfg["limits.dq_max"], cfg["limits.ddq_max"] * cfg.dt
    seqs = sorted(refs)
    assert seqs == list(range(seqs[0], seqs[-1] + 1)), "a follower cycle without a reference"
    for s in seqs:
        r = refs[s]
        assert np.all(r.q_ref >= q_min) and np.all(r.q_ref <= q_max), s
        assert np.all(np.abs(r.dq_ref) <= dq_max + 1e-12), s
        prev = refs.get(s - 1)
        if prev is not None and r.mode != "hold" and prev.mode != "hold":  # a hold brakes at once, by design
            assert np.all(np.abs(r.dq_ref - prev.dq_ref) <= dv + 1e-9), s


def test_follower_never_moves_faster_than_its_velocity_limit_at_engagement(session):
    _d, cfg, refs, sensors, statuses, _eng = session
    first = min(s for s, r in refs.items() if r.mode == "mirror")
    t_first_log = next(lt for lt, st in statuses if st.code == "mirror_engaging")
    engaged_log = next(lt for lt, st in statuses if st.code == "mirror_engaged" and lt >= t_first_log)
    assert engaged_log > t_first_log
    dq_max = cfg["limits.dq_max"]
    ramp = [s for s in sorted(refs) if first <= s <= first + 300]  # covers the ramp (~0.3 s) with margin
    start_gap = np.abs(refs[first].q_ref - refs[first + 100].q_ref).max()
    assert start_gap > 0.1, "the engagement was a real ramp"
    peak_ref = max(float((np.abs(refs[s].dq_ref) / dq_max).max()) for s in ramp)
    peak_meas = max(float((np.abs(sensors[FOLLOWER][s].dq) / dq_max).max()) for s in ramp if s in sensors[FOLLOWER])
    assert peak_ref <= 1.0 + 1e-12 and peak_meas <= 1.0 + 1e-9
    assert peak_ref > 0.9  # it did move at (nearly) full allowed speed: the limiter, not luck


def test_report_has_finite_numbers_and_its_figures(session):
    d, *_ = session
    rep = json.loads((d / "mirror_report.json").read_text())
    assert "NaN" not in json.dumps(rep) and rep["limits"]["all_ok"]
    assert rep["latency_ms"]["n"] > 2000 and rep["engagement"]["by_status"]
    for f in ("mirror_report.md", "mirror_tracking.png", "mirror_tips_frontal.png", "mirror_latency.png"):
        assert (d / f).stat().st_size > 1000, f


# ------------------------------------------------------------------------------------------- faults
class TwoArms(ReferenceWatch):
    """Plays sensor_io for both arms: per cycle the leader's sample, its MirrorTarget, then the follower's
    sample and its reference; the follower's 'drive' follows q_ref exactly."""

    def __init__(self, s: zenoh.Session, dt_s: float = 0.01):
        super().__init__(s, FOLLOWER)
        self.s, self.dt_ns = s, int(dt_s * 1e9)
        self.pubs = {a: s.declare_publisher(keys.sensors(a)) for a in (LEADER, FOLLOWER)}
        self.estop_pub = s.declare_publisher(keys.ESTOP)
        self.targets: dict[int, MirrorTarget] = {}
        self.q = {a: start_posture(a).copy() for a in (LEADER, FOLLOWER)}
        self.seq = 0
        self._subs.append(s.declare_subscriber(keys.mirror(FOLLOWER), self._on_target))

    def _on_target(self, sample) -> None:
        try:
            m = MirrorTarget.decode(sample.payload.to_bytes())
        except DecodeError:
            return
        with self.cond:
            self.targets[m.seq] = m
            self.cond.notify_all()

    def _put(self, arm: str, seq: int) -> None:
        msg = SensorSample(arm=arm, seq=seq, t_ns=seq * self.dt_ns, q=self.q[arm].copy(), dq=np.zeros(7),
                           wrench={x: np.zeros(6) for x in SENSORS}, flags={x: 0 for x in SENSORS})
        self.pubs[arm].put(msg.encode())

    def cycle(self) -> JointReference:
        k = self.seq
        self._put(LEADER, k)
        assert self.wait(lambda: k in self.targets), f"no MirrorTarget for seq {k}"
        self._put(FOLLOWER, k)
        assert self.wait(lambda: k in self.refs), f"no follower reference for seq {k}"
        self.seq += 1
        r = self.refs[k]
        self.q[FOLLOWER] = r.q_ref.copy()
        return r

    def engage(self, max_cycles: int = 300) -> JointReference:
        # the re-arm is refused while the follower's reference has no fresh mirror target yet (it comes
        # from the mirror process by another route than the one this session saw it on): re-send it
        # every 20 cycles until engaged (bounded), as an operator would
        for k in range(max_cycles):
            if k % 20 == 0:
                self.estop_pub.put(EStop(arm=FOLLOWER, seq=1 + k, t_ns=0, engaged=False, source="test").encode())
            r = self.cycle()
            st = self.status.get("reference")
            if r.mode == "mirror" and st is not None and st.code == "mirror_engaged":
                return r
        raise AssertionError(f"follower did not engage: {self.status.get('reference')}")

    def close(self) -> None:
        super().close()
        for x in [*self.pubs.values(), self.estop_pub]:
            x.undeclare()


@pytest.fixture
def fake(tmp_path):
    cfg = tmp_path / "mirror.toml"
    cfg.write_text(f'[mirror]\nleader = "{LEADER}"\n\n[{FOLLOWER}.reference]\nmode = "mirror"\n')
    with LocalStack(tmp_path / "logs") as st:
        for name in ("estimator", "reference", "mirror"):
            st.spawn(name, f"services.{name}", ["--arm", "both", "--config", str(cfg)])
        s = zenoh.open(zenoh_config(mode="peer", connect=[st.endpoint]))
        try:
            wait_services(s, [LEADER, FOLLOWER], ("estimator", "reference", "mirror"), timeout_s=60)
            io = TwoArms(s)
            yield st, io, s, load_config(cfg).arm(FOLLOWER)
            io.close()
        finally:
            s.close()


def test_mirror_killed_mid_session_follower_holds_within_stale_cycles(fake):
    st, io, s, cfg = fake
    io.engage()
    for k in range(40):  # the leader moves; the follower mirrors it
        io.q[LEADER] = start_posture(LEADER) + 0.002 * k
        assert io.cycle().mode == "mirror"
    st.terminate("mirror", sig=9)
    last = max(io.targets)
    stale = cfg["watchdog.stale_cycles"]
    # the follower's cycles go on; a cycle waiting for the leader runs when the next sample comes
    for k in range(io.seq, io.seq + stale + 4):
        io._put(LEADER, k)
        io._put(FOLLOWER, k)
        assert io.wait(lambda k=k: k - 1 in io.refs), f"no follower reference for seq {k - 1}"
    modes = {q: r.mode for q, r in io.refs.items() if q > last}
    first_hold = min(q for q, m in modes.items() if m == "hold")
    # cycle last+1 still uses the target of last (within 1.5 periods), then at most stale_cycles misses
    assert first_hold <= last + 1 + stale, modes
    assert all(modes[q] == "mirror" for q in range(last + 1, first_hold))
    assert io.wait(lambda: io.status["reference"].code == "stale_mirror")
    assert io.status["reference"].state == "hold"


def _garbage() -> list[bytes]:
    good = MirrorTarget(arm=FOLLOWER, seq=10**9, t_ns=0, source_arm=LEADER).to_dict()
    return [b"", b"\xc1\xff", msgpack.packb([1, 2]), msgpack.packb({"v": 99}),
            msgpack.packb(dict(good, v=2)), msgpack.packb(dict(good, q=[math.nan] * 7)),
            msgpack.packb(dict(good, q=[0.1] * 6)), msgpack.packb(dict(good, clipped=[1] * 7)),
            msgpack.packb(dict(good, arm=LEADER)),  # a target for the wrong arm
            msgpack.packb(dict(good, source_arm=FOLLOWER, q=[1.0] * 7))]  # not from the leader


def test_malformed_payloads_on_the_followers_mirror_key_change_nothing(fake):
    st, io, s, _cfg = fake
    io.engage()
    for _ in range(60):  # settle exactly on the (static) mirrored pose
        r = io.cycle()
    hold_q = r.q_ref.copy()
    np.testing.assert_allclose(hold_q, io.targets[r.seq].q, atol=1e-9)
    pub = s.declare_publisher(keys.mirror(FOLLOWER))
    garbage = _garbage()
    for payload in garbage:
        pub.put(payload)
        r = io.cycle()
        assert r.mode == "mirror"
        np.testing.assert_allclose(r.q_ref, hold_q, atol=1e-9)
        np.testing.assert_allclose(r.dq_ref, 0.0, atol=1e-9)
    pub.undeclare()
    assert io.wait(lambda: io.status["reference"].counters.get("rejected", 0) >= len(garbage))
    assert io.status["reference"].state == "ok" and st.check_alive() == []
    # and mirroring still works: the leader moves, the follower follows
    io.q[LEADER] = start_posture(LEADER) + 0.05
    for _ in range(40):
        r = io.cycle()
    assert r.mode == "mirror" and np.abs(r.q_ref - hold_q).max() > 0.04
