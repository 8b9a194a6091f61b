"""The reference component: Γ̂ -> joint references, the single writer of ``exo/{arm}/reference``.

Per arm and per cycle ``seq``: the torque estimate of ``seq`` is joined with the sensor sample of
``seq`` (measured pose, sensor flags) and stepped through the ReferenceGenerator core. Safety
(docs/architecture.md, safety invariants), all latching ``hold`` until an explicit re-arm (``EStop(engaged=False)``):

- e-stop on ``exo/estop``;
- no fresh torque for ``watchdog.stale_cycles`` cycles (counted in sensor seqs, i.e. in sample time);
- a saturated / stale / faulted sensor (any flag bit);
- tracking error ``|q_ref - q|`` above ``safety.max_tracking_error`` (a drive is not following);
- a sensor's wrench above ``safety.max_wrench_force`` / ``safety.max_wrench_torque`` (that cycle);
- a new producer run, a second producer or a broken sequence on the sensors, torque or mirror stream
  (docs/safety.md);

and, not a latch: no sensor sample for :data:`NO_INPUT_TIMEOUT_S` (wall clock) while armed makes the
Status say ``hold``/``no_input`` until the next sample: it never says ``ok/armed`` while no reference
is produced. A re-arm request that no cycle consumed within :data:`ARM_REQUEST_TIMEOUT_S` (wall clock)
is forgotten (``hold``/``arm_expired``): an old release never arms a sensor_io that comes up later.
Live config changes may only make safety stricter (``ArmConfig.with_live_changes``);
loosening needs the config file and a restart.

The join, watchdog and hold latch per arm are :class:`services.reference.core.arm.ArmReference`
(pure); this component wires it to its host. Malformed payloads never reach the core (dropped and
counted by the host). Every cycle whose sensor sample arrives gets exactly one reference
(``admittance``, ``mirror`` or ``hold``). A bug in a handler faults the component (the host stops
its inputs and outputs): its last word per arm is a hold reference at the last measured pose for a
cycle it had not answered, so sensor_io brakes at once rather than after ``watchdog.stale_cycles``.

Mirror mode (``reference.mode = "mirror"`` on the follower arm, docs/mirror.md): the newest
MirrorTarget on ``exo/{arm}/mirror`` (from ``mirror.leader`` only) is tracked through the core's
mirror blend, supervised by :class:`services.mirror.core.MirrorFollower`: arming needs a fresh
target, then the follower ramps to the mirrored pose (``mirror_engaging`` -> ``mirror_engaged``); no
new target for ``watchdog.stale_cycles`` cycles, a discrepancy above ``mirror.max_discrepancy`` or no
engagement within ``mirror.engage_timeout_s`` latch hold. Changing ``reference.mode`` while armed
latches hold (``mode_change``): the follower only ever starts at an explicit arm. With
``mirror.bilateral`` the leader arm (admittance) subtracts the follower's tracking error times
``mirror.bilateral_gain`` from its Γ̂ (:class:`services.mirror.core.BilateralFeedback`), fed by the
follower's ``exo/{follower}/sensors`` and ``exo/{follower}/mirror``.
"""
from __future__ import annotations

import argparse
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from exo_runtime.host import Component, ComponentHost, Output
from exo_ul8 import N_JOINTS, keys
from exo_ul8.config import ArmConfig, restrict_changes
from exo_ul8.messages import EStop, JointReference, MirrorTarget, SensorSample, TorqueEstimate
from services.mirror.core import other_arm
from services.reference.core.arm import ArmReference

log = logging.getLogger(__name__)
#: an armed arm without a sensor sample for this long (wall clock, s) shows hold/no_input
NO_INPUT_TIMEOUT_S = 1.0
#: a re-arm request (``EStop(engaged=False)``) that no cycle consumed within this long (wall clock, s)
#: is forgotten (hold/arm_expired): the operator releases again
ARM_REQUEST_TIMEOUT_S = 2.0


