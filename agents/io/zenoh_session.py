"""Zenoh session setup shared by every process: network settings, session opening, stop signals.

Settings come from, in falling precedence: command-line flags, a Zenoh configuration file
(`--zenoh-config`, JSON5 or YAML as Zenoh reads it), the environment (`NETFUSION_CONNECT`,
`NETFUSION_LISTEN`, comma-separated; `NETFUSION_ROOT`), a cell registered on this machine
(see `cells_dir`), and the defaults below. The file is also the base of the session's
configuration, so TLS or access control written there apply.

A client's opening waits for its router at most `router_wait_s` (the verbs' `--wait`), in short
attempts, so that SIGTERM and SIGINT end it at once; see `open_session`.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import re
import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Literal

import zenoh
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from netfusion.errors import ConfigError
from protocol.keys import Keys

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_WAIT_S = 10.0
"""How long a verb waits for its router unless told otherwise (`--wait`)."""
ROOT_METADATA_KEY = "netfusion_root"
"""Key under the Zenoh file's `metadata` section that names the key root."""

Mode = Literal["client", "peer", "router"]

_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/[^\s]+$")
# Reconnect quickly so a restarted router is found again in well under a second.
_RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}
# A client's zenoh.open blocks (in native code, deaf to signals) until it connects or its
# connect timeout passes, and fails at the timeout; so a client opens in attempts this long.
_ATTEMPT_MS = 100
_MAX_ATTEMPT_S = 1.0
_MIN_ATTEMPT_S = 0.05
_log = logging.getLogger("netfusion.zenoh")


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
    router_wait_s: float | None = Field(None, ge=0)
    """How long a client's opening waits for a router; None (or inf) waits for ever."""
    origin: str = ""
    """Where `connect` came from, said when no router answers there."""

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

    def where(self) -> str:
        """The endpoints a client tries, and where they came from."""
        return ", ".join(self.connect) + (f" ({self.origin})" if self.origin else "")


def add_network_arguments(parser: argparse.ArgumentParser, *, router: bool = False,
                          root_help: str | None = None) -> None:
    """Add --connect/--listen/--root/--zenoh-config to a verb's parser (a router listens, a
    client connects: each is told the other's option does nothing for it). `root_help`: what
    --root means to a verb that gives it a meaning of its own."""
    group = parser.add_argument_group("network")
    found = ("else, in this order, the --zenoh-config file's, NETFUSION_{0}'s, a cell's registered on "
             "this machine, " + DEFAULT_ENDPOINT)
    group.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="unused by a router, which others connect to" if router else
        f"router endpoint to connect to, repeatable ({found.format('CONNECT')})",
    )
    group.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to listen on, repeatable (else, in this order, the --zenoh-config file's, "
        f"NETFUSION_LISTEN's, {DEFAULT_ENDPOINT})" if router else
        "unused by a client verb, which connects to a router",
    )
    group.add_argument(
        "--root", metavar="ROOT",
        help=root_help or "key-expression root of the cell (else, in this order, the --zenoh-config "
        "file's, " + ("NETFUSION_ROOT's, nf)" if router else "NETFUSION_ROOT's, the registered cell's, nf)"),
    )
    group.add_argument(
        "--zenoh-config",
        type=Path,
        metavar="FILE",
        help="Zenoh configuration file (JSON5 or YAML) used as the base of the session",
    )


