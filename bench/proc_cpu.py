"""CPU time a process has used so far, all its threads, from Linux's per-thread schedstat (time
on a CPU in nanoseconds: fine enough for windows of a few hundred milliseconds, which the stat
file's 10 ms ticks are not). The benches' one reader of process CPU."""

from __future__ import annotations

import os


def cpu_ns(pid: int | None, *, main_only: bool = False) -> int | None:
    """Nanoseconds on a CPU of process `pid` so far, summed over its threads (`main_only`: its
    main thread's alone, where a Python agent does its own work and Zenoh's threads do not);
    None where it is gone or the system has no /proc (a thread that ends meanwhile is skipped)."""
    if pid is None:
        return None
    try:
        tids = [str(pid)] if main_only else os.listdir(f"/proc/{pid}/task")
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


def cpu_s(pid: int | None, *, main_only: bool = False) -> float:
    """`cpu_ns` in seconds; NaN where it cannot be read."""
    ns = cpu_ns(pid, main_only=main_only)
    return float("nan") if ns is None else ns / 1e9
