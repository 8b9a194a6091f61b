"""The reference component on a host, fed directly by stand-in components of the same process (so every
cycle runs synchronously in the publishing call): a bug in its handler faults it, its last word is a
hold reference at the measured pose for the cycle it had not answered, and then it says nothing more;
the sensor_io component latches hold on every arm when one of its handlers has a bug; a re-arm request
that no cycle consumed in time expires; one arm's cycle stuck in its delivery does not hold up the other
arm's."""

from __future__ import annotations

import argparse
import threading
import time

import numpy as np
import pytest

from exo_runtime.host import Component, ComponentHost, Host
from exo_ul8 import keys
from exo_ul8.config import load_config
from exo_ul8.messages import Cue, EStop, JointReference, SensorSample, TorqueEstimate
from exo_ul8.protocol import start_posture, target_positions
from services.reference.component import ARM_REQUEST_TIMEOUT_S, ReferenceComponent
from services.sensor_io.component import SensorIOComponent

ARM = "right"


class FakeIO(Component):
    service = "sensor_io"

    def __init__(self, host: ComponentHost, dep, arms, args):
        super().__init__(host, dep, arms, args)
        self.refs: dict[int, JointReference] = {}
        self.out = host.writes(keys.sensors(ARM), SensorSample)
        host.reads(keys.reference(ARM), JointReference, lambda r: self.refs.__setitem__(r.seq, r), arm=ARM)


class FakeEstimator(Component):
    service = "estimator"

    def __init__(self, host: ComponentHost, dep, arms, args):
        super().__init__(host, dep, arms, args)
        self.out = host.writes(keys.torque(ARM), TorqueEstimate)


class FakeOperator(Component):
    service = "trial"

    def __init__(self, host: ComponentHost, dep, arms, args):
        super().__init__(host, dep, arms, args)
        self.estop = host.writes(keys.ESTOP, EStop)
        self.cue = host.writes(keys.CUE, Cue)


@pytest.fixture
def dep():
    return load_config("deploy/config/default.toml")


@pytest.fixture
def host(session_factory):
    h = Host(session_factory())
    yield h
    h.close()


def _cycle(io: FakeIO, est: FakeEstimator, k: int, q: np.ndarray) -> SensorSample:
    s = SensorSample(arm=ARM, seq=k, t_ns=k * 10_000_000, q=q.copy())
    io.out.put(s)  # the reference waits for the torque of this seq
    est.out.put(TorqueEstimate(arm=ARM, seq=k, t_ns=s.t_ns))
    return s


def test_a_bug_in_the_reference_holds_the_arm_at_once_and_silences_it(host, dep):
    ns = argparse.Namespace()
    io, est, op = (host.add(c, dep, [ARM], ns) for c in (FakeIO, FakeEstimator, FakeOperator))
    ref = host.add(ReferenceComponent, dep, [ARM], ns)
    host.ready(exclusive_wait_s=0.0)
    q = start_posture(ARM)
    op.estop.put(EStop(arm="both", seq=0, t_ns=0, engaged=False, source="test"))
    for k in range(5):
        _cycle(io, est, k, q)
    assert [io.refs[k].mode for k in range(5)] == ["admittance"] * 5

    def boom(*a, **kw):
        raise ZeroDivisionError("a bug in the generator")

    ref.arms[ARM].core.step = boom
    s5 = _cycle(io, est, 5, q + 0.01)
    ch = host.components["reference"]
    assert ch.faulted is not None and ch.faulted[0] == keys.torque(ARM)  # the join ran in the torque's handler
    assert ch.state[ARM][:2] == ("fault", "handler_error")
    assert ch.counters["handler_errors"] == 1 and ch.counters["fault_holds"] == 1
    last = io.refs[5]
    assert last.mode == "hold" and last.seq == 5
    np.testing.assert_array_equal(last.q_ref, s5.q)
    np.testing.assert_array_equal(last.dq_ref, np.zeros(7))
    # silent from then on, whatever comes: samples, torques, a re-arm
    op.estop.put(EStop(arm="both", seq=1, t_ns=0, engaged=False, source="test"))
    for k in (6, 7):
        _cycle(io, est, k, q)
    assert max(io.refs) == 5
    assert ch.counters["dropped_after_fault"] == 5
    ch.set_state(ARM, "ok", "armed", "")
    assert ch.state[ARM][0] == "fault"


