"""The committed Zenoh router config (deploy/zenoh/router.json5) enforces the lab network's access
control (docs/architecture.md, safety invariants): only authenticated identities connect, only ``reference`` publishes
references, only the two console identities ``operator`` and ``trial`` (the protocol tool, a
deliberate choice: docs/deploy.md section 2) publish the e-stop / re-arm and query or change configs.

The router is a router-mode session of the pinned eclipse-zenoh opened in this process from the
committed file (only the listen endpoint changed to a free loopback port, and the credentials path
mapped from its container path to the repository file through compose's mounts). Clients load the
committed ``client-<role>.json5`` files (endpoint changed to that router, connect timeout bounded).

"Sees nothing" assertions first prove the same path delivers for the allowed identity, then send
the forbidden message, then an allowed sentinel after it, and only then assert absence.
"""

from __future__ import annotations

import importlib.metadata
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from tests.deploy.deploy_model import (
    DEV_CREDENTIALS,
    REPO,
    ROLES,
    ROUTER_CONFIG,
    WAIT_S,
    Inbox,
    client_conf,
    client_config_path,
    config_json,
    dictionary,
    open_router,
    publish_until_seen,
    router_host_path,
)

ABSENT_S = 0.5  #: extra bounded wait before asserting that something did not arrive

# ---------------------------------------------------------------------------- the ACL as data
ACL = config_json(ROUTER_CONFIG, "access_control")
RULES = {r["id"]: r for r in ACL["rules"]}
SUBJECT_OF_USER = {u: s["id"] for s in ACL["subjects"] for u in s.get("usernames", [])}


def granted(role: str, flow: str, message: str) -> list[str]:
    """Key expressions the ACL allows ``role`` for (flow, message)."""
    subject = SUBJECT_OF_USER[role]
    out = []
    for policy in ACL["policies"]:
        if subject in policy["subjects"]:
            for rid in policy["rules"]:
                r = RULES[rid]
                if r["permission"] == "allow" and flow in r["flows"] and message in r["messages"]:
                    out.extend(r["key_exprs"])
    return sorted(set(out))


def may(role: str, flow: str, message: str, key: str) -> bool:
    return any(zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key)) for k in granted(role, flow, message))


#: the identities a person at the console runs: e-stop / re-arm
CONTROL = ("trial", "operator")
#: who may read services' configs (exo/{arm}/{service}/config), and who may change them (.../config/set)
READERS = ("recorder", "trial", "operator")
CHANGERS = ("operator",)
SERVES_CONFIG = [r for r in ROLES if r not in ("operator", "viewer")]
#: the services a role's process declares (liveliness, Status, config): control = estimator + reference
SERVICES_OF = {role: ["estimator", "reference"] if role == "control" else [role] for role in ROLES}


def own_config_keys(role: str) -> list[str]:
    return [k for svc in SERVICES_OF[role] for k in (f"exo/*/{svc}/config", f"exo/*/{svc}/config/set")]

