"""sensor_io hosted with the control components (the launcher's ``composed-io`` / ``composed-all``):
one callback chain per cycle in sensor_io's own cycle thread, on real Zenoh sessions on loopback.

The boundary keeps its rules: every reference still goes through sensor_io's decode (a checked local
copy) and its guard, and a reference the chain produces later than the cycle's timeout counts as
missed, exactly as one arriving late over the network."""

from __future__ import annotations

import argparse
import threading
import time

import numpy as np
import zenoh

from exo_runtime.host import Host
from exo_ul8 import keys
from exo_ul8.config import load_config
from exo_ul8.messages import EStop, JointReference, SensorSample
from services.estimator.component import EstimatorComponent
from services.reference.component import ReferenceComponent
from services.sensor_io.component import ArmLoop, SensorIOComponent
from services.sensor_io.sim.backend import SimBackend

ARM = "right"
WAIT_S = 30.0


def _until(pred, timeout_s: float = WAIT_S) -> bool:
    """Poll a condition of another thread, bounded (retry until seen)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.005)
    return bool(pred())


def _start_chain(host: Host, dep, args: argparse.Namespace) -> ArmLoop:
    """sensor_io, the estimator and the reference of ARM hosted in ``host``, started; sensor_io's loop."""
    io = host.add(SensorIOComponent, dep, [ARM], args)
    host.add(EstimatorComponent, dep, [ARM], args)
    host.add(ReferenceComponent, dep, [ARM], args)
    host.ready()
    host.start()
    return io.loops[ARM]  # type: ignore[attr-defined]


