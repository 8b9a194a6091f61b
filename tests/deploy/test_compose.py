"""deploy/compose.yaml as docker compose would run it (no Docker engine needed): it parses, every
service runs a console script of pyproject.toml under its own Zenoh identity, every file it names
exists behind a mount, the profiles start what docs/deploy.md says, and nothing restarts into
motion or runs twice."""

from __future__ import annotations

import importlib.metadata
import subprocess
import sys
from itertools import chain, combinations
from pathlib import Path, PurePosixPath

import pytest
import zenoh

from exo_runtime import realtime, watchdog
from exo_ul8.config import load_config
from tests.deploy.deploy_model import (
    DEPLOY,
    DEV_CREDENTIALS,
    PER_ARM_ROLES,
    REPO,
    ROUTER_CONFIG,
    ZENOH_DIR,
    Inbox,
    active_services,
    client_conf,
    config_json,
    console_scripts,
    free_port,
    hardware_env,
    host_path,
    hosted,
    jobs,
    liveliness_check,
    load_compose,
    mounts,
    open_router,
    option,
    profiles_of,
    role_of,
    sim_env,
)

ENVS = {"sim": sim_env(), "hardware": hardware_env()}
ALL_PROFILES = {"sim", "hardware", "composed", "separate", "mirror", "tools", "viewer"}
#: the jobs of a whole stack (either layout): both arms of the control chain and the recorder
STACK_JOBS = {(c, a) for c in ("sensor_io", "estimator", "reference", "recorder") for a in ("right", "left")}
HEARTBEAT_CHECK = ["python", "-m", "exo_runtime.watchdog", "check"]


def exo_services(compose: dict) -> dict[str, dict]:
    """Services running the project's image (everything but the Zenoh router)."""
    return {n: s for n, s in compose["services"].items() if s.get("image", "").startswith("exo-ul8")}


def arm_of(argv: list[str]) -> str | None:
    return option(argv, "--arm")


@pytest.fixture(scope="module")
def sim() -> dict:
    return load_compose(ENVS["sim"])


@pytest.fixture(scope="module")
def hw() -> dict:
    return load_compose(ENVS["hardware"])


def test_compose_parses_with_the_services_of_both_arms(sim):
    services = exo_services(sim)
    for layout in ("composed", "separate"):
        up = active_services(sim, {"sim", layout, "mirror"})
        done = set(chain(*(jobs(s) for n, s in up.items() if n != "router")))
        assert STACK_JOBS | {("mirror", "right"), ("mirror", "left")} <= done, layout
    control = ["exo", "run", "estimator", "reference"]
    assert {n: s["command"][:4] for n, s in services.items() if n.startswith("control-")} == {
        "control-right": control, "control-left": control}
    assert "router" in sim["services"]


def test_every_command_is_a_console_script_of_pyproject(sim):
    scripts = console_scripts()
    for name, svc in exo_services(sim).items():
        assert svc["command"][0] in scripts, name
        test = svc.get("healthcheck", {}).get("test")
        if test:
            assert liveliness_check(test)[0] in scripts, name


def test_every_healthcheck_first_checks_the_watchdogs_heartbeat(sim):
    """The heartbeat file the healthcheck reads is the one the process's watchdog writes (EXO_WATCHDOG,
    which parses); the liveliness check runs after it."""
    for name, svc in exo_services(sim).items():
        if "healthcheck" not in svc:
            continue
        test = svc["healthcheck"]["test"]
        assert test[1:5] == HEARTBEAT_CHECK and test[6] == "--", name
        opts = watchdog.parse_options(svc["environment"]["EXO_WATCHDOG"])
        assert opts.heartbeat_file == test[5] == "/tmp/exo-heartbeat", name
        assert opts.stall_s > 0 and opts.fault_s > 0 and opts.router_s > 0, name
    assert "EXO_WATCHDOG" not in sim["services"]["operator"]["environment"]  # a tool, not a host