#: what each identity may SEND (ingress at the router): the whole power of an identity
EXPECTED_INGRESS = {
    role: {
        "put": {"sensor_io": ["exo/*/sensors", "exo/*/status/sensor_io", "exo/*/truth"],
                "estimator": ["exo/*/status/estimator", "exo/*/torque"],
                "reference": ["exo/*/reference", "exo/*/status/reference"],
                "control": ["exo/*/reference", "exo/*/status/estimator", "exo/*/status/reference", "exo/*/torque"],
                "mirror": ["exo/*/mirror", "exo/*/status/mirror"],
                "recorder": ["exo/*/status/recorder"],
                "trial": ["exo/*/status/trial", "exo/estop", "exo/trial/cue"],
                "operator": ["exo/estop"],
                "viewer": []}[role],
        "delete": [],
        "declare_subscriber": {"sensor_io": ["exo/*/reference", "exo/estop", "exo/trial/cue"],
                               "estimator": ["exo/*/sensors", "exo/estop"],
                               "reference": ["exo/*/mirror", "exo/*/sensors", "exo/*/torque", "exo/estop"],
                               "control": ["exo/*/mirror", "exo/*/sensors", "exo/*/torque", "exo/estop"],
                               "mirror": ["exo/*/sensors", "exo/estop"],
                               "recorder": ["exo/**"],
                               "trial": ["exo/*/reference", "exo/*/sensors", "exo/*/status/*", "exo/estop"],
                               "operator": ["exo/*/status/*", "exo/estop"],
                               "viewer": ["exo/**"]}[role],
        "query": (["exo/*/*/config"] if role in READERS else []) + (
            ["exo/*/*/config/set"] if role in CHANGERS else []),
        "declare_queryable": own_config_keys(role) if role in SERVES_CONFIG else [],
        "reply": own_config_keys(role) if role in SERVES_CONFIG else [],
        "liveliness_token": [] if role == "operator" else [f"exo/alive/*/{svc}" for svc in SERVICES_OF[role]],
        "declare_liveliness_subscriber": ["exo/alive/**"],
        "liveliness_query": ["exo/alive/**"],
    }
    for role in ROLES
}


#: what the router FORWARDS to each identity (egress): what it can learn
EXPECTED_EGRESS = {
    role: {
        "put": {"sensor_io": ["exo/*/reference", "exo/estop", "exo/trial/cue"],
                "estimator": ["exo/*/sensors", "exo/estop"],
                "reference": ["exo/*/mirror", "exo/*/sensors", "exo/*/torque", "exo/estop"],
                "control": ["exo/*/mirror", "exo/*/sensors", "exo/*/torque", "exo/estop"],
                "mirror": ["exo/*/sensors", "exo/estop"],
                "recorder": ["exo/**"],
                "trial": ["exo/*/reference", "exo/*/sensors", "exo/*/status/*", "exo/estop"],
                "operator": ["exo/*/status/*", "exo/estop"],
                "viewer": ["exo/**"]}[role],
        "delete": [],
        # the queries for its own queryables (the ingress rules let it declare only its own)
        "query": ["exo/*/*/config", "exo/*/*/config/set"] if role in SERVES_CONFIG else [],
        # replies to its queries: only the identities that may query
        "reply": (["exo/*/*/config"] if role in READERS else []) + (
            ["exo/*/*/config/set"] if role in CHANGERS else []),
        "liveliness_token": ["exo/alive/**"],
        "declare_subscriber": ["exo/**"],
        "declare_queryable": ["exo/**"],
    }
    for role in ROLES
}


def test_acl_denies_by_default_and_is_enabled():
    assert ACL["enabled"] is True
    assert ACL["default_permission"] == "deny"
    assert all(r["permission"] == "allow" for r in ACL["rules"])  # deny-by-default, nothing to subtract


def test_every_rule_is_used_and_every_policy_names_defined_rules():
    used = {r for p in ACL["policies"] for r in p["rules"]}
    assert used == set(RULES)


@pytest.mark.parametrize("role", ROLES)
def test_each_identity_sends_only_its_own_keys(role):
    actual = {m: granted(role, "ingress", m) for m in EXPECTED_INGRESS[role]}
    assert actual == {m: sorted(v) for m, v in EXPECTED_INGRESS[role].items()}


@pytest.mark.parametrize("role", ROLES)
def test_each_identity_receives_only_what_it_needs(role):
    actual = {m: granted(role, "egress", m) for m in EXPECTED_EGRESS[role]}
    assert actual == {m: sorted(v) for m, v in EXPECTED_EGRESS[role].items()}


