"""Live config over Zenoh (``exo/{arm}/{service}/config``), with the estimator and reference as
separate processes and the test playing sensor_io: a change takes effect at the next cycle, bumpless
(q_ref continues, within dq_max·Δt), exactly as the offline reference core predicts with the change
applied at that cycle; an invalid change is refused, names the key and changes nothing; and
``exo config get|set`` does the same from the command line.

The prediction: the reference core is pure (services/reference/core.py), so the test re-runs it on
the live Γ̂ (the estimator's ``exo/right/torque``) and the poses it sent, arming at the first
admittance cycle and applying the change before the first cycle after the change's reply, and
compares every q_ref and dq_ref with what the service published.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field

import msgpack
import numpy as np
import pytest
import zenoh

from exo_runtime.config_client import query_config
from exo_runtime.discovery import wait_services
from exo_runtime.launcher import LocalStack
from exo_runtime.session import zenoh_config
from exo_ul8 import keys
from exo_ul8.config import ArmConfig, load_config
from exo_ul8.errors import DecodeError, ExoError
from exo_ul8.messages import JointReference, TorqueEstimate
from services.reference.core import ReferenceGenerator
from tests.e2e.helpers import FakeSensorIO

pytestmark = pytest.mark.slow

ARM = "right"
CONFIG = "deploy/config/default.toml"
PUSH = [0.0, 0.0, 6.0, 0.0, 0.0, 0.0]  # a handle force that moves the arm (N)
EXACT = {"rtol": 0.0, "atol": 1e-12}


class Torques:
    """Γ̂ of every seq, as the estimator published it."""

    def __init__(self, session: zenoh.Session):
        self.by_seq: dict[int, TorqueEstimate] = {}
        self.cond = threading.Condition()
        self.sub = session.declare_subscriber(keys.torque(ARM), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        try:
            t = TorqueEstimate.decode(sample.payload.to_bytes())
        except DecodeError:
            return
        with self.cond:
            self.by_seq[t.seq] = t
            self.cond.notify_all()

    def get(self, seqs: list[int]) -> dict[int, TorqueEstimate]:
        with self.cond:
            assert self.cond.wait_for(lambda: all(s in self.by_seq for s in seqs), timeout=5.0)
            return {s: self.by_seq[s] for s in seqs}


@dataclass
class Run:
    """Cycles played since arming: (seq, pose sent, reference received)."""

    cycles: list[tuple[int, np.ndarray, JointReference]] = field(default_factory=list)

    def play(self, io: FakeSensorIO, n: int, wrench=PUSH) -> None:
        for _ in range(n):
            seq, q = io.seq, io.q.copy()
            ref = io.cycle(wrench_handle=wrench)
            assert ref is not None, f"no reference for seq {seq}"
            assert ref.mode == "admittance", (seq, ref.mode)
            self.cycles.append((seq, q, ref))

    @property
    def next_seq(self) -> int:
        return self.cycles[-1][0] + 1


@pytest.fixture(scope="module")
def stack(tmp_path_factory) -> Iterator[tuple[LocalStack, FakeSensorIO, zenoh.Session]]:
    """estimator + reference for the right arm as processes on the launcher's router (one stack for
    this module: the tests read the config they start from, so their order does not matter)."""
    with LocalStack(tmp_path_factory.mktemp("live-config") / "logs") as st:
        for name in ("estimator", "reference"):
            st.spawn(name, f"services.{name}", ["--arm", ARM, "--config", CONFIG])
        s = zenoh.open(zenoh_config(mode="peer", connect=[st.endpoint]))
        try:
            wait_services(s, [ARM], ("estimator", "reference"), timeout_s=60)
            io = FakeSensorIO(s, ARM)
            yield st, io, s
            io.close()
        finally:
            s.close()


def arm(io: FakeSensorIO) -> Run:
    """Hold, then arm afresh (arming an armed reference changes nothing, so the offline core could
    not know its state): the run starts at the first admittance cycle."""
    io.estop(True)
    for _ in range(20):
        ref = io.cycle()
        if ref is not None and ref.mode == "hold":
            break
    else:
        raise AssertionError("reference did not hold")
    first = None
    io.estop(False)
    for _ in range(200):
        seq, q = io.seq, io.q.copy()
        ref = io.cycle()
        if ref is not None and ref.mode == "admittance":
            first = (seq, q, ref)
            break
    assert first is not None, "reference did not arm"
    return Run([first])


def live_arm_config(session: zenoh.Session) -> ArmConfig:
    """The reference service's effective config as an ArmConfig (validated like a TOML)."""
    return load_config(CONFIG).arm(ARM).with_changes(query_config(session, ARM, "reference"))


