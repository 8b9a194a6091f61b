"""Generate a lab's own Zenoh credentials and TLS certificates, replacing the repository's
DEVELOPMENT ONLY ones.

    python3 deploy/make_lab_credentials.py /etc/exo-lab/zenoh --router-address 192.0.2.10 [--mtls]

writes, in that directory (created 0700), every file 0600 except the CA certificate:
    credentials.txt          the router's user:password dictionary (one random password per role)
    ca.pem, ca-key.pem       the lab's certificate authority (keep ca-key.pem offline after this run:
                             it signs every certificate of the lab network)
    router.json5             the committed deploy/zenoh/router.json5 (the same access control) on TLS:
                             listens on tls/0.0.0.0:7447 only, its certificate (names: router,
                             localhost, 127.0.0.1 and every --router-address) and key inline
    client-<role>.json5      one client config per role, from deploy/zenoh/client-<role>.json5: that
                             password, tls/ endpoint, the lab CA inline; with --mtls also the role's
                             own certificate (common name = the role) and key inline
With --mtls the router refuses any client without a certificate of the lab CA (mutual TLS), and each
identity of the access control must present both its password and its certificate (the subjects
match the user name AND the certificate's common name). deploy/hardware.env points compose at
/etc/exo-lab/zenoh; docs/deploy.md, "Credentials", says who must be able to read which file.
Refuses to overwrite existing files (--force to rotate: then restart the router and every service,
and hand the new operator and trial files to the consoles). Needs the `cryptography` package: the
project's `lab` extra (`pip install '.[lab]'` in a checkout), which is what the exo host installs.
"""

from __future__ import annotations

import argparse
import base64
import datetime
import ipaddress
import json
import os
import re
import secrets
import sys
from pathlib import Path

ZENOH_DIR = Path(__file__).resolve().parent / "zenoh"
DEV_DICTIONARY = ZENOH_DIR / "dev-credentials.txt"
ROUTER_TEMPLATE = ZENOH_DIR / "router.json5"
#: names every router certificate carries: its compose service name and the loopback address
ROUTER_NAMES = ("router", "localhost", "127.0.0.1")
#: the roles that run one process per arm: with --per-arm each arm's process gets its own identity
PER_ARM_ROLES = ("sensor_io", "estimator", "reference", "control")
ARMS = ("right", "left")
WRITES = {"put", "declare_queryable", "reply", "liveliness_token"}
CA_DAYS, LEAF_DAYS = 3650, 825


def roles() -> list[str]:
    """The identities of the lab network: the users of the development dictionary."""
    return [line.split(":", 1)[0] for line in DEV_DICTIONARY.read_text().splitlines() if line.strip()]


def identities(per_arm: bool) -> list[tuple[str, str]]:
    """(identity, role) of every credential: with ``per_arm``, ``sensor_io-right`` etc. instead of
    the both-arm identities of the per-arm roles."""
    out = []
    for role in roles():
        if per_arm and role in PER_ARM_ROLES:
            out += [(f"{role}-{arm}", role) for arm in ARMS]
        else:
            out.append((role, role))
    return out


def per_arm_acl(acl: dict) -> dict:
    """The committed access control with each per-arm role split into one identity per arm: its own
    writing rules (ids starting with the role's name) narrowed from ``exo/*/…`` to that arm's keys,
    every other rule kept. One credential then publishes, serves and declares the liveliness of one
    arm only."""
    rules = {r["id"]: r for r in acl["rules"]}
    out_rules = [r for r in acl["rules"]]
    subjects = [s for s in acl["subjects"] if s["id"] not in PER_ARM_ROLES]
    policies = [p for p in acl["policies"] if p["id"] not in PER_ARM_ROLES]
    for role in PER_ARM_ROLES:
        policy = next(p for p in acl["policies"] if p["id"] == role)
        subject = next(s for s in acl["subjects"] if s["id"] == role)
        # what it WRITES (publishes, serves, the liveliness it declares) is narrowed to its arm; what it
        # reads stays (a leader's reference reads the follower's state in a mirror session)
        own = [rid for rid in policy["rules"] if rid.startswith(f"{role}-") and rules[rid]["flows"] == ["ingress"]
               and set(rules[rid]["messages"]) <= WRITES]
        for arm in ARMS:
            ident = f"{role}-{arm}"
            for rid in own:
                r = dict(rules[rid], id=f"{rid}-{arm}")
                r["key_exprs"] = [k.replace("exo/alive/*/", f"exo/alive/{arm}/").replace("exo/*/", f"exo/{arm}/", 1)
                                  if k.startswith(("exo/*/", "exo/alive/*/")) else k for k in rules[rid]["key_exprs"]]
                out_rules.append(r)
            subjects.append({k: ([ident] if k in ("usernames", "cert_common_names") and v else v)
                             for k, v in subject.items() if k != "id"} | {"id": ident})
            policies.append({"id": ident, "subjects": [ident],
                             "rules": [f"{rid}-{arm}" if rid in own else rid for rid in policy["rules"]]})
    used = {rid for p in policies for rid in p["rules"]}
    return {**acl, "rules": [r for r in out_rules if r["id"] in used], "subjects": subjects, "policies": policies}


