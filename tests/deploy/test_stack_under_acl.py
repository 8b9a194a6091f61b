"""The simulated stack exactly as deploy/compose.yaml runs it, under the committed router's access
control, passes a short trial run with the ``trial`` identity, records it, and obeys the operator.

The router is a router-mode session of the pinned zenoh loaded from the committed
deploy/zenoh/router.json5 with its DEVELOPMENT ONLY credentials (deploy_model.open_router). Every
service of the ``sim`` profile runs as a local process with the command compose gives it and its own
committed client config (deploy_model.local_command: container paths mapped to the repository files
behind the mounts, the recorder's ``trials`` volume to a temporary directory, ``--connect`` to this
router). One change, for speed: the trained arm's simulated sensor_io gets ``--speed 0`` (lockstep as
fast as the stack answers; the course of a simulated trial does not depend on it, see
services/sensor_io/main.py); the other arm runs as compose runs it (real time, in hold).

The trial runs as the operator runs it against a deployed stack:
``exo trial --connect <router> --zenoh-config deploy/zenoh/client-trial.json5``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from exo_analysis.recording import iter_decoded
from exo_runtime.discovery import wait_services
from exo_ul8 import keys
from exo_ul8.errors import DecodeError
from exo_ul8.messages import JointReference, Status
from services.trial.runner import TrialError
from tests.deploy.deploy_model import (
    REPO,
    active_services,
    client_conf,
    client_config_path,
    jobs,
    load_compose,
    local_command,
    open_router,
    option,
    profiles_of,
    sim_env,
)

pytestmark = pytest.mark.slow

TRAINED = "right"
START_S = 90.0  #: bound on the stack coming up (7 processes importing pinocchio on 2 shared cores)


class ComposeProcesses:
    """The services ``docker compose up`` starts, as local processes; stopped (SIGTERM, recorder last,
    as compose's stop_grace_period allows it to close its file) by :meth:`stop`."""

    def __init__(self, endpoint: str, trials: Path, logs: Path, env: dict[str, str] | None = None,
                 only: Callable[[str], bool] | None = None):
        self.endpoint, self.trials, self.logs = endpoint, trials, logs
        self.env = env or sim_env()  #: compose's variables (e.g. the lab's EXO_ZENOH_CLIENT_DIR)
        self.only = only or (lambda name: True)  #: which compose services to start
        self.procs: dict[str, subprocess.Popen] = {}
        self.alive: set[tuple[str, str]] = set()  #: (arm, role) of every liveliness token they declare
        self._files: list = []

    def start(self) -> None:
        env = self.env
        compose = load_compose(env)
        self.logs.mkdir(parents=True, exist_ok=True)
        for name, svc in sorted(active_services(compose, profiles_of(env)).items()):
            if name == "router" or not self.only(name):
                continue
            argv = local_command(svc, self.endpoint, {"trials": self.trials})
            self.alive |= {(a, c) for c, a in jobs(svc)}
            if svc["command"][0] == "exo-sensor-io" and option(argv, "--arm") == TRAINED:
                argv += ["--speed", "0"]
            log = open(self.logs / f"{name}.log", "wb")  # noqa: SIM115 - closed in stop()
            self._files.append(log)
            self.procs[name] = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, cwd=REPO,
                                                env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True)

    def dead(self) -> list[str]:
        return [n for n, p in self.procs.items() if p.poll() is not None]

    def check(self) -> None:
        if dead := self.dead():
            raise TrialError(f"exited: {dead}; logs in {self.logs}")

    def log_tail(self, name: str) -> str:
        return (self.logs / f"{name}.log").read_text(errors="replace")[-3000:]

    def stop(self) -> dict[str, int]:
        codes = {}
        for name in sorted(self.procs, key=lambda n: n == "recorder"):
            p = self.procs[name]
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(timeout=10)
            codes[name] = p.returncode
        for f in self._files:
            f.close()
        return codes


