"""Shared fixtures for network tests: a fresh port and key root, a real router, reaped children."""

from __future__ import annotations

import os
import tempfile
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from agents.cell.launcher import (
    Processes,
    free_tcp_port,
    network_environment,
    tcp_address,
    terminate,
    wait_listening,
)
from agents.cell.launcher import spawn as spawn_process
from agents.io.zenoh_session import NetworkConfig, open_session, wait_connected

# Routers and cells started by tests register in a folder of this test session's own: they
# must not show up in (or be found through) the user's registry of local cells.
os.environ["NETFUSION_CELLS"] = tempfile.mkdtemp(prefix="netfusion-test-cells-")


def wait_until(predicate: Callable[[], object], timeout_s: float, what: str,
               poll_s: float = 0.02) -> None:
    """Wait for the condition itself: return once `predicate()` is true, or fail naming `what`
    after `timeout_s` (a deadline, never a guess at how long something takes)."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(poll_s)


@pytest.fixture
def tcp_port() -> int:
    return free_tcp_port()


@pytest.fixture
def key_root() -> str:
    """A root of its own per test, so a stray process of another test is never heard."""
    return f"nf-{uuid.uuid4().hex[:8]}"


@pytest.fixture
def net(tcp_port: int, key_root: str) -> NetworkConfig:
    endpoint = f"tcp/127.0.0.1:{tcp_port}"
    return NetworkConfig(connect=[endpoint], listen=[endpoint], root=key_root)


@pytest.fixture
def router(net: NetworkConfig, tmp_path: Path) -> Iterator[str]:
    """A real `netfusion router` process on the test's port; yields its endpoint."""
    log = tmp_path / "router.log"
    process = spawn_process(["router", "--listen", net.listen[0]], log_path=log)
    try:
        wait_listening(*tcp_address(net.listen[0]), 15.0, process)
        yield net.listen[0]
    finally:
        terminate(process, grace_s=5.0)


@pytest.fixture
def agents(net: NetworkConfig, router: str, tmp_path: Path) -> Iterator[Processes]:
    """Start agent processes pointed at the router; every one is reaped at teardown."""
    with Processes(env=network_environment(net), log_dir=tmp_path / "logs") as processes:
        yield processes


@pytest.fixture
def session(net: NetworkConfig, router: str) -> Iterator[zenoh.Session]:
    """A client session of the test process, connected to the router, always closed."""
    with open_session(net) as opened:
        assert wait_connected(opened, 10.0), "client did not reach the router"
        yield opened