def test_the_control_path_may_use_the_real_time_options(sim, hw):
    """sensor_io and the control containers (docs/realtime.md): SCHED_FIFO and locked memory permitted
    to the unprivileged user (rtprio, memlock limits; SYS_NICE), their options valid; nothing else."""
    assert hardware_env()["COMPOSE_FILE"] == "compose.yaml:compose.realtime.yaml"
    assert "COMPOSE_FILE" not in sim_env()  # the default stack asks for no limit an engine may refuse
    for compose, limits in ((sim, False), (hw, True)):
        for name, svc in exo_services(compose).items():
            control_path = name.startswith(("sensor-io-", "control-"))
            assert ("SYS_NICE" in svc.get("cap_add", [])) == control_path, name
            if not control_path or not limits:
                assert "ulimits" not in svc, name
            if not control_path:
                continue
            assert svc["cap_add"] == ["SYS_NICE"] and svc["cap_drop"] == ["ALL"], name
            if limits:
                assert svc["ulimits"] == {"rtprio": {"soft": 98, "hard": 98}, "memlock": {"soft": -1, "hard": -1}}
            text = svc["environment"]["EXO_REALTIME"]
            opts = realtime.effective(load_config(None).arm("right"), text)  # validated as the service does
            assert opts["realtime.policy"] == "fifo" and opts["realtime.lock_memory"] is True, name
            assert opts["realtime.priority"] == (80 if name.startswith("sensor-io-") else 70), name
    quiet = load_compose({**ENVS["sim"], "EXO_REALTIME_CONTROL": "", "EXO_REALTIME_SENSOR_IO": ""})
    assert {s["environment"]["EXO_REALTIME"] for s in exo_services(quiet).values() if "EXO_REALTIME" in
            s.get("environment", {})} == {""}


def test_the_zenoh_image_is_the_installed_zenoh_version(sim):
    image, _, tag = sim["services"]["router"]["image"].partition(":")
    assert image == "eclipse/zenoh"
    assert tag == importlib.metadata.version("eclipse-zenoh") == "1.10.2"


@pytest.mark.parametrize("env_name", ["sim", "hardware"])
def test_every_config_file_a_service_names_is_mounted_and_exists(env_name):
    compose = load_compose(ENVS[env_name])
    for name, svc in exo_services(compose).items():
        argv = svc["command"] + svc.get("healthcheck", {}).get("test", [])[1:]
        named = [option(argv, "--config"), option(argv, "--zenoh-config"), svc.get("environment", {}).get(
            "EXO_ZENOH_CONFIG")]
        for container_path in filter(None, named):
            src = host_path(svc, container_path)
            assert src is not None, f"{name}: nothing mounted at {container_path}"
            if env_name == "hardware" and container_path.startswith("/etc/exo/zenoh/"):
                # the lab's own credentials, outside the repository (see the test below)
                continue
            assert src.is_file(), f"{name}: {container_path} is {src}, which does not exist"
        assert all(m.read_only for m in mounts(svc) if m.target != PurePosixPath("/trials")), name


@pytest.mark.parametrize("env_name", ["sim", "hardware"])
def test_the_deployment_toml_loads(env_name):
    """The TOML every service is started with passes the contract's validation (exo_ul8.config.SPEC)."""
    compose = load_compose(ENVS[env_name])
    svc = next(s for s in exo_services(compose).values() if s["command"][0] == "exo-reference")
    path = host_path(svc, option(svc["command"], "--config"))
    cfg = load_config(path)
    for arm in ("right", "left"):
        cfg.arm(arm)


def test_the_router_runs_the_committed_config_with_credentials_mounted_read_only(sim):
    router = sim["services"]["router"]
    cmd = router["command"]
    cfg = host_path(router, option(cmd, "--config"))
    assert cfg == ROUTER_CONFIG
    dictionary = host_path(router, config_json(ROUTER_CONFIG, "transport/auth/usrpwd/dictionary_file"))
    assert dictionary == DEV_CREDENTIALS and dictionary.is_file()
    assert all(m.read_only for m in mounts(router))
    assert option(cmd, "--rest-http-port") == "none"  # the REST plugin would bypass the access control
    assert router["init"] is True
    assert router["restart"] == "unless-stopped"
    assert any(p.endswith(":7447:7447/tcp") for p in router["ports"])


def test_each_service_runs_under_its_own_identity(sim):
    """The client config a service gets carries the credentials of its role, and only that one."""
    for name, svc in exo_services(sim).items():
        role = role_of(svc)
        zcfg = option(svc["command"], "--zenoh-config") or svc["environment"]["EXO_ZENOH_CONFIG"]
        assert zcfg == f"/etc/exo/zenoh/client-{role}.json5", name
        src = host_path(svc, zcfg)
        assert src == ZENOH_DIR / f"client-{role}.json5"
        assert config_json(src, "transport/auth/usrpwd/user") == role
        zenoh_mounts = [m for m in mounts(svc) if m.source.parent == ZENOH_DIR]
        assert [m.source for m in zenoh_mounts] == [src], f"{name} sees other identities' files"


