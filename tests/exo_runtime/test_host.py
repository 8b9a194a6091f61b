"""The component host on real Zenoh sessions (loopback router): direct delivery between components of
one process, Zenoh for everyone else and no echo, decode once, rejects, a handler bug faulting only
its component, liveliness after wiring, Status, the config queryable."""

from __future__ import annotations

import argparse
import logging
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh

from exo_runtime.host import Component, ComponentHost, Host, local_copy
from exo_ul8 import SENSORS, keys
from exo_ul8.errors import ConfigError, DecodeError, ExoError
from exo_ul8.messages import SensorSample, Status, TorqueEstimate

ARM = "right"


def _sample(seq: int, arm: str = ARM) -> SensorSample:
    return SensorSample(arm=arm, seq=seq, t_ns=seq * 10_000_000, q=np.full(7, 0.1 * seq), dq=np.zeros(7),
                        wrench={s: np.arange(6.0) + seq for s in SENSORS}, flags={s: 0 for s in SENSORS})


class Producer(Component):
    """sensors -> torque (gamma = q), like the estimator; ``boom_at``: raise a bug at that seq."""

    service = "estimator"

    def __init__(self, host: ComponentHost, dep, arms, args):
        super().__init__(host, dep, arms, args)
        self.boom_at: int | None = getattr(args, "boom_at", None)
        self.refuse_at: int | None = getattr(args, "refuse_at", None)
        self.seen: list[int] = []
        self.faults: list[str] = []
        self.out = host.writes(keys.torque(ARM), TorqueEstimate)
        host.reads(keys.sensors(ARM), SensorSample, self.on_sensors, arm=ARM)
        host.serve_config(ARM, lambda: {"gain": 1.0}, self.change)

    def on_sensors(self, s: SensorSample) -> None:
        self.seen.append(s.seq)
        if s.seq == self.boom_at:
            raise ZeroDivisionError("a bug")
        if s.seq == self.refuse_at:
            raise ExoError("refused by the core")
        self.out.put(TorqueEstimate(arm=ARM, seq=s.seq, t_ns=s.t_ns, gamma=s.q.copy()))
        self.host.counters["published"] += 1

    def change(self, ch: dict) -> dict:
        if "gain" not in ch:
            raise ConfigError(f"unknown keys {sorted(ch)}")
        return {"gain": float(ch["gain"])}

    def on_fault(self, key: str, err: BaseException) -> None:
        self.faults.append(key)


class Consumer(Component):
    """sensors + torque -> records the chain, like the reference."""

    service = "reference"

    def __init__(self, host: ComponentHost, dep, arms, args):
        super().__init__(host, dep, arms, args)
        self.cond = threading.Condition()
        self.torques: list[TorqueEstimate] = []
        self.sensors: list[SensorSample] = []
        self.events: list[tuple[str, int, int]] = []  #: (what, seq, thread)
        host.reads(keys.sensors(ARM), SensorSample, self.on_sensors, arm=ARM)
        host.reads(keys.torque(ARM), TorqueEstimate, self.on_torque, arm=ARM)

    def on_sensors(self, s: SensorSample) -> None:
        with self.cond:
            self.sensors.append(s)
            self.events.append(("sensors", s.seq, threading.get_ident()))
            self.cond.notify_all()

    def on_torque(self, t: TorqueEstimate) -> None:
        with self.cond:
            self.torques.append(t)
            self.events.append(("torque", t.seq, threading.get_ident()))
            self.cond.notify_all()

    def wait(self, pred, timeout_s: float = 10.0) -> bool:
        with self.cond:
            return self.cond.wait_for(pred, timeout=timeout_s)


