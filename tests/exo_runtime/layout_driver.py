"""A closed-loop simulated trial driven from a test, to feed the same input to both layouts.

:class:`SimDriver` plays sensor_io for the given arms with the simulated arm and person of
``exo_sim`` in lockstep: per cycle k it publishes every arm's ``SensorSample`` seq k, waits (bounded)
for every arm's reference seq k, and steps the physics with it. It arms at cycle ``arm_at``: the
re-arm goes out before that cycle's samples, which are sent only once every arm's reference Status
acknowledges the request (``hold``/``arm_requested``), so it lands in that cycle in either layout
(in one process the e-stop and the samples are separate subscriptions whose callbacks are not
ordered). It cues the person to reach target #1 and come back, and records the raw payloads of
``exo/{arm}/torque`` and ``exo/{arm}/reference`` by seq, as every other process sees them on Zenoh.
Nothing depends on wall time: the same run gives the same bytes whatever the layout.
"""

from __future__ import annotations

import threading
import time

import zenoh

from exo_sim import SimArm
from exo_ul8 import keys
from exo_ul8.config import DeploymentConfig
from exo_ul8.messages import EStop, JointReference, Status, TorqueEstimate, message_type_for_key
from exo_ul8.protocol import start_posture, target_positions

WAIT_S = 20.0
#: the cycle the driver arms at: its release goes out just before that cycle's samples, so the first
#: admittance reference answers this cycle unless the release was overtaken (a late arming)
ARM_AT = 20


class SimDriver:
    def __init__(self, session: zenoh.Session, arms: list[str], dep: DeploymentConfig):
        self.session, self.arms = session, list(arms)
        kw = {"priority": zenoh.Priority.REAL_TIME, "congestion_control": zenoh.CongestionControl.BLOCK}
        self.pubs = {a: session.declare_publisher(keys.sensors(a), **kw) for a in arms}
        self.estop_pub = session.declare_publisher(keys.ESTOP, **kw)
        self.cond = threading.Condition()
        self.payloads: dict[str, dict[int, bytes]] = {}
        self.subs = []
        for a in arms:
            for key in (keys.torque(a), keys.reference(a)):
                self.payloads[key] = {}
                self.subs.append(session.declare_subscriber(key, lambda s, key=key: self._on(key, s)))
        self.arm_acked: set[str] = set()
        for a in arms:
            self.subs.append(session.declare_subscriber(keys.status(a, "reference"),
                                                        lambda s, a=a: self._on_status(a, s)))
        self.sims = {a: SimArm(a, dep.arm(a), subject="S1", seed=3) for a in arms}
        for a, sim in self.sims.items():
            sim.reset(start_posture(a))

    def _on(self, key: str, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        seq = (JointReference if key.endswith("/reference") else TorqueEstimate).decode(payload).seq
        with self.cond:
            self.payloads[key][seq] = payload
            self.cond.notify_all()

    def _on_status(self, arm: str, sample: zenoh.Sample) -> None:
        if Status.decode(sample.payload.to_bytes()).code == "arm_requested":
            with self.cond:
                self.arm_acked.add(arm)
                self.cond.notify_all()

    def wait_alive(self, services: tuple[str, ...] = ("estimator", "reference")) -> None:
        """Bounded wait for every service's liveliness token (declared once its subscriptions are in
        place, so afterwards nothing this session publishes is lost)."""
        want = {keys.alive(a, s) for a in self.arms for s in services}
        have: set[str] = set()
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:  # retry until seen, bounded (processes take seconds to import)
            have = {str(r.ok.key_expr) for r in self.session.liveliness().get(keys.ALL_ALIVE, timeout=0.5)
                    if r.ok is not None}
            if want <= have:
                return
            time.sleep(0.05)
        raise AssertionError(f"services not alive: {sorted(want - have)}")

    def run(self, n: int, arm_at: int = ARM_AT, reach_at: int = 60, return_at: int = 260) -> dict[str, list[str]]:
        """Run ``n`` cycles; returns the reference modes per arm."""
        modes: dict[str, list[str]] = {a: [] for a in self.arms}
        for k in range(n):
            if k == arm_at:
                self.estop_pub.put(EStop(arm="both", seq=k, t_ns=0, engaged=False, source="test").encode())
                with self.cond:  # bounded: the request is acknowledged before this cycle's samples go out
                    assert self.cond.wait_for(lambda: set(self.arms) <= self.arm_acked, timeout=WAIT_S), \
                        f"re-arm not acknowledged: {sorted(set(self.arms) - self.arm_acked)}"
            for a, sim in self.sims.items():
                if k == reach_at:
                    sim.set_cue(target_positions(a)[1], 1.5, sim.t_ns)
                elif k == return_at:
                    sim.set_cue(target_positions(a)[0], 1.5, sim.t_ns)
                self.pubs[a].put(sim.sample(k).encode())
            refs = {}
            with self.cond:
                ok = self.cond.wait_for(lambda k=k: all(k in self.payloads[keys.reference(a)] for a in self.arms),
                                        timeout=WAIT_S)
                assert ok, f"no reference for cycle {k}"
                for a in self.arms:
                    refs[a] = JointReference.decode(self.payloads[keys.reference(a)][k])
            for a, ref in refs.items():
                modes[a].append(ref.mode)
                self.sims[a].step(ref.q_ref, ref.dq_ref, ref.mode == "hold")
        with self.cond:  # every torque of the run is in too (it goes out before its reference)
            assert self.cond.wait_for(lambda: all(len(self.payloads[keys.torque(a)]) >= n for a in self.arms),
                                      timeout=WAIT_S)
        return modes

    def close(self) -> None:
        for x in [*self.pubs.values(), self.estop_pub, *self.subs]:
            x.undeclare()


def _without_run(key: str, payload: bytes) -> bytes:
    """The payload with its producer run id taken out: the one field that differs between two runs
    by design (a random id per producer process, docs/safety.md)."""
    cls = message_type_for_key(key)
    if cls is None:
        return payload
    msg = cls.decode(payload)
    msg.run = 0
    return msg.encode()


def assert_bit_identical(a: dict[str, dict[int, bytes]], b: dict[str, dict[int, bytes]]) -> int:
    """Every key's payloads equal byte for byte (but for the producer run id), seq by seq; returns how
    many payloads were compared."""
    assert set(a) == set(b)
    n = 0
    for key in sorted(a):
        assert set(a[key]) == set(b[key]), f"{key}: different seqs"
        for seq in sorted(a[key]):
            assert _without_run(key, a[key][seq]) == _without_run(key, b[key][seq]), \
                f"{key} seq {seq} differs between the layouts"
            n += 1
    return n
