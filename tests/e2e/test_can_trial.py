"""End to end through the CAN path, every part a separate process: a short protocol (two targets, both
schemes, subject S1) with sensor_io on the ``can`` backend (unpaced), the device-simulator process
(ATI boards + CiA 402 drives driven by the simulated exoskeleton + person, in lockstep with SYNC) on
python-can ``udp_multicast`` buses (interface-local IPv6 groups, hop limit 0: nothing leaves the
host), and the estimator, reference and recorder on the launcher's Zenoh router, walked by the
trial runner as ``exo trial`` walks it."""

from __future__ import annotations

import json
import re
import socket
import threading
from pathlib import Path

import can
import numpy as np
import pytest
import zenoh

from exo_analysis.recording import iter_decoded
from exo_runtime.config_client import query_config
from exo_runtime.discovery import wait_services
from exo_runtime.launcher import LocalStack, can_trial_services
from exo_runtime.session import zenoh_config
from exo_ul8 import keys
from exo_ul8.errors import DecodeError, ExoError
from exo_ul8.messages import FLAG_DEVICE_ERROR, FLAG_SATURATED, JointReference, SensorSample, Status, TorqueEstimate
from services.trial.protocol import ProtocolTiming
from services.trial.runner import REQUIRED, TrialError, TrialRunner

pytestmark = pytest.mark.slow

ARM = "right"
REPO = Path(__file__).resolve().parents[2]
CAN_SIM_TOML = REPO / "deploy" / "config" / "can_sim.toml"


