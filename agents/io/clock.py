"""One clock for what decides: steady nanoseconds that read like wall-clock time.

Deadlines, contract expiry and frame freshness compare times; a wall clock stepped back (NTP,
a user) would make fresh frames look older than the last move and blind a unit until the clock
caught up. `steady_ns` is the wall clock read once at start plus the monotonic time since:
it never steps, and it still prints and records as a date. Stamps meant for people may use the
wall clock; anything compared uses this.
"""

from __future__ import annotations

import time

_WALL0_NS = time.time_ns()
_MONO0_NS = time.monotonic_ns()


def steady_ns() -> int:
    """Nanoseconds since the epoch as of this process's start, advanced monotonically."""
    return _WALL0_NS + (time.monotonic_ns() - _MONO0_NS)