# --------------------------------------------------------------------------- certificates
class LabCA:
    """A lab certificate authority (EC P-256) issuing one certificate per role and one for the router."""

    def __init__(self, name: str = "EXO-UL8 lab CA") -> None:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import NameOID

        self._x509, self._hashes, self._ec, self._oid = x509, hashes, ec, NameOID
        self.key = ec.generate_private_key(ec.SECP256R1())
        subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
        now = datetime.datetime.now(datetime.UTC)
        self.cert = (
            x509.CertificateBuilder().subject_name(subject).issuer_name(subject)
            .public_key(self.key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=CA_DAYS))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(self.key.public_key()), critical=False)
            .sign(self.key, hashes.SHA256()))

    def issue(self, common_name: str, names: tuple[str, ...] = (), server: bool = False) -> tuple[bytes, bytes]:
        """(certificate PEM, private key PEM) for ``common_name``; ``names`` = DNS names / IP addresses."""
        x509, oid = self._x509, self._x509.oid.ExtendedKeyUsageOID
        key = self._ec.generate_private_key(self._ec.SECP256R1())
        now = datetime.datetime.now(datetime.UTC)
        builder = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(self._oid.COMMON_NAME, common_name)]))
            .issuer_name(self.cert.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=LEAF_DAYS))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([oid.SERVER_AUTH if server else oid.CLIENT_AUTH]), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(self.key.public_key()), critical=False))
        if names:
            builder = builder.add_extension(x509.SubjectAlternativeName([_general_name(x509, n) for n in names]),
                                            critical=False)
        cert = builder.sign(self.key, self._hashes.SHA256())
        return _cert_pem(cert), _key_pem(key)

    def cert_pem(self) -> bytes:
        return _cert_pem(self.cert)

    def key_pem(self) -> bytes:
        return _key_pem(self.key)


def _general_name(x509, name: str):
    try:
        return x509.IPAddress(ipaddress.ip_address(name))
    except ValueError:
        return x509.DNSName(name)


def _cert_pem(cert) -> bytes:
    from cryptography.hazmat.primitives import serialization
    return cert.public_bytes(serialization.Encoding.PEM)


def _key_pem(key) -> bytes:
    from cryptography.hazmat.primitives import serialization
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def b64(pem: bytes) -> str:
    return base64.b64encode(pem).decode()


# --------------------------------------------------------------------------- config files
def _sub_once(pattern: str, repl: str, text: str, what: str) -> str:
    out, n = re.subn(pattern, lambda _m: repl, text)
    if n != 1:
        raise SystemExit(f"{what}: expected exactly one match of {pattern!r}, found {n}")
    return out


def tls_block(tls: dict[str, object]) -> str:
    return "link: { protocols: [\"tls\"], tls: " + json.dumps(tls, indent=2).replace("\n", "\n    ") + " },\n    "


def client_config(role: str, password: str, endpoint: str | None, ca_pem: bytes | None = None,
                  cert: tuple[bytes, bytes] | None = None, user: str | None = None) -> str:
    """The committed client config of ``role`` with the lab's password, endpoint and TLS settings
    (``ca_pem`` None: plain tcp, as the committed file)."""
    what = f"client-{role}.json5"
    text = (ZENOH_DIR / what).read_text()
    body = text[text.index("{"):]  # drop the DEVELOPMENT ONLY header
    body = _sub_once(r'password: "[^"]*"', f'password: "{password}"', body, what)
    if user is not None and user != role:
        body = _sub_once(rf'user: "{re.escape(role)}"', f'user: "{user}"', body, what)
    if endpoint is None and ca_pem is not None:
        endpoint = "tls/router:7447"
    if endpoint is not None:
        body = _sub_once(r'endpoints: \["tcp/router:7447"\]', f'endpoints: [{json.dumps(endpoint)}]', body, what)
    if ca_pem is not None:
        tls: dict[str, object] = {"root_ca_certificate_base64": b64(ca_pem)}
        if cert is not None:
            tls |= {"enable_mtls": True, "connect_certificate_base64": b64(cert[0]),
                    "connect_private_key_base64": b64(cert[1])}
        body = _sub_once(r"transport: \{\n    ", "transport: {\n    " + tls_block(tls), body, what)
    header = (f'// Zenoh client config of the "{user or role}" identity on this lab network.\n'
              "// LAB CREDENTIALS (deploy/make_lab_credentials.py): secret, never commit or copy it into\n"
              "// the repository. Give it only to the host or container that runs this role.\n")
    return header + body


