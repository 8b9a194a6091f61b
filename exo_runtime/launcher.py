"""Start the local stack: a router-mode Zenoh session held by this process on loopback, and every
service as a separate process connected to it (the same entry points as the compose file).

:func:`default_services` is the usual service list; :func:`can_trial_services` the same with
sensor_io on the ``can`` backend and the CAN device simulators (``deploy/config/can_sim.toml``).
sensor_io waits (``--wait-for``) for the simulators' liveliness before it starts its drives, and
the simulators come after sensor_io in the list, so :meth:`LocalStack.stop` (which stops in start
order, the recorder last) stops sensor_io while its devices still answer.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import zenoh

from exo_runtime.session import router_config
from exo_ul8.errors import ConfigError

log = logging.getLogger(__name__)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LocalStack:
    """Context manager: ``with LocalStack(...) as stack: stack.endpoint``.

    ``services`` maps a name to its argv after ``python -m``; :meth:`default_services` builds the
    usual set. Children get ``--connect`` to the router; their stderr goes to ``log_dir``.
    """

    def __init__(self, log_dir: Path, endpoint: str | None = None, router_config_file: str | None = None):
        self.endpoint = endpoint or f"tcp/127.0.0.1:{free_port()}"
        self.log_dir = Path(log_dir)
        self.router_config_file = router_config_file
        self.router: zenoh.Session | None = None
        self.procs: dict[str, subprocess.Popen] = {}
        self._logs: list = []

    def __enter__(self) -> LocalStack:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.router = zenoh.open(router_config([self.endpoint], self.router_config_file))
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def spawn(self, name: str, module: str, args: list[str], connect: bool = True) -> subprocess.Popen:
        argv = [sys.executable, "-m", module, *args]
        if connect:
            argv += ["--connect", self.endpoint]
        f = open(self.log_dir / f"{name}.log", "wb")  # noqa: SIM115 - closed in stop()
        self._logs.append(f)
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        p = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        self.procs[name] = p
        log.debug("started %s (pid %d): %s", name, p.pid, " ".join(argv))
        return p

    def terminate(self, name: str, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> int | None:
        p = self.procs.pop(name, None)
        if p is None:
            return None
        if p.poll() is None:
            p.send_signal(sig)
            try:
                p.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop within %.0f s: killing", name, timeout_s)
                p.kill()
                p.wait(timeout=5)
        return p.returncode

    def check_alive(self) -> list[str]:
        """Names of children that have exited."""
        return [n for n, p in self.procs.items() if p.poll() is not None]

    def stop(self) -> None:
        # the recorder last, so it sees everything up to the end
        order = sorted(self.procs, key=lambda n: n.startswith("recorder"))
        for name in order:
            self.terminate(name)
        for f in self._logs:
            f.close()
        self._logs.clear()
        if self.router is not None:
            self.router.close()
            self.router = None


#: how the control components run: one process per service (the default), or estimator + reference
#: (+ mirror) hosted in one process ``control`` for the requested arms, or one such process per arm, or
#: sensor_io hosted with them in ``control`` (``composed-io``: one callback chain per cycle in sensor_io's
#: cycle thread, no network hop on the control path; the recorder apart), or the recorder too
#: (``composed-all``: one process, nothing of the control path on the network)
LAYOUTS: tuple[str, ...] = ("separate", "composed", "composed-per-arm", "composed-io", "composed-all")
#: the layouts whose sensor_io runs in the ``control`` process
IO_LAYOUTS: tuple[str, ...] = ("composed-io", "composed-all")


def default_services(config: str | None, arms: str, speed: float, out_mcap: Path | None,
                     meta: dict | None = None, mirror: bool = False,
                     layout: str = "separate") -> list[tuple[str, str, list[str]]]:
    """(name, module, args) of the usual stack. ``layout`` "separate": one process per service serves
    the requested arms; "composed": ``exo run estimator reference [mirror]`` in one process
    (``control``); "composed-per-arm": one such process per arm (``control-right``, ``control-left``);
    "composed-io": ``exo run sensor_io estimator reference [mirror]`` (``control``), "composed-all": the
    recorder in it too. Either way the other processes see the same keys, Status and liveliness."""
    if layout not in LAYOUTS:
        raise ConfigError(f"layout {layout!r} is not one of {list(LAYOUTS)}")
    cfg = ["--config", config] if config else []
    common = ["--arm", arms, *cfg]
    wait = "estimator,reference" + (",recorder" if out_mcap is not None else "") + (",mirror" if mirror else "")
    io = ["--backend", "sim", "--speed", str(speed), "--wait-for", wait]
    rec = None
    if out_mcap is not None:
        rec = ["--out", str(out_mcap)]
        if meta:
            rec += ["--meta", json.dumps(meta)]
    if layout in IO_LAYOUTS:
        components = ["sensor_io", "estimator", "reference", *(["mirror"] if mirror else [])]
        argv = [*common, *io]
        if layout == "composed-all" and rec is not None:
            components.append("recorder")
            argv += rec
        out = [("control", "exo_runtime.run", [*components, *argv])]
        if layout == "composed-io" and rec is not None:
            out.insert(0, ("recorder", "services.recorder", [*common, *rec]))
        return out
    out = [("sensor_io", "services.sensor_io", [*common, *io])]
    if layout == "separate":
        out += [("estimator", "services.estimator", common), ("reference", "services.reference", common)]
        if mirror:
            out.append(("mirror", "services.mirror", common))
    else:
        components = ["estimator", "reference"]
        if layout == "composed-per-arm" and arms == "both" and not mirror:
            out += [(f"control-{a}", "exo_runtime.run", [*components, "--arm", a, *cfg]) for a in ("right", "left")]
        else:  # the mirror needs both arms in one process (leader sensors, follower targets)
            out.append(("control", "exo_runtime.run", [*components, *(["mirror"] if mirror else []), *common]))
    if rec is not None:
        out.insert(0, ("recorder", "services.recorder", [*common, *rec]))
    return out


#: the device-simulator process of a simulated trial through CAN (:mod:`services.sensor_io.can.sim.main`)
CAN_SIM = "can_sim"


def can_speed(speed: float) -> float:
    """The trial's ``--speed`` for the can backend: 0 stays unpaced; anything else runs paced in real time."""
    return 0.0 if speed == 0 else 1.0


