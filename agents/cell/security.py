"""The secure profile of a cell: an identity per role and per sensor unit, router access control
generated from the key rules (protocol/key_rules.py), size limits, and TLS with a self-made
certificate authority (mutual TLS on request).

Pure builders (`access_control`, `traffic_limits`, `role_config`, `router_zenoh_config`) decide
what goes into each Zenoh configuration; `write_profile` is the shell that makes keys and writes
the files. Every process of the cell is then started with its identity's file as
`--zenoh-config` (`Profile.of_process` names it).
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import re
import secrets
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from agents.io.zenoh_session import ROOT_METADATA_KEY
from netfusion.errors import ConfigError
from protocol.base import ProtocolError
from protocol.key_rules import RULES, key_expr
from protocol.keys import Keys, check_id, default_unit_id

ROLES: tuple[str, ...] = ("manager", "sensor", "sim", "recorder", "inject", "watch", "view")
"""One Zenoh identity (user name, and certificate common name with mutual TLS) per role; with
units named, each unit has its own identity instead of the shared `sensor` one. `watch` hears
truth, telemetry, results and presence: whoever watches the cell's task (`netfusion up`);
`view`, the live view, hears everything and asks what inject asks (faults, pause and resume)."""

ROUTER_FILE = "router.json5"
CREDENTIALS_FILE = "credentials.txt"
CA_FILE = "ca.pem"
_CERT_DAYS = 365
UNIT_PREFIX = "sensor."
"""A unit's identity is this prefix and its unit id (so that no unit id can name a role)."""

# Message kinds of Zenoh's access control, grouped by what an agent does with a key.
_FLOWS: dict[str, dict[str, list[str]]] = {
    "publish": {"ingress": ["put"]},
    "subscribe": {"ingress": ["declare_subscriber"], "egress": ["put"]},
    "ask": {"ingress": ["query"], "egress": ["reply", "declare_queryable"]},
    "serve": {"ingress": ["declare_queryable", "reply"]},
    # A query for every unit (`sensor/*/cfp`) is within no one unit's key: each unit hears
    # queries on the whole pattern and may declare and answer on its own key only.
    "hear": {"egress": ["query"]},
    "token": {"ingress": ["liveliness_token"]},
    "watch": {
        "ingress": ["declare_liveliness_subscriber", "liveliness_query"],
        "egress": ["liveliness_token", "reply"],
    },
}
_TOKENS = ("manager", "sensor", "sim", "recorder", "view")
"""Roles whose agents declare a liveliness token (alive/<role>/<id>)."""
_WATCHES: dict[str, tuple[str, ...]] = {
    "manager": ("sensor", "manager"),  # who can bid; a standby watches the active manager
    "sensor": ("manager",),  # a unit drops a contract whose manager is gone
    "sim": ("manager",),  # the robot obeys the manager that is alive (see the sim agent)
    "recorder": ("**",),
    "watch": ("**",),
    "view": ("**",),
}


def unit_identity(unit_id: str) -> str:
    """The identity (user name, certificate common name) of sensor unit `unit_id`."""
    return UNIT_PREFIX + check_id(unit_id, "unit id")


def role_of(identity: str) -> tuple[str, str | None]:
    """(role, unit id or None) of an identity."""
    if identity.startswith(UNIT_PREFIX):
        return "sensor", identity[len(UNIT_PREFIX):]
    return identity, None


ACTS_AS: dict[str, tuple[str, ...]] = {"view": ("inject", "watch"), "manager": ("watch",)}
"""Roles an identity acts in besides its own: the live view asks what inject asks (faults,
pause and resume), and it and a standby manager ask what a watcher asks (a task's history), so
every key keeps one speaking role."""


def _grants(keys: Keys, identity: str) -> dict[str, list[str]]:
    """What one identity may do (flow name -> key expressions), derived from the key rules:
    the speaking side of a key named after its speaker is that one agent's key only."""
    role, unit = role_of(identity)
    acting = (role, *ACTS_AS.get(role, ()))
    own = {} if unit is None else {"id": unit}
    grants: dict[str, list[str]] = {}

    def grant(flow: str, expr: str) -> None:
        grants.setdefault(flow, [])
        if expr not in grants[flow]:
            grants[flow].append(expr)

    for name, rule in RULES.items():
        if set(acting) & set(rule.senders):
            grant("ask" if rule.queried else "publish",
                  key_expr(keys, name, **(own if rule.own == "sender" else {})))
        if role == rule.replier:
            grant("serve", key_expr(keys, name, **(own if rule.own == "replier" else {})))
            grant("hear", key_expr(keys, name))
        if role in rule.readers:  # a unit hears its own fault key only
            grant("subscribe", key_expr(keys, name, **(own if rule.own else {})))
    if role in ("recorder", "view"):
        grant("subscribe", keys.everything())
    if role in _TOKENS:
        grant("token", keys.alive(role, unit) if unit else f"{keys.root}/alive/{role}/*")
    for watched in _WATCHES.get(role, ()):
        grant("watch", keys.alive_all() if watched == "**" else keys.alive_role(watched))
    return grants