def predict(cfg0: ArmConfig, run: Run, torques: Torques, change_at: int | None = None,
            cfg1: ArmConfig | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """(q_ref, dq_ref) of every cycle of ``run`` by the offline core: armed at the first cycle's pose,
    ``cfg1`` applied before the cycle ``change_at``."""
    core = ReferenceGenerator(cfg0)
    gammas = torques.get([seq for seq, _q, _r in run.cycles])
    core.arm(run.cycles[0][1])
    out = []
    for seq, q, _ref in run.cycles:
        if seq == change_at:
            core.apply_config(cfg1)
        q_ref, dq_ref, _limited, mode = core.step(gammas[seq].gamma, q)
        assert mode == "admittance"
        out.append((q_ref, dq_ref))
    return out


def assert_bumpless(run: Run, cfg: ArmConfig) -> None:
    dt = 1.0 / cfg["loop.rate_hz"]
    dq_max, ddq_max = np.asarray(cfg["limits.dq_max"]), np.asarray(cfg["limits.ddq_max"])
    for (s0, _q0, r0), (s1, _q1, r1) in zip(run.cycles, run.cycles[1:], strict=False):
        assert s1 == s0 + 1
        assert (np.abs(r1.q_ref - r0.q_ref) <= dq_max * dt + 1e-12).all(), (s1, r1.q_ref - r0.q_ref)
        assert (np.abs(r1.dq_ref - r0.dq_ref) <= ddq_max * dt + 1e-12).all(), (s1, r1.dq_ref - r0.dq_ref)


def _double_gain(cfg: ArmConfig) -> list[tuple[str, dict]]:
    """Twice the admittance gain of the live scheme (A: reference.pd.kp, B: reference.first_order.gain)."""
    key = "reference.pd.kp" if cfg["reference.scheme"] == "A" else "reference.first_order.gain"
    return [("reference", {key: (2 * cfg[key]).tolist()})]


CHANGES = {
    "gain": _double_gain,
    # scheme switch of both services, estimator first (as the trial runner does it)
    "scheme": lambda cfg: [(svc, {f"{svc}.scheme": "B" if cfg["reference.scheme"] == "A" else "A"})
                           for svc in ("estimator", "reference")],
}


@pytest.mark.parametrize("what", CHANGES)
def test_a_change_acts_from_the_next_cycle_without_a_jump(stack, what):
    _st, io, s = stack
    torques = Torques(s)
    try:
        cfg0 = live_arm_config(s)
        estimator_scheme = query_config(s, ARM, "estimator")["estimator"]["scheme"]
        run = arm(io)
        run.play(io, 40)  # moving
        changes = CHANGES[what](cfg0)
        for service, change in changes:
            new = query_config(s, ARM, service, change)  # the reply comes once the change is applied
            for dotted, value in change.items():
                node = new
                for part in dotted.split("."):
                    node = node[part]
                assert node == value, dotted
        change_at = run.next_seq
        run.play(io, 40)
        cfg1 = cfg0.with_changes({k: v for _svc, ch in changes for k, v in ch.items() if k.startswith("reference.")})

        expected = predict(cfg0, run, torques, change_at, cfg1)
        unchanged = predict(cfg0, run, torques)
        k = next(i for i, (seq, _q, _r) in enumerate(run.cycles) if seq == change_at)
        for i, (seq, _q, ref) in enumerate(run.cycles):
            np.testing.assert_allclose(ref.q_ref, expected[i][0], **EXACT, err_msg=f"q_ref of seq {seq}")
            np.testing.assert_allclose(ref.dq_ref, expected[i][1], **EXACT, err_msg=f"dq_ref of seq {seq}")
            assert ref.scheme == (cfg1 if i >= k else cfg0)["reference.scheme"], seq
        # the change acts at the first cycle after its reply, not later: already that cycle's velocity
        # differs from what the old config would have commanded; its q_ref continues the previous one
        assert np.abs(run.cycles[k][2].dq_ref - unchanged[k][1]).max() > 1e-6
        np.testing.assert_allclose(run.cycles[k][2].q_ref, unchanged[k][0], **EXACT)
        assert_bumpless(run, cfg1)
        if what == "scheme":
            t = torques.get([change_at - 1, change_at])
            assert (t[change_at - 1].scheme, t[change_at].scheme) == (estimator_scheme, cfg1["reference.scheme"])
    finally:
        torques.sub.undeclare()


def test_a_live_change_of_scheme_b_model_keeps_the_arm_armed(stack):
    """estimator.kalman.model paper -> per_cuff -> wrench -> paper while scheme B is published and the arm moves:
    the estimator starts a new filter (no new run), every cycle stays in admittance, a torque is
    published for every seq, and the reference follows exactly those torques."""
    _st, io, s = stack
    torques = Torques(s)
    before = query_config(s, ARM, "estimator")["estimator"]
    try:
        cfg0 = live_arm_config(s)
        run = arm(io)
        query_config(s, ARM, "estimator", {"estimator.scheme": "B"})
        run.play(io, 30)
        for model in ("per_cuff", "wrench", "paper"):
            new = query_config(s, ARM, "estimator", {"estimator.kalman.model": model})
            assert new["estimator"]["kalman"]["model"] == model
            run.play(io, 30)  # asserts admittance (armed) every cycle
        seqs = [seq for seq, _q, _r in run.cycles]
        got = torques.get(seqs)
        assert all(np.isfinite(got[q].gamma).all() for q in seqs)
        expected = predict(cfg0, run, torques)
        for i, (seq, _q, ref) in enumerate(run.cycles):
            np.testing.assert_allclose(ref.q_ref, expected[i][0], **EXACT, err_msg=f"q_ref of seq {seq}")
    finally:
        torques.sub.undeclare()
        query_config(s, ARM, "estimator", {"estimator.scheme": before["scheme"],
                                           "estimator.kalman.model": before["kalman"]["model"]})


def raw_change(session: zenoh.Session, service: str, payload: bytes) -> dict:
    replies = [r.ok for r in session.get(keys.config_set(ARM, service), payload=payload, timeout=5.0)
               if r.ok is not None]
    assert len(replies) == 1, f"{service}: {len(replies)} replies"
    assert str(replies[0].key_expr) == keys.config_set(ARM, service)
    return msgpack.unpackb(replies[0].payload.to_bytes(), raw=False)


def packed(change: dict) -> bytes:
    return msgpack.packb(change, use_bin_type=True)


def test_invalid_changes_are_refused_naming_the_key_and_change_nothing(stack):
    _st, io, s = stack
    torques = Torques(s)
    try:
        cfg0 = live_arm_config(s)
        run = arm(io)
        run.play(io, 20)
        q_ref = run.cycles[-1][2].q_ref + run.cycles[-1][2].dq_ref / cfg0["loop.rate_hz"]  # the next q_ref
        q_min, q_max = np.asarray(cfg0["limits.q_min"]), np.asarray(cfg0["limits.q_max"])
        j = int(np.argmax(q_ref - q_min))
        below = q_max.copy()
        below[j] = (q_min[j] + q_ref[j]) / 2  # a valid range, but the arm's reference lies above it
        kp = cfg0["reference.pd.kp"].tolist()
        cases = [
            ("reference", packed({"reference.pd.kp": [0.1, 0.2, 0.3]}), "reference.pd.kp"),  # wrong length
            ("reference", packed({"reference.pd.gain": 1.0}), "reference.pd.gain"),  # unknown key
            ("reference", packed({"reference.pd.kp": [1000.0] * 7}), "reference.pd.kp"),  # out of range
            ("reference", packed({"reference.scheme": "C"}), "reference.scheme"),  # not a choice
            ("reference", packed({"reference.pd": {"kp": [float("nan")] * 7}}), "reference.pd.kp"),  # non-finite
            ("reference", packed({"estimator.scheme": "B"}), "estimator.scheme"),  # another service's key
            ("estimator", packed({"reference.pd.kp": kp}), "reference.pd.kp"),  # another service's key
            ("estimator", packed({"estimator.kalman.q": [-1.0] * 7}), "estimator.kalman.q"),  # out of range
            ("estimator", packed({"estimator.kalman.model": "cuffs"}), "estimator.kalman.model"),  # not a choice
            ("estimator", packed({"estimator.kalman.q_handle": [1.0] * 6}), "estimator.kalman.q_handle"),  # length
            ("estimator", packed({"estimator.kalman.r_model": "sensor"}), "estimator.kalman.r_model"),  # needs per_cuff
            # atomic: a valid key beside an invalid one is not applied either
            ("reference", packed({"reference.pd.filter_hz": 2.0, "reference.pd.kd": [-1.0] * 7}), "reference.pd.kd"),
            ("reference", packed({"limits.q_max": below.tolist()}), "limits.q_max"),  # the reference is outside
            ("reference", packed([1, 2, 3]), None),  # not a map
            ("reference", b"\xc1", None),  # not msgpack
        ]
        before = {svc: query_config(s, ARM, svc) for svc in ("estimator", "reference")}
        for service, payload, key in cases:
            body = raw_change(s, service, payload)
            assert body["ok"] is False and "config" not in body, (service, payload, body)
            if key is not None:
                assert f"'{key}'" in body["error"], (key, body["error"])
            assert {svc: query_config(s, ARM, svc) for svc in before} == before, (service, payload)
        run.play(io, 20)  # still armed, still moving as if nothing had been asked
        expected = predict(cfg0, run, torques)
        for i, (seq, _q, ref) in enumerate(run.cycles):
            np.testing.assert_allclose(ref.q_ref, expected[i][0], **EXACT, err_msg=f"q_ref of seq {seq}")
            np.testing.assert_allclose(ref.dq_ref, expected[i][1], **EXACT, err_msg=f"dq_ref of seq {seq}")
    finally:
        torques.sub.undeclare()


def exo_config(endpoint: str, *argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "exo_runtime.cli", "config", *argv, "--connect", endpoint],
                          capture_output=True, text=True, timeout=60)


