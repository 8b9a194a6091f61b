"""Read the committed deployment files the way docker compose and the Zenoh router do, so the tests
check the files as shipped: compose.yaml with its ``${VAR:-default}`` interpolation and env files,
container paths mapped back to repository paths through each service's bind mounts, and the
router's access-control block as data."""

from __future__ import annotations

import json
import re
import socket
import sys
import threading
import tomllib
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

import yaml
import zenoh

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
ZENOH_DIR = DEPLOY / "zenoh"
COMPOSE = DEPLOY / "compose.yaml"
ROUTER_CONFIG = ZENOH_DIR / "router.json5"
DEV_CREDENTIALS = ZENOH_DIR / "dev-credentials.txt"
SIM_ENV = DEPLOY / ".env"
HARDWARE_ENV = DEPLOY / "hardware.env"

#: the identities of the lab network (one per service role, plus the operator's tools)
ROLES = ("sensor_io", "estimator", "reference", "control", "mirror", "recorder", "trial", "operator", "viewer")
#: console script -> the role (and client-<role>.json5) the service must run as
SCRIPT_ROLE = {
    "exo-sensor-io": "sensor_io",
    "exo-estimator": "estimator",
    "exo-reference": "reference",
    "exo-mirror": "mirror",
    "exo-recorder": "recorder",
    "exo-viewer": "viewer",
    "exo": "operator",
}


#: the command of a control container (the composed layout): ``exo run COMPONENT ...``
CONTROL_COMMAND = ["exo", "run"]
#: the roles that run one process per arm (make_lab_credentials.py --per-arm splits them)
PER_ARM_ROLES = ("sensor_io", "estimator", "reference", "control")


def role_of(service: dict[str, Any]) -> str:
    """The identity a compose service runs as: its console script's role, ``control`` for ``exo run``."""
    argv = service["command"]
    return "control" if argv[:2] == CONTROL_COMMAND else SCRIPT_ROLE[argv[0]]


def hosted(service: dict[str, Any]) -> list[str]:
    """The service components a compose service's process hosts (the liveliness tokens it declares)."""
    argv = service["command"]
    if argv[:2] == CONTROL_COMMAND:
        names = []
        for a in argv[2:]:
            if a.startswith("-"):
                break
            names.append(a)
        return names
    return [SCRIPT_ROLE[argv[0]]]


def jobs(service: dict[str, Any]) -> set[tuple[str, str]]:
    """(component, arm) of every job a compose service does (a both-arm process: both arms)."""
    arm = option(service["command"], "--arm")
    arms = ["right", "left"] if arm == "both" else [arm]
    return {(c, a) for c in hosted(service) for a in arms}


def liveliness_check(test: list[str]) -> list[str]:
    """The ``exo status --check ...`` part of a service's healthcheck (after the watchdog's heartbeat
    check ``python -m exo_runtime.watchdog check FILE --``)."""
    assert test[0] == "CMD", test
    argv = test[1:]
    return argv[argv.index("--") + 1:] if "--" in argv else argv


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --------------------------------------------------------------------------- compose
def read_env_file(path: Path) -> dict[str, str]:
    """KEY=VALUE lines of a compose env file (comments and blank lines skipped)."""
    env: dict[str, str] = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        key, sep, value = line.partition("=")
        assert sep, f"{path.name}: not KEY=VALUE: {line!r}"
        env[key.strip()] = value.strip().strip("'\"")
    return env


_VAR = re.compile(r"\$(?:\$|\{(\w+)(?:(:?-)([^}]*))?\}|(\w+))")


def interpolate(value: Any, env: dict[str, str]) -> Any:
    """Compose's variable substitution: ``${VAR}``, ``${VAR:-default}``, ``${VAR-default}``, ``$$``."""
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if not isinstance(value, str):
        return value

    def sub(m: re.Match) -> str:
        if m.group(0) == "$$":
            return "$"
        name = m.group(1) or m.group(4)
        op, default = m.group(2), m.group(3)
        if op == ":-":
            return env.get(name) or default
        if op == "-":
            return env[name] if name in env else default
        return env.get(name, "")

    return _VAR.sub(sub, value)


def _merged(base: Any, over: Any) -> Any:
    """Compose's merge of an override file, for mappings (what our overrides use): keys added or
    merged, any other value replaced."""
    if isinstance(base, dict) and isinstance(over, dict):
        return {**base, **{k: _merged(base[k], v) if k in base else v for k, v in over.items()}}
    return over