def test_health_is_the_liveliness_of_the_service_itself(sim):
    for name, svc in exo_services(sim).items():
        if name == "operator":
            continue
        arm = arm_of(svc["command"])
        test = liveliness_check(svc["healthcheck"]["test"])
        assert test[:3] == ["exo", "status", "--check"] and test[4] == "--arm", name
        # a composed process: its last component's token (all are declared at once, once every one is wired)
        assert test[3] == hosted(svc)[-1], name
        assert test[5] == (arm if arm != "both" else "right"), name  # a both-arms process: its right token
        assert option(test, "--zenoh-config") == option(svc["command"], "--zenoh-config"), name
        assert option(test, "--connect") == option(svc["command"], "--connect"), name


def test_restarts_never_move_anything(sim):
    """unless-stopped is safe because every service comes up in hold (docs/deploy.md); tools never restart."""
    for name, svc in exo_services(sim).items():
        expected = "no" if name == "operator" else "unless-stopped"
        assert svc["restart"] == expected, name
        assert svc["stop_signal"] == "SIGTERM"


@pytest.mark.parametrize("env_name", ["sim", "hardware"])
def test_one_deployment_config_for_every_service(env_name):
    compose = load_compose(ENVS[env_name])
    configs = {option(s["command"], "--config") for s in exo_services(compose).values()
               if option(s["command"], "--config")}
    expected = {"sim": "/etc/exo/default.toml", "hardware": "/etc/exo/can_lab.toml"}[env_name]
    assert configs == {expected}


def test_default_up_is_the_simulated_stack_in_the_composed_layout(sim):
    profiles = profiles_of(ENVS["sim"])
    assert profiles == {"sim", "composed"}
    up = active_services(sim, profiles)
    assert sorted(up) == ["control-left", "control-right", "recorder", "router", "sensor-io-sim-left",
                          "sensor-io-sim-right"]
    assert set(chain(*(jobs(s) for n, s in up.items() if n != "router"))) == STACK_JOBS
    for arm in ("right", "left"):
        assert jobs(up[f"control-{arm}"]) == {("estimator", arm), ("reference", arm)}
    assert all(option(s["command"], "--backend") == "sim" for s in up.values()
               if s.get("command", [""])[0] == "exo-sensor-io")


def test_hardware_runs_sensor_io_on_can_with_the_host_network(hw):
    profiles = profiles_of(ENVS["hardware"])
    assert profiles == {"hardware", "composed"}
    up = active_services(hw, profiles)
    sio = [s for s in up.values() if s.get("command", [""])[0] == "exo-sensor-io"]
    assert sorted(arm_of(s["command"]) for s in sio) == ["left", "right"]
    for s in sio:
        assert option(s["command"], "--backend") == "can"
        assert option(s["command"], "--config") == "/etc/exo/can_lab.toml"
        assert s["network_mode"] == "host" and "networks" not in s  # SocketCAN is in the host's namespace
        # the router's published port, on the one address variable
        env = ENVS["hardware"]
        address, port = env.get("EXO_ROUTER_ADDRESS", "127.0.0.1"), env.get("EXO_ROUTER_PORT", "7447")
        assert option(s["command"], "--connect") == f"{env.get('EXO_ROUTER_PROTOCOL', 'tcp')}/{address}:{port}"
        assert hw["services"]["router"]["ports"] == [f"{address}:{port}:7447/tcp"]


def test_hardware_never_runs_on_the_development_credentials(hw):
    """hardware.env points the router and every service at the lab's own files, outside the repo:
    compose refuses to start until the lab has created them."""
    for name, svc in {**exo_services(hw), "router": hw["services"]["router"]}.items():
        for m in mounts(svc):
            if m.target.parts[:4] == ("/", "etc", "exo", "zenoh") or m.target in (
                    PurePosixPath("/etc/zenoh/credentials.txt"), PurePosixPath("/etc/zenoh/router.json5")):
                assert REPO not in m.source.parents, f"{name}: {m.source} is in the repository"


def test_mirror_profile_adds_the_mirror():
    profiles = profiles_of(ENVS["sim"]) | {"mirror"}
    up = active_services(load_compose(ENVS["sim"]), profiles)
    assert [s["command"][:1] for s in up.values()].count(["exo-mirror"]) == 1
    assert not any(s.get("command", [""])[0] == "exo-mirror"
                   for s in active_services(load_compose(ENVS["sim"]), {"sim"}).values())


def test_no_service_of_an_arm_can_run_twice(sim):
    """Whatever profiles are combined, either two active services share a container_name, so compose
    refuses to start (`--profile sim --profile hardware`: two sensor_io on one arm; composed and
    separate: two references on one arm), or no job (component, arm) runs twice."""
    refused = []
    for n in range(1, len(ALL_PROFILES) + 1):
        for profiles in map(set, combinations(sorted(ALL_PROFILES), n)):
            up = {k: v for k, v in active_services(sim, profiles).items() if k != "router"}
            names = [s["container_name"] for s in up.values() if "container_name" in s]
            if len(names) != len(set(names)):
                refused.append(profiles)
                continue
            done = [j for s in up.values() for j in jobs(s)]
            assert len(done) == len(set(done)), profiles
    assert {"sim", "hardware"} in refused and {"composed", "separate"} in refused


