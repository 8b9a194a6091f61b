"""deploy/make_lab_credentials.py gives a lab its own credentials and TLS certificates: a router on
them (the generated router.json5: the committed access control on tls/ endpoints) lets the generated
identities in and refuses the repository's DEVELOPMENT ONLY ones, plain tcp, a certificate of
another CA and, with --mtls, a client without a certificate or with another role's."""

from __future__ import annotations

import importlib.util
import json
import stat
from pathlib import Path

import pytest
import zenoh

from tests.deploy.deploy_model import (
    DEPLOY,
    PER_ARM_ROLES,
    REPO,
    ROLES,
    ROUTER_CONFIG,
    Inbox,
    client_conf,
    config_json,
    dictionary,
    open_router,
    publish_until_seen,
)


def make_lab_credentials():
    spec = importlib.util.spec_from_file_location("make_lab_credentials", DEPLOY / "make_lab_credentials.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture
def lab_dir(tmp_path) -> Path:
    out = tmp_path / "exo-lab" / "zenoh"
    assert make_lab_credentials().main([str(out)]) == 0
    return out


def test_writes_private_random_credentials_for_every_role(lab_dir):
    users = dictionary(lab_dir / "credentials.txt")
    dev = dictionary()
    assert sorted(users) == sorted(ROLES)
    assert len(set(users.values())) == len(ROLES)
    assert not set(users.values()) & set(dev.values())
    for f in [lab_dir / "credentials.txt", *(lab_dir / f"client-{r}.json5" for r in ROLES)]:
        assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
    for role in ROLES:
        path = lab_dir / f"client-{role}.json5"
        assert config_json(path, "transport/auth/usrpwd") == {"user": role, "password": users[role],
                                                                "dictionary_file": None}
        assert config_json(path, "connect/endpoints") == ["tls/router:7447"]
        assert config_json(path, "transport/link/protocols") == ["tls"]
        assert config_json(path, "transport/link/tls/root_ca_certificate_base64")
        assert "DEVELOPMENT" not in path.read_text()
    assert stat.S_IMODE((lab_dir / "router.json5").stat().st_mode) == 0o600
    assert stat.S_IMODE((lab_dir / "ca-key.pem").stat().st_mode) == 0o600


def test_refuses_to_overwrite_without_force(lab_dir):
    before = (lab_dir / "credentials.txt").read_text()
    assert make_lab_credentials().main([str(lab_dir)]) == 1
    assert (lab_dir / "credentials.txt").read_text() == before
    assert make_lab_credentials().main([str(lab_dir), "--force"]) == 0
    assert (lab_dir / "credentials.txt").read_text() != before


def test_endpoint_option(tmp_path):
    out = tmp_path / "console"
    assert make_lab_credentials().main([str(out), "--endpoint", "tcp/192.0.2.10:7447"]) == 0
    assert config_json(out / "client-operator.json5", "connect/endpoints") == ["tcp/192.0.2.10:7447"]


def lab_router(lab_dir: Path) -> tuple[zenoh.Session, str]:
    """The generated router.json5 on a free loopback port (its certificate names 127.0.0.1)."""
    return open_router(lab_dir / "credentials.txt", config=lab_dir / "router.json5")


def lab_conf(endpoint: str, lab_dir: Path, role: str, **kw) -> zenoh.Config:
    return client_conf(endpoint, role, path=lab_dir / f"client-{role}.json5", **kw)


def test_the_lab_router_keeps_the_committed_access_control(lab_dir):
    assert config_json(lab_dir / "router.json5", "access_control") == config_json(ROUTER_CONFIG, "access_control")
    assert config_json(lab_dir / "router.json5", "listen/endpoints") == ["tls/0.0.0.0:7447"]
    assert config_json(lab_dir / "router.json5", "transport/link/protocols") == ["tls"]
    assert config_json(lab_dir / "router.json5", "transport/link/tls/enable_mtls") is False


def test_router_on_lab_credentials_admits_them_and_refuses_the_development_ones(lab_dir):
    router, endpoint = lab_router(lab_dir)
    assert endpoint.startswith("tls/")
    opened: list[zenoh.Session] = []
    try:
        def lab(role: str) -> zenoh.Session:
            s = zenoh.open(lab_conf(endpoint, lab_dir, role))
            opened.append(s)
            return s

        inbox = Inbox()
        _sub = lab("recorder").declare_subscriber("exo/**", inbox.on_sample)
        assert publish_until_seen(lab("reference"), "exo/right/reference", b"lab-ref", inbox)
        for role in ("reference", "operator"):
            with pytest.raises(zenoh.ZError):
                zenoh.open(client_conf(endpoint, role)).close()  # the committed dev client config
    finally:
        for s in opened:
            s.close()
        router.close()


def test_the_lab_router_refuses_plain_tcp_and_foreign_certificates(lab_dir, tmp_path):
    """Only TLS: a plain tcp client of the right identity gets no link (the router has no tcp
    listener), nor a TLS client that trusts another lab's CA (it cannot verify the router)."""
    other = tmp_path / "other-lab"
    assert make_lab_credentials().main([str(other)]) == 0
    router, endpoint = lab_router(lab_dir)
    try:
        with pytest.raises(zenoh.ZError):
            zenoh.open(lab_conf(endpoint.replace("tls/", "tcp/"), lab_dir, "operator")).close()
        foreign = lab_conf(endpoint, lab_dir, "operator")
        foreign.insert_json5("transport/link/tls/root_ca_certificate_base64", json.dumps(
            config_json(other / "client-operator.json5", "transport/link/tls/root_ca_certificate_base64")))
        with pytest.raises(zenoh.ZError):
            zenoh.open(foreign).close()
        ok = zenoh.open(lab_conf(endpoint, lab_dir, "operator"))
        assert len(ok.info.routers_zid()) == 1  # the same path links with the lab's own file
        ok.close()
    finally:
        router.close()


@pytest.fixture
def mtls_dir(tmp_path) -> Path:
    out = tmp_path / "mtls"
    assert make_lab_credentials().main([str(out), "--mtls"]) == 0
    return out


def test_mutual_tls_refuses_a_client_without_a_valid_certificate(mtls_dir, tmp_path):
    other = tmp_path / "other-lab"
    assert make_lab_credentials().main([str(other), "--mtls"]) == 0
    router, endpoint = lab_router(mtls_dir)
    try:
        ok = zenoh.open(lab_conf(endpoint, mtls_dir, "operator"))
        assert len(ok.info.routers_zid()) == 1
        ok.close()
        # the right password, no client certificate
        no_cert = lab_conf(endpoint, mtls_dir, "operator")
        for key in ("connect_certificate_base64", "connect_private_key_base64"):
            no_cert.insert_json5(f"transport/link/tls/{key}", "null")
        with pytest.raises(zenoh.ZError):
            zenoh.open(no_cert).close()
        # the right password, a certificate of another lab's CA
        foreign = lab_conf(endpoint, mtls_dir, "operator")
        for key in ("connect_certificate_base64", "connect_private_key_base64"):
            foreign.insert_json5(f"transport/link/tls/{key}", json.dumps(
                config_json(other / "client-operator.json5", f"transport/link/tls/{key}")))
        with pytest.raises(zenoh.ZError):
            zenoh.open(foreign).close()
    finally:
        router.close()


def test_mutual_tls_binds_each_password_to_its_role_certificate(mtls_dir):
    """With --mtls a subject matches the user name AND the certificate's common name: the
    operator's password presented with the sensor_io certificate links, but is granted nothing (its
    e-stop reaches no one), while the operator's own file stops the arm."""
    router, endpoint = lab_router(mtls_dir)
    opened: list[zenoh.Session] = []
    try:
        def open_(conf: zenoh.Config) -> zenoh.Session:
            s = zenoh.open(conf)
            opened.append(s)
            return s

        estops = Inbox()
        _sub = open_(lab_conf(endpoint, mtls_dir, "reference")).declare_subscriber("exo/estop", estops.on_sample)
        mixed = lab_conf(endpoint, mtls_dir, "operator")
        for key in ("connect_certificate_base64", "connect_private_key_base64"):
            mixed.insert_json5(f"transport/link/tls/{key}", json.dumps(
                config_json(mtls_dir / "client-sensor_io.json5", f"transport/link/tls/{key}")))
        try:
            impostor = open_(mixed)
        except zenoh.ZError:
            impostor = None  # refused outright: also fine
        operator = open_(lab_conf(endpoint, mtls_dir, "operator"))
        assert publish_until_seen(operator, "exo/estop", b"operator-before", estops)
        if impostor is not None:
            impostor.put("exo/estop", b"impostor")
        assert publish_until_seen(operator, "exo/estop", b"operator-after", estops)
        assert b"impostor" not in estops.items
    finally:
        for s in opened:
            s.close()
        router.close()


# ---------------------------------------------------------------------------- per-arm identities
@pytest.fixture
def per_arm_dir(tmp_path) -> Path:
    out = tmp_path / "per-arm"
    assert make_lab_credentials().main([str(out), "--per-arm"]) == 0
    return out


def per_arm_acl_allows(acl: dict, ident: str, flow: str, message: str, key: str) -> bool:
    rules = {r["id"]: r for r in acl["rules"]}
    subject = next(s["id"] for s in acl["subjects"] if ident in s.get("usernames", []))
    granted = [k for p in acl["policies"] if subject in p["subjects"] for rid in p["rules"]
               for k in rules[rid]["key_exprs"]
               if flow in rules[rid]["flows"] and message in rules[rid]["messages"]]
    return any(zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key)) for k in granted)