class Collector:
    """A remote session's view of one key (another process: recorder, operator tool)."""

    def __init__(self, session: zenoh.Session, key: str):
        self.cond = threading.Condition()
        self.payloads: list[bytes] = []
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample) -> None:
        with self.cond:
            self.payloads.append(sample.payload.to_bytes())
            self.cond.notify_all()

    def wait(self, pred, timeout_s: float = 10.0) -> bool:
        with self.cond:
            return self.cond.wait_for(pred, timeout=timeout_s)


def _route(pub, cons: Consumer, timeout_s: float = 10.0) -> None:
    """Put samples until ``cons`` receives them (the far side is routed), then a fence sample, and
    wait for it: afterwards no routing sample is in flight and every put arrives."""
    fence = 900_000
    for k in range(int(timeout_s / 0.05)):
        pub.put(_sample(800_000 + k).encode())
        if cons.wait(lambda: len(cons.sensors) > 0, 0.05):
            break
    pub.put(_sample(fence).encode())
    assert cons.wait(lambda: any(s.seq == fence for s in cons.sensors), timeout_s), "the host never got a sample"


@pytest.fixture
def host_of(session_factory):
    hosts: list[Host] = []

    def make(*classes, **args) -> tuple[Host, list]:
        h = Host(session_factory())
        comps = [h.add(c, None, [ARM], argparse.Namespace(**args)) for c in classes]
        h.ready()
        h.start()
        hosts.append(h)
        return h, comps

    yield make
    for h in hosts:
        h.close()


def test_composed_components_chain_directly_and_publish_on_zenoh_without_echo(host_of, session_factory):
    host, (prod, cons) = host_of(Producer, Consumer)
    remote = session_factory()
    torque_seen = Collector(remote, keys.torque(ARM))
    pub = remote.declare_publisher(keys.sensors(ARM))
    # a key written in the process is not subscribed on Zenoh at all
    assert host._subs[keys.torque(ARM)].zsub is None and host._subs[keys.sensors(ARM)].zsub is not None
    _route(pub, cons)
    n0 = len(cons.sensors)
    assert torque_seen.wait(lambda: len(torque_seen.payloads) >= n0)
    # a remote writer of the locally written key is never heard by the composed reader
    remote.put(keys.torque(ARM), TorqueEstimate(arm=ARM, seq=999_999, t_ns=0).encode())
    n = 50
    for k in range(n):
        pub.put(_sample(k).encode())
    # the last sample's torque reaches the consumer just after the sample itself (same chain)
    assert cons.wait(lambda: len(cons.sensors) >= n0 + n and len(cons.torques) >= n0 + n)
    # one callback chain per sample: the consumer got the sample first (a Zenoh input reaches the
    # consumer of the next stage first), then the torque answering it inside the producer's put, on the
    # Zenoh callback thread that delivered the sample
    assert len(cons.torques) == n0 + n, "a torque was delivered twice (echo) or lost"
    assert [t.seq for t in cons.torques[n0:]] == list(range(n))
    assert 999_999 not in [t.seq for t in cons.torques]
    chain = [e for e in cons.events if e[1] < n]
    assert [(w, q) for w, q, _ in chain] == [(w, k) for k in range(n) for w in ("sensors", "torque")]
    assert all(chain[2 * k][2] == chain[2 * k + 1][2] for k in range(n))
    np.testing.assert_array_equal(cons.torques[-1].gamma, _sample(n - 1).q)
    # ... and every torque also went out on Zenoh for the other processes
    def host_torques() -> list[int]:  # (the remote session hears its own put of seq 999_999 too)
        return [q for q in (TorqueEstimate.decode(p).seq for p in torque_seen.payloads) if q != 999_999]

    assert torque_seen.wait(lambda: len(host_torques()) >= n0 + n)
    assert host_torques()[-n:] == list(range(n))
    assert prod.host.counters["published"] == n0 + n


