"""Finding the cell: the port `netfusion up` picks, the registry of live cells and the order in
which a verb's network settings are chosen (flags > zenoh file > environment > registered cell
> default). The process tests start real routers and cells with a registry folder of their own."""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
import zenoh

from agents.cell.launcher import (
    free_tcp_port,
    netfusion_command,
    port_in_use,
    spawn_command,
    terminate,
    wait_listening,
)
from agents.cell.runner import DEFAULT_PORT, pick_port
from agents.cli import EXIT_INTERRUPTED
from agents.io.zenoh_session import (
    CELLS_ENV,
    CellEntry,
    NetworkConfig,
    add_network_arguments,
    cells_dir,
    choose_cell,
    claimed_ports,
    connectable,
    network_from_args,
    open_session,
    read_cells,
    registered,
    write_cell,
)
from protocol import FaultAck, Stamper, encode
from sim.scenario import load_scenario, parse_scenario
from tests.conftest import wait_until


def entry(pid: int, started: float, root: str = "nf", port: int = 7447) -> CellEntry:
    return CellEntry(endpoint=f"tcp/127.0.0.1:{port}", root=root, pid=pid, started=started)


# --- the pure choice --------------------------------------------------------------------------


def test_the_newest_live_cell_is_chosen() -> None:
    entries = [entry(10, 1.0, port=7447), entry(11, 3.0, port=7448), entry(12, 2.0, port=7449)]
    alive = {10, 12}.__contains__
    assert choose_cell(entries, alive) == entries[2]  # 11 is newer but dead
    assert choose_cell(entries, lambda pid: True) == entries[1]
    assert choose_cell(entries, lambda pid: False) is None
    assert choose_cell([], alive) is None


def test_a_given_root_picks_only_cells_of_that_root() -> None:
    entries = [entry(10, 1.0, root="a"), entry(11, 2.0, root="b")]
    alive = lambda pid: True  # noqa: E731
    assert choose_cell(entries, alive, "a") == entries[0]
    assert choose_cell(entries, alive, "b") == entries[1]
    assert choose_cell(entries, alive, "c") is None


def test_claimed_ports_are_those_of_live_tcp_cells() -> None:
    entries = [
        entry(10, 1.0, port=7447),
        entry(11, 1.0, port=7450),
        CellEntry(endpoint="unixsock-stream//tmp/x", root="nf", pid=12, started=1.0),
    ]
    assert claimed_ports(entries, {10, 12}.__contains__) == {7447}


def test_registry_folder_follows_the_environment(tmp_path: Path) -> None:
    assert cells_dir({CELLS_ENV: str(tmp_path), "HOME": "/h"}) == tmp_path
    assert cells_dir({"XDG_RUNTIME_DIR": "/run/u", "HOME": "/h"}) == Path("/run/u/netfusion/cells")
    assert cells_dir({"XDG_CACHE_HOME": "/c", "HOME": "/h"}) == Path("/c/netfusion/cells")
    assert cells_dir({"HOME": "/h"}) == Path("/h/.cache/netfusion/cells")
    assert cells_dir({}) is None


def test_a_wildcard_listener_is_dialled_on_loopback() -> None:
    assert connectable("tcp/0.0.0.0:7447") == "tcp/127.0.0.1:7447"
    assert connectable("tcp/[::]:7447") == "tcp/127.0.0.1:7447"
    assert connectable("tcp/10.0.0.2:7447") == "tcp/10.0.0.2:7447"


# --- precedence, with a registry folder on disk -----------------------------------------------


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_network_arguments(parser)
    parser.add_argument("--wait", type=float)
    return parser.parse_args(argv)


def test_network_precedence_flags_file_environment_registry_default(tmp_path: Path) -> None:
    registry = tmp_path / "cells"
    mine = os.getpid()  # alive for the whole test
    write_cell(registry / f"{mine}.json", entry(mine, time.time(), root="reg", port=7100))
    write_cell(registry / "1.json", entry(2**22 + 7, time.time() + 9, port=7101))  # dead pid
    (registry / "junk.json").write_text("{not json")
    file = tmp_path / "zenoh.json5"
    file.write_text('{ connect: { endpoints: ["tcp/127.0.0.1:7001"] } }')
    env = {CELLS_ENV: str(registry)}
    with_env = {**env, "NETFUSION_CONNECT": "tcp/127.0.0.1:7000"}

    found = network_from_args(_parse([]), env)
    assert (found.connect, found.root) == (["tcp/127.0.0.1:7100"], "reg")
    assert f"pid {mine}" in found.origin and str(registry) in found.origin
    assert network_from_args(_parse([]), with_env).connect == ["tcp/127.0.0.1:7000"]
    from_file = network_from_args(_parse(["--zenoh-config", str(file)]), with_env)
    assert from_file.connect == ["tcp/127.0.0.1:7001"]
    flags = _parse(["--zenoh-config", str(file), "--connect", "tcp/127.0.0.1:7002"])
    assert network_from_args(flags, with_env).connect == ["tcp/127.0.0.1:7002"]
    # a root given that no live cell has: the default endpoint, and the message says why
    other = network_from_args(_parse(["--root", "other"]), env)
    assert other.connect == ["tcp/127.0.0.1:7447"]
    assert "no live cell of root 'other'" in other.origin
    assert network_from_args(_parse([]), env, discover=False).connect == ["tcp/127.0.0.1:7447"]


