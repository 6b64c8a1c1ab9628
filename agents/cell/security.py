"""The secure profile of a cell that spans machines: per-role credentials, router access control
and, optionally, TLS with a self-made certificate authority (mutual TLS on request).

Pure builders (`access_control`, `role_config`, `router_zenoh_config`) decide what goes into each
Zenoh configuration; `write_profile` is the shell that makes keys and writes the files. Every
process of the cell is then started with its role's file as `--zenoh-config`.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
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
from protocol.keys import Keys

ROLES: tuple[str, ...] = ("manager", "sensor", "sim", "recorder", "inject", "view")
"""One Zenoh identity (user name, and certificate common name with mutual TLS) per role."""

ROUTER_FILE = "router.json5"
CREDENTIALS_FILE = "credentials.txt"
CA_FILE = "ca.pem"
_CERT_DAYS = 365

# Message kinds of Zenoh's access control, grouped by what an agent does with a key.
_PUBLISH = {"ingress": ["put"]}
_SUBSCRIBE = {"ingress": ["declare_subscriber"], "egress": ["put"]}
_ASK = {"ingress": ["query"], "egress": ["reply", "declare_queryable"]}
_SERVE = {"ingress": ["declare_queryable", "reply"], "egress": ["query"]}
_TOKEN = {"ingress": ["liveliness_token"]}
_WATCH = {
    "ingress": ["declare_liveliness_subscriber", "liveliness_query"],
    "egress": ["liveliness_token", "reply"],
}
# inject waits until its publisher matches a subscriber, which it learns from the declaration
_PUBLISH_MATCHED = {"ingress": ["put"], "egress": ["declare_subscriber"]}


def _grants(keys: Keys) -> dict[str, list[tuple[dict[str, list[str]], list[str]]]]:
    """What each role may do on which keys; everything else is denied by the router."""
    r = keys.root
    sensor_services = [f"{r}/sensor/*/{s}" for s in ("cfp", "contract", "measure", "describe")]
    robot = [f"{r}/robot/move", f"{r}/robot/insert"]
    return {
        "manager": [
            (_ASK, sensor_services + robot),
            (_SERVE, [f"{r}/manager/*/control"]),
            (_PUBLISH, [f"{r}/manager/**", f"{r}/log/**"]),
            (_TOKEN, [f"{r}/alive/manager/*"]),
            (_WATCH, [f"{r}/alive/sensor/*"]),
        ],
        "sensor": [
            (_SERVE, [*sensor_services, f"{r}/sensor/*/fault"]),
            (_SUBSCRIBE, [f"{r}/cam/*/frame", f"{r}/cam/*/features", f"{r}/sensor/*/fault"]),
            (_TOKEN, [f"{r}/alive/sensor/*"]),
            (_WATCH, [f"{r}/alive/manager/*"]),
        ],
        "sim": [
            (_SERVE, [*robot, f"{r}/cam/*/fault"]),
            (_SUBSCRIBE, [f"{r}/cam/*/fault"]),
            (_PUBLISH, [f"{r}/cam/*/frame", f"{r}/cam/*/features", f"{r}/sim/truth"]),
            (_TOKEN, [f"{r}/alive/sim/*"]),
        ],
        "recorder": [
            (_SUBSCRIBE, [f"{r}/**"]),
            (_PUBLISH, [f"{r}/log/**"]),
            (_TOKEN, [f"{r}/alive/recorder/*"]),
            (_WATCH, [f"{r}/alive/**"]),
        ],
        # A fault is a confirmed exchange (the target answers applied or refused); the asker
        # publishes the exchange as a QueryLog so that the recording holds it.
        "inject": [
            (_ASK, [f"{r}/cam/*/fault", f"{r}/sensor/*/fault", f"{r}/manager/*/control"]),
            (_PUBLISH, [f"{r}/log/*/fault", f"{r}/log/*/control"]),
        ],
        # The live view watches everything and asks what inject asks (faults, pause and resume).
        "view": [
            (_SUBSCRIBE, [f"{r}/**"]),
            (_ASK, [f"{r}/cam/*/fault", f"{r}/sensor/*/fault", f"{r}/manager/*/control"]),
            (_PUBLISH, [f"{r}/log/*/fault", f"{r}/log/*/control"]),
            (_TOKEN, [f"{r}/alive/view/*"]),
        ],
    }


def access_control(keys: Keys, *, by_certificate: bool = False) -> dict[str, Any]:
    """The router's `access_control` section: deny by default, allow each role its grants.

    A subject is a role's user name; with `by_certificate` it must also present a client
    certificate whose common name is the role (both must match).
    """
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for role, grants in _grants(keys).items():
        ids = []
        for n, (flows, key_exprs) in enumerate(grants):
            for flow, messages in flows.items():
                rule_id = f"{role}-{n}-{flow}"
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
        subject: dict[str, Any] = {"id": role, "usernames": [role]}
        if by_certificate:
            subject["cert_common_names"] = [role]
        subjects.append(subject)
        policies.append({"id": role, "rules": ids, "subjects": [role]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


@dataclass(frozen=True)
class TlsFiles:
    """PEM files of one party: the CA it trusts, and its own certificate and key (if any)."""

    ca: Path
    certificate: Path | None = None
    private_key: Path | None = None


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

    def __post_init__(self) -> None:
        try:
            Keys(self.root)  # a bad root is refused before anything is written
        except ProtocolError as exc:
            raise ConfigError(str(exc)) from None
        if self.mutual and not self.tls:
            raise ConfigError("--mutual needs --tls")
        if not 0 < self.port < 65536:
            raise ConfigError(f"port {self.port} is out of range")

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
    """The router's Zenoh configuration: credentials dictionary, access control, TLS."""
    config: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": [opts.endpoint(opts.bind or opts.host)]},
        "metadata": {ROOT_METADATA_KEY: opts.root},
        "transport": {"auth": {"usrpwd": {"dictionary_file": str(credentials_file)}}},
        "access_control": access_control(Keys(opts.root), by_certificate=opts.mutual),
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

    def role(self, role: str) -> Path:
        """The Zenoh file to start a process of `role` with (`--zenoh-config`)."""
        if role not in self.roles:
            raise ConfigError(f"no role {role!r}: use one of {', '.join(self.roles)}")
        return self.roles[role]


def profile_paths(folder: Path) -> Profile:
    """The file layout of a profile in `folder` (whether or not it is written yet)."""
    folder = folder.resolve()
    return Profile(
        folder=folder,
        router=folder / ROUTER_FILE,
        credentials=folder / CREDENTIALS_FILE,
        roles={role: folder / f"{role}.json5" for role in ROLES},
    )


def write_profile(folder: Path, opts: ProfileOptions, *, overwrite: bool = False) -> Profile:
    """Make fresh passwords (and certificates with TLS) and write every configuration file."""
    paths = profile_paths(folder)
    if paths.router.exists() and not overwrite:
        raise ConfigError(f"{paths.router} exists: pass --overwrite to replace the profile")
    try:
        paths.folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create {paths.folder}: {exc.strerror}") from None
    passwords = {role: secrets.token_urlsafe(24) for role in ROLES}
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
    for role in ROLES:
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
        commands[f"sensor-{cam}"] = ["sensor", cam, "--scenario", scenario, *role("sensor")]
    commands["manager"] = ["manager", "--scenario", scenario, *role("manager")]
    return commands