class ReferenceComponent(Component):
    """One :class:`ArmReference` per arm, each under its own lock, between the torque estimates (joined
    with the sensor samples) and the joint references.

    Why a lock per arm: the two arms' chains run on their own threads (sensor_io's cycle threads when
    hosted with it, Zenoh's callback threads otherwise). Under one lock, one arm's cycle, which publishes
    its reference (and, hosted, delivers it to sensor_io) inside the lock, made the other arm's sample
    wait: 107 waits of more than 0.5 ms and one of 4.2 ms in 20 s at 1 kHz (stop 22). The arms share no
    state here: a callback of arm ``a`` takes ``a``'s lock, and the peer feeds (bilateral mirror:
    the follower's samples and targets to the leader) take the peer's lock on their own, never both
    at once, so no lock order is needed. Only the wall-clock checks, the e-stop and a fault visit every
    arm, one lock at a time."""

    service = "reference"
    description = "Joint reference generation (paper III-B), limits, hold; every arm comes up in hold"

    def __init__(self, host: ComponentHost, dep, arms: list[str], args: argparse.Namespace):
        super().__init__(host, dep, arms, args)
        cfgs: dict[str, ArmConfig] = {a: dep.arm(a) for a in arms}
        self.locks: dict[str, threading.Lock] = {a: threading.Lock() for a in cfgs}
        self.arms: dict[str, ArmReference] = {}
        self._peer_subs: set[str] = set()
        self.outs: dict[str, Output] = {}
        self._last_input: dict[str, float] = {arm: time.monotonic() for arm in cfgs}
        self._arm_request_at: dict[str, float] = {}  # wall clock (monotonic s) of each arm's latest release
        self._stop = threading.Event()
        self._watch: threading.Thread | None = None
        for arm, cfg in cfgs.items():
            out = self.outs[arm] = host.writes(keys.reference(arm), JointReference)
            self.arms[arm] = ArmReference(arm, cfg, out.put, host.set_state, host.counters)
            host.set_state(arm, "hold", "not_armed", "waiting for an explicit arm")
        for arm in cfgs:
            host.reads(keys.sensors(arm), SensorSample, lambda m, a=arm: self._on_sensors(a, m), arm=arm)
            host.reads(keys.torque(arm), TorqueEstimate, self._locked(arm, self.arms[arm].on_torque), arm=arm)
            host.reads(keys.mirror(arm), MirrorTarget, lambda m, a=arm: self._on_mirror(a, m), arm=arm)
            host.serve_config(arm, lambda a=arm: self.arms[a].cfg.to_dict(), lambda ch, a=arm: self.change(a, ch))
        for arm in cfgs:
            self._wire_peer(arm)
        host.on_estop(self._on_estop)

    def start(self, stop: threading.Event) -> None:
        self._watch = threading.Thread(target=self._watch_inputs, name="reference-inputs", daemon=True)
        self._watch.start()

    def _watch_inputs(self) -> None:
        while not self._stop.wait(0.1):
            self.check_inputs(time.monotonic())

    def check_inputs(self, now: float) -> None:
        """The wall-clock checks, every 0.1 s (``now``: monotonic s). An armed arm whose sensor samples
        stopped (sensor_io dead, network down) says hold/no_input: it must not keep saying ok/armed
        while it produces no reference. A re-arm request that no cycle consumed within
        :data:`ARM_REQUEST_TIMEOUT_S` is forgotten (hold/arm_expired): sensor_io started or resumed
        later must not arm on an old release."""
        for arm, a in self.arms.items():
            with self.locks[arm]:
                idle = now - self._last_input[arm]
                if idle > NO_INPUT_TIMEOUT_S and a.core.state != "hold" and not a.idle:
                    a.on_input_timeout(f"no sensor sample on {keys.sensors(arm)} for {idle:.1f} s")
                # a request without a recorded release time (never: _on_estop records it) expires at once
                if a.arm_requested and now - self._arm_request_at.get(arm, -math.inf) > ARM_REQUEST_TIMEOUT_S:
                    a.on_arm_request_timeout(
                        f"re-arm request expired: no cycle within {ARM_REQUEST_TIMEOUT_S:.1f} s of the release "
                        f"(no sensor sample and torque on {keys.sensors(arm)} / {keys.torque(arm)}); release again")

    def close(self) -> None:
        self._stop.set()
        if self._watch is not None:
            self._watch.join(timeout=2.0)
        super().close()

    def _on_sensors(self, arm: str, s: SensorSample) -> None:
        a = self.arms.get(arm)
        if a is not None:
            with self.locks[arm]:
                self._last_input[arm] = time.monotonic()
                a.on_sensors(s)
        self._to_peer(arm, lambda peer: peer.on_peer_sensors(s))

    def _on_mirror(self, arm: str, m: MirrorTarget) -> None:
        self._to_peer(arm, lambda peer: peer.on_peer_mirror(m))
        a = self.arms.get(arm)
        if a is not None:
            with self.locks[arm]:
                a.on_mirror(m)

    def _to_peer(self, arm: str, feed: Callable[[ArmReference], None]) -> None:
        """``feed`` the other arm's :class:`ArmReference` (served here) under its own lock, if it listens
        to ``arm`` (bilateral feedback of a leader). Unread without a lock when it does not: the attribute
        changes only under the peer's lock (a live config change), and a sample missed at that moment
        is one sample of feedback, re-checked under the lock before use."""
        other = other_arm(arm)
        peer = self.arms.get(other)
        if peer is None or peer.bilateral is None:
            return
        with self.locks[other]:
            feed(peer)

    def _wire_peer(self, arm: str) -> None:
        """Bilateral feedback of a leader served here whose follower is served elsewhere: subscribe the
        follower's sensors and mirror targets (once, when first needed)."""
        other = other_arm(arm)
        if self.arms[arm].bilateral is None or other in self.arms or other in self._peer_subs:
            return
        self._peer_subs.add(other)
        self.host.reads(keys.sensors(other), SensorSample, lambda m: self._on_sensors(other, m), arm=other)
        self.host.reads(keys.mirror(other), MirrorTarget, lambda m: self._on_mirror(other, m), arm=other)
        log.info("bilateral feedback for %s: listening to %s and %s", arm, keys.sensors(other), keys.mirror(other))

    def _locked(self, arm: str, fn: Callable[[Any], None]) -> Callable[[Any], None]:
        lock = self.locks[arm]

        def wrapped(msg: Any) -> None:
            with lock:
                fn(msg)

        return wrapped

    def _on_estop(self, e: EStop) -> None:
        now = time.monotonic()
        for arm, a in self.arms.items():
            if e.arm not in (arm, "both"):
                continue
            with self.locks[arm]:
                a.on_estop(e)
                if a.arm_requested:
                    self._arm_request_at[arm] = now  # a repeated release renews the request
                else:
                    self._arm_request_at.pop(arm, None)

    def change(self, arm: str, changes: dict) -> dict:
        flat = restrict_changes(changes, ("reference.", "limits.", "comfort.", "watchdog.", "safety.", "mirror."),
                                self.service)
        with self.locks[arm]:
            a = self.arms[arm]
            new, changed = a.cfg.with_live_changes(flat)  # only stricter: loosening needs the file and a restart
            a.apply_config(new)
        if changed:
            log.warning("%s: live config change applied: %s", arm,
                        ", ".join(f"{k} = {_show(new[k])}" for k in changed))
        self._wire_peer(arm)
        return new.to_dict()

    def on_fault(self, key: str, err: BaseException) -> None:
        """A handler raised a bug: per arm, a hold reference at the last measured pose for the newest
        cycle not answered yet (sensor_io brakes at once); then the host silences this component."""
        for arm, a in self.arms.items():
            with self.locks[arm]:
                s = a.last_sensor
                if s is None or s.seq <= a.last_published:
                    continue
                ref = JointReference(arm=arm, seq=s.seq, t_ns=s.t_ns, scheme=a.cfg["reference.scheme"], mode="hold",
                                     q_ref=np.array(s.q, dtype=float), dq_ref=np.zeros(N_JOINTS),
                                     limited=np.zeros(N_JOINTS, dtype=bool))
                a.last_published = s.seq
                self.outs[arm].put(ref)
                self.host.counters["fault_holds"] += 1


def _show(v: Any) -> str:
    return str(v.tolist()) if hasattr(v, "tolist") else repr(v)
