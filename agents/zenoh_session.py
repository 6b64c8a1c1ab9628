"""Zenoh session setup shared by every process: network settings, session opening, stop signals.

Settings come from, in falling precedence: command-line flags, a Zenoh configuration file
(`--zenoh-config`, JSON5 or YAML as Zenoh reads it), the environment (`NETFUSION_CONNECT`,
`NETFUSION_LISTEN`, comma-separated; `NETFUSION_ROOT`), and the defaults below. The file is
also the base of the session's configuration, so TLS or access control written there apply.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import threading
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Literal

import zenoh
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from netfusion.errors import ConfigError
from protocol.keys import Keys

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
ROOT_METADATA_KEY = "netfusion_root"
"""Key under the Zenoh file's `metadata` section that names the key root."""

Mode = Literal["client", "peer", "router"]

_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/[^\s]+$")
# Reconnect quickly so a restarted router is found again in well under a second.
_RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}


class NetworkConfig(BaseModel):
    """Where a process meets the others: endpoints, key root, lease and optional credentials."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    connect: list[str] = Field(default_factory=lambda: [DEFAULT_ENDPOINT])
    listen: list[str] = Field(default_factory=lambda: [DEFAULT_ENDPOINT])
    root: str = "nf"
    lease_ms: int = Field(2000, ge=100, le=600_000)
    user: str | None = None
    password: str | None = None
    credentials_file: Path | None = None
    """Router only: the `user:password` lines it accepts (Zenoh's usrpwd dictionary)."""
    zenoh_config: Path | None = None

    @field_validator("connect", "listen")
    @classmethod
    def _endpoints(cls, value: list[str]) -> list[str]:
        for endpoint in value:
            if not _ENDPOINT.fullmatch(endpoint):
                raise ValueError(f"{endpoint!r} is not an endpoint like 'tcp/127.0.0.1:7447'")
        return value

    @field_validator("root")
    @classmethod
    def _root(cls, value: str) -> str:
        Keys(value)  # raises ProtocolError (a ValueError) on a bad root
        return value

    @property
    def keys(self) -> Keys:
        """The key layout under this network's root."""
        return Keys(self.root)


def add_network_arguments(parser: argparse.ArgumentParser) -> None:
    """Add --connect/--listen/--root/--zenoh-config to a verb's parser."""
    group = parser.add_argument_group("network")
    group.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"router endpoint to connect to, repeatable (default {DEFAULT_ENDPOINT})",
    )
    group.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"endpoint a router listens on, repeatable (default {DEFAULT_ENDPOINT})",
    )
    group.add_argument(
        "--root", metavar="ROOT", help="key-expression root of the cell (default nf)"
    )
    group.add_argument(
        "--zenoh-config",
        type=Path,
        metavar="FILE",
        help="Zenoh configuration file (JSON5 or YAML) used as the base of the session",
    )


def _split(text: str) -> list[str]:
    return [part.strip() for part in text.split(",") if part.strip()]


def _from_environment(environ: Mapping[str, str]) -> dict[str, Any]:
    found: dict[str, Any] = {}
    for field, name in (("connect", "NETFUSION_CONNECT"), ("listen", "NETFUSION_LISTEN")):
        if environ.get(name, "").strip():
            found[field] = _split(environ[name])
    if environ.get("NETFUSION_ROOT", "").strip():
        found["root"] = environ["NETFUSION_ROOT"].strip()
    return found


def _load_zenoh_file(path: Path) -> zenoh.Config:
    if not path.is_file():
        raise ConfigError(f"zenoh config {path}: no such file")
    try:
        return zenoh.Config.from_file(str(path))
    except Exception as exc:  # zenoh raises its own ZError or plain exceptions
        raise ConfigError(f"zenoh config {path}: {exc}") from None


def _from_zenoh_file(path: Path) -> dict[str, Any]:
    """The settings a Zenoh file changes from Zenoh's own defaults."""
    config, default = _load_zenoh_file(path), zenoh.Config()

    def changed(key: str) -> Any:
        value = json.loads(config.get_json(key))
        return None if value == json.loads(default.get_json(key)) else value

    found: dict[str, Any] = {"zenoh_config": path}
    for field, key in (
        ("connect", "connect/endpoints"),
        ("listen", "listen/endpoints"),
        ("lease_ms", "transport/link/tx/lease"),
        ("user", "transport/auth/usrpwd/user"),
        ("password", "transport/auth/usrpwd/password"),
        ("credentials_file", "transport/auth/usrpwd/dictionary_file"),
    ):
        value = changed(key)
        if value not in (None, []):
            found[field] = value
    metadata = json.loads(config.get_json("metadata")) or {}
    if isinstance(metadata, dict) and isinstance(metadata.get(ROOT_METADATA_KEY), str):
        found["root"] = metadata[ROOT_METADATA_KEY]
    return found