def add_wait_argument(parser: argparse.ArgumentParser, what: str = "the router") -> None:
    """Add --wait S: how long the verb waits for `what` before it gives up with exit code 3."""
    parser.add_argument(
        "--wait",
        type=float,
        default=DEFAULT_WAIT_S,
        metavar="S",
        help=f"seconds to wait for {what} (default {DEFAULT_WAIT_S:g}; inf waits for ever)",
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


def _wait_from(args: argparse.Namespace) -> float | None:
    wait = getattr(args, "wait", None)
    wait = DEFAULT_WAIT_S if wait is None else float(wait)
    if math.isnan(wait) or wait < 0:
        raise ConfigError(f"--wait {wait:g}: give seconds >= 0 (inf waits for ever)")
    return None if math.isinf(wait) else wait


def network_from_args(
    args: argparse.Namespace, environ: Mapping[str, str] | None = None, *, discover: bool = True
) -> NetworkConfig:
    """Flags beat the Zenoh file, which beats the environment, which beats a cell registered
    on this machine (with `discover`), which beats the defaults. The wait for a router is
    `args.wait` (default DEFAULT_WAIT_S)."""
    environ = os.environ if environ is None else environ
    layers = _from_environment(environ)
    origin = "from NETFUSION_CONNECT" if "connect" in layers else ""
    path = getattr(args, "zenoh_config", None)
    if path is not None:
        from_file = _from_zenoh_file(Path(path))
        origin = f"from {path}" if "connect" in from_file else origin
        layers |= from_file
    flags = _from_flags(args)
    origin = "from --connect" if "connect" in flags else origin
    layers |= flags
    if discover and "connect" not in layers:
        found, origin = _discover(environ, layers.get("root"))
        if found is not None:
            layers["connect"] = [found.endpoint]
            layers.setdefault("root", found.root)
    layers["origin"] = origin
    layers["router_wait_s"] = _wait_from(args)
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
        # `connect_timeout_ms` bounds one opening attempt (-1: for ever, deaf to signals);
        # once connected, a client reconnects after its router restarts.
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


class NoRouterError(RuntimeError):
    """No router answered a client's opening within its wait (the CLI exits 3)."""


class OpeningInterruptedError(RuntimeError):
    """SIGTERM or SIGINT came while the session was still opening (the CLI exits 130)."""


_STOP: threading.Event | None = None
"""The event that `install_signal_handlers` made: signals are process-wide, so is it."""


def _stopped() -> bool:
    return _STOP is not None and _STOP.is_set()


def _pause(seconds: float) -> None:
    if _STOP is not None:
        _STOP.wait(seconds)
    else:
        time.sleep(seconds)


def _open_client(net: NetworkConfig, mode: Mode) -> zenoh.Session:
    """Open in short attempts until one connects; NoRouterError past `net.router_wait_s`,
    OpeningInterruptedError as soon as a signal came. A session once open reconnects by itself."""
    wait = net.router_wait_s
    deadline = None if wait is None or math.isinf(wait) else time.monotonic() + wait
    told = False
    attempt_s = _ATTEMPT_MS / 1000
    while True:
        if _stopped():
            raise OpeningInterruptedError(f"stopped while waiting for a router at {net.where()}")
        left = math.inf if deadline is None else deadline - time.monotonic()
        attempt_ms = int(max(_MIN_ATTEMPT_S, min(attempt_s, left)) * 1000)
        # A link that needs longer than one attempt (a TLS handshake on a loaded machine, a far
        # router) gets longer attempts, up to a second, so that it connects at all; a signal
        # still ends the wait within about a second.
        attempt_s = min(attempt_s * 2, _MAX_ATTEMPT_S)
        config = zenoh_config(net, mode, attempt_ms)  # a bad setting is a ConfigError at once
        started = time.monotonic()
        try:
            return zenoh.open(config)
        except Exception as exc:  # zenoh's own error type: nothing answered in time
            if not told:
                _log.info("waiting for a router at %s", net.where())
                told = True
            _log.debug("opening attempt failed: %s", exc)
        if deadline is not None and time.monotonic() >= deadline:
            raise NoRouterError(f"no router at {net.where()} within {wait:g} s")
        # an attempt refused at once (not a timeout) must not spin
        _pause(max(0.0, _MIN_ATTEMPT_S - (time.monotonic() - started)))


@contextmanager
def open_session(net: NetworkConfig, *, mode: Mode = "client") -> Iterator[zenoh.Session]:
    """An open session that is always closed, so callback subscribers never hang the exit.

    A router opens at once. A client (or peer) returns once it is connected: NoRouterError when no
    router answered within `net.router_wait_s`, OpeningInterruptedError on SIGTERM/SIGINT meanwhile
    (once `install_signal_handlers` ran). Connected, it reconnects after a router restart.
    """
    if mode == "router":
        try:
            session = zenoh.open(zenoh_config(net, mode))
        except Exception as exc:  # e.g. a listen endpoint already in use
            raise ConfigError(f"cannot open a zenoh {mode} session: {exc}") from None
    else:
        session = _open_client(net, mode)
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
    global _STOP
    stop = threading.Event()

    def _handle(signum: int, frame: object) -> None:
        stop.set()
        if signum == signal.SIGTERM:
            # Asked once is enough. A cell's launcher asks again while a process winds down (a
            # SIGTERM can be lost), and the interpreter, once it is finalizing, would take a
            # later one with the default action: killed mid-close, a recording left unindexed.
            signal.signal(signal.SIGTERM, signal.SIG_IGN)

    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, _handle)
    _STOP = stop  # so that a session still opening gives up too
    return stop


# --- cells registered on this machine -------------------------------------------------------
# `netfusion up` and `netfusion router` leave one small JSON file per live cell in a per-user
# folder, so verbs run on the same machine find the cell without flags.

CELLS_ENV = "NETFUSION_CELLS"
"""Environment variable naming the registry folder (tests point it at their own)."""