def test_per_arm_identities_write_one_arm_only(per_arm_dir):
    users = dictionary(per_arm_dir / "credentials.txt")
    per_arm = {f"{r}-{a}" for r in PER_ARM_ROLES for a in ("right", "left")}
    assert set(users) == per_arm | {"mirror", "recorder", "trial", "operator", "viewer"}
    for ident in users:
        assert config_json(per_arm_dir / f"client-{ident}.json5", "transport/auth/usrpwd/user") == ident
    acl = config_json(per_arm_dir / "router.json5", "access_control")
    # role -> (what it publishes, the services whose tokens and config it declares)
    owned = {"sensor_io": (["exo/{}/sensors"], ["sensor_io"]), "estimator": (["exo/{}/torque"], ["estimator"]),
             "reference": (["exo/{}/reference"], ["reference"]),
             "control": (["exo/{}/torque", "exo/{}/reference"], ["estimator", "reference"])}
    for role, (keys, services) in owned.items():
        for arm, other in (("right", "left"), ("left", "right")):
            ident = f"{role}-{arm}"
            for key in keys:
                assert per_arm_acl_allows(acl, ident, "ingress", "put", key.format(arm)), (ident, key)
                assert not per_arm_acl_allows(acl, ident, "ingress", "put", key.format(other)), (ident, key)
            for svc in services:
                assert per_arm_acl_allows(acl, ident, "ingress", "liveliness_token", f"exo/alive/{arm}/{svc}")
                assert not per_arm_acl_allows(acl, ident, "ingress", "liveliness_token", f"exo/alive/{other}/{svc}")
                assert not per_arm_acl_allows(acl, ident, "ingress", "declare_queryable",
                                              f"exo/{other}/{svc}/config/set")
                assert per_arm_acl_allows(acl, ident, "ingress", "put", f"exo/{arm}/status/{svc}")
                assert not per_arm_acl_allows(acl, ident, "ingress", "put", f"exo/{other}/status/{svc}")
    # control-right: exactly its arm's torque, reference and the two Status keys, nothing else
    assert {k for k in ("exo/right/torque", "exo/right/reference", "exo/left/torque", "exo/left/reference",
                        "exo/right/sensors", "exo/right/mirror", "exo/estop", "exo/trial/cue")
            if per_arm_acl_allows(acl, "control-right", "ingress", "put", k)} == {"exo/right/torque",
                                                                                  "exo/right/reference"}
    # the shared identities and every other rule are the committed ones
    committed = config_json(ROUTER_CONFIG, "access_control")
    shared = ("mirror", "recorder", "trial", "operator", "viewer")
    keep = {p["id"]: p for p in committed["policies"] if p["id"] in shared}
    assert {p["id"]: p for p in acl["policies"] if p["id"] in keep} == keep