def test_a_bug_in_a_sensor_io_handler_latches_hold_on_every_arm(host, dep):
    ns = argparse.Namespace(speed=0.0, backend="sim", replay_file=None, wait_for="")
    op = host.add(FakeOperator, dep, ["right", "left"], ns)
    sio = host.add(SensorIOComponent, dep, ["right", "left"], ns)
    host.ready(exclusive_wait_s=0.0)
    assert not any(lp.estop for lp in sio.loops.values())

    def boom(cue):
        raise KeyError("a bug in the cue handling")

    sio.loops["left"].on_cue = boom
    cue = Cue(arm="left", seq=1, t_ns=0, trial="t", scheme="A", phase="reach", target=1, from_target=0,
              duration_s=1.0, position=target_positions("left")[1].copy(), subject="S1")
    op.cue.put(cue)
    ch = host.components["sensor_io"]
    assert ch.faulted is not None and ch.faulted[0] == keys.CUE
    assert all(lp.estop for lp in sio.loops.values())  # both arms write hold from the next cycle
    op.estop.put(EStop(arm="both", seq=2, t_ns=0, engaged=False, source="test"))  # a re-arm does not reach it
    assert all(lp.estop for lp in sio.loops.values())
    assert {ch.state[a][:2] for a in ("right", "left")} == {("fault", "handler_error")}


def test_a_rearm_request_no_cycle_consumed_expires_and_a_later_first_sample_does_not_arm(host, dep):
    """A release while no sensor_io runs (or it is paused): after ARM_REQUEST_TIMEOUT_S of wall clock the
    request is forgotten (hold/arm_expired, counted); sensor_io's first samples then stay in hold; only a new
    release arms. Before the timeout the request stands."""
    ns = argparse.Namespace()
    io, est, op = (host.add(c, dep, [ARM], ns) for c in (FakeIO, FakeEstimator, FakeOperator))
    ref = host.add(ReferenceComponent, dep, [ARM], ns)
    host.ready(exclusive_wait_s=0.0)
    ch = host.components["reference"]
    q = start_posture(ARM)
    t_before = time.monotonic()
    op.estop.put(EStop(arm="both", seq=0, t_ns=0, engaged=False, source="test"))
    assert ch.state[ARM][:2] == ("hold", "arm_requested")
    ref.check_inputs(t_before + ARM_REQUEST_TIMEOUT_S / 2)  # not yet: the request was made after t_before
    assert ref.arms[ARM].arm_requested and ch.state[ARM][:2] == ("hold", "arm_requested")
    ref.check_inputs(time.monotonic() + ARM_REQUEST_TIMEOUT_S + 0.1)
    assert not ref.arms[ARM].arm_requested
    assert ch.state[ARM][:2] == ("hold", "arm_expired") and "release again" in ch.state[ARM][2]
    assert ch.counters["arm_requests_expired"] == 1
    for k in range(5):  # sensor_io comes up now: its first samples do not arm on the old release
        _cycle(io, est, k, q)
    assert [io.refs[k].mode for k in range(5)] == ["hold"] * 5
    op.estop.put(EStop(arm="both", seq=1, t_ns=0, engaged=False, source="test"))
    _cycle(io, est, 5, q)
    assert io.refs[5].mode == "admittance" and ch.state[ARM][:2] == ("ok", "armed")
    # a release while armed that no cycle consumes: forgotten, the arm stays as it is
    op.estop.put(EStop(arm="both", seq=2, t_ns=0, engaged=False, source="test"))
    ref.check_inputs(time.monotonic() + ARM_REQUEST_TIMEOUT_S + 0.1)  # (also past NO_INPUT_TIMEOUT_S)
    assert ch.counters["arm_requests_expired"] == 2 and ref.arms[ARM].core.state != "hold"
    assert ch.state[ARM][:2] == ("hold", "no_input")  # not arm_expired: the arm is armed, only idle
    _cycle(io, est, 6, q)
    assert io.refs[6].mode == "admittance" and ch.state[ARM][:2] == ("ok", "armed")


