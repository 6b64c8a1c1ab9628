"""CPU time a process has used so far, all its threads, from Linux's per-thread schedstat (time
on a CPU in nanoseconds: fine enough for windows of a few hundred milliseconds, which the stat
file's 10 ms ticks are not). The benches' one reader of process CPU."""

from __future__ import annotations

import os


def cpu_ns(pid: int | None) -> int | None:
    """Nanoseconds on a CPU of process `pid` so far, summed over its threads; None where it is
    gone or the system has no /proc (a thread that ends meanwhile is skipped)."""
    if pid is None:
        return None
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return None
    total = 0
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/schedstat") as f:
                total += int(f.read().split()[0])
        except (OSError, ValueError, IndexError):
            continue
    return total


def cpu_s(pid: int | None) -> float:
    """`cpu_ns` in seconds; NaN where it cannot be read."""
    ns = cpu_ns(pid)
    return float("nan") if ns is None else ns / 1e9
