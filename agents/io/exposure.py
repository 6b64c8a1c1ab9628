"""Whether a router may listen where it is asked to: beyond loopback only on a secure profile.

On the open profile anyone who reaches the router can move the robot, forge ground truth, bid
or measure for any unit: fine on loopback (one machine, one user's processes), not on a network.
`refusal` decides (pure); `secured` reads what a Zenoh configuration enforces.
"""

from __future__ import annotations

import ipaddress
import json
from collections.abc import Iterable

import zenoh

_LOCAL_PROTOCOLS = ("unixsock-stream", "unixpipe", "vsock")


def host_of(endpoint: str) -> str:
    """The host of an endpoint like 'tcp/10.0.0.5:7447' or 'tls/[::1]:7447#...' ('' if none)."""
    address = endpoint.partition("/")[2].split("#", 1)[0].split("?", 1)[0]
    if address.startswith("["):
        return address[1:].partition("]")[0]
    return address.rpartition(":")[0] if ":" in address else address


def is_loopback(endpoint: str) -> bool:
    """Whether only this machine can reach `endpoint` (a wildcard like 0.0.0.0 is not)."""
    if endpoint.partition("/")[0] in _LOCAL_PROTOCOLS:
        return True
    host = host_of(endpoint)
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to anything


def refusal(listen: Iterable[str], secured: bool, insecure: bool) -> str:
    """Why a router must not listen on `listen` ('' if it may)."""
    beyond = [e for e in listen if not is_loopback(e)]
    if not beyond or secured or insecure:
        return ""
    return (
        f"refusing to listen on {', '.join(beyond)}: beyond loopback on the open profile (no "
        "authentication and deny-by-default access control) anyone who reaches the router can "
        "move the robot. Write a secure profile (`netfusion secure init DIR --host ADDRESS "
        "--tls --mutual`) and start the router with --zenoh-config DIR/router.json5, or pass "
        "--insecure to listen there anyway"
    )


def secured(config: zenoh.Config) -> bool:
    """Whether a router's configuration authenticates its clients (user/password or mutual
    TLS) and denies by default what its access control does not allow."""

    def get(key: str) -> object:
        try:
            return json.loads(config.get_json(key))
        except Exception:  # a key this zenoh does not know: not set
            return None

    denies = get("access_control/enabled") is True and get("access_control/default_permission") == "deny"
    authenticates = bool(get("transport/auth/usrpwd/dictionary_file")) or (
        get("transport/link/tls/enable_mtls") is True
    )
    return denies and authenticates
