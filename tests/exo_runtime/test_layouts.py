"""Both layouts on real Zenoh sessions in this process: the estimator and the reference each on its own
host (the separate layout: two sessions, torque over the network) and both on one host (the composed
layout: torque delivered directly), fed the same closed-loop simulated trial, give bit-identical
torques and references (payload bytes, seq by seq)."""

from __future__ import annotations

import argparse
import threading

import pytest
import zenoh

from exo_runtime.host import Host
from exo_sim import SimArm
from exo_ul8 import keys
from exo_ul8.config import load_config
from exo_ul8.messages import JointReference
from exo_ul8.protocol import start_posture
from services.estimator.component import EstimatorComponent
from services.reference.component import ReferenceComponent
from tests.exo_runtime.layout_driver import SimDriver, assert_bit_identical

ARMS = ["right"]
CYCLES = 400


def _run(session_factory, dep, groups: list[list[type]]) -> tuple[dict, dict]:
    hosts = []
    driver = None
    try:
        for classes in groups:
            h = Host(session_factory())
            for c in classes:
                h.add(c, dep, ARMS, argparse.Namespace())
            h.ready()
            h.start()
            hosts.append(h)
        driver = SimDriver(session_factory("client"), ARMS, dep)  # one link: re-arm and samples in order
        driver.wait_alive()
        modes = driver.run(CYCLES)
        return driver.payloads, modes
    finally:
        if driver is not None:
            driver.close()
        for h in hosts:
            h.close()


@pytest.fixture(scope="module")
def dep():
    return load_config("deploy/config/default.toml")


def test_separate_and_composed_give_bit_identical_torques_and_references(session_factory, dep):
    # The re-arm (an EStop on its own key) races the sensor samples through the router: under load it
    # has been seen to land up to 3 cycles late, in either layout, and on a machine loaded past its cores
    # a late cycle can trip a hold in one run and not the other. What is compared here is the
    # computation, so a pair whose modes differ is run again (bounded); a difference that persists fails.
    for _attempt in range(4):
        separate, modes_s = _run(session_factory, dep, [[EstimatorComponent], [ReferenceComponent]])
        composed, modes_c = _run(session_factory, dep, [[EstimatorComponent, ReferenceComponent]])
        if modes_s == modes_c:
            break
    for a in ARMS:  # name the first cycle where the layouts part (a failure must be diagnosable)
        diff = [k for k, (x, y) in enumerate(zip(modes_s[a], modes_c[a], strict=True)) if x != y]
        assert not diff, f"{a}: modes differ from cycle {diff[0]}: separate {modes_s[a][diff[0]:diff[0] + 3]}, " \
                         f"composed {modes_c[a][diff[0]:diff[0] + 3]} ({len(diff)} cycles differ)"
    n = assert_bit_identical(separate, composed)
    assert n == 2 * CYCLES * len(ARMS)
    for a in ARMS:
        admittance = modes_c[a].count("admittance")
        assert admittance >= CYCLES - 40, f"{a}: only {admittance} of {CYCLES} cycles in admittance"
        assert len(separate[keys.torque(a)]) == CYCLES


def test_composed_process_subscribes_on_zenoh_only_what_it_does_not_write(session_factory, dep):
    h = Host(session_factory())
    try:
        h.add(EstimatorComponent, dep, ARMS, argparse.Namespace())
        h.add(ReferenceComponent, dep, ARMS, argparse.Namespace())
        h.ready()
        on_zenoh = {k for k, s in h._subs.items() if s.zsub is not None}
        assert keys.torque("right") not in on_zenoh
        assert {keys.sensors("right"), keys.mirror("right"), keys.ESTOP} <= on_zenoh
        assert isinstance(h.session, zenoh.Session)
    finally:
        h.close()


def test_composed_reference_sees_a_sample_before_the_torque_that_answers_it(session_factory, dep):
    # In one process the estimator hands its torque to the reference in the same call; the sample must
    # reach the reference first. Otherwise a torque answering the first sample (seq 500) looks like it
    # answers no sample seen, and after a sensor_io restart (new run, seq from 0) the torque's seq going
    # back is blamed on the estimator ("torque_sequence") instead of "sensor_io_restart".
    h = Host(session_factory())
    s = session_factory("client")
    got: dict[tuple[int, int], JointReference] = {}
    cond = threading.Condition()

    def on_ref(sample):
        r = JointReference.decode(sample.payload.to_bytes())
        with cond:
            got[(r.run, r.seq)] = r
            cond.notify_all()

    sub = s.declare_subscriber(keys.reference("right"), on_ref)
    pub = s.declare_publisher(keys.sensors("right"), priority=zenoh.Priority.REAL_TIME,
                              congestion_control=zenoh.CongestionControl.BLOCK)
    try:
        h.add(EstimatorComponent, dep, ARMS, argparse.Namespace())
        h.add(ReferenceComponent, dep, ARMS, argparse.Namespace())
        h.ready()
        h.start()
        SimDriver(s, ARMS, dep).wait_alive()
        sim = SimArm("right", dep.arm("right"), subject="S1", seed=3)
        sim.reset(start_posture("right"))
        ref = h.components["reference"].component.arms["right"]
        before = None
        for run, seqs in ((11, range(500, 520)), (22, range(0, 20))):
            for k in seqs:
                m = sim.sample(k)
                m.run = run
                pub.put(m.encode())
                with cond:  # every sample is answered (bounded wait), in hold: not armed
                    assert cond.wait_for(lambda k=k, run=run: any(key[1] == k for key in got), timeout=20.0)
                sim.step(sim.q.copy(), sim.dq * 0.0, True)
            if before is None:
                before = dict(ref.counters)
        assert before.get("refused_torque", 0) == 0, before
        assert ref.counters.get("refused_torque", 0) == 0, dict(ref.counters)
        assert ref.counters["stream:new_run"] == 1  # the restart is seen as sensor_io's (sensor_io_restart)
        assert ref.counters.get("stream:seq_jump", 0) == 0, dict(ref.counters)
    finally:
        sub.undeclare()
        pub.undeclare()
        s.close()
        h.close()