def test_the_wait_comes_from_the_verb(tmp_path: Path) -> None:
    from netfusion.errors import ConfigError

    env = {CELLS_ENV: str(tmp_path)}
    assert network_from_args(_parse([]), env).router_wait_s == 10.0
    assert network_from_args(_parse(["--wait", "2.5"]), env).router_wait_s == 2.5
    assert network_from_args(_parse(["--wait", "inf"]), env).router_wait_s is None
    with pytest.raises(ConfigError, match="--wait"):
        network_from_args(_parse(["--wait", "-1"]), env)


def test_registration_lasts_the_block_and_clears_dead_entries(tmp_path: Path) -> None:
    dead = 2**22 + 11
    write_cell(tmp_path / f"{dead}.json", entry(dead, 1.0))
    me = entry(os.getpid(), time.time(), port=7200)
    with registered(me, tmp_path) as path:
        assert path is not None and read_cells(tmp_path) == [me]
    assert read_cells(tmp_path) == []


# --- ports ------------------------------------------------------------------------------------


def _time_wait_port() -> int:
    """A port whose only socket is a connection in TIME_WAIT (the server side closed first).

    The listener sets SO_REUSEADDR as Zenoh's does: Linux lets a new bind pass a TIME_WAIT
    connection only when both sockets carry the flag (so the probe answers what the router
    would meet)."""
    with socket.socket() as server:
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        server.bind(("127.0.0.1", 0))
        server.listen(1)
        port = server.getsockname()[1]
        client = socket.create_connection(("127.0.0.1", port))
        conn, _ = server.accept()
        conn.close()  # the active close leaves the server's side in TIME_WAIT
        client.recv(1)  # the peer saw the close
        client.close()
    return port


def test_a_listener_holds_a_port_and_time_wait_does_not() -> None:
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen(1)
        assert port_in_use("127.0.0.1", listener.getsockname()[1])
    port = _time_wait_port()
    state = subprocess.run(
        ["ss", "-tan", f"sport = :{port}"], capture_output=True, text=True, check=False
    ).stdout
    assert "TIME-WAIT" in state, state  # the situation the probe must see through
    assert not port_in_use("127.0.0.1", port)


def test_pick_port_keeps_7447_for_a_live_cell_that_claimed_it() -> None:
    assert pick_port(1234, {1234}) == 1234  # a port asked for is taken as is
    assert pick_port(None, {DEFAULT_PORT}) != DEFAULT_PORT
    if not port_in_use("127.0.0.1", DEFAULT_PORT):  # another cell on this machine may hold it
        assert pick_port(None) == DEFAULT_PORT


# --- real processes ---------------------------------------------------------------------------


def _env(registry: Path, **extra: str) -> dict[str, str]:
    """The environment of a verb run by hand: no connect settings, our own registry."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("NETFUSION_")}
    return {**env, CELLS_ENV: str(registry), **extra}


def _run(argv: list[str], env: dict[str, str], timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        netfusion_command(argv), env=env, capture_output=True, text=True, timeout=timeout_s,
        check=False, cwd=Path(__file__).resolve().parents[3],
    )


@pytest.fixture
def registry(tmp_path: Path) -> Path:
    return tmp_path / "cells"


@pytest.mark.cell
def test_router_binds_while_its_old_connections_are_in_time_wait(tmp_path: Path) -> None:
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = _env(tmp_path / "cells")
    router = spawn_command(netfusion_command(["router", "--listen", endpoint]), env=env)
    try:
        wait_listening("127.0.0.1", port, 15.0, router)
        with open_session(NetworkConfig(connect=[endpoint], router_wait_s=10.0)):
            assert terminate(router, 5.0) == 0  # the router closes first: TIME_WAIT on its port
    finally:
        terminate(router, 5.0)
    assert not port_in_use("127.0.0.1", port)
    again = spawn_command(netfusion_command(["router", "--listen", endpoint]), env=env)
    try:
        wait_listening("127.0.0.1", port, 15.0, again)
    finally:
        terminate(again, 5.0)


@pytest.mark.cell
def test_a_registered_router_is_found_without_flags(registry: Path) -> None:
    port, root = free_tcp_port(), f"nf-{uuid.uuid4().hex[:8]}"
    env = _env(registry)
    router = spawn_command(
        # a wildcard listener (registered as loopback) on the open profile needs --insecure
        netfusion_command(["router", "--listen", f"tcp/0.0.0.0:{port}", "--root", root, "--insecure"]),
        env=env,
    )
    heard = threading.Event()
    try:
        wait_listening("127.0.0.1", port, 15.0, router)
        deadline = time.monotonic() + 10.0
        while not read_cells(registry) and time.monotonic() < deadline:
            time.sleep(0.02)
        [cell] = read_cells(registry)
        assert (cell.endpoint, cell.root, cell.pid) == (f"tcp/127.0.0.1:{port}", root, router.pid)
        net = NetworkConfig(connect=[cell.endpoint], root=root, router_wait_s=10.0)
        with open_session(net) as session:
            # A stand-in camera owner: it takes the fault and answers that it applied it.
            stamper = Stamper("sim")

            def take(query: zenoh.Query) -> None:
                heard.set()
                ack = stamper.make(FaultAck, target="cam-xz", fault="noisy", level="features",
                                   code="applied", params={"sigma_px": 20.0}, reason="")
                query.reply(net.keys.cam_fault("cam-xz"), encode(ack))

            owner = session.declare_queryable(net.keys.cam_fault("cam-xz"), take)
            done = _run(["inject", "cam-xz", "noisy", "sigma_px=20"], env)
            assert done.returncode == 0, done.stdout + done.stderr
            assert f"via tcp/127.0.0.1:{port}" in done.stdout
            assert heard.is_set()
            owner.undeclare()
    finally:
        # Ended by SIGTERM, the router removes its entry; the grace is long, since one killed
        # after it (a heavily loaded machine) could not, and its entry would stay behind.
        code = terminate(router, 30.0)
    assert code == 0, code
    assert read_cells(registry) == []  # gone with its router


def _paced(tmp_path: Path, interval_ms: float) -> Path:
    """The default (kinematic) scenario with the manager's moves paced, so the task lasts."""
    data = load_scenario().model_dump(mode="json")
    data["contracts"]["min_move_interval_ms"] = interval_ms
    path = tmp_path / "paced.yaml"
    path.write_text(yaml.safe_dump(parse_scenario(data, "paced").model_dump(mode="json")))
    return path


