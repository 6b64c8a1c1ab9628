"""Every verb ends: with no router, `replay FILE`, `inject`, `sensor` and `manager` give up within
their --wait with "no router at ENDPOINT" and exit code 3; SIGTERM or SIGINT ends each within a
second, also while it waits for the router. Real processes on a port nobody listens on."""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from agents.cell.launcher import child_environment, free_tcp_port, netfusion_command
from agents.io.zenoh_session import CELLS_ENV
from protocol import Stamper, Truth
from protocol.codec import encode
from recordings.writer import Recorder

WAIT_S = 2.0
STARTUP_S = 8.0
"""Allowance for an interpreter and its imports to start on a loaded 2-core machine."""
SIGNAL_S = 1.0


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("replay") / "truth.mcap"
    stamper = Stamper("sim")
    with Recorder(path) as rec:
        for n in range(3):
            msg = stamper.make(
                Truth, tcp_mm=(n, 0.0, 0.0), target_mm=(0.0, 0.0, 0.0), goal_mm=(0.0, 0.0, 0.0),
                peg_inserted=False,
            )
            rec.record("nf/sim/truth", encode(msg), log_time_ns=1_000_000_000 + n)
    return path


def _verbs(recording: Path) -> dict[str, list[str]]:
    return {
        "replay": ["replay", str(recording)],
        "inject": ["inject", "cam-xz", "noisy", "sigma_px=20"],
        "sensor": ["sensor", "cam-xz"],
        "manager": ["manager"],
    }


VERBS = ("replay", "inject", "sensor", "manager")


@pytest.fixture
def nowhere(tmp_path: Path) -> str:
    """An endpoint nobody listens on."""
    return f"tcp/127.0.0.1:{free_tcp_port()}"


@pytest.fixture
def started(tmp_path: Path) -> Iterator[list[subprocess.Popen]]:
    processes: list[subprocess.Popen] = []
    yield processes
    for process in processes:
        if process.poll() is None:
            os.kill(process.pid, signal.SIGKILL)
        process.wait()


def _start(argv: list[str], tmp_path: Path, processes: list[subprocess.Popen]) -> subprocess.Popen:
    env = {k: v for k, v in child_environment().items() if not k.startswith("NETFUSION_")}
    env[CELLS_ENV] = str(tmp_path / "cells")  # no registered cell: nothing to find
    process = subprocess.Popen(
        netfusion_command(argv), env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True, start_new_session=True,
    )
    processes.append(process)
    return process


class Lines:
    """The stderr of a process, read line by line by a thread, to wait on a line's arrival."""

    def __init__(self, process: subprocess.Popen) -> None:
        self.lines: list[str] = []
        self._changed = threading.Condition()
        self._thread = threading.Thread(target=self._read, args=(process,), daemon=True)
        self._thread.start()

    def _read(self, process: subprocess.Popen) -> None:
        assert process.stderr is not None
        for line in process.stderr:
            with self._changed:
                self.lines.append(line)
                self._changed.notify_all()

    def wait_for(self, needle: str, timeout_s: float) -> bool:
        with self._changed:
            return self._changed.wait_for(
                lambda: any(needle in line for line in self.lines), timeout_s
            )

    def text(self) -> str:
        self._thread.join(10.0)
        return "".join(self.lines)


@pytest.mark.cell
@pytest.mark.parametrize("verb", VERBS)
def test_no_router_ends_within_the_wait(
    verb: str, recording: Path, nowhere: str, tmp_path: Path, started: list
) -> None:
    t0 = time.monotonic()
    process = _start([*_verbs(recording)[verb], "--wait", str(WAIT_S), "--connect", nowhere],
                     tmp_path, started)
    _, err = process.communicate(timeout=WAIT_S + STARTUP_S)
    elapsed = time.monotonic() - t0
    assert process.returncode == 3, err
    assert f"netfusion {verb}: no router at {nowhere}" in err, err
    assert WAIT_S <= elapsed < WAIT_S + STARTUP_S, elapsed


@pytest.mark.cell
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["TERM", "INT"])
@pytest.mark.parametrize("verb", VERBS)
def test_a_signal_ends_the_wait_for_a_router_within_a_second(
    verb: str, signum: int, recording: Path, nowhere: str, tmp_path: Path, started: list
) -> None:
    process = _start([*_verbs(recording)[verb], "--wait", "60", "--connect", nowhere],
                     tmp_path, started)
    err = Lines(process)
    assert err.wait_for("waiting for a router", 30.0), err.text()  # inside the opening
    t0 = time.monotonic()
    os.kill(process.pid, signum)
    process.wait(10.0)
    elapsed = time.monotonic() - t0
    err = err.text()
    assert elapsed < SIGNAL_S, (elapsed, err)
    assert process.returncode == 130, err
    assert "interrupted" in err, err


@pytest.mark.cell
@pytest.mark.parametrize("verb", VERBS)
def test_sigterm_half_a_second_after_start_ends_the_verb_within_a_second(
    verb: str, recording: Path, nowhere: str, tmp_path: Path, started: list
) -> None:
    process = _start([*_verbs(recording)[verb], "--connect", nowhere], tmp_path, started)
    time.sleep(0.5)  # the moment the check asks for, not a synchronisation
    t0 = time.monotonic()
    os.kill(process.pid, signal.SIGTERM)
    process.communicate(timeout=10.0)
    assert time.monotonic() - t0 < SIGNAL_S
    # still starting (the default action), or in its opening (a handler, exit 130)
    assert process.returncode in (-signal.SIGTERM, 130), process.returncode
