"""`netfusion up`: start a whole cell as separate processes, watch the task, summarise it.

The cell: a Zenoh router on loopback (the embedded default, port 7447 unless a process holds
it or another live cell claimed it), the MCAP recorder, the sim, one sensor unit per camera and
the manager (with --standby, a standby manager too). The first line printed names the router's
endpoint. Everything goes into a run folder: `cell.json` (endpoint, root, pid), the effective
scenario, every process's log, the recording and (with --json) the outcome. While it runs the
cell is registered on this machine (see `agents.io.zenoh_session.cells_dir`), so `netfusion
inject` and the other verbs find it without --connect.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from agents.cli import EXIT_FAILED, EXIT_OK, EXIT_RUNTIME, check_seconds
from netfusion.errors import ConfigError
from protocol.base import ProtocolError
from sim.rigs import concrete
from sim.scenario import Scenario, load_scenario, shipped_names

if TYPE_CHECKING:
    from agents.cell.runner import CellOutcome
    from agents.io.zenoh_session import CellEntry


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "scenario",
        nargs="?",
        metavar="SCENARIO",
        help=f"scenario file, or a shipped one: {', '.join(shipped_names())} (default: default)",
    )
    parser.add_argument("--json", type=Path, metavar="PATH", help="write the outcome as JSON")
    parser.add_argument("--run-dir", type=Path, metavar="DIR", help="run folder (default runs/NAME-TIME)")
    parser.add_argument(
        "--port", type=int, help="router port (default 7447, or a free one if a process holds it)"
    )
    parser.add_argument("--root", default="nf", help="key-expression root of the cell (default nf)")
    parser.add_argument("--no-record", action="store_true", help="do not record to MCAP")
    parser.add_argument("--timeout", type=float, metavar="S", help="give up after S seconds")
    parser.add_argument("--quiet", action="store_true", help="no progress line")
    parser.add_argument(
        "--cameras", choices=("zenoh", "http"), default="zenoh",
        help="how units get the rendered views: the sim's frames over Zenoh (default), or http: "
        "the sim serves each view as an MJPEG stream on loopback and the units open the URLs "
        "with OpenCV, as they would IP cameras",
    )
    parser.add_argument(
        "--secure",
        action="store_true",
        help="run on a fresh secure profile written into the run folder (mutual TLS, an identity "
        "per role and per sensor unit, deny-by-default access control); other verbs join the "
        "cell with --zenoh-config RUN/profile/ROLE.json5",
    )
    parser.add_argument(
        "--standby", action="store_true",
        help="also start a standby manager (id manager-standby): it follows the manager's task and "
        "takes it over within a second if the manager is lost mid-task (in the task's next term, "
        "which the robot and the units then hold to), without repeating test moves",
    )
    parser.add_argument(
        "--target-in", metavar="CAMERA[:U,V|:X0,Y0,X1,Y1]",
        help="name the target in this camera only, by a pixel or a box (the camera alone: at the "
        "target's true projection); the other units find it along the epipolar line of the "
        "views' pinhole fits, which a survey of known moves teaches",
    )
    parser.add_argument("--live", action="store_true",
                        help="also start `netfusion view`: watch the cell in Foxglove while it runs")
    parser.add_argument("--live-port", type=int, default=8765, metavar="PORT",
                        help="the live view's WebSocket port on 127.0.0.1 (default 8765)")


def _check(args: argparse.Namespace) -> None:
    """What would otherwise fail only once the cell is up, or after its task: exit 2 at once."""
    from agents.cell.launcher import port_in_use
    from protocol.keys import Keys

    for name in ("port", "live_port"):
        port = getattr(args, name)
        if port is not None and not 1 <= port <= 65535:
            raise ConfigError(f"--{name.replace('_', '-')} must be a TCP port from 1 to 65535, got {port}")
    if args.port is not None and port_in_use("127.0.0.1", args.port):
        raise ConfigError(f"--port {args.port}: a process holds it; leave --port out for a free one")
    check_seconds(args.timeout, "--timeout")
    try:
        Keys(args.root)
    except ProtocolError as e:
        raise ConfigError(f"--root {args.root!r}: {e.reason}") from None
    if args.json is not None:
        if args.json.is_dir():
            raise ConfigError(f"--json {args.json} is a folder")
        if not args.json.parent.is_dir():
            raise ConfigError(f"--json {args.json}: no folder {args.json.parent}")


def run(args: argparse.Namespace) -> int:
    _check(args)
    # A drawn rig first: a target named in one camera is placed in the cameras the cell runs.
    scenario = concrete(load_scenario(args.scenario))
    if args.target_in:
        from agents.cell.experiment import named_at_truth
        from agents.cli.experiment import with_target_hint

        scenario = named_at_truth(with_target_hint(scenario, args.target_in))
    if args.cameras == "http" and scenario.backend != "pybullet":
        raise ConfigError(f"--cameras http: scenario {scenario.name!r} renders no pictures "
                          f"(backend {scenario.backend}); use a pybullet one")
    with contextlib.ExitStack() as registration:  # the cell stays registered until it ends
        return _run(args, scenario, registration)


def _claim(
    port: int | None, root: str, run_dir: Path, registration: contextlib.ExitStack,
    scheme: str = "tcp",
) -> CellEntry:
    """Pick the router's port and register the cell under the registry's lock, so that two
    cells started at once never pick the same port (the first router may not listen yet)."""
    from agents.cell.runner import pick_port
    from agents.io.zenoh_session import (
        CellEntry,
        cells_dir,
        claimed_ports,
        pid_alive,
        read_cells,
        registered,
        registry_lock,
    )

    def entry(claimed: set[int]) -> CellEntry:
        chosen = pick_port(port, claimed)
        return CellEntry(
            endpoint=f"{scheme}/127.0.0.1:{chosen}",
            root=root,
            pid=os.getpid(),
            started=time.time(),
            run_dir=str(run_dir),
        )

    directory = cells_dir()
    if directory is None:
        return entry(set())
    try:
        with registry_lock(directory):
            found = entry(claimed_ports(read_cells(directory), pid_alive))
            registration.enter_context(registered(found, directory))
            return found
    except OSError:  # no registry here: the cell still runs, undiscoverable
        return entry(set())


def _over_http(scenario: Scenario) -> tuple[Scenario, list[str]]:
    """The scenario with its cameras read from the sim's MJPEG streams, and the sim's flags."""
    from agents.cell.launcher import free_tcp_port
    from agents.sources.ip_cameras import served_over_http

    port = free_tcp_port()
    served = served_over_http(scenario, port)
    for c in served.cameras:
        print(f"netfusion up: camera {c.id} served at {c.source}")
    return served, ["--http-cameras", str(port)]


def _live(port: int):
    from agents.live.launch import start_view

    return start_view(port)


def _run(args: argparse.Namespace, scenario: Scenario, registration: contextlib.ExitStack) -> int:
    from tqdm import tqdm

    from agents.cell.runner import run_cell

    run_dir = args.run_dir or Path("runs") / f"{scenario.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    bar = tqdm(
        total=scenario.servo.criterion.max_iterations,
        desc="iterations",
        unit="it",
        disable=args.quiet or not sys.stderr.isatty(),
        leave=False,
    )

    def show(t) -> None:
        bar.n = t.iteration
        est = "-" if t.distance_mm is None else f"{t.distance_mm:.1f}±{t.distance_sigma_mm or 0:.1f} mm"
        bar.set_postfix_str(f"{t.phase} est {est} contractors {','.join(t.contractors)}")

    cell = _claim(args.port, args.root, run_dir, registration, "tls" if args.secure else "tcp")
    print(f"netfusion up: router {cell.endpoint}, root {args.root!r}", flush=True)
    scenario = concrete(scenario)  # random views: one rig, drawn from the scenario's seed
    sim_args: list[str] = []
    if args.cameras == "http":
        scenario, sim_args = _over_http(scenario)
    print(f"netfusion up: scenario {scenario.name!r}, {len(scenario.cameras)} cameras, run folder {run_dir}")
    try:
        out = run_cell(
            scenario,
            run_dir,
            port=cell.port,
            root=args.root,
            record=not args.no_record,
            timeout_s=args.timeout,
            on_telemetry=show,
            sim_args=sim_args,
            secure=args.secure,
            before_manager=_live(args.live_port) if args.live else None,
            standby=args.standby,
        )
    finally:
        bar.close()
    state = "succeeded" if out.success else "FAILED"
    dist = "unknown" if out.final_distance_mm is None else f"{out.final_distance_mm:.2f} mm"
    print(f"task {state}: {out.reason}")
    print(
        f"  iterations {out.iterations}, final distance to the goal {dist} (ground truth), "
        f"wall time {out.wall_time_s:.1f} s"
    )
    if out.iteration_s is not None:
        print(f"  {1 / out.iteration_s:.2f} iterations/s ({out.iteration_s * 1000:.0f} ms each, "
              f"cameras over {args.cameras})")
    # A set replaced within the same iteration (none while the first tender ran) was never served.
    served = [c for c, after in zip(out.contractors, [*out.contractors[1:], None], strict=True)
              if after is None or after["iteration"] != c["iteration"]]
    for c in served:
        print(f"  from iteration {c['iteration']}: contractors {', '.join(c['ids']) or 'none'}")
    for e in out.events:  # why a contract ended: what changed the contractors above
        if " ended: " in e.get("detail", ""):
            print(f"    {e.get('unit_id')} at iteration {e.get('iteration')}: {e['detail']}")
    for e in out.events:
        if e["kind"] == "takeover" and e.get("elapsed_ms") is not None:
            print(f"  taken over by the standby: {e['detail']} in {e['elapsed_ms']:.0f} ms")
    print(f"  {len(out.events)} events; recording {out.recording or 'off'}; logs {run_dir / 'logs'}")
    if args.json:
        args.json.write_text(out.to_json(), encoding="utf-8")
        print(f"  outcome written to {args.json}")
    return exit_code(out)


def exit_code(out: CellOutcome) -> int:
    """0 the task succeeded; 3 no result came because a process of the cell died (the cell
    failed, not the task); else 1."""
    if out.success:
        return EXIT_OK
    return EXIT_RUNTIME if out.crashed and out.code is None else EXIT_FAILED
