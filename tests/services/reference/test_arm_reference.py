"""The reference service's join/watchdog/hold logic (ArmReference) without Zenoh."""

from collections import Counter

import numpy as np
import pytest

from exo_ul8.config import load_config
from exo_ul8.messages import EStop, SensorSample, TorqueEstimate
from exo_ul8.protocol import start_posture
from services.reference.core.arm import ArmReference


def _rig():
    out = []
    ref = ArmReference("right", load_config().arm("right"), out.append, lambda *a: None, Counter())
    q = start_posture("right")
    return ref, out, q


def test_rearm_after_the_estimator_returns_even_if_torques_arrive_after_their_samples():
    ref, out, q = _rig()
    seq = 0

    def cycle(with_torque: bool, torque_first: bool = False):
        nonlocal seq
        s = SensorSample(arm="right", seq=seq, t_ns=seq * 10_000_000, q=q)
        t = TorqueEstimate(arm="right", seq=seq, t_ns=s.t_ns)
        if with_torque and torque_first:
            ref.on_torque(t)
        ref.on_sensors(s)
        if with_torque and not torque_first:
            ref.on_torque(t)
        seq += 1
        return out[-1] if out and out[-1].seq == seq - 1 else None

    ref.on_estop(EStop(arm="right", seq=0, t_ns=0, engaged=False))
    for _ in range(5):
        cycle(True, torque_first=True)
    assert out[-1].mode == "admittance"
    for _ in range(8):  # estimator gone: the watchdog holds
        cycle(False)
    assert out[-1].mode == "hold" and ref.hold_code == "stale_torque"
    for _ in range(3):  # it is back, its torques arriving after their samples (the usual order)
        cycle(True)
    ref.on_estop(EStop(arm="right", seq=0, t_ns=0, engaged=False))
    modes = [cycle(True) for _ in range(3)]
    assert modes[-1] is not None and modes[-1].mode == "admittance"
    assert np.isfinite(modes[-1].q_ref).all()


def test_a_rearm_request_on_a_held_arm_is_acknowledged_in_status_and_moves_nothing():
    states = []
    out = []
    ref = ArmReference("right", load_config().arm("right"), out.append, lambda *a: states.append(a[1:3]), Counter())
    q = start_posture("right")

    def cycle(seq: int):
        s = SensorSample(arm="right", seq=seq, t_ns=seq * 10_000_000, q=q)
        ref.on_torque(TorqueEstimate(arm="right", seq=seq, t_ns=s.t_ns))
        ref.on_sensors(s)
        return out[-1]

    assert cycle(0).mode == "hold"
    ref.on_estop(EStop(arm="right", seq=0, t_ns=0, engaged=False))
    assert states[-1] == ("hold", "arm_requested") and len(out) == 1  # acknowledged; no reference sent
    assert cycle(1).mode == "admittance" and states[-1] == ("ok", "armed")  # granted at the next cycle
    n = len(states)
    ref.on_estop(EStop(arm="right", seq=0, t_ns=0, engaged=False))  # a release while armed: Status stays ok
    assert len(states) == n and cycle(2).mode == "admittance"


def _status_rig():
    states, out = [], []
    ref = ArmReference("right", load_config().arm("right"), out.append, lambda *a: states.append(a[1:3]), Counter())
    q = start_posture("right")

    def cycle(seq: int, run: int = 7, t_ns: int | None = None):
        t = seq * 10_000_000 if t_ns is None else t_ns
        ref.on_torque(TorqueEstimate(arm="right", seq=seq, t_ns=t, run=3))
        ref.on_sensors(SensorSample(arm="right", seq=seq, t_ns=t, q=q, run=run))
        return out[-1]

    return ref, states, cycle


#: after five cycles of run 7 (seq 0-4, t_ns = seq x 10 ms): the samples that follow, as (seq, run, t_ns)
#: of the event and of the cycles after it (the same stream goes on)
EVENTS = {
    "sensor_io restarted": lambda k: (5 + k, 8, (5 + k) * 10_000_000),
    "seq far ahead": lambda k: (10**9 + k, 7, (5 + k) * 10_000_000),
    "seq behind": lambda k: (2, 7, 50_000_000) if k == 0 else (4 + k, 7, (4 + k) * 10_000_000),
    "time far ahead": lambda k: (5 + k, 7, 10**18 + k * 10_000_000),
}


@pytest.mark.parametrize("event", sorted(EVENTS))
def test_a_pending_rearm_does_not_arm_across_a_restart_or_a_jump(event):
    """A release acknowledged on a held arm (hold/arm_requested), then sensor_io restarts or one valid sample
    carries a seq or time far ahead or behind: the request is refused, the arm stays held on every later
    cycle of that stream, and only a new explicit release arms it."""
    ref, states, cycle = _status_rig()
    for k in range(5):
        assert cycle(k).mode == "hold"
    ref.on_estop(EStop(arm="right", seq=0, t_ns=0, engaged=False))
    assert states[-1] == ("hold", "arm_requested")
    stream = EVENTS[event]
    refs = [cycle(*stream(k)) for k in range(6)]
    assert all(r.mode == "hold" for r in refs) and states[-1] == ("hold", "arm_refused")
    ref.on_estop(EStop(arm="right", seq=0, t_ns=0, engaged=False))
    assert states[-1] == ("hold", "arm_requested")
    assert cycle(*stream(6)).mode == "admittance" and states[-1] == ("ok", "armed")