class TwoArmIO(Component):
    """sensor_io of both arms; the left arm's reference handler blocks until ``release`` is set (a slow
    consumer inside the left arm's reference cycle) and says so on ``entered``."""

    service = "sensor_io"

    def __init__(self, host: ComponentHost, dep, arms, args):
        super().__init__(host, dep, arms, args)
        self.refs: dict[str, dict[int, JointReference]] = {"right": {}, "left": {}}
        self.entered, self.release = threading.Event(), threading.Event()
        self.out = {a: host.writes(keys.sensors(a), SensorSample) for a in ("right", "left")}
        host.reads(keys.reference("right"), JointReference, lambda r: self.refs["right"].__setitem__(r.seq, r),
                   arm="right")
        host.reads(keys.reference("left"), JointReference, self._on_left, arm="left")

    def _on_left(self, r: JointReference) -> None:
        self.entered.set()
        self.release.wait(30.0)  # bounded: a broken test fails, it does not hang
        self.refs["left"][r.seq] = r


class TwoArmEstimator(Component):
    service = "estimator"

    def __init__(self, host: ComponentHost, dep, arms, args):
        super().__init__(host, dep, arms, args)
        self.out = {a: host.writes(keys.torque(a), TorqueEstimate) for a in ("right", "left")}


def test_one_arms_stuck_cycle_does_not_hold_up_the_other_arm(host, dep):
    """Each arm's reference runs under its own lock: while the left arm's cycle is inside its reference
    delivery (blocked there), the right arm's sample and torque produce the right arm's reference at once.
    Under one lock for both arms the right arm's cycle waited for the left's (stop 22: up to 4.2 ms)."""
    ns = argparse.Namespace()
    arms = ["right", "left"]
    io = host.add(TwoArmIO, dep, arms, ns)
    est = host.add(TwoArmEstimator, dep, arms, ns)
    host.add(ReferenceComponent, dep, arms, ns)
    host.ready(exclusive_wait_s=0.0)
    q = {a: start_posture(a) for a in arms}

    def cycle(arm: str, k: int) -> None:
        s = SensorSample(arm=arm, seq=k, t_ns=k * 10_000_000, q=q[arm].copy())
        io.out[arm].put(s)
        est.out[arm].put(TorqueEstimate(arm=arm, seq=k, t_ns=s.t_ns))

    left = threading.Thread(target=cycle, args=("left", 0), daemon=True)
    left.start()
    assert io.entered.wait(30.0), "the left arm's reference never reached its handler"
    right = threading.Thread(target=cycle, args=("right", 0), daemon=True)
    right.start()
    right.join(10.0)
    done_while_left_stuck = not right.is_alive() and 0 in io.refs["right"]
    io.release.set()
    left.join(30.0)
    right.join(30.0)
    assert done_while_left_stuck, "the right arm's cycle waited for the left arm's"
    assert io.refs["right"][0].mode == "hold" and io.refs["left"][0].mode == "hold"  # not armed: hold


