"""Who may reach the live view: loopback by default; beyond it only with the secure profile's
TLS certificate (wss://), so a cell's pictures and its fault service never leave the machine
in the clear."""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass
from pathlib import Path

from netfusion.errors import ConfigError

CERT_FILE, KEY_FILE = "router.pem", "router-key.pem"
"""The secure profile's server certificate and key (written by `netfusion secure init --tls`)."""


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name: it may resolve anywhere


@dataclass(frozen=True)
class Listening:
    """Where the server listens and, beyond loopback, its TLS files."""

    host: str
    port: int
    cert: Path | None = None
    key: Path | None = None

    @property
    def url(self) -> str:
        return f"{'wss' if self.cert else 'ws'}://{self.host}:{self.port}"


def listening(host: str, port: int, secure: Path | None) -> Listening:
    """The checked plan; ConfigError (exit 2) for a host beyond loopback without a secure
    profile that holds a TLS certificate."""
    if not 0 <= port < 65536:
        raise ConfigError(f"--port {port} is out of range")
    if secure is None:
        if not is_loopback(host):
            raise ConfigError(f"--host {host} is beyond loopback: give --secure PROFILE (a profile "
                              "written by `netfusion secure init --tls`), or listen on 127.0.0.1")
        return Listening(host, port)
    cert, key = secure / CERT_FILE, secure / KEY_FILE
    missing = [p.name for p in (cert, key) if not p.is_file()]
    if missing:
        raise ConfigError(f"--secure {secure}: no {', '.join(missing)} (write the profile with --tls)")
    return Listening(host, port, cert, key)