def test_exo_config_get_and_set_on_the_live_stack(stack):
    st, io, s = stack
    kd = query_config(s, ARM, "reference")["reference"]["pd"]["kd"]
    got = exo_config(st.endpoint, "get", ARM, "reference", "reference.pd.kd")
    assert got.returncode == 0, got.stderr[-2000:]
    assert json.loads(got.stdout) == kd

    new = [round(x * 1.5, 6) for x in kd]
    done = exo_config(st.endpoint, "set", ARM, "reference", "reference.pd.kd", json.dumps(new))
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.dumps(new) in done.stdout  # the effective value, from the service's reply
    assert query_config(s, ARM, "reference")["reference"]["pd"]["kd"] == new

    bad = exo_config(st.endpoint, "set", ARM, "reference", "reference.pd.kd", "[1, 2]")
    assert bad.returncode == 2 and "'reference.pd.kd'" in bad.stderr, bad.stderr[-2000:]
    other = exo_config(st.endpoint, "set", ARM, "reference", "estimator.scheme", "B")
    assert other.returncode == 2 and "'estimator.scheme'" in other.stderr, other.stderr[-2000:]
    assert query_config(s, ARM, "reference")["reference"]["pd"]["kd"] == new
    assert query_config(s, ARM, "estimator")["estimator"]["scheme"] in ("A", "B")

    whole = exo_config(st.endpoint, "get", ARM, "estimator")
    assert whole.returncode == 0, whole.stderr[-2000:]
    assert json.loads(whole.stdout) == query_config(s, ARM, "estimator")
    missing = exo_config(st.endpoint, "get", ARM, "reference", "reference.pd.nothing")
    assert missing.returncode == 2 and "reference.pd.nothing" in missing.stderr
    with pytest.raises(ExoError, match="reference.pd.kd"):
        query_config(s, ARM, "reference", {"reference.pd.kd": [1.0]})
    assert st.check_alive() == []
