"""Ending a cell's process: SIGTERM again while it runs, SIGKILL only after the grace period.

A SIGTERM can be lost (one that reaches a process held stopped by a debugger or a profiler is
dropped); a recorder killed for it leaves its recording without an index. The child here drops
its first SIGTERM on purpose, as such a process would have.
"""

from __future__ import annotations

import selectors
import signal
import subprocess
import sys
import time

from agents.cell.launcher import terminate

CHILD = """
import signal, sys
seen = []
def on_term(signum, frame):
    seen.append(signum)
    if len(seen) >= int(sys.argv[1]):
        sys.exit(0)
signal.signal(signal.SIGTERM, on_term)
print("ready", flush=True)
while True:
    signal.pause()
"""


def _started(terms_to_end: int) -> subprocess.Popen[bytes]:
    """The child, once its handler is installed (it says so on its stdout)."""
    process = subprocess.Popen([sys.executable, "-c", CHILD, str(terms_to_end)], stdout=subprocess.PIPE)
    assert process.stdout is not None
    with selectors.DefaultSelector() as selector:
        selector.register(process.stdout, selectors.EVENT_READ)
        if not selector.select(timeout=30.0):
            _end(process)
            raise AssertionError("the child never got ready")
    assert process.stdout.readline() == b"ready\n"
    return process


def test_a_lost_sigterm_is_sent_again_before_any_kill() -> None:
    process = _started(terms_to_end=2)  # the first SIGTERM is "lost"
    try:
        assert terminate(process, grace_s=10.0) == 0
    finally:
        _end(process)


def test_a_process_that_never_ends_is_killed_after_the_grace() -> None:
    process = _started(terms_to_end=10**9)
    try:
        t0 = time.monotonic()
        assert terminate(process, grace_s=1.2) == -signal.SIGKILL
        assert time.monotonic() - t0 >= 1.2
    finally:
        _end(process)


def _end(process: subprocess.Popen[bytes]) -> None:
    """Whatever the test saw: the child ended by its PID and its pipe closed."""
    if process.poll() is None:
        process.kill()
        process.wait()
    if process.stdout is not None:
        process.stdout.close()