def _set_option(args: list[str], option: str, value: str) -> list[str]:
    out = list(args)
    if option in out:
        out[out.index(option) + 1] = value
    else:
        out += [option, value]
    return out


def can_trial_services(config: str, arms: str, speed: float, out_mcap: Path | None, meta: dict | None = None,
                       mirror: bool = False, subject: str | None = None,
                       seed: int | None = None, layout: str = "separate") -> list[tuple[str, str, list[str]]]:
    """(name, module, args) of the stack with sensor_io on ``--backend can`` and the device simulators.
    ``config`` must hold the ``[can]`` layout of simulated buses (e.g. ``deploy/config/can_sim.toml``)."""
    sp = can_speed(speed)
    out: list[tuple[str, str, list[str]]] = []
    for name, module, args in default_services(config, arms, speed, out_mcap, meta, mirror, layout):
        if "--backend" in args:  # the process hosting sensor_io (sensor_io, or control in an IO layout)
            args = _set_option(args, "--backend", "can")
            args = _set_option(args, "--speed", f"{sp:g}")
            wait = args[args.index("--wait-for") + 1] if "--wait-for" in args else "estimator,reference"
            args = _set_option(args, "--wait-for", ",".join([w for w in wait.split(",") if w] + [CAN_SIM]))
        out.append((name, module, args))
    sim = ["--arm", arms, "--config", config, "--speed", f"{sp:g}"]
    if subject is not None:
        sim += ["--subject", subject]
    if seed is not None:
        sim += ["--seed", str(seed)]
    out.append((CAN_SIM, "services.sensor_io.can.sim.main", sim))
    return out


def wait_for(pred, timeout_s: float, poll_s: float = 0.05) -> bool:
    """Poll ``pred`` until true or the timeout (used for process-level conditions only)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(poll_s)
    return bool(pred())


def default_config_path(backend: str = "sim") -> str | None:
    """The repository's deploy/config/default.toml (can_sim.toml for ``backend`` "can"), if present."""
    name = "can_sim.toml" if backend == "can" else "default.toml"
    here = Path(__file__).resolve().parents[1] / "deploy" / "config" / name
    return str(here) if here.is_file() else None