def _free_udp_ports(n: int) -> list[int]:
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
            s.bind(("::", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _private_config(tmp: Path) -> Path:
    """deploy/config/can_sim.toml on fresh UDP ports (concurrent runs on one host must not share a bus)."""
    text = CAN_SIM_TOML.read_text()
    n = len(re.findall(r"port = \d+", text))
    ports = iter(_free_udp_ports(n))
    out = tmp / "can_sim.toml"
    out.write_text(re.sub(r"port = \d+", lambda _m: f"port = {next(ports)}", text))
    return out


def _require_udp_multicast() -> None:
    group = re.search(r'channel = "(ff11::[0-9a-f:]+)"', CAN_SIM_TOML.read_text()).group(1)
    try:
        bus = can.Bus(interface="udp_multicast", channel=group, port=_free_udp_ports(1)[0], hop_limit=0)
    except Exception as e:  # no IPv6 multicast on this host: an environment limit, not a code failure
        pytest.skip(f"udp_multicast on {group} unavailable: {e}")
    bus.shutdown()


class StatusLog:
    """The last Status of every service of the arm."""

    def __init__(self, session: zenoh.Session):
        self.last: dict[str, Status] = {}
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(f"exo/{ARM}/status/*", self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        try:
            st = Status.decode(sample.payload.to_bytes())
        except DecodeError:
            return
        with self.lock:
            self.last[st.service] = st


@pytest.fixture(scope="module")
def can_trial(tmp_path_factory):
    _require_udp_multicast()
    out = tmp_path_factory.mktemp("can_trial")
    config = str(_private_config(out))
    mcap = out / "trial.mcap"
    timing = ProtocolTiming(familiarize_s=2.0, rest_s=1.0)
    meta = {"trial": "can-e2e", "arm": ARM, "schemes": "A,B", "subjects": "S1", "targets": "2", "speed": "0",
            "config": config, "backend": "can"}
    with LocalStack(out / "logs") as stack:
        for name, module, args in can_trial_services(config, ARM, 0.0, mcap, meta):
            stack.spawn(name, module, args)
        session = zenoh.open(zenoh_config(mode="peer", connect=[stack.endpoint]))
        statuses = StatusLog(session)

        def check_children() -> None:
            if dead := stack.check_alive():
                raise TrialError(f"service(s) exited: {dead}; see {out / 'logs'}")

        try:
            wait_services(session, [ARM], (*REQUIRED, "recorder", "can_sim"), timeout_s=90.0, check=check_children)
            runner = TrialRunner(session, ARM, "can-e2e", timing, progress=lambda _t, _f: check_children())
            try:
                result = runner.run(["S1"], ["A", "B"], 2)
            finally:
                runner.close()
            with statuses.lock:
                last = dict(statuses.last)
            sim_cfg = query_config(session, ARM, "can_sim")
            try:
                query_config(session, ARM, "can_sim", {"sim.substeps": 20})
                refused = None
            except ExoError as e:
                refused = str(e)
        finally:
            statuses.sub.undeclare()
            session.close()
        # stop sensor_io first (its drives end disabled, brakes on), the recorder last
        codes = {name: stack.terminate(name) for name in ("sensor_io", "estimator", "reference", "can_sim")}
    (out / "moves.json").write_text(json.dumps([m.__dict__ for m in result.moves], indent=1))
    return {"result": result, "mcap": mcap, "statuses": last, "exit_codes": codes, "logs": out / "logs",
            "sim_config": sim_cfg, "sim_refused": refused}


def _by_seq(path, key, cls):
    return {m.seq: m for _t, m, _lt in iter_decoded(path, [key]) if isinstance(m, cls)}


def test_every_target_reached_within_2cm_through_the_can_path(can_trial):
    moves = can_trial["result"].moves
    reaches = [m for m in moves if m.phase == "reach"]
    assert {(m.scheme, m.target) for m in reaches} == {("A", 1), ("A", 2), ("B", 1), ("B", 2)}
    for m in moves:
        assert m.touched, m
        assert m.min_distance_m <= 0.02, m


def test_samples_came_over_can_in_lockstep_with_the_stack(can_trial):
    mcap = can_trial["mcap"]
    sensors = _by_seq(mcap, keys.sensors(ARM), SensorSample)
    torque = _by_seq(mcap, keys.torque(ARM), TorqueEstimate)
    refs = _by_seq(mcap, keys.reference(ARM), JointReference)
    assert len(sensors) > 1000
    seqs = sorted(sensors)
    assert seqs == list(range(seqs[0], seqs[-1] + 1)), "gap in the sensor samples"
    # lockstep from the first cycle the stack answered: sensor_io starts once it has seen every service's
    # liveliness, but a subscriber's route can reach its session a few samples later (seen once: sample 5
    # reached the recorder and the estimator, not yet the reference, and the drives held for that cycle)
    first = min(refs)
    assert first - seqs[0] <= 10, f"the stack answered only from seq {first} (samples from {seqs[0]})"
    assert {k for k in sensors if k >= first} == {k for k in torque if k >= first} == set(refs)
    # unpaced can backend: the sample clock is the SYNC clock, one period per cycle
    dt_ns = 10_000_000
    assert all(sensors[k].t_ns == (k - 1) * dt_ns for k in seqs)
    assert {r.scheme for r in refs.values() if r.mode == "admittance"} == {"A", "B"}
    # the person's cuff forces arrive through the boards' gauges (not zero, not saturated)
    handle = np.array([sensors[k].wrench["handle"][:3] for k in seqs])
    assert np.abs(handle).max() > 0.5
    bad = FLAG_SATURATED | FLAG_DEVICE_ERROR
    assert not any(sensors[k].flags[s] & bad for k in seqs for s in ("upper", "forearm", "handle"))


def test_sensor_io_status_carries_the_can_backend_and_services_exit_cleanly(can_trial):
    st = can_trial["statuses"]["sensor_io"]
    assert st.counters["can.cycles"] > 1000
    assert st.counters["can.faults"] == 0 and st.counters["can.emcy"] == 0
    assert "can.brakes_engaged" in st.counters
    sim = can_trial["statuses"]["can_sim"]
    assert sim.counters["steps"] > 1000 and sim.counters["cues_started"] == 2 * (8 + 4)  # familiarize + moves
    assert can_trial["exit_codes"] == {"sensor_io": 0, "estimator": 0, "reference": 0, "can_sim": 0}, \
        can_trial["logs"]


def test_the_device_simulator_serves_its_config_and_is_recorded(can_trial):
    from mcap.reader import make_reader

    assert can_trial["sim_config"]["sim"]["subject"] == "S1"
    assert can_trial["sim_config"]["sensor_io"]["backend"] == "can"
    assert "sim.substeps" in can_trial["sim_refused"]  # only sim.subject / sim.seed are live
    with open(can_trial["mcap"], "rb") as f:
        meta = {m.name for m in make_reader(f).iter_metadata()}
    assert {"live_config/start/right/can_sim", "live_config/start/right/sensor_io"} <= meta