def load_compose(env: dict[str, str]) -> dict[str, Any]:
    """The files of ``COMPOSE_FILE`` (default compose.yaml, ``:``-separated, relative to deploy/)
    parsed (YAML anchors and merge keys resolved), merged in order and interpolated with ``env``."""
    files = [f for f in env.get("COMPOSE_FILE", COMPOSE.name).split(":") if f]
    assert files[0] == COMPOSE.name, f"COMPOSE_FILE must start with {COMPOSE.name}: {files}"
    data: dict[str, Any] = {}
    for f in files:
        part = yaml.safe_load((DEPLOY / f).read_text())
        unknown = set(part.get("services", {})) - set(data.get("services", part["services"]))
        assert not unknown, f"{f} adds services compose.yaml does not have: {sorted(unknown)}"
        data = _merged(data, part)
    return interpolate(data, env)


def sim_env() -> dict[str, str]:
    return read_env_file(SIM_ENV)


def hardware_env() -> dict[str, str]:
    return read_env_file(HARDWARE_ENV)


def profiles_of(env: dict[str, str]) -> set[str]:
    return {p.strip() for p in env.get("COMPOSE_PROFILES", "").split(",") if p.strip()}


def active_services(compose: dict[str, Any], profiles: set[str]) -> dict[str, dict[str, Any]]:
    """Services ``docker compose up`` starts with these profiles (no profile = always)."""
    return {name: svc for name, svc in compose["services"].items()
            if not svc.get("profiles") or set(svc["profiles"]) & profiles}


@dataclass(frozen=True)
class Mount:
    source: Path  # on the host, relative sources resolved against deploy/ (compose's project dir)
    target: PurePosixPath
    read_only: bool


def mounts(service: dict[str, Any]) -> list[Mount]:
    """Bind mounts of a service (long syntax, or short ``source:target[:ro]``); named volumes skipped."""
    out = []
    for spec in service.get("volumes", []):
        if isinstance(spec, dict):
            if spec["type"] != "bind":
                continue
            source, target, read_only = spec["source"], spec["target"], bool(spec.get("read_only"))
        else:
            parts = spec.split(":")
            source, target = parts[0], parts[1]
            read_only = len(parts) > 2 and "ro" in parts[2].split(",")
            if not source.startswith((".", "/", "~")):
                continue  # a named volume
        path = Path(source).expanduser()
        out.append(Mount((DEPLOY / path).resolve() if not path.is_absolute() else path,
                         PurePosixPath(target), read_only))
    return out


def host_path(service: dict[str, Any], container_path: str) -> Path | None:
    """The host file behind ``container_path`` in this service (through a bind mount), or None."""
    p = PurePosixPath(container_path)
    for m in mounts(service):
        if p == m.target:
            return m.source
        if m.target in p.parents:
            return m.source / p.relative_to(m.target)
    return None


def named_volumes(service: dict[str, Any]) -> dict[PurePosixPath, str]:
    """Container path -> volume name of a service's named volumes (long syntax)."""
    return {PurePosixPath(v["target"]): v["source"] for v in service.get("volumes", [])
            if isinstance(v, dict) and v["type"] == "volume"}


def local_command(service: dict[str, Any], endpoint: str, volumes: dict[str, Path]) -> list[str]:
    """The command compose runs in ``service``, as a process on this host: its console script from
    this interpreter's environment, every container path mapped to the host file behind its bind
    mount (or to ``volumes[name]`` for a named volume), and the router reached at ``endpoint``: an
    existing ``--connect`` is replaced, else one is appended (the client configs name the compose
    service ``router``; the services' --connect option replaces that list)."""
    argv = list(service["command"])
    out = [str(Path(sys.executable).with_name(argv[0]))]
    for arg in argv[1:]:
        if arg.startswith("/"):
            mapped = host_path(service, arg)
            if mapped is None:
                p = PurePosixPath(arg)
                vol = next((t for t in named_volumes(service) if p == t or t in p.parents), None)
                assert vol is not None, f"{arg}: neither a bind mount nor a named volume of this service"
                mapped = volumes[named_volumes(service)[vol]] / p.relative_to(vol)
            arg = str(mapped)
        out.append(arg)
    if "--connect" in out:
        out[out.index("--connect") + 1] = endpoint
    else:
        out += ["--connect", endpoint]
    return out