@pytest.mark.parametrize("arm", ["right", "left"])
def test_only_reference_may_publish_references_and_only_the_console_identities_the_estop(arm):
    # the reference service (separate layout) and the control process hosting it (composed layout)
    assert [r for r in ROLES if may(r, "ingress", "put", f"exo/{arm}/reference")] == ["reference", "control"]
    assert [r for r in ROLES if may(r, "ingress", "put", f"exo/{arm}/torque")] == ["estimator", "control"]
    assert [r for r in ROLES if may(r, "ingress", "put", "exo/estop")] == list(CONTROL)
    for service in ("sensor_io", "estimator", "reference", "mirror", "recorder"):
        assert [r for r in ROLES if may(r, "ingress", "query", f"exo/{arm}/{service}/config")] == list(READERS)
        assert [r for r in ROLES if may(r, "ingress", "query", f"exo/{arm}/{service}/config/set")] == list(CHANGERS)


def test_every_identity_has_credentials_a_subject_and_a_client_config():
    users = dictionary()
    assert sorted(users) == sorted(ROLES)
    assert sorted(SUBJECT_OF_USER) == sorted(ROLES)
    assert all(p.startswith("DEVELOPMENT-ONLY-") for p in users.values())
    for role in ROLES:
        usrpwd = config_json(client_config_path(role), "transport/auth/usrpwd")
        assert (usrpwd["user"], usrpwd["password"]) == (role, users[role])
        assert config_json(client_config_path(role), "mode") == "client"
        assert "DEVELOPMENT ONLY" in client_config_path(role).read_text()


def test_router_config_as_committed():
    assert importlib.metadata.version("eclipse-zenoh") == "1.10.2"
    assert config_json(ROUTER_CONFIG, "mode") == "router"
    assert config_json(ROUTER_CONFIG, "listen/endpoints") == ["tcp/0.0.0.0:7447"]
    assert config_json(ROUTER_CONFIG, "scouting/multicast/enabled") is False
    dict_file = config_json(ROUTER_CONFIG, "transport/auth/usrpwd/dictionary_file")
    assert router_host_path(dict_file) == DEV_CREDENTIALS


# ---------------------------------------------------------------------------- a live router
@pytest.fixture(scope="module")
def lab_router() -> Iterator[str]:
    """The committed router config in a router-mode session of the pinned zenoh; yields its endpoint."""
    session, endpoint = open_router()
    try:
        yield endpoint
    finally:
        session.close()


@pytest.fixture
def connect(lab_router) -> Iterator[Callable[..., zenoh.Session]]:
    """``connect(role)`` opens a client session with that role's committed config; all closed after."""
    opened: list[zenoh.Session] = []

    def _connect(role: str | None, **kw) -> zenoh.Session:
        s = zenoh.open(client_conf(lab_router, role, **kw))
        opened.append(s)
        return s

    yield _connect
    for s in reversed(opened):
        s.close()


def assert_not_delivered(allowed: zenoh.Session, forbidden: zenoh.Session, key: str, inbox: Inbox) -> None:
    """The allowed identity's put on ``key`` reaches ``inbox``; the forbidden one's does not."""
    assert publish_until_seen(allowed, key, b"allowed-before", inbox), f"{key}: the allowed path does not deliver"
    pub = forbidden.declare_publisher(key)
    pub.put(b"forbidden-publisher")
    forbidden.put(key, b"forbidden-put")
    pub.undeclare()
    assert publish_until_seen(allowed, key, b"allowed-after", inbox)
    with inbox.cond:
        inbox.cond.wait_for(lambda: b"forbidden-put" in inbox.items or b"forbidden-publisher" in inbox.items,
                            timeout=ABSENT_S)
        assert b"forbidden-put" not in inbox.items
        assert b"forbidden-publisher" not in inbox.items


def config_queryable(session: zenoh.Session, key: str, inbox: Inbox) -> list[zenoh.Queryable]:
    """The config queryables as a service declares them (exo_runtime.host.Host._serve_config): reads
    on ``key``, changes on ``key/set``; each records the query's payload (a change prefixed
    ``set:``) and replies on its own key."""

    def on(k: str, tag: bytes):
        def on_query(query: zenoh.Query) -> None:
            inbox.add(tag + (query.payload.to_bytes() if query.payload is not None else b""))
            query.reply(k, b"effective-config")
        return on_query

    return [session.declare_queryable(key, on(key, b"")),
            session.declare_queryable(f"{key}/set", on(f"{key}/set", b"set:"))]