def identities(opts: ProfileOptions) -> tuple[str, ...]:
    """Every identity of a profile: the roles, with one per named unit instead of `sensor`."""
    if not opts.units:
        return ROLES
    return (*(r for r in ROLES if r != "sensor"), *(unit_identity(u) for u in opts.units))


def access_control(
    keys: Keys, *, by_certificate: bool = False, units: tuple[str, ...] = ()
) -> dict[str, Any]:
    """The router's `access_control` section: deny by default, allow each identity its grants.

    A subject is an identity's user name; with `by_certificate` it must also present a client
    certificate whose common name is the identity (both must match).
    """
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for identity in identities(ProfileOptions(root=keys.root, units=units)):
        ids = []
        for flow_name, key_exprs in _grants(keys, identity).items():
            for flow, messages in _FLOWS[flow_name].items():
                rule_id = f"{identity}-{flow_name}-{flow}"
                ids.append(rule_id)
                rules.append(
                    {
                        "id": rule_id,
                        "messages": messages,
                        "flows": [flow],
                        "permission": "allow",
                        "key_exprs": key_exprs,
                    }
                )
        subject: dict[str, Any] = {"id": identity, "usernames": [identity]}
        if by_certificate:
            subject["cert_common_names"] = [identity]
        subjects.append(subject)
        policies.append({"id": identity, "rules": ids, "subjects": [identity]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def traffic_limits(keys: Keys) -> dict[str, Any]:
    """The router's own size limits (`low_pass_filter`), from the key rules: a message over its
    key's size is dropped at the router, before any agent sees it."""
    by_size: dict[int, list[str]] = {}
    for name, rule in RULES.items():
        by_size.setdefault(rule.max_bytes, []).append(key_expr(keys, name))
    return {
        "low_pass_filter": [
            {
                "id": f"size-{size}",
                "flows": ["ingress"],
                "messages": ["put", "query", "reply"],
                "key_exprs": exprs,
                "size_limit": size,
            }
            for size, exprs in sorted(by_size.items())
        ]
    }


@dataclass(frozen=True)
class TlsFiles:
    """PEM files of one party: the CA it trusts, and its own certificate and key (if any)."""

    ca: Path
    certificate: Path | None = None
    private_key: Path | None = None


_HOST_LABEL = re.compile(r"(?!-)[A-Za-z0-9-]{1,63}(?<!-)")
MAX_CN_CHARS = 64
"""X.509's upper bound on a common name: a TLS router's host name is its certificate's."""


def _host_refusal(host: str, *, tls: bool) -> str:
    """Why `host` cannot be a router's address ('' if it can): an IP literal, or a DNS name."""
    try:
        ipaddress.ip_address(host)
    except ValueError:
        labels = host.rstrip(".").split(".")
        if not host or len(host) > 253 or not all(_HOST_LABEL.fullmatch(x) for x in labels):
            return "not an IP address or a host name (letters, digits and '-' between dots)"
    if tls and len(host) > MAX_CN_CHARS:
        return f"a TLS router's host is its certificate's common name: at most {MAX_CN_CHARS} characters"
    return ""


@dataclass(frozen=True)
class ProfileOptions:
    """What `netfusion secure init` is asked for."""

    root: str = "nf"
    host: str = "127.0.0.1"
    port: int = 7447
    tls: bool = False
    mutual: bool = False
    bind: str | None = None
    """Address the router listens on (default `host`); e.g. 0.0.0.0 behind a NAT."""
    units: tuple[str, ...] = ()
    """Sensor units that get an identity each (none: one `sensor` identity for every unit)."""

    def __post_init__(self) -> None:
        try:
            Keys(self.root)  # a bad root is refused before anything is written
            for unit in self.units:
                check_id(unit, "unit id")
        except ProtocolError as exc:
            raise ConfigError(str(exc)) from None
        if len(set(self.units)) != len(self.units):
            raise ConfigError(f"a unit is named twice in {', '.join(self.units)}")
        if self.mutual and not self.tls:
            raise ConfigError("--mutual needs --tls")
        if not 0 < self.port < 65536:
            raise ConfigError(f"port {self.port} is out of range")
        for option, host in (("--host", self.host), ("--bind", self.bind)):
            if host is not None and (why := _host_refusal(host, tls=self.tls)):
                raise ConfigError(f"{option} {host!r}: {why}")

    @property
    def protocol(self) -> str:
        return "tls" if self.tls else "tcp"

    def endpoint(self, host: str) -> str:
        shown = f"[{host}]" if ":" in host else host
        return f"{self.protocol}/{shown}:{self.port}"


def role_config(
    role: str, opts: ProfileOptions, password: str, tls: TlsFiles | None
) -> dict[str, Any]:
    """The Zenoh configuration of one role's processes (clients of the router)."""
    config: dict[str, Any] = {
        "mode": "client",
        "connect": {"endpoints": [opts.endpoint(opts.host)]},
        "metadata": {ROOT_METADATA_KEY: opts.root},
        "transport": {"auth": {"usrpwd": {"user": role, "password": password}}},
    }
    if tls is not None:
        link: dict[str, Any] = {"root_ca_certificate": str(tls.ca)}
        if tls.certificate is not None and tls.private_key is not None:
            link |= {
                "enable_mtls": True,
                "connect_certificate": str(tls.certificate),
                "connect_private_key": str(tls.private_key),
            }
        config["transport"]["link"] = {"tls": link}
    return config


def router_zenoh_config(
    opts: ProfileOptions, credentials_file: Path, tls: TlsFiles | None
) -> dict[str, Any]:
    """The router's Zenoh configuration: credentials dictionary, access control, size limits,
    TLS."""
    keys = Keys(opts.root)
    config: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": [opts.endpoint(opts.bind or opts.host)]},
        "metadata": {ROOT_METADATA_KEY: opts.root},
        "transport": {"auth": {"usrpwd": {"dictionary_file": str(credentials_file)}}},
        "access_control": access_control(keys, by_certificate=opts.mutual, units=opts.units),
        **traffic_limits(keys),
    }
    if tls is not None:
        config["transport"]["link"] = {
            "tls": {
                "root_ca_certificate": str(tls.ca),
                "listen_certificate": str(tls.certificate),
                "listen_private_key": str(tls.private_key),
                "enable_mtls": opts.mutual,
            }
        }
    return config


# --- certificates --------------------------------------------------------------------------
@dataclass(frozen=True)
class _Issuer:
    name: x509.Name
    key: ec.EllipticCurvePrivateKey


def _subject_alt_names(hosts: tuple[str, ...]) -> list[x509.GeneralName]:
    names: list[x509.GeneralName] = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    return names


def _certificate(
    common_name: str,
    key: ec.EllipticCurvePrivateKey,
    issuer: _Issuer | None,
    *,
    hosts: tuple[str, ...] = (),
    usage: x509.ObjectIdentifier | None = None,
) -> x509.Certificate:
    """A certificate for `key`: self-signed CA when `issuer` is None, else a leaf it signs."""
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])
    now = datetime.datetime.now(datetime.UTC)
    is_ca = issuer is None
    signer = issuer or _Issuer(name, key)
    builder = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(signer.name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))  # tolerate a little clock skew
        .not_valid_after(now + datetime.timedelta(days=_CERT_DAYS))
        .add_extension(x509.BasicConstraints(ca=is_ca, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=is_ca,
                crl_sign=is_ca,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
    )
    if usage is not None:
        builder = builder.add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
    if hosts:
        builder = builder.add_extension(
            x509.SubjectAlternativeName(_subject_alt_names(hosts)), critical=False
        )
    return builder.sign(signer.key, hashes.SHA256())


def _write_private(path: Path, data: bytes) -> None:
    """Write a secret readable by its owner only."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as out:
        out.write(data)


def _write_pair(folder: Path, stem: str, cert: x509.Certificate, key: ec.EllipticCurvePrivateKey) -> TlsFiles:
    cert_path, key_path = folder / f"{stem}.pem", folder / f"{stem}-key.pem"
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    _write_private(
        key_path,
        key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        ),
    )
    return TlsFiles(folder / CA_FILE, cert_path, key_path)


def _new_key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


# --- the shell -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Profile:
    """Where a written profile's files are."""

    folder: Path
    router: Path
    credentials: Path
    roles: dict[str, Path] = field(default_factory=dict)
    """Identity -> its Zenoh file: one per role, and one per unit when units are named."""

    def role(self, role: str) -> Path:
        """The Zenoh file to start a process of `role` (or identity) with (`--zenoh-config`)."""
        if role not in self.roles:
            raise ConfigError(f"no role {role!r}: use one of {', '.join(self.roles)}")
        return self.roles[role]

    def unit(self, unit_id: str) -> Path:
        """The Zenoh file of sensor unit `unit_id`: its own, else the shared `sensor` one."""
        own = self.roles.get(unit_identity(unit_id))
        return own if own is not None else self.role("sensor")

    def of_process(self, name: str, argv: list[str] | tuple[str, ...] = ()) -> Path:
        """The Zenoh file of a cell's process by the name the launcher gives it: `router`,
        `recorder`, `sim`, `manager` (or `manager-ID`, a standby), `watch`, or `sensor-CAMERA`
        (its unit: `--id` in `argv`, else the camera's default unit)."""
        if name == "router":
            return self.router
        if name.startswith("manager-"):  # a standby acts as the manager it stands in for
            return self.role("manager")
        if name.startswith("sensor-"):
            given = list(argv)
            unit = given[given.index("--id") + 1] if "--id" in given[:-1] else None
            return self.unit(unit or default_unit_id(name.removeprefix("sensor-")))
        return self.role(name)


def profile_paths(folder: Path, units: tuple[str, ...] = ()) -> Profile:
    """The file layout of a profile in `folder` (whether or not it is written yet)."""
    folder = folder.resolve()
    return Profile(
        folder=folder,
        router=folder / ROUTER_FILE,
        credentials=folder / CREDENTIALS_FILE,
        roles={who: folder / f"{who}.json5" for who in identities(ProfileOptions(units=units))},
    )


def read_profile(folder: Path) -> Profile:
    """A written profile, with the identities it holds (ConfigError if it has no router file)."""
    folder = folder.resolve()
    if not (folder / ROUTER_FILE).is_file():
        raise ConfigError(f"{folder}: no {ROUTER_FILE} (write one with `netfusion secure init`)")
    users = [line.split(":", 1)[0] for line in
             (folder / CREDENTIALS_FILE).read_text().splitlines() if line]
    units = tuple(u for who in users if (u := role_of(who)[1]) is not None)
    return profile_paths(folder, units)


def write_profile(folder: Path, opts: ProfileOptions, *, overwrite: bool = False) -> Profile:
    """Make fresh passwords (and certificates with TLS) and write every configuration file."""
    paths = profile_paths(folder, opts.units)
    if paths.router.exists() and not overwrite:
        raise ConfigError(f"{paths.router} exists: pass --overwrite to replace the profile")
    try:
        paths.folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create {paths.folder}: {exc.strerror}") from None
    passwords = {who: secrets.token_urlsafe(24) for who in paths.roles}
    _write_private(
        paths.credentials, "".join(f"{r}:{p}\n" for r, p in passwords.items()).encode()
    )
    router_tls, role_tls = _write_certificates(paths.folder, opts)
    _write_private(
        paths.router,
        _json(router_zenoh_config(opts, paths.credentials, router_tls)),
    )
    for role, path in paths.roles.items():
        _write_private(path, _json(role_config(role, opts, passwords[role], role_tls.get(role))))
    return paths


def _write_certificates(
    folder: Path, opts: ProfileOptions
) -> tuple[TlsFiles | None, dict[str, TlsFiles]]:
    if not opts.tls:
        return None, {}
    ca_key = _new_key()
    ca_cert = _certificate("netfusion cell CA", ca_key, None)
    (folder / CA_FILE).write_bytes(ca_cert.public_bytes(serialization.Encoding.PEM))
    issuer = _Issuer(ca_cert.subject, ca_key)
    router_key = _new_key()
    router_cert = _certificate(
        opts.host, router_key, issuer, hosts=(opts.host,), usage=ExtendedKeyUsageOID.SERVER_AUTH
    )
    router = _write_pair(folder, "router", router_cert, router_key)
    roles: dict[str, TlsFiles] = {}
    for role in identities(opts):
        if opts.mutual:
            key = _new_key()
            cert = _certificate(role, key, issuer, usage=ExtendedKeyUsageOID.CLIENT_AUTH)
            roles[role] = _write_pair(folder, role, cert, key)
        else:
            roles[role] = TlsFiles(folder / CA_FILE)
    return router, roles


def _json(config: dict[str, Any]) -> bytes:
    return (json.dumps(config, indent=2) + "\n").encode()


def cell_commands(
    profile: Profile, scenario: str, cameras: list[str], recording: Path | None = None
) -> dict[str, list[str]]:
    """`netfusion` argv of every process of a secure cell, each with its role's file (pure)."""
    def role(name: str) -> list[str]:
        return ["--zenoh-config", str(profile.role(name))]

    commands = {"router": ["router", "--zenoh-config", str(profile.router)]}
    if recording is not None:
        commands["recorder"] = ["record", "--out", str(recording), "--overwrite", *role("recorder")]
    commands["sim"] = ["sim", "--scenario", scenario, *role("sim")]
    for cam in cameras:
        sensor = f"sensor-{cam}"
        commands[sensor] = ["sensor", cam, "--scenario", scenario,
                            "--zenoh-config", str(profile.of_process(sensor))]
    commands["manager"] = ["manager", "--scenario", scenario, *role("manager")]
    return commands