def test_sensor_io_hosted_with_estimator_and_reference_closes_the_loop_in_its_cycle(session_factory):
    dep = load_config("deploy/config/default.toml")
    host = Host(session_factory())
    args = argparse.Namespace(backend="sim", speed=0.0, replay_file=None, wait_for="",
                              hosted=("sensor_io", "estimator", "reference"))
    observer = session_factory()
    seen: dict[str, dict[int, bytes]] = {"sensors": {}, "reference": {}}
    lock = threading.Lock()

    def on(kind: str, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        seq = (SensorSample if kind == "sensors" else JointReference).decode(payload).seq
        with lock:
            seen[kind][seq] = payload

    subs = [observer.declare_subscriber(keys.sensors(ARM), lambda s: on("sensors", s)),
            observer.declare_subscriber(keys.reference(ARM), lambda s: on("reference", s))]
    estop = observer.declare_publisher(keys.ESTOP)
    try:
        loop = _start_chain(host, dep, args)

        def admitting() -> list[int]:
            with lock:
                return [k for k, p in seen["reference"].items() if JointReference.decode(p).mode == "admittance"]

        # re-arm (the reference and sensor_io's guard) until the remote view shows admittance, bounded
        for _ in range(200):
            estop.put(EStop(arm=ARM, seq=0, t_ns=0, engaged=False, source="test").encode())
            if _until(lambda: bool(admitting()) and loop.guard.armed, 0.25):
                break
        assert admitting(), "no admittance reference seen"
        first = min(admitting())
        assert _until(lambda: len([k for k in admitting() if k > first]) >= 200)
        moved = _until(lambda: not loop.holding)
    finally:
        host.close()
        for s in subs:
            s.undeclare()
        estop.undeclare()
    # every reference the network sees answers a sample the network saw (seq and t_ns)
    with lock:
        refs = {k: JointReference.decode(p) for k, p in seen["reference"].items()}
        samples = {k: SensorSample.decode(p) for k, p in seen["sensors"].items()}
    for k, r in refs.items():
        assert k in samples and r.t_ns == samples[k].t_ns
    assert moved and loop.guard.armed, loop.guard.code  # sensor_io's guard took the references: the arm moved
    counters = {ch: dict(c.counters) for ch, c in host.components.items()}
    for ch, c in counters.items():
        assert not [k for k in c if k.startswith(("rejected", "handler_errors"))], (ch, c)
    io_c = counters["sensor_io"]
    assert "guard:reference_refused" not in io_c and "reference_future" not in io_c, io_c
    # in lockstep (the chain runs inside the put) the reference is there when sensor_io looks for it
    assert io_c.get("late_reference", 0) == 0 and io_c.get("missed_reference", 0) == 0, io_c


class _Answerer:
    """A stand-in for the control components hosted with sensor_io: answers each sample with a hold
    reference in the same call (inside sensor_io's put)."""

    def __init__(self, host: Host):
        port = host.port("reference", [ARM])
        self.out = port.writes(keys.reference(ARM), JointReference)
        port.reads(keys.sensors(ARM), SensorSample, self._on, arm=ARM)

    def _on(self, s: SensorSample) -> None:
        self.out.put(JointReference(arm=ARM, seq=s.seq, t_ns=s.t_ns, mode="hold", q_ref=np.array(s.q, float),
                                    dq_ref=np.zeros(7)))


def _run_cycles(session_factory, ref_timeout_s: float, n: int = 20) -> dict[str, int]:
    dep = load_config("deploy/config/default.toml")
    host = Host(session_factory())
    node = host.port("sensor_io", [ARM])
    loop = ArmLoop(node, SimBackend(ARM, dep.arm(ARM)), speed=0.0, ref_timeout_s=ref_timeout_s)
    _Answerer(host)
    host.ready()
    stop = threading.Event()
    t = threading.Thread(target=loop.run, args=(stop,), daemon=True)
    t.start()
    try:
        assert _until(lambda: node.counters["published"] >= n)
    finally:
        stop.set()
        t.join(timeout=10)
        host.close()
    return dict(node.counters)


def test_a_reference_produced_within_the_put_but_after_the_timeout_is_a_missed_reference(session_factory):
    late = _run_cycles(session_factory, ref_timeout_s=0.0)  # every answer comes after its cycle's deadline
    assert late["late_reference"] >= late["published"] - 1 and late["missed_reference"] >= late["published"] - 1
    assert late.get("guard:stale_reference", 0) >= 1  # ... and the guard holds on a stale stream
    in_time = _run_cycles(session_factory, ref_timeout_s=30.0)
    assert in_time.get("late_reference", 0) == 0 and in_time.get("missed_reference", 0) == 0, in_time


def test_the_launcher_hosts_sensor_io_in_control_in_the_io_layouts(tmp_path):
    from exo_runtime.launcher import can_trial_services, default_services

    mcap = tmp_path / "t.mcap"
    io = default_services("deploy/config/default.toml", "both", 0.0, mcap, layout="composed-io")
    assert [n for n, _m, _a in io] == ["recorder", "control"]
    _n, module, argv = io[1]
    assert module == "exo_runtime.run" and argv[:3] == ["sensor_io", "estimator", "reference"]
    assert argv[argv.index("--backend") + 1] == "sim" and "--out" not in argv
    every = default_services(None, "right", 1.0, mcap, mirror=True, layout="composed-all")
    assert [(n, a[:5]) for n, _m, a in every] == [("control", ["sensor_io", "estimator", "reference", "mirror",
                                                               "recorder"])]
    assert every[0][2][every[0][2].index("--out") + 1] == str(mcap)
    can = can_trial_services("deploy/config/can_sim.toml", "right", 0.0, mcap, layout="composed-io")
    control = dict((n, a) for n, _m, a in can)["control"]
    assert control[control.index("--backend") + 1] == "can" and control[control.index("--speed") + 1] == "0"
    assert "can_sim" in control[control.index("--wait-for") + 1].split(",")


def test_a_chain_that_never_returns_faults_sensor_io_which_then_holds(session_factory):
    """A hosted handler stuck inside sensor_io's put stops that arm's cycle: on the host's heartbeat the
    component faults (Status fault on every arm, latched, e-stop set: it holds when it runs again)."""
    dep = load_config("deploy/config/default.toml")
    host = Host(session_factory(), status_hz=20.0)
    release = threading.Event()
    args = argparse.Namespace(backend="sim", speed=0.0, replay_file=None, wait_for="", hosted=("sensor_io",))
    try:
        io = host.add(SensorIOComponent, dep, [ARM], args)
        port = host.port("reference", [ARM])
        out = port.writes(keys.reference(ARM), JointReference)

        def answer(s: SensorSample) -> None:
            if s.seq >= 5:
                release.wait(WAIT_S)  # stuck (until the test ends)
            out.put(JointReference(arm=ARM, seq=s.seq, t_ns=s.t_ns, mode="hold", q_ref=np.array(s.q, float),
                                   dq_ref=np.zeros(7)))

        port.reads(keys.sensors(ARM), SensorSample, answer, arm=ARM)
        host.ready()
        host.start()
        ch = host.components["sensor_io"]
        assert _until(lambda: ch.counters["published"] == 5)  # seq 0..4 went out; the put of seq 5 is stuck
        io.stall_s = 0.2  # type: ignore[attr-defined]  # (instead of CYCLE_STALL_S, once the cycles before ran)
        # the fault latches in steps on the heartbeat thread (faulted, then Status, then the component's
        # hold): wait for all of them, bounded, before reading them
        assert _until(lambda: ch.faulted is not None and ch.state[ARM][0] == "fault"
                      and io.loops[ARM].estop), (ch.faulted, ch.state, dict(ch.counters))  # type: ignore[attr-defined]
        assert "CycleStalled" in ch.faulted[1] and ch.state[ARM][0] == "fault", (ch.faulted, ch.state)
        assert io.loops[ARM].estop  # type: ignore[attr-defined]
        assert ch.counters["published"] == 5  # seq 0..4: the put of seq 5 never returned
    finally:
        release.set()
        host.close()


def test_hosted_chain_never_moves_before_an_arm_and_an_estop_holds_until_the_next_arm(session_factory):
    """exo trial's default layout hosts sensor_io with the control components: the arm does not move
    before an explicit arm (hundreds of cycles in hold), moves once armed, holds on an e-stop within a
    few cycles, and stays held (no admittance reference, sensor_io's guard not armed) for hundreds of
    cycles until it is armed again; then it moves again."""
    dep = load_config("deploy/config/default.toml")
    host = Host(session_factory())
    args = argparse.Namespace(backend="sim", speed=0.0, replay_file=None, wait_for="",
                              hosted=("sensor_io", "estimator", "reference"))
    observer = session_factory()
    modes: dict[int, str] = {}
    lock = threading.Lock()

    def on_ref(sample: zenoh.Sample) -> None:
        r = JointReference.decode(sample.payload.to_bytes())
        with lock:
            modes[r.seq] = r.mode

    sub = observer.declare_subscriber(keys.reference(ARM), on_ref)
    estop = observer.declare_publisher(keys.ESTOP)

    def admittance_after(seq: int) -> list[int]:
        with lock:
            return [k for k, m in modes.items() if k > seq and m == "admittance"]

    try:
        loop = _start_chain(host, dep, args)
        ch = host.components["sensor_io"]
        # 1. not armed: 300 cycles, every one in hold, the observer routed (it sees references)
        assert _until(lambda: ch.counters["published"] >= 300 and len(modes) > 0)
        assert loop.holding and not loop.guard.armed and not admittance_after(-1)

        def arm_until_moving() -> None:
            for _ in range(200):  # an arm sent before the subscriber is routed is lost: retry, bounded
                estop.put(EStop(arm=ARM, seq=0, t_ns=0, engaged=False, source="test").encode())
                if _until(lambda: loop.guard.armed and not loop.holding, 0.25):
                    return
            raise AssertionError(f"never armed: {loop.guard.code}")

        # 2. armed: it moves
        arm_until_moving()
        # 3. an e-stop: hold (retried until seen, bounded), then 300 more cycles without a re-arm
        for _ in range(200):
            estop.put(EStop(arm=ARM, seq=1, t_ns=0, engaged=True, source="test", reason="test").encode())
            if _until(lambda: loop.holding and not loop.guard.armed, 0.25):
                break
        assert loop.holding and not loop.guard.armed, loop.guard.code
        held_at = ch.counters["published"]
        with lock:
            last_seen = max(modes)
        assert _until(lambda: ch.counters["published"] >= held_at + 300)
        assert loop.holding and not loop.guard.armed, loop.guard.code
        assert _until(lambda: max(modes) > last_seen + 200)  # the observer saw those cycles' references
        assert not admittance_after(last_seen + 5), "admittance after the e-stop without a re-arm"
        # 4. an explicit re-arm: it moves again
        arm_until_moving()
    finally:
        host.close()
        sub.undeclare()
        estop.undeclare()