def router_config(ca_pem: bytes, cert: tuple[bytes, bytes], mtls: bool, per_arm: bool = False) -> str:
    """The committed router config, access control unchanged, on TLS only; with ``mtls`` the router
    requires a client certificate of the lab CA and each subject also matches its common name."""
    what = ROUTER_TEMPLATE.name
    text = ROUTER_TEMPLATE.read_text()
    text = _sub_once(r'listen: \{ endpoints: \["tcp/0\.0\.0\.0:7447"\] \}',
                     'listen: { endpoints: ["tls/0.0.0.0:7447"] }', text, what)
    tls: dict[str, object] = {"root_ca_certificate_base64": b64(ca_pem), "listen_certificate_base64": b64(cert[0]),
                              "listen_private_key_base64": b64(cert[1]), "enable_mtls": mtls}
    text = _sub_once(r"transport: \{\n    ", "transport: {\n    " + tls_block(tls), text, what)
    if mtls:
        for role in roles():
            text = _sub_once(rf'\{{ id: "{re.escape(role)}", usernames: \["{re.escape(role)}"\] \}}',
                             f'{{ id: "{role}", usernames: ["{role}"], cert_common_names: ["{role}"] }}', text, what)
    if per_arm:
        import zenoh  # the committed file parsed as zenoh parses it

        acl = json.loads(zenoh.Config.from_file(str(ROUTER_TEMPLATE)).get_json("access_control"))
        if mtls:
            for s in acl["subjects"]:
                s["cert_common_names"] = s["usernames"]
        start = text.index("  access_control: {")
        text = (text[:start] + "  // per-arm identities (make_lab_credentials.py --per-arm)\n  access_control: "
                + json.dumps(per_arm_acl(acl), indent=2).replace("\n", "\n  ") + ",\n}\n")
    header = ("// Zenoh router of this lab network: deploy/zenoh/router.json5 on TLS\n"
              "// (deploy/make_lab_credentials.py).\n"
              "// LAB CREDENTIALS: holds the router's private key; never commit it.\n")
    return header + text


def write_private(path: Path, text: str | bytes, mode: int = 0o600) -> None:
    data = text.encode() if isinstance(text, str) else text
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, mode)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out_dir", type=Path)
    p.add_argument("--endpoint", default=None,
                   help="connect endpoint written into the client configs (default: tls/router:7447, the "
                        "router's name on the compose network; a console: tls/<exo host>:7447)")
    p.add_argument("--router-address", action="append", default=[], metavar="ADDR",
                   help="an address or host name the router is reached at (its certificate names it); "
                        "repeat for several. router, localhost and 127.0.0.1 are always included")
    p.add_argument("--mtls", action="store_true",
                   help="mutual TLS: every client also presents its role's certificate")
    p.add_argument("--per-arm", action="store_true",
                   help="one identity per arm for sensor_io, estimator, reference and control "
                        "(client-control-right.json5 ...): a leaked credential acts on one arm only; compose: "
                        "EXO_ARM_IDENTITY_RIGHT=-right, EXO_ARM_IDENTITY_LEFT=-left")
    p.add_argument("--force", action="store_true", help="overwrite existing files (rotate everything)")
    args = p.parse_args(argv)
    try:
        import cryptography  # noqa: F401
    except ImportError:
        print("make_lab_credentials.py needs the cryptography package: install the project's lab extra, "
              "pip install '.[lab]' (in a checkout; or pip install 'cryptography>=41'), then run it again",
              file=sys.stderr)
        return 2

    out: Path = args.out_dir
    out.mkdir(mode=0o700, parents=True, exist_ok=True)
    idents = identities(args.per_arm)
    targets = ([out / "credentials.txt", out / "ca.pem", out / "ca-key.pem", out / "router.json5"]
               + [out / f"client-{i}.json5" for i, _r in idents])
    existing = [t for t in targets if t.exists()]
    if existing and not args.force:
        print(f"refusing to overwrite {', '.join(map(str, existing))} (use --force to rotate)", file=sys.stderr)
        return 1
    ca = LabCA()
    names = tuple(dict.fromkeys([*ROUTER_NAMES, *args.router_address]))
    router_cert = ca.issue("router", names, server=True)
    passwords = {i: secrets.token_urlsafe(24) for i, _r in idents}
    write_private(out / "credentials.txt", "".join(f"{i}:{pw}\n" for i, pw in passwords.items()))
    write_private(out / "ca.pem", ca.cert_pem(), 0o644)
    write_private(out / "ca-key.pem", ca.key_pem())
    write_private(out / "router.json5", router_config(ca.cert_pem(), router_cert, args.mtls, args.per_arm))
    for ident, role in idents:
        cert = ca.issue(ident) if args.mtls else None
        write_private(out / f"client-{ident}.json5",
                      client_config(role, passwords[ident], args.endpoint, ca.cert_pem(), cert, user=ident))
    print(f"wrote {len(targets)} files to {out} (TLS{', mutual' if args.mtls else ''}; router certificate for "
          f"{', '.join(names)}); see docs/deploy.md (Credentials) for ownership, and move ca-key.pem offline")
    return 0


if __name__ == "__main__":
    sys.exit(main())