def ok_replies(session: zenoh.Session, selector: str, payload: bytes, timeout: float = 2.0) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in session.get(selector, payload=payload, timeout=timeout)
            if r.ok is not None]


def answered(session: zenoh.Session, selector: str, payload: bytes) -> list[bytes]:
    """The replies of the first query that reaches a queryable: a queryable declared just before is
    not routed yet, and a query sent before that gets no reply at all (retried, bounded)."""
    deadline = time.monotonic() + WAIT_S
    while True:
        replies = ok_replies(session, selector, payload, timeout=1.0)
        if replies or time.monotonic() > deadline:
            return replies
        threading.Event().wait(0.05)  # retry pacing, not synchronisation: the loop ends on a reply


# ---------------------------------------------------------------------------- authentication
def test_committed_router_config_opens_in_pinned_zenoh(lab_router, connect):
    assert importlib.metadata.version("eclipse-zenoh") == "1.10.2"
    s = connect("reference")
    assert len(s.info.routers_zid()) == 1


BAD_IDENTITIES = {"no credentials": {"role": None},
                  "wrong password": {"role": "reference", "password": "not-the-password"},
                  "unknown user": {"role": "reference", "user": "intruder"}}


@pytest.mark.parametrize("who", BAD_IDENTITIES)
def test_unauthenticated_clients_are_refused(lab_router, who):
    with pytest.raises(zenoh.ZError):
        s = zenoh.open(client_conf(lab_router, **BAD_IDENTITIES[who]))
        s.close()


@pytest.mark.parametrize("who", BAD_IDENTITIES)
def test_unauthenticated_peers_get_no_link(lab_router, who):
    """A peer-mode session opens even when its connects fail; the router still never links it."""
    s = zenoh.open(client_conf(lab_router, mode="peer", **BAD_IDENTITIES[who]))
    try:
        assert s.info.routers_zid() == [] and s.info.peers_zid() == []
    finally:
        s.close()
    ok = zenoh.open(client_conf(lab_router, role="reference", mode="peer"))
    try:
        assert len(ok.info.routers_zid()) == 1  # the same path links with the right credentials
    finally:
        ok.close()


@pytest.mark.parametrize("who", ["no credentials", "wrong password"])
def test_unauthenticated_cannot_move_stop_or_reconfigure(lab_router, connect, who):
    """Nothing an unauthenticated client tries arrives: not a reference, not an e-stop/re-arm, not a
    config query or change; the same paths deliver for the right identities."""
    refs, estops, queries = Inbox(), Inbox(), Inbox()
    keep = [connect("recorder").declare_subscriber("exo/**", refs.on_sample),
            connect("sensor_io").declare_subscriber("exo/estop", estops.on_sample),
            config_queryable(connect("reference"), "exo/right/reference/config", queries)]
    assert publish_until_seen(connect("reference"), "exo/right/reference", b"ref-ok", refs)
    assert publish_until_seen(connect("operator"), "exo/estop", b"estop-ok", estops)
    assert answered(connect("operator"), "exo/right/reference/config", b"query-ok") == [b"effective-config"]

    kw = {"role": None} if who == "no credentials" else {"role": "reference", "password": "guess"}
    try:
        intruder = zenoh.open(client_conf(lab_router, **kw))
    except zenoh.ZError:
        intruder = None  # refused at connection: nothing can be sent
    if intruder is not None:
        try:
            intruder.put("exo/right/reference", b"intruder")
            intruder.put("exo/estop", b"intruder")
            assert ok_replies(intruder, "exo/right/reference/config", b"intruder") == []
        finally:
            intruder.close()
    assert publish_until_seen(connect("reference"), "exo/right/reference", b"ref-after", refs)
    assert publish_until_seen(connect("operator"), "exo/estop", b"estop-after", estops)
    assert answered(connect("operator"), "exo/right/reference/config", b"query-after") == [b"effective-config"]
    assert b"intruder" not in refs.items + estops.items + queries.items
    assert len(keep) == 3