def option(argv: list[str], name: str) -> str | None:
    """Value of ``--name VALUE`` in an argv list."""
    for i, a in enumerate(argv[:-1]):
        if a == name:
            return argv[i + 1]
    return None


def console_scripts() -> dict[str, str]:
    return tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]


# --------------------------------------------------------------------------- zenoh configs
def config_json(path: Path, key: str) -> Any:
    """A key of a committed Zenoh JSON5 config, as zenoh itself parses it."""
    return json.loads(zenoh.Config.from_file(str(path)).get_json(key))


def router_host_path(container_path: str) -> Path:
    """A path of the router's config inside its container, mapped back through compose's mounts
    (the defaults, i.e. the repository's files)."""
    router = load_compose(sim_env())["services"]["router"]
    found = host_path(router, container_path)
    assert found is not None, f"the router container has no mount for {container_path}"
    return found


def dictionary(path: Path = DEV_CREDENTIALS) -> dict[str, str]:
    """user -> password of a Zenoh usrpwd dictionary file."""
    out = {}
    for line in path.read_text().splitlines():
        if line.strip():
            user, sep, password = line.partition(":")
            assert sep, f"{path.name}: a line without ':' makes zenoh reject the file"
            out[user] = password
    return out


def client_config_path(role: str) -> Path:
    return ZENOH_DIR / f"client-{role}.json5"


# --------------------------------------------------------------------------- live sessions
CONNECT_TIMEOUT_MS = 2000  #: a refused client gives up after this instead of the files' 30 s
WAIT_S = 5.0  #: bound of every wait for something that must arrive


def open_router(dictionary_file: Path | None = None, config: Path = ROUTER_CONFIG,
                listen: str | None = None) -> tuple[zenoh.Session, str]:
    """The committed router config (or ``config``) in a router-mode session of the installed zenoh,
    listening on a free loopback port (of the config's protocol), or on ``listen``; the credentials
    path mapped to the repository file behind it (or ``dictionary_file``). Returns (session,
    endpoint); the caller closes the session."""
    conf = zenoh.Config.from_file(str(config))
    protocol = json.loads(conf.get_json("listen/endpoints"))[0].split("/", 1)[0]
    endpoint = listen or f"{protocol}/127.0.0.1:{free_port()}"
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    if dictionary_file is None:
        committed = json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file"))
        assert committed, f"{ROUTER_CONFIG.name} has no usrpwd dictionary_file: nothing would be authenticated"
        dictionary_file = router_host_path(committed)
    conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(dictionary_file)))
    return zenoh.open(conf), endpoint


def client_conf(endpoint: str, role: str | None, password: str | None = None, user: str | None = None,
                mode: str = "client", path: Path | None = None) -> zenoh.Config:
    """A client session config: the committed client-<role>.json5 (or ``path``; ``role=None``: no
    credentials at all) with the endpoint replaced by ``endpoint`` and a bounded connect timeout."""
    if role is None and path is None:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", "false")
    else:
        conf = zenoh.Config.from_file(str(path or client_config_path(role)))
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/timeout_ms", str(CONNECT_TIMEOUT_MS))
    if password is not None:
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    if user is not None:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
    return conf


class Inbox:
    """Collects payloads from a subscriber / liveliness subscriber / queryable callback."""

    def __init__(self) -> None:
        self.items: list[bytes | str] = []
        self.cond = threading.Condition()

    def add(self, item: bytes | str) -> None:
        with self.cond:
            self.items.append(item)
            self.cond.notify_all()

    def on_sample(self, sample: zenoh.Sample) -> None:
        self.add(sample.payload.to_bytes())

    def on_token(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self.add(str(sample.key_expr))

    def wait_for(self, item: bytes | str, timeout: float = WAIT_S) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: item in self.items, timeout=timeout)


def publish_until_seen(session: zenoh.Session, key: str, payload: bytes, inbox: Inbox) -> bool:
    """Publish like a service does (a declared publisher) until the subscriber has it (bounded):
    the first puts may precede the router's knowledge of the subscription."""
    pub = session.declare_publisher(key)
    try:
        for _ in range(int(WAIT_S / 0.1)):
            pub.put(payload)
            if inbox.wait_for(payload, timeout=0.1):
                return True
        return False
    finally:
        pub.undeclare()