def test_local_reader_gets_a_checked_read_only_copy():
    s = _sample(3)
    c = local_copy(s)
    assert c is not s and c.q is not s.q
    np.testing.assert_array_equal(c.q, s.q)
    with pytest.raises(ValueError):
        c.q[0] = 1.0
    with pytest.raises(ValueError):
        c.wrench["handle"][0] = 1.0
    s.q[2] = np.nan
    with pytest.raises(DecodeError, match="'q'"):
        local_copy(s)


def test_a_malformed_local_message_is_rejected_like_on_the_wire(host_of, session_factory):
    host, (prod, cons) = host_of(Producer, Consumer)
    t = TorqueEstimate(arm=ARM, seq=5, t_ns=0, gamma=np.array([np.nan] * 7))
    prod.out.put(t)  # as if the estimator produced NaN
    assert cons.torques == []
    assert cons.host.counters["rejected"] == 1 and cons.host.counters[f"rejected:{keys.torque(ARM)}"] == 1
    other = TorqueEstimate(arm="left", seq=6, t_ns=0)
    prod.out.put(other)  # the wrong arm for this reader
    assert cons.torques == [] and cons.host.counters["rejected"] == 2


def test_bad_payload_is_decoded_once_and_rejected_for_each_reader(host_of, session_factory):
    host, (prod, cons) = host_of(Producer, Consumer)
    remote = session_factory()
    pub = remote.declare_publisher(keys.sensors(ARM))
    _route(pub, cons)
    pub.put(b"\x93garbage")
    pub.put(SensorSample(arm="left", seq=1, t_ns=0).encode())  # another arm's sample on this key
    fence = 10_000
    pub.put(_sample(fence).encode())  # same session, same key: arrives after the two bad ones
    assert cons.wait(lambda: any(s.seq == fence for s in cons.sensors))
    for ch in (prod.host, cons.host):
        assert ch.counters["rejected"] == 2, ch.service
        assert ch.counters[f"rejected:{keys.sensors(ARM)}"] == 2
        assert ch.faulted is None


def test_exo_error_in_a_handler_is_a_reject_not_a_fault(host_of):
    host, (prod, cons) = host_of(Producer, Consumer, refuse_at=4)
    inp = prod.host.inputs[0]
    for k in range(3, 6):
        host._call(inp, keys.sensors(ARM), _sample(k))
    assert prod.host.counters["rejected"] == 1 and prod.host.counters[f"rejected:{keys.sensors(ARM)}"] == 1
    assert prod.host.faulted is None and prod.host.counters["handler_errors"] == 0
    assert [t.seq for t in cons.torques] == [3, 5]


def test_a_handler_bug_faults_its_component_which_then_holds_silent(host_of, session_factory, caplog):
    host, (prod, cons) = host_of(Producer, Consumer, boom_at=3)
    remote = session_factory()
    status = Collector(remote, keys.status(ARM, "estimator"))
    torque_seen = Collector(remote, keys.torque(ARM))
    caplog.set_level(logging.ERROR, logger="exo_runtime.host")
    pub = remote.declare_publisher(keys.sensors(ARM))
    _route(pub, cons)
    n0 = len(cons.sensors)
    for k in range(1, 8):
        pub.put(_sample(k).encode())
    assert cons.wait(lambda: len(cons.sensors) >= n0 + 7)
    ch = prod.host
    # the bug is counted, logged once with its key, the component held (on_fault) and faulted in Status
    assert ch.counters["handler_errors"] == 1 and ch.counters[f"handler_errors:{keys.sensors(ARM)}"] == 1
    assert prod.faults == [keys.sensors(ARM)]
    assert ch.faulted is not None and ch.faulted[0] == keys.sensors(ARM)
    errors = [r for r in caplog.records if "handler for" in r.getMessage()]
    assert len(errors) == 1 and keys.sensors(ARM) in errors[0].getMessage() and errors[0].exc_info
    # from then on it gets no input and publishes nothing: torques stop at seq 2
    assert prod.seen[-1] == 3 and ch.counters["dropped_after_fault"] == 4
    assert [t.seq for t in cons.torques][-1] == 2
    prod.out.put(TorqueEstimate(arm=ARM, seq=100, t_ns=0))  # a thread of a faulted component
    assert [t.seq for t in cons.torques][-1] == 2 and ch.counters["dropped_after_fault"] == 5
    # the fault is latched in Status: the component's own state changes do not hide it
    ch.set_state(ARM, "ok", "armed", "")
    assert ch.state[ARM][0] == "fault" and ch.state[ARM][1] == "handler_error"

    def fault_seen() -> bool:
        for p in status.payloads:
            st = Status.decode(p)
            if st.state == "fault" and st.code == "handler_error" and keys.sensors(ARM) in st.detail:
                return st.counters.get("handler_errors") == 1
        return False

    assert status.wait(fault_seen)
    # the other component of the process goes on
    assert cons.host.faulted is None and cons.host.state[ARM][0] == "ok"
    assert all(TorqueEstimate.decode(p).seq <= 2 for p in torque_seen.payloads if TorqueEstimate.decode(p).seq < 100)


