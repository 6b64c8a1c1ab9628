"""Ending a cell's process: SIGTERM again while it runs, SIGKILL only after the grace period.

A SIGTERM can be lost (one that reaches a process held stopped by a debugger or a profiler is
dropped); a recorder killed for it leaves its recording without an index. The child here drops
its first SIGTERM on purpose, as such a process would have.
"""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

from agents.cell.launcher import spawn_command, terminate

CHILD = """
import signal, sys, time
from pathlib import Path
seen = []
def on_term(signum, frame):
    seen.append(signum)
    if len(seen) >= int(sys.argv[2]):
        sys.exit(0)
signal.signal(signal.SIGTERM, on_term)
Path(sys.argv[1]).write_text("ready")
while True:
    time.sleep(0.01)
"""


def _started(tmp_path: Path, terms_to_end: int):
    ready = tmp_path / "ready"
    process = spawn_command([sys.executable, "-c", CHILD, str(ready), str(terms_to_end)])
    deadline = time.monotonic() + 20.0
    while not ready.exists():
        assert process.poll() is None, "the child ended before it was ready"
        assert time.monotonic() < deadline, "the child never got ready"
        time.sleep(0.01)
    return process


def test_a_lost_sigterm_is_sent_again_before_any_kill(tmp_path: Path) -> None:
    process = _started(tmp_path, terms_to_end=2)  # the first SIGTERM is "lost"
    try:
        assert terminate(process, grace_s=10.0) == 0
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()


def test_a_process_that_never_ends_is_killed_after_the_grace(tmp_path: Path) -> None:
    process = _started(tmp_path, terms_to_end=10**9)
    try:
        t0 = time.monotonic()
        assert terminate(process, grace_s=1.2) == -signal.SIGKILL
        assert time.monotonic() - t0 >= 1.2
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
