"""The router's refusals, logged: who was refused what on which key.

Zenoh's access control says each decision only at trace level, on stderr, along with every
permitted message and the permission tables it fills for a key it sees first. `RefusalFilter`
(pure) keeps the refusals of real traffic that came in (ingress), each (identity, action, key)
once per `every_s`, and passes every other line through; `log_router_refusals` (the shell) puts
it between Zenoh (which logs on stdout) and the process's output.
"""

from __future__ import annotations

import os
import re
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

ACL_TARGET = "zenoh::net::routing::interceptor::access_control"
LINK_TARGETS = {
    "zenoh_link_tls::unicast": "warn",  # a client without a valid certificate
    "zenoh_transport::unicast::establishment::accept": "debug",  # a wrong user or password
}
"""Where Zenoh says it refused a link, and the level it says it at."""
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_DECISION = re.compile(r"is (un)?authorized to (.+?) \((ingress|egress)\) on (\S+)")
_USER = re.compile(r"Username\(([^)]*)\)")
_CN = re.compile(r"CertCommonName\(([^)]*)\)")
_ZID = re.compile(r"\b([0-9a-f]{16,32})\b")


@dataclass
class RefusalFilter:
    """Turns Zenoh's access-control trace into one line per refusal (flood: once per second)."""

    every_s: float = 1.0
    _in_table: bool = False
    _told: dict[tuple[str, str, str], float] = field(default_factory=dict)
    _names: dict[str, str] = field(default_factory=dict)  # session id -> identity, as first seen

    def feed(self, raw: str, now_s: float) -> str | None:
        """The line to write for `raw` (None: drop it)."""
        line = _ANSI.sub("", raw).rstrip("\n")
        for target in LINK_TARGETS:
            if f" {target}: " in line:
                return self._link(line.split(f" {target}: ", 1)[1], now_s)
        if ACL_TARGET not in line or " TRACE " not in line:
            self._in_table = False
            return line
        zid, name = _ZID.search(line), _USER.search(line) or _CN.search(line)
        if zid and name and len(self._names) < 4096:
            self._names[zid.group(1)] = name.group(1)
        if "caching permissions" in line:
            self._in_table = True  # what follows lists every action for the key: no traffic
            return None
        decision = _DECISION.search(line)
        cached = "Using cached result" in line
        if decision is None or (self._in_table and not cached):
            return None
        self._in_table = False
        denied, action, flow, key = decision.groups()
        if not denied or flow != "ingress":
            return None
        identity = name.group(1) if name else self._names.get(zid.group(1), zid.group(1)) if zid else "?"
        return self._once((identity, action, key), now_s,
                          f"netfusion router: refused {action} on {key} from {identity}")


    def _link(self, said: str, now_s: float) -> str | None:
        """A refused link (a client that retries: once per second per reason)."""
        reason = said.split(" at /", 1)[0].split(" Hint:", 1)[0].strip()
        if not any(w in reason.lower() for w in ("invalid", "no certificate", "unknown", "refus",
                                                  "denied", "fail")):
            return None  # how a link opens, not a refusal
        return self._once(("link", reason, ""), now_s, f"netfusion router: refused a link: {reason}")

    def _once(self, told: tuple[str, str, str], now_s: float, line: str) -> str | None:
        if now_s - self._told.get(told, -self.every_s) < self.every_s:
            return None
        if len(self._told) > 4096:
            self._told.clear()
        self._told[told] = now_s
        return line


def log_router_refusals(clock: Callable[[], float] = time.monotonic) -> None:
    """From now on, Zenoh's access-control refusals go to stdout as `RefusalFilter` lines.

    Call before the router's session opens (Zenoh's log is set up once per process)."""
    import zenoh

    read, write = os.pipe()
    out_fd = os.dup(1)
    sys.stdout.flush()
    sys.stderr.flush()
    for fd in (1, 2):  # Zenoh's log (on stdout), and Python's own output, go through the filter
        os.dup2(write, fd)
    os.close(write)
    level = os.environ.get("RUST_LOG") or "error"
    said = ",".join(f"{t}={v}" for t, v in LINK_TARGETS.items())
    os.environ["RUST_LOG"] = f"{level},{ACL_TARGET}=trace,{said}"
    zenoh.init_log_from_env_or("error")
    sieve = RefusalFilter()

    def pump() -> None:
        with os.fdopen(read, "r", errors="replace") as lines, os.fdopen(out_fd, "w", buffering=1) as out:
            for raw in lines:
                if (line := sieve.feed(raw, clock())) is not None:
                    out.write(line + "\n")

    threading.Thread(target=pump, name="refusal-log", daemon=True).start()