@pytest.mark.parametrize("role", ["reference", "control"])
def test_a_per_arm_reference_cannot_move_the_other_arm(per_arm_dir, role):
    """Live, on the generated router: reference-left's (control-left's) reference for the right arm
    never reaches the right arm's sensor_io, while reference-right's (control-right's) does."""
    router, endpoint = lab_router(per_arm_dir)
    opened: list[zenoh.Session] = []
    try:
        def lab(ident: str) -> zenoh.Session:
            s = zenoh.open(client_conf(endpoint, None, path=per_arm_dir / f"client-{ident}.json5"))
            opened.append(s)
            return s

        inbox = Inbox()
        _sub = lab("sensor_io-right").declare_subscriber("exo/right/reference", inbox.on_sample)
        right, left = lab(f"{role}-right"), lab(f"{role}-left")
        assert publish_until_seen(right, "exo/right/reference", b"right-before", inbox)
        left.put("exo/right/reference", b"from-left")
        assert publish_until_seen(right, "exo/right/reference", b"right-after", inbox)
        assert b"from-left" not in inbox.items
        own = Inbox()
        _sub2 = lab("sensor_io-left").declare_subscriber("exo/left/reference", own.on_sample)
        assert publish_until_seen(left, "exo/left/reference", b"left-own", own)
    finally:
        for s in opened:
            s.close()
        router.close()


def test_without_cryptography_the_script_says_to_install_the_lab_extra(tmp_path, monkeypatch, capsys):
    """make_lab_credentials.py needs cryptography, the project's `lab` extra (what the exo host installs)."""
    import sys
    import tomllib

    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert any(r.startswith("cryptography") for r in extras["lab"])
    monkeypatch.setitem(sys.modules, "cryptography", None)  # import cryptography -> ImportError
    assert make_lab_credentials().main([str(tmp_path / "lab")]) == 2
    err = capsys.readouterr().err
    assert "pip install '.[lab]'" in err and "cryptography" in err
    assert not (tmp_path / "lab").exists()
