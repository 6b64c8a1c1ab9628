"""Start `netfusion view` as a process of a cell (`netfusion up --live`, `replay --live`)."""

from __future__ import annotations

import time
from collections.abc import Callable

from agents.cell.launcher import CellError, Processes
from agents.cli import EXIT_USAGE
from netfusion.errors import ConfigError
from protocol import Keys

VIEW = "view"
START_TIMEOUT_S = 20.0


def view_argv(port: int, scenario_file: str | None) -> list[str]:
    return [VIEW, "--port", str(port), *(["--scenario", scenario_file] if scenario_file else [])]


def await_view(processes: Processes, alive: Callable[[], bool], timeout_s: float = START_TIMEOUT_S) -> None:
    """Return once the view serves (its liveliness token is seen); ConfigError if it refused its
    settings (a port in use), CellError if it died or did not come up."""
    process = processes.process(VIEW)
    deadline = time.monotonic() + timeout_s
    while not alive():
        code = process.poll()
        if code is not None:
            tail = processes.log_tail(VIEW, 2)
            if code == EXIT_USAGE:
                raise ConfigError(f"the live view refused to start:{tail}")
            raise CellError(f"the live view exited with code {code}:{tail}")
        if time.monotonic() > deadline:
            raise CellError(f"the live view did not come up in {timeout_s:g} s")
        time.sleep(0.02)


def start_view(port: int) -> Callable[[Processes, set[str], str], None]:
    """A `before_manager` hook for `run_cell`: the view starts, and the task waits for it, so
    the view sees the task's start (its servo mirror needs it)."""

    def start(cell, alive: set[str], scenario_file: str) -> None:
        token = Keys(cell.net.root).alive(VIEW, VIEW)
        cell.start(VIEW, view_argv(port, scenario_file))
        await_view(cell, lambda: token in alive)
        print(f"netfusion up: live view {served_url(cell) or f'on port {port}'} (Foxglove: open "
              "connection, Foxglove WebSocket)", flush=True)

    return start


def served_url(processes: Processes) -> str | None:
    """The URL the view printed it serves (from its log), if it logs to a file."""
    path = processes.log_path(VIEW)
    if path is None or not path.is_file():
        return None
    for line in path.read_text(errors="replace").splitlines():
        if line.startswith("netfusion view: serving "):
            return line.split()[3]
    return None


def recorded_root(path) -> str | None:
    """The key root of a recording's first message under a root (what a replay without --root
    publishes under, so the view must listen there)."""
    from recordings import read_records

    for rec in read_records(path):
        root, sep, _ = rec.topic.partition("/")
        if sep:
            return root
    return None


def live_replay(args, publish: Callable[..., int]) -> int:
    """`netfusion replay --live`: a private router, the view on it, then the replay into it at
    the recording's pace (`publish(args, net)`); both end with the replay."""
    from agents.cell.launcher import Cell
    from agents.io.zenoh_session import open_session

    root = args.root or args.source_root or recorded_root(args.file) or "nf"
    with Cell({}, root=root) as cell:
        token = Keys(root).alive(VIEW, VIEW)
        seen: set[str] = set()
        with open_session(cell.net) as session:
            sub = session.liveliness().declare_subscriber(
                token, lambda s: seen.add(str(s.key_expr)), history=True)
            cell.start(VIEW, view_argv(args.live_port, None))
            try:
                await_view(cell, lambda: token in seen)
            finally:
                sub.undeclare()
        return publish(args, cell.net.model_copy(update={"router_wait_s": args.wait}))