# ---------------------------------------------------------------------------- publishing
def test_reference_identity_publishes_references_to_the_recorder_and_sensor_io(connect):
    recorder, sensor_io = Inbox(), Inbox()
    _subs = [connect("recorder").declare_subscriber("exo/**", recorder.on_sample),
             connect("sensor_io").declare_subscriber("exo/right/reference", sensor_io.on_sample)]
    ref = connect("reference")
    assert publish_until_seen(ref, "exo/right/reference", b"q_ref", recorder)
    assert publish_until_seen(ref, "exo/right/reference", b"q_ref-2", sensor_io)


@pytest.mark.parametrize("role", ["estimator", "sensor_io", "mirror", "recorder", "trial", "operator"])
def test_no_other_identity_publishes_references(connect, role):
    inbox = Inbox()
    _sub = connect("recorder").declare_subscriber("exo/**", inbox.on_sample)
    assert_not_delivered(connect("reference"), connect(role), "exo/right/reference", inbox)


@pytest.mark.parametrize("sender", CONTROL)
def test_console_identities_publish_estop_to_every_service(connect, sender):
    inboxes = {role: Inbox() for role in ROLES if role != sender}
    _subs = [connect(role).declare_subscriber("exo/estop", inbox.on_sample) for role, inbox in inboxes.items()]
    op = connect(sender)
    for role, inbox in inboxes.items():
        assert publish_until_seen(op, "exo/estop", f"estop-{sender}-{role}".encode(), inbox), role


@pytest.mark.parametrize("role", ["reference", "estimator", "sensor_io", "mirror", "recorder"])
def test_no_other_identity_publishes_the_estop_or_rearm(connect, role):
    inbox = Inbox()
    _sub = connect("reference").declare_subscriber("exo/estop", inbox.on_sample)
    assert_not_delivered(connect("operator"), connect(role), "exo/estop", inbox)


@pytest.mark.parametrize(("role", "key", "owner"), [
    ("estimator", "exo/right/status/reference", "reference"),   # a forged Status of another service
    ("recorder", "exo/right/sensors", "sensor_io"),             # the recorder only reads
    ("reference", "exo/right/torque", "estimator"),
    ("estimator", "exo/left/mirror", "mirror"),
    ("sensor_io", "exo/trial/cue", "trial"),
])
def test_services_publish_only_their_own_keys(connect, role, key, owner):
    inbox = Inbox()
    _sub = connect("recorder").declare_subscriber("exo/**", inbox.on_sample)
    assert_not_delivered(connect(owner), connect(role), key, inbox)


def test_the_control_identity_publishes_torque_and_references_and_nothing_else(connect):
    """The composed layout's identity (compose's control-X): the estimator's and the reference's outputs
    and Status reach the recorder and sensor_io; sensors, mirror targets, cues, e-stops, other
    services' Status do not."""
    recorder, sensor_io = Inbox(), Inbox()
    _subs = [connect("recorder").declare_subscriber("exo/**", recorder.on_sample),
             connect("sensor_io").declare_subscriber("exo/right/reference", sensor_io.on_sample)]
    control = connect("control")
    assert publish_until_seen(control, "exo/right/reference", b"control-ref", sensor_io)
    for key in ("exo/right/torque", "exo/left/reference", "exo/right/status/estimator", "exo/right/status/reference"):
        assert publish_until_seen(control, key, f"control:{key}".encode(), recorder), key
    for key, owner in [("exo/right/sensors", "sensor_io"), ("exo/right/mirror", "mirror"), ("exo/trial/cue", "trial"),
                       ("exo/estop", "operator"), ("exo/right/status/sensor_io", "sensor_io")]:
        assert_not_delivered(connect(owner), control, key, recorder)