@pytest.fixture(scope="module")
def deployed(tmp_path_factory) -> Iterator[tuple[str, ComposeProcesses, zenoh.Session]]:
    """Router + the sim profile's services; yields (endpoint, processes, a session of the trial
    identity that saw every service alive)."""
    tmp = tmp_path_factory.mktemp("acl-stack")
    router, endpoint = open_router()
    stack = ComposeProcesses(endpoint, tmp / "trials", tmp / "logs")
    session = None
    try:
        (tmp / "trials").mkdir()
        stack.start()
        session = zenoh.open(client_conf(endpoint, "trial"))
        arms, roles = sorted({a for a, _ in stack.alive}), tuple(sorted({r for _, r in stack.alive}))
        assert stack.alive == {(a, r) for a in arms for r in roles}  # both arms of every role
        wait_services(session, arms, roles, timeout_s=START_S, check=stack.check)
        yield endpoint, stack, session
    finally:
        if session is not None:
            session.close()
        stack.stop()
        router.close()


def exo(*argv: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([str(Path(sys.executable).with_name("exo")), *argv], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


@pytest.fixture(scope="module")
def trial(deployed, tmp_path_factory) -> Path:
    """`exo trial` against the running stack with the trial identity: 1 subject, 1 target, A then B."""
    endpoint, stack, _session = deployed
    out = tmp_path_factory.mktemp("acl-trial")
    done = exo("trial", "--connect", endpoint, "--zenoh-config", str(client_config_path("trial")),
               "--operator-zenoh-config", str(client_config_path("operator")),
               "--subjects", "S1", "--schemes", "A,B", "--targets", "1", "--speed", "0",
               "--familiarize-s", "2", "--rest-s", "1", "--out", str(out), "--id", "acl")
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:] + stack.log_tail("reference-right")
    return out / "acl"


@pytest.fixture(scope="module")
def recording(deployed, trial) -> tuple[dict[str, int], list[Path]]:
    """Stops the stack as compose stops it (SIGTERM, the recorder last): exit codes and the files left
    in the recorder's volume. Every test using the live stack runs before (file order)."""
    _endpoint, stack, _session = deployed
    codes = stack.stop()
    return codes, sorted(stack.trials.glob("*.mcap"))


def test_compose_stack_runs_a_trial_with_the_trial_identity(deployed, trial):
    _endpoint, stack, _session = deployed
    moves = json.loads((trial / "moves.json").read_text())
    assert {(m["scheme"], m["phase"], m["target"]) for m in moves} == {
        ("A", "reach", 1), ("A", "return", 0), ("B", "reach", 1), ("B", "return", 0)}
    for m in moves:
        assert m["touched"], m
    assert stack.dead() == []


def test_the_operator_identity_stops_both_arms_of_the_compose_stack(deployed, trial):
    """After the trial: `exo estop` and `exo status` as a lab console runs them (operator identity):
    both references latch the operator's e-stop, and the status table lists every compose service."""
    endpoint, stack, session = deployed
    seen: dict[str, Status] = {}
    cond = threading.Condition()

    def on_status(sample: zenoh.Sample) -> None:
        try:
            st = Status.decode(sample.payload.to_bytes())
        except DecodeError:
            return
        with cond:
            seen[st.arm] = st
            cond.notify_all()

    def operator_latched(arm: str) -> bool:
        st = seen.get(arm)
        return st is not None and st.state == "hold" and st.code == "estop" and "operator" in st.detail

    sub = session.declare_subscriber("exo/*/status/reference", on_status)
    try:
        op = ["--zenoh-config", str(client_config_path("operator")), "--connect", endpoint]
        done = exo("estop", *op, "--reason", "acl test", timeout=60)
        assert done.returncode == 0, done.stderr[-2000:]
        with cond:
            assert cond.wait_for(lambda: operator_latched("right") and operator_latched("left"), timeout=10), seen
        status = exo("status", "--once", *op, timeout=60)
        assert status.returncode == 0, status.stderr[-2000:]
        # piped, the table is Markdown (every cell in full)
        rows = {tuple(c.strip() for c in line.split("|")[1:4]) for line in status.stdout.splitlines() if "|" in line}
        for arm in ("right", "left"):
            for service in ("sensor_io", "estimator", "reference", "recorder"):
                assert (arm, service, "yes") in rows, status.stdout
    finally:
        sub.undeclare()
    assert stack.dead() == []


def test_the_recorder_wrote_the_references_of_the_trial(deployed, recording, tmp_path):
    """Last (its fixture stops the stack): every service stopped cleanly, and the recorder left one
    complete file in its volume holding the references the ``reference`` identity published and the
    cues of the ``trial`` identity; `exo report` makes the trial's report from it (docs/deploy.md)."""
    _endpoint, stack, _session = deployed
    codes, files = recording
    assert codes == {n: 0 for n in codes}, {n: stack.log_tail(n) for n, c in codes.items() if c}
    assert len(files) == 1, files
    refs = [m for _t, m, _lt in iter_decoded(files[0], [keys.reference(TRAINED)]) if isinstance(m, JointReference)]
    assert len(refs) > 100
    assert {r.scheme for r in refs if r.mode == "admittance"} == {"A", "B"}
    cues = list(iter_decoded(files[0], [keys.CUE]))
    assert cues, "the trial identity's cues were not recorded"
    report = exo("report", str(files[0]), "--out", str(tmp_path / "report"), timeout=120)
    assert report.returncode == 0, report.stderr[-3000:]
    blocks = json.loads((tmp_path / "report" / "report.json").read_text())["blocks"]
    assert sorted((b["subject"], b["arm"], b["scheme"]) for b in blocks) == [("S1", TRAINED, "A"), ("S1", TRAINED, "B")]
    assert all(target["reached"] for b in blocks for target in b["targets"]), blocks


# ---------------------------------------------------------------------------- the lab network on TLS
def make_lab_credentials(out: Path, *argv: str) -> Path:
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_lab_credentials", REPO / "deploy" / "make_lab_credentials.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main([str(out), *argv]) == 0
    return out


def test_a_trial_runs_through_a_tls_router_with_generated_certificates(tmp_path):
    """The lab's files from make_lab_credentials.py --mtls: the router on its generated router.json5
    (TLS only, mutual, the committed ACL), the trained arm's compose services with the lab's client
    configs (EXO_ZENOH_CLIENT_DIR, as hardware.env sets it) on a tls/ endpoint, and `exo trial` as the
    console runs it: trial identity, config changes through the operator identity."""
    lab = make_lab_credentials(tmp_path / "lab", "--mtls")
    router, endpoint = open_router(lab / "credentials.txt", config=lab / "router.json5")
    assert endpoint.startswith("tls/")
    env = {**sim_env(), "EXO_ZENOH_CLIENT_DIR": str(lab)}
    stack = ComposeProcesses(endpoint, tmp_path / "trials", tmp_path / "logs", env=env,
                             only=lambda name: name.endswith(f"-{TRAINED}"))
    session = None
    try:
        stack.start()
        assert {n for n in stack.procs} == {f"sensor-io-sim-{TRAINED}", f"control-{TRAINED}"}
        session = zenoh.open(client_conf(endpoint, "trial", path=lab / "client-trial.json5"))
        wait_services(session, [TRAINED], ("sensor_io", "estimator", "reference"), timeout_s=START_S,
                      check=stack.check)
        out = tmp_path / "out"
        done = exo("trial", "--connect", endpoint, "--zenoh-config", str(lab / "client-trial.json5"),
                   "--operator-zenoh-config", str(lab / "client-operator.json5"),
                   "--subjects", "S1", "--schemes", "A", "--targets", "1", "--speed", "0",
                   "--familiarize-s", "1", "--rest-s", "1", "--out", str(out), "--id", "tls", "--no-report")
        assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:] + stack.log_tail(f"reference-{TRAINED}")
        moves = json.loads((out / "tls" / "moves.json").read_text())
        assert [(m["scheme"], m["phase"], m["target"], m["touched"]) for m in moves] == [
            ("A", "reach", 1, True), ("A", "return", 0, True)]
        assert stack.dead() == []
    finally:
        if session is not None:
            session.close()
        codes = stack.stop()
        router.close()
    assert codes == {n: 0 for n in codes}, {n: stack.log_tail(n) for n, c in codes.items() if c}