def test_liveliness_only_once_every_component_is_wired(session_factory):
    remote = session_factory()
    h = Host(session_factory())
    try:
        h.add(Producer, None, [ARM], argparse.Namespace())

        def alive() -> set[str]:
            return {str(r.ok.key_expr) for r in remote.liveliness().get(keys.ALL_ALIVE, timeout=1.0)
                    if r.ok is not None}

        assert alive() == set()
        h.add(Consumer, None, [ARM], argparse.Namespace())
        assert alive() == set()
        h.ready()
        want = {keys.alive(ARM, "estimator"), keys.alive(ARM, "reference")}
        deadline = time.monotonic() + 30.0  # bounded: the remote session's route may take a while under load
        # the answer that ended the wait is the one asserted: under load one answer in a few comes back
        # empty although the tokens are there, so asking once more could see that instead
        seen = alive()
        while seen != want and time.monotonic() < deadline:
            time.sleep(0.05)  # a polling interval between queries, not a synchronisation
            seen = alive()
        assert seen == want
    finally:
        h.close()


def test_config_queryable_get_change_and_refusal(host_of, session_factory):
    host, _ = host_of(Producer)
    remote = session_factory()
    key = keys.config(ARM, "estimator")

    def query(payload: bytes | None = None) -> dict:
        """Reads on the config key, changes (a payload) on its set key."""
        k = key if payload is None else keys.config_set(ARM, "estimator")
        for _ in range(100):
            replies = list(remote.get(k, payload=payload, timeout=1.0))
            for r in replies:
                if r.ok is not None:
                    return msgpack.unpackb(r.ok.payload.to_bytes(), raw=False)
        raise AssertionError("no reply")

    assert query() == {"ok": True, "config": {"gain": 1.0}}
    assert query(msgpack.packb({"gain": 2})) == {"ok": True, "config": {"gain": 2.0}}
    ch = host.components["estimator"]
    assert ch.counters["config_changes"] == 1 and ch.counters["config_change:gain"] == 1
    bad = query(msgpack.packb({"nope": 1}))
    assert bad["ok"] is False and "nope" in bad["error"]
    assert query(b"\xc1")["ok"] is False
    assert ch.counters["config_rejected"] == 2 and ch.counters["config_changes"] == 1
    for _ in range(100):  # a payload on the read key is refused, never applied
        replies = [r.ok for r in remote.get(key, payload=msgpack.packb({"gain": 3}), timeout=1.0) if r.ok is not None]
        if replies:
            break
    body = msgpack.unpackb(replies[0].payload.to_bytes(), raw=False)
    assert body["ok"] is False and "only reads" in body["error"]
    assert ch.counters["config_changes"] == 1