def test_the_control_chain_flows(connect):
    """sensors -> estimator, mirror; torque -> reference; mirror -> reference; cue -> sensor_io."""
    chain = [("sensor_io", "exo/right/sensors", "estimator", "exo/right/sensors"),
             ("sensor_io", "exo/left/sensors", "mirror", "exo/*/sensors"),
             ("estimator", "exo/right/torque", "reference", "exo/right/torque"),
             ("mirror", "exo/right/mirror", "reference", "exo/right/mirror"),
             ("trial", "exo/trial/cue", "sensor_io", "exo/trial/cue")]
    for publisher, key, subscriber, sub_key in chain:
        inbox = Inbox()
        sub = connect(subscriber).declare_subscriber(sub_key, inbox.on_sample)
        assert publish_until_seen(connect(publisher), key, key.encode(), inbox), f"{publisher} -> {subscriber}"
        sub.undeclare()


# ---------------------------------------------------------------------------- config queries
@pytest.mark.parametrize("role", READERS)
@pytest.mark.parametrize("selector", ["exo/right/reference/config", "exo/*/*/config", "exo/right/*/config"])
def test_reader_identities_read_configs(connect, role, selector):
    queries = Inbox()
    _q = config_queryable(connect("reference"), "exo/right/reference/config", queries)
    reader = connect(role)
    assert answered(reader, selector, b"") == [b"effective-config"]
    assert queries.wait_for(b"")


@pytest.mark.parametrize("selector", ["exo/right/reference/config/set", "exo/*/*/config/set"])
def test_only_the_operator_changes_configs(connect, selector):
    queries = Inbox()
    _q = config_queryable(connect("reference"), "exo/right/reference/config", queries)
    op = connect("operator")
    change = b"change by operator: reference.pd.kp"
    assert answered(op, selector, change) == [b"effective-config"]
    assert queries.wait_for(b"set:" + change)


def test_trial_identity_runs_the_protocol_paths(connect):
    """What the trial runner does on a deployed stack (services/trial/runner.py), identity by identity:
    its cue reaches sensor_io, its hold / re-arm reaches the reference, its scheme and subject
    changes reach the estimator, reference and sensor_io queryables, and it sees sensors, references,
    the reference's Status and liveliness."""
    trial = connect("trial")
    cues, estops = Inbox(), Inbox()
    _subs = [connect("sensor_io").declare_subscriber("exo/trial/cue", cues.on_sample),
             connect("reference").declare_subscriber("exo/estop", estops.on_sample)]
    assert publish_until_seen(trial, "exo/trial/cue", b"cue", cues)
    assert publish_until_seen(trial, "exo/estop", b"re-arm", estops)
    # it reads the services' configs; its scheme and subject changes go through an operator session
    # (exo trial --operator-zenoh-config): the trial identity may not change a config
    operator = connect("operator")
    for service in ("estimator", "reference", "sensor_io"):
        queries = Inbox()
        _q = config_queryable(connect(service), f"exo/right/{service}/config", queries)
        assert answered(trial, f"exo/right/{service}/config", b"") == [b"effective-config"], service
        assert answered(operator, f"exo/right/{service}/config/set", f"{service}.scheme".encode()) == [
            b"effective-config"], service
        assert queries.wait_for(f"set:{service}.scheme".encode())
    seen = Inbox()
    _watch = [trial.declare_subscriber(k, seen.on_sample) for k in
              ("exo/right/sensors", "exo/right/reference", "exo/right/status/reference")]
    for owner, key in (("sensor_io", "exo/right/sensors"), ("reference", "exo/right/reference"),
                       ("reference", "exo/right/status/reference")):
        assert publish_until_seen(connect(owner), key, key.encode(), seen), key
    _token = connect("reference").liveliness().declare_token("exo/alive/right/reference")
    alive = Inbox()
    _sub = trial.liveliness().declare_subscriber("exo/alive/**", alive.on_token, history=True)
    assert alive.wait_for("exo/alive/right/reference")


@pytest.mark.parametrize(("role", "may_read"), [("estimator", False), ("sensor_io", False), ("mirror", False),
                                               ("reference", False), ("recorder", True), ("trial", True)])