def _from_flags(args: argparse.Namespace) -> dict[str, Any]:
    found: dict[str, Any] = {}
    for field in ("connect", "listen", "root"):
        value = getattr(args, field, None)
        if value:
            found[field] = value
    return found


def network_from_args(
    args: argparse.Namespace, environ: Mapping[str, str] | None = None
) -> NetworkConfig:
    """Flags beat the Zenoh file, which beats the environment, which beats the defaults."""
    layers = _from_environment(os.environ if environ is None else environ)
    path = getattr(args, "zenoh_config", None)
    if path is not None:
        layers |= _from_zenoh_file(Path(path))
    layers |= _from_flags(args)
    try:
        return NetworkConfig(**layers)
    except ValidationError as err:
        first = err.errors(include_url=False)[0]
        where = ".".join(str(p) for p in first["loc"])
        what = first["msg"].removeprefix("Value error, ")
        raise ConfigError(f"network setting {where}: {what}") from None


def _insert(config: zenoh.Config, key: str, value: Any) -> None:
    try:
        config.insert_json5(key, json.dumps(value))
    except Exception as exc:  # zenoh rejects a value with its own error type
        raise ConfigError(f"zenoh setting {key}={value!r} refused: {exc}") from None


def zenoh_config(net: NetworkConfig, mode: Mode, connect_timeout_ms: int = -1) -> zenoh.Config:
    """The session configuration for `mode`: explicit endpoints, no scouting, waiting connects."""
    config = zenoh.Config() if net.zenoh_config is None else _load_zenoh_file(net.zenoh_config)
    _insert(config, "mode", mode)
    # Multicast scouting does not reach other processes here; endpoints are always explicit.
    _insert(config, "scouting/multicast/enabled", False)
    _insert(config, "scouting/gossip/enabled", mode != "client")
    _insert(config, "transport/link/tx/lease", net.lease_ms)
    if mode == "router":
        _insert(config, "listen/endpoints", net.listen)
        _insert(config, "connect/endpoints", [])
    else:
        _insert(config, "connect/endpoints", net.connect)
        # A client waits for its router for ever and reconnects after the router restarts.
        _insert(config, "connect/timeout_ms", connect_timeout_ms)
        _insert(config, "connect/exit_on_failure", False)
        _insert(config, "connect/retry", _RETRY)
        if mode == "client":
            _insert(config, "listen/endpoints", [])
    if net.user is not None or net.password is not None:
        _insert(config, "transport/auth/usrpwd/user", net.user or "")
        _insert(config, "transport/auth/usrpwd/password", net.password or "")
    if mode == "router" and net.credentials_file is not None:
        _insert(config, "transport/auth/usrpwd/dictionary_file", str(net.credentials_file))
    return config


def router_config(net: NetworkConfig) -> zenoh.Config:
    """Configuration of the cell's router: listens on `net.listen`, connects nowhere."""
    return zenoh_config(net, "router")


@contextmanager
def open_session(
    net: NetworkConfig, *, mode: Mode = "client", connect_timeout_ms: int = -1
) -> Iterator[zenoh.Session]:
    """An open session that is always closed, so callback subscribers never hang the exit.

    A client session opens at once even when no router is up yet; see `wait_connected`.
    """
    config = zenoh_config(net, mode, connect_timeout_ms)
    try:
        session = zenoh.open(config)
    except Exception as exc:  # e.g. a listen endpoint already in use
        raise ConfigError(f"cannot open a zenoh {mode} session: {exc}") from None
    try:
        yield session
    finally:
        session.close()


def wait_connected(session: zenoh.Session, timeout_s: float, poll_s: float = 0.02) -> bool:
    """True once the session has a router (or a peer) to talk to; False at the timeout."""
    deadline = time.monotonic() + timeout_s
    while True:
        if session.info.routers_zid() or session.info.peers_zid():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)


def install_signal_handlers() -> threading.Event:
    """An event that SIGTERM and SIGINT set, so the main loop unwinds and sessions close.

    Call it from the main thread (Python delivers signals only there).
    """
    stop = threading.Event()

    def _handle(signum: int, frame: object) -> None:
        stop.set()

    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, _handle)
    return stop