def _wait_file(path: Path, process: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.is_file():
        assert process.poll() is None, f"{process.args} ended with {process.returncode}"
        assert time.monotonic() < deadline, f"no {path} after {timeout_s:g} s"
        time.sleep(0.05)


@pytest.fixture
def ups(tmp_path: Path) -> Iterator[list[subprocess.Popen]]:
    started: list[subprocess.Popen] = []
    yield started
    for process in started:
        terminate(process, 10.0)


@pytest.mark.cell
def test_inject_without_flags_reaches_the_newest_of_two_cells(
    tmp_path: Path, registry: Path, ups: list[subprocess.Popen]
) -> None:
    """`netfusion up`, then at once a second one with paced moves: an inject with no network
    flags reaches the second cell (its sim applies the fault), not the first; interrupted, both
    cells end and leave the registry."""
    env = _env(registry)
    runs = [tmp_path / "first", tmp_path / "second"]
    first_lines: list[str] = []
    scenarios = [_paced(tmp_path, 300.0), _paced(tmp_path, 600.0)]
    for run_dir, scenario in zip(runs, scenarios, strict=True):
        command = netfusion_command(
            ["up", str(scenario), "--run-dir", str(run_dir), "--quiet", "--no-record",
             "--json", str(run_dir.parent / f"{run_dir.name}.json")]
        )
        ups.append(subprocess.Popen(command, env=env, stdout=subprocess.PIPE, text=True,
                                    start_new_session=True))
        # "then at once": the second starts as soon as the first has said where it listens
        first_lines.append(ups[-1].stdout.readline())
    for run_dir, process in zip(runs, ups, strict=True):
        _wait_file(run_dir / "cell.json", process, 30.0)  # written once its router listens
    cells = [json.loads((run_dir / "cell.json").read_text()) for run_dir in runs]
    assert cells[0]["endpoint"] != cells[1]["endpoint"]
    for line, cell in zip(first_lines, cells, strict=True):
        assert line.startswith(f"netfusion up: router {cell['endpoint']}"), line
    # the registry holds both; the second registered last
    assert sorted(c.endpoint for c in read_cells(registry)) == sorted(c["endpoint"] for c in cells)
    newest = choose_cell(read_cells(registry), lambda pid: True)
    assert newest is not None and newest.pid == ups[1].pid

    done = _run(["inject", "cam-xz", "noisy", "sigma_px=20"], env)
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"via {cells[1]['endpoint']}" in done.stdout
    applied = "camera cam-xz: fault noisy {'sigma_px': 20.0}"
    second_sim = runs[1] / "logs" / "sim.log"
    wait_until(lambda: applied in second_sim.read_text(), 20.0, "the second cell's sim to apply it")
    # Shown where it went: the paced tasks need not run to their end. Interrupted, each cell
    # ends its processes and leaves the registry.
    for process in ups:
        os.kill(process.pid, signal.SIGINT)
    codes = [process.wait(60.0) for process in ups]
    assert applied not in (runs[0] / "logs" / "sim.log").read_text()
    assert all(code in (0, 1, EXIT_INTERRUPTED) for code in codes), codes
    assert read_cells(registry) == []