def test_one_writer_per_key_per_process(session_factory):
    class Twin(Producer):
        service = "mirror"

    h = Host(session_factory())
    try:
        h.add(Producer, None, [ARM], argparse.Namespace())
        with pytest.raises(ConfigError, match="written by both"):
            h.add(Twin, None, [ARM], argparse.Namespace())
        with pytest.raises(ConfigError, match="hosted twice"):
            h.add(Producer, None, [ARM], argparse.Namespace())
    finally:
        h.close()


def test_a_second_instance_of_a_service_for_an_arm_refuses_to_start(host_of, session_factory):
    second = Host(session_factory())

    def visible() -> bool:
        return any(r.ok is not None for r in second.session.liveliness().get(keys.alive(ARM, "estimator"), timeout=1.0))

    # a token of an earlier test's host may still be withdrawing: seeing it would not prove the first
    # instance below is visible (it was, under load: the check then met neither), so wait for it to go
    deadline = time.monotonic() + 30.0
    while visible() and time.monotonic() < deadline:
        time.sleep(0.05)  # a polling interval between queries, not a synchronisation
    assert not visible(), "an earlier estimator token never went"
    host_of(Producer)
    for _ in range(200):  # the first one's token has reached the router (retry until seen, bounded)
        if visible():
            break
        time.sleep(0.05)
    else:
        raise AssertionError("the first instance never became visible")
    try:
        second.add(Producer, None, [ARM], argparse.Namespace())
        with pytest.raises(ExoError, match=r"already serves exo/alive/right/estimator"):
            second.ready(exclusive_wait_s=0.5)
        assert second.components["estimator"].counters["refused_start"] == 1
    finally:
        second.close()


def test_a_second_instance_started_on_a_fresh_session_refuses_too(host_of, session_factory):
    """The start check runs on a session opened just before it (as a service's is). A peer learns the
    other peers' tokens only when they push them after the link comes up: a liveliness query in the
    first milliseconds of a session came back empty about half the time (zenoh 1.10, peer mode), and
    under CI load three queries 50 ms apart all missed, so a second reference for an arm started (stop
    22's CI). The check now keeps asking until the session's links have been the same for
    ``Host.LINK_SETTLE_S``. (This test passes on the old check on an idle machine too: it keeps the
    behaviour, the race itself needs the load.)"""
    host_of(Producer)
    probe = session_factory()
    for _ in range(200):  # the first instance's token is routed (retry until seen, bounded)
        if any(r.ok is not None for r in probe.liveliness().get(keys.alive(ARM, "estimator"), timeout=1.0)):
            break
        time.sleep(0.05)
    else:
        raise AssertionError("the first instance never became visible")
    for _ in range(12):
        h = Host(session_factory())  # a fresh session each time, checked at once
        try:
            h.add(Producer, None, [ARM], argparse.Namespace())
            with pytest.raises(ExoError, match=r"already serves exo/alive/right/estimator"):
                h.ready(exclusive_wait_s=0.0)
        finally:
            h.close()


def test_without_any_link_the_start_check_says_so_and_starts(caplog):
    """The network is down when a service starts (no router, no peer): the check cannot ask anyone, so
    it waits LINK_SETTLE_MAX_S for a link, logs that it could not check, and starts (its component
    comes up in hold, and sensor_io's guard refuses a second writer's stream on its own)."""
    from exo_runtime.launcher import free_port
    from exo_runtime.session import zenoh_config

    s = zenoh.open(zenoh_config("peer", [f"tcp/127.0.0.1:{free_port()}"]))  # nothing listens there
    h = Host(s)
    try:
        h.LINK_SETTLE_MAX_S = 0.3  # the instance's own bound, short for the test
        h.add(Producer, None, [ARM], argparse.Namespace())
        with caplog.at_level(logging.WARNING, logger="exo_runtime.host"):
            h.ready(exclusive_wait_s=0.0)
        assert "could not check that no other instance serves" in caplog.text
        assert h.components["estimator"].counters["refused_start"] == 0
    finally:
        h.close()
        s.close()