def test_the_separate_layout_does_the_same_jobs_in_one_container_each(sim):
    """COMPOSE_PROFILES=sim,separate: estimator-X and reference-X instead of control-X, under the
    estimator and reference identities, each reference after its arm's estimator is healthy."""
    composed = active_services(sim, {"sim", "composed"})
    separate = active_services(sim, {"sim", "separate"})
    assert not any(n.startswith("control-") for n in separate)
    assert {j for n, s in separate.items() if n != "router" for j in jobs(s)} == {
        j for n, s in composed.items() if n != "router" for j in jobs(s)}
    for arm in ("right", "left"):
        assert [role_of(separate[f"{c}-{arm}"]) for c in ("estimator", "reference")] == ["estimator", "reference"]
        assert separate[f"reference-{arm}"]["depends_on"][f"estimator-{arm}"] == {"condition": "service_healthy"}
        assert separate[f"reference-{arm}"]["container_name"] == composed[f"control-{arm}"]["container_name"]


def test_recorder_writes_trials_to_a_volume(sim):
    rec = next(s for s in exo_services(sim).values() if s["command"][0] == "exo-recorder")
    assert option(rec["command"], "--out") == "/trials"
    assert {"type": "volume", "source": "trials", "target": "/trials"} in rec["volumes"]
    assert "trials" in sim["volumes"]


def test_a_missing_file_stops_up_instead_of_becoming_a_directory(sim):
    """Bind mounts never let Docker create a missing source (it would make an empty directory where
    the lab's credentials should be, and start anyway)."""
    for name, svc in sim["services"].items():
        for spec in svc.get("volumes", []):
            assert isinstance(spec, dict), f"{name}: short volume syntax creates missing host paths"
            if spec["type"] == "bind":
                assert spec["bind"]["create_host_path"] is False, name
                assert spec["read_only"] is True, name


def test_services_drop_privileges(sim):
    for name, svc in exo_services(sim).items():
        assert svc["cap_drop"] == ["ALL"], name
        assert "no-new-privileges:true" in svc["security_opt"], name
        assert svc["build"] == {"context": "..", "dockerfile": "deploy/Dockerfile"}, name
        assert (DEPLOY / svc["build"]["context"]).resolve() == REPO


def test_every_healthcheck_passes_exactly_when_its_service_is_alive(sim, hw, tmp_path):
    """Each healthcheck line of compose.yaml, run as a process against the committed router config
    (its files mapped to the repository, its endpoint to this router): exit 0 once the service's
    liveliness token is up under its own identity, 1 before."""
    free_path = tmp_path / "exo-heartbeat"
    router, endpoint = open_router()
    opened: list[zenoh.Session] = []
    try:
        services = {**exo_services(sim), **{n: s for n, s in exo_services(hw).items() if n.startswith("sensor-io-can")}}
        for name, svc in services.items():
            if "healthcheck" not in svc:
                continue
            argv = list(svc["healthcheck"]["test"][1:])
            assert argv[:4] == HEARTBEAT_CHECK
            argv[0] = sys.executable
            argv[4] = str(free_path)  # no heartbeat yet (as while a service waits for its router)
            exo_at = argv.index("--") + 1
            argv[exo_at] = str(Path(sys.executable).with_name(argv[exo_at]))
            role, arm, service = role_of(svc), option(argv, "--arm"), option(argv, "--check")
            zcfg = host_path(svc, option(argv, "--zenoh-config"))
            if REPO not in zcfg.parents:  # hardware.env: the lab's file of the same role
                zcfg = ZENOH_DIR / zcfg.name
            argv[argv.index("--zenoh-config") + 1] = str(zcfg)
            if "--connect" in argv:
                argv[argv.index("--connect") + 1] = endpoint
            else:
                argv += ["--connect", endpoint]
            before = subprocess.run(argv, capture_output=True, text=True, timeout=60, cwd=REPO)
            assert before.returncode == 1 and "Traceback" not in before.stderr, f"{name}: {before.stderr[-1500:]}"
            s = zenoh.open(client_conf(endpoint, role))
            opened.append(s)
            token = s.liveliness().declare_token(f"exo/alive/{arm}/{service}")
            inbox = Inbox()
            watch = s.liveliness().declare_subscriber(f"exo/alive/{arm}/{service}", inbox.on_token, history=True)
            assert inbox.wait_for(f"exo/alive/{arm}/{service}")
            after = subprocess.run(argv, capture_output=True, text=True, timeout=60, cwd=REPO)
            assert after.returncode == 0, f"{name}: {after.stderr[-1500:]}"
            watch.undeclare()
            token.undeclare()
    finally:
        for s in opened:
            s.close()
        router.close()