def test_no_other_identity_changes_config_and_services_do_not_read_it(connect, role, may_read):
    """Only the operator changes a config: neither a service identity nor the recorder nor the
    trial identity (a read-only identity's change, on .../config/set, never reaches the service);
    the service identities cannot even read one."""
    queries = Inbox()
    _q = config_queryable(connect("reference"), "exo/right/reference/config", queries)
    assert answered(connect("operator"), "exo/right/reference/config", b"") == [b"effective-config"]
    intruder = connect(role)
    tag = b"change-by-" + role.encode()
    assert ok_replies(intruder, "exo/right/reference/config/set", tag, timeout=1.0) == []
    assert ok_replies(intruder, "exo/*/*/config/set", tag, timeout=1.0) == []
    if may_read:
        assert answered(intruder, "exo/right/reference/config", b"") == [b"effective-config"]
    else:
        assert ok_replies(intruder, "exo/right/reference/config", b"read-by-" + role.encode(), timeout=1.0) == []
    assert answered(connect("operator"), "exo/right/reference/config/set", b"operator-after") == [b"effective-config"]
    assert queries.wait_for(b"set:operator-after")
    assert not [q for q in queries.items if role.encode() in q]


def test_a_service_cannot_serve_another_services_config(connect):
    """A forged config queryable (the estimator answering for the reference) gets no query."""
    real, forged = Inbox(), Inbox()
    _qs = [config_queryable(connect("reference"), "exo/right/reference/config", real),
           config_queryable(connect("estimator"), "exo/right/reference/config", forged)]
    assert answered(connect("operator"), "exo/right/reference/config", b"who") == [b"effective-config"]
    assert real.wait_for(b"who")
    assert forged.items == []


# ---------------------------------------------------------------------------- liveliness
def test_operator_and_health_check_see_liveliness(connect):
    _token = connect("reference").liveliness().declare_token("exo/alive/right/reference")
    seen = Inbox()
    _sub = connect("operator").liveliness().declare_subscriber("exo/alive/**", seen.on_token, history=True)
    assert seen.wait_for("exo/alive/right/reference")
    # `exo status --check reference --arm right` runs with the service's own identity
    health = connect("reference")
    for selector in ("exo/alive/**", "exo/alive/right/reference"):
        keys = [str(r.ok.key_expr) for r in health.liveliness().get(selector, timeout=2.0) if r.ok is not None]
        assert keys == ["exo/alive/right/reference"], selector


@pytest.mark.parametrize(("service", "arm", "expected"), [("reference", "right", 0), ("reference", "left", 1),
                                                          ("estimator", "right", 1)])
def test_the_compose_health_check_command(lab_router, connect, service, arm, expected):
    """The exact healthcheck of compose.yaml, run as a process with the service's committed client
    config: exit 0 iff the service's own liveliness token is up."""
    _token = connect("reference").liveliness().declare_token("exo/alive/right/reference")
    seen = Inbox()
    _sub = connect("operator").liveliness().declare_subscriber("exo/alive/**", seen.on_token, history=True)
    assert seen.wait_for("exo/alive/right/reference")
    exo = Path(sys.executable).with_name("exo")
    argv = [str(exo), "status", "--check", service, "--arm", arm,
            "--zenoh-config", str(client_config_path(service)), "--connect", lab_router]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=60, cwd=REPO)
    assert done.returncode == expected, done.stderr[-2000:]


def test_a_service_cannot_fake_another_services_liveliness(connect):
    seen = Inbox()
    _sub = connect("operator").liveliness().declare_subscriber("exo/alive/**", seen.on_token, history=True)
    estimator = connect("estimator")
    _tokens = [estimator.liveliness().declare_token("exo/alive/right/reference"),  # a forged "reference is up"
               estimator.liveliness().declare_token("exo/alive/right/estimator")]
    assert seen.wait_for("exo/alive/right/estimator")
    with seen.cond:
        seen.cond.wait_for(lambda: "exo/alive/right/reference" in seen.items, timeout=ABSENT_S)
    assert "exo/alive/right/reference" not in seen.items