class CellEntry(BaseModel):
    """One live cell: where its router listens, its key root, the process that owns it."""

    model_config = ConfigDict(extra="ignore", frozen=True)

    endpoint: str
    root: str
    pid: int
    started: float
    """Wall-clock stamp (time.time()) of the registration; the newest cell wins."""
    run_dir: str | None = None

    @property
    def port(self) -> int | None:
        """The TCP port of `endpoint`, if it is a tcp (or tls, over tcp) endpoint."""
        proto, _, address = self.endpoint.partition("/")
        port = address.rpartition(":")[2]
        return int(port) if proto in ("tcp", "tls") and port.isdigit() else None


def choose_cell(
    entries: Iterable[CellEntry], alive: Callable[[int], bool], root: str | None = None
) -> CellEntry | None:
    """The newest entry whose process is alive (and whose root is `root`, when given)."""
    live = [e for e in entries if (root is None or e.root == root) and alive(e.pid)]
    return max(live, key=lambda e: (e.started, e.pid), default=None)


def claimed_ports(entries: Iterable[CellEntry], alive: Callable[[int], bool]) -> set[int]:
    """TCP ports of the live cells' routers (a router that may not listen yet)."""
    return {e.port for e in entries if e.port is not None and alive(e.pid)}


def cells_dir(environ: Mapping[str, str] | None = None) -> Path | None:
    """The registry folder: $NETFUSION_CELLS, else $XDG_RUNTIME_DIR/netfusion/cells, else
    ${XDG_CACHE_HOME:-$HOME/.cache}/netfusion/cells; None when the environment names no home."""
    environ = os.environ if environ is None else environ
    if environ.get(CELLS_ENV):
        return Path(environ[CELLS_ENV])
    if environ.get("XDG_RUNTIME_DIR"):
        return Path(environ["XDG_RUNTIME_DIR"]) / "netfusion" / "cells"
    if environ.get("XDG_CACHE_HOME"):
        return Path(environ["XDG_CACHE_HOME"]) / "netfusion" / "cells"
    if environ.get("HOME"):
        return Path(environ["HOME"]) / ".cache" / "netfusion" / "cells"
    return None


def pid_alive(pid: int) -> bool:
    """Whether a process of that id exists (one of another user counts too)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return False
    return pid > 0


def read_cells(directory: Path) -> list[CellEntry]:
    """Every readable entry of the folder; unreadable files are passed over."""
    entries = []
    for path in sorted(directory.glob("*.json")) if directory.is_dir() else []:
        try:
            entries.append(CellEntry.model_validate_json(path.read_bytes()))
        except (OSError, ValidationError):
            continue  # a half-written or foreign file says nothing about a cell
    return entries


def _discover(environ: Mapping[str, str], root: str | None) -> tuple[CellEntry | None, str]:
    """The registered cell to connect to, and how a message names where that came from."""
    directory = cells_dir(environ)
    of_root = "" if root is None else f" of root {root!r}"
    if directory is None:
        return None, "the default"
    found = choose_cell(read_cells(directory), pid_alive, root)
    if found is None:
        return None, f"the default; no live cell{of_root} registered in {directory}"
    return found, f"the cell of pid {found.pid} registered in {directory}"


@contextmanager
def registry_lock(directory: Path) -> Iterator[None]:
    """Hold the registry's lock, so that choosing a port and registering it is one step."""
    directory.mkdir(parents=True, exist_ok=True)
    with (directory / ".lock").open("a") as lock:
        try:
            import fcntl
        except ImportError:  # no advisory locks here: two cells started at once may collide
            yield
            return
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def write_cell(path: Path, entry: CellEntry) -> None:
    """Write `entry` to `path` whole (readers never see half a file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    partial.write_text(entry.model_dump_json(indent=2) + "\n", encoding="utf-8")
    os.replace(partial, path)


@contextmanager
def registered(entry: CellEntry, directory: Path | None) -> Iterator[Path | None]:
    """Keep `entry` registered in `directory` while the block runs; stale entries of dead
    processes are cleared on the way. A registry that cannot be written costs only discovery."""
    if directory is None:
        yield None
        return
    path = directory / f"{entry.pid}.json"
    try:
        for old in read_cells(directory):
            if not pid_alive(old.pid):
                with contextlib.suppress(OSError):
                    (directory / f"{old.pid}.json").unlink()
        write_cell(path, entry)
    except OSError as exc:
        _log.warning("cannot register the cell in %s: %s", directory, exc)
        yield None
        return
    try:
        yield path
    finally:
        with contextlib.suppress(OSError):
            path.unlink()


def connectable(endpoint: str) -> str:
    """The endpoint a client on this machine dials for a router listening on `endpoint`."""
    for wildcard in ("0.0.0.0", "[::]"):
        head, sep, port = endpoint.rpartition(":")
        if head.endswith("/" + wildcard) and sep:
            return f"{head[: -len(wildcard)]}127.0.0.1:{port}"
    return endpoint