def test_with_a_lock_per_arm_each_arm_holds_on_its_own_faults_and_rearms_only_on_its_own_release(host, dep):
    """Both arms served by one reference component (a lock each), armed. The right arm's sensor_io
    restarts (a new run, seq from 0): the right arm holds at once and stays held, cycle after cycle, while
    the left arm stays in admittance. Then one left sample far ahead in seq and time: the left arm holds.
    A release of the right arm alone re-arms only the right arm; the left stays held until its own
    release. A second of network outage on the left (no sample, then the wall-clock check): the left
    shows no_input, the right arm is unaffected."""
    ns = argparse.Namespace()
    arms = ["right", "left"]
    io = host.add(TwoArmIO, dep, arms, ns)
    io.release.set()  # no arm's delivery blocks in this test
    est = host.add(TwoArmEstimator, dep, arms, ns)
    op = host.add(FakeOperator, dep, arms, ns)
    ref = host.add(ReferenceComponent, dep, arms, ns)
    host.ready(exclusive_wait_s=0.0)
    ch = host.components["reference"]
    q = {a: start_posture(a) for a in arms}
    dt_ns = 10_000_000

    def cycle(arm: str, seq: int, t_ns: int, run: int | None = None) -> str:
        s = SensorSample(arm=arm, seq=seq, t_ns=t_ns, q=q[arm].copy())
        if run is None:
            io.out[arm].put(s)
        else:  # another sensor_io process: its own run id on the wire
            s.run = run
            io.out[arm].put_bytes(s.encode())
        est.out[arm].put(TorqueEstimate(arm=arm, seq=seq, t_ns=t_ns))
        return io.refs[arm][seq].mode

    op.estop.put(EStop(arm="both", seq=0, t_ns=0, engaged=False, source="test"))
    for k in range(5):
        assert cycle("right", k, k * dt_ns) == "admittance" and cycle("left", k, k * dt_ns) == "admittance"
    # the right arm's sensor_io restarts: a new run, seq from 0, the same clock
    io.refs["right"].clear()
    modes_right = [cycle("right", j, (5 + j) * dt_ns, run=0x5EED) for j in range(20)]
    modes_left = [cycle("left", k, k * dt_ns) for k in range(5, 25)]
    assert modes_right == ["hold"] * 20 and ch.state["right"][1] == "sensor_io_restart"
    assert modes_left == ["admittance"] * 20 and ch.state["left"][:2] == ("ok", "armed")
    # one valid left sample far ahead in seq and time: refused, and the left arm holds
    io.out["left"].put(SensorSample(arm="left", seq=10**9, t_ns=10**18, q=q["left"].copy()))
    assert [cycle("left", k, k * dt_ns) for k in range(25, 30)] == ["hold"] * 5
    assert ch.state["left"][:2] == ("hold", "sensors_sequence") and "ahead" in ch.state["left"][2]
    assert [cycle("right", j, (5 + j) * dt_ns, run=0x5EED) for j in range(20, 25)] == ["hold"] * 5
    # a release of the right arm alone: only the right arm moves again
    op.estop.put(EStop(arm="right", seq=1, t_ns=0, engaged=False, source="test"))
    assert [cycle("right", j, (5 + j) * dt_ns, run=0x5EED) for j in range(25, 30)] == ["admittance"] * 5
    assert [cycle("left", k, k * dt_ns) for k in range(30, 35)] == ["hold"] * 5
    op.estop.put(EStop(arm="left", seq=2, t_ns=0, engaged=False, source="test"))
    assert [cycle("left", k, k * dt_ns) for k in range(35, 40)] == ["admittance"] * 5
    # the left arm's samples stop for more than a second (network down): the wall-clock check shows it
    # (the right arm keeps running: its last input is renewed by the cycle just before the check)
    cycle("right", 30, 35 * dt_ns, run=0x5EED)
    ref._last_input["left"] -= 1.5
    ref.check_inputs(time.monotonic())
    assert ch.state["left"][:2] == ("hold", "no_input")
    assert ch.state["right"][:2] == ("ok", "armed")
    assert cycle("right", 31, 36 * dt_ns, run=0x5EED) == "admittance"