@pytest.mark.parametrize("env_name", ["sim", "hardware"])
def test_one_variable_sets_the_router_address(env_name):
    """EXO_ROUTER_ADDRESS moves the published port and every host-network service together."""
    env = {**ENVS[env_name], "EXO_ROUTER_ADDRESS": "192.0.2.10", "EXO_ROUTER_PORT": "7448"}
    compose = load_compose(env)
    assert compose["services"]["router"]["ports"] == ["192.0.2.10:7448:7447/tcp"]
    for name, svc in exo_services(compose).items():
        for argv in (svc["command"], svc.get("healthcheck", {}).get("test", [])):
            connect = option(argv, "--connect")
            if connect is not None:
                assert connect.endswith("/192.0.2.10:7448"), name
    assert "EXO_ROUTER_LOCAL_ENDPOINT" not in COMPOSE_TEXT and "EXO_ROUTER_BIND" not in COMPOSE_TEXT


COMPOSE_TEXT = (DEPLOY / "compose.yaml").read_text()


@pytest.mark.parametrize("profiles", [{"sim", "composed"}, {"hardware", "composed"}, {"sim", "separate"},
                                      {"sim", "composed", "mirror"}, {"hardware", "composed", "mirror"},
                                      {"hardware", "separate", "mirror"}, {"sim", "composed", "tools"}])
def test_start_up_waits_for_a_healthy_router_and_upstream(sim, profiles):
    """Every service waits until the router (and each reference until its estimator) is healthy;
    every dependency runs in the same profiles and has a healthcheck; no cycle."""
    up = active_services(sim, profiles)
    for name, svc in up.items():
        if name == "router":
            continue
        deps = svc["depends_on"]
        assert deps["router"] == {"condition": "service_healthy"}, name
        for dep, cond in deps.items():
            assert dep in up, f"{name} depends on {dep}, which {sorted(profiles)} does not start"
            assert cond["condition"] == "service_healthy" and "healthcheck" in up[dep], (name, dep)
    for arm in ("right", "left"):
        if f"reference-{arm}" in up:  # separate: a reference without torques would only hold
            assert f"estimator-{arm}" in up[f"reference-{arm}"]["depends_on"]
    seen: set[str] = set()

    def visit(name: str, path: tuple[str, ...]) -> None:
        assert name not in path, f"dependency cycle {path + (name,)}"
        for dep in up[name].get("depends_on", {}):
            visit(dep, path + (name,))
        seen.add(name)

    for name in up:
        visit(name, ())


def test_the_router_healthcheck_passes_exactly_when_the_router_listens(sim):
    """The router's healthcheck line, run as a shell command here with the router's port (7447 in
    its container) replaced by the test router's: 1 before it listens, 0 while it does."""
    test = sim["services"]["router"]["healthcheck"]["test"]
    assert test[0] == "CMD-SHELL" and ":1D17 " in test[1] and "7447" not in test[1]
    port = free_port()
    line = test[1].replace(":1D17 ", f":{port:04X} ")
    assert subprocess.run(["sh", "-c", line]).returncode == 1
    router, endpoint = open_router(listen=f"tcp/0.0.0.0:{port}")
    try:
        assert subprocess.run(["sh", "-c", line]).returncode == 0
    finally:
        router.close()


def test_per_arm_identities_mount_each_arms_own_file():
    """EXO_ARM_IDENTITY_RIGHT/LEFT (make_lab_credentials.py --per-arm): each arm's sensor_io,
    estimator and reference get that arm's client file, at the same path in the container."""
    env = {**ENVS["hardware"], "EXO_ARM_IDENTITY_RIGHT": "-right", "EXO_ARM_IDENTITY_LEFT": "-left"}
    compose = load_compose(env)
    for name, svc in exo_services(compose).items():
        role = role_of(svc)
        zcfg = option(svc["command"], "--zenoh-config") or svc["environment"]["EXO_ZENOH_CONFIG"]
        arm = option(svc["command"], "--arm")
        per_arm = role in PER_ARM_ROLES
        expected = f"client-{role}-{arm}.json5" if per_arm else f"client-{role}.json5"
        assert host_path(svc, zcfg).name == expected, name
