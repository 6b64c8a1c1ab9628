"""`netfusion up`: start a whole cell as separate processes, watch the task, summarise it.

The cell: a Zenoh router on loopback (the embedded default, port 7447 when free), the MCAP
recorder, the sim, one sensor unit per camera and the manager. Everything goes into a run
folder: the effective scenario, every process's log, the recording and (with --json) the outcome.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from netfusion.cli import EXIT_FAILED, EXIT_OK
from netfusion.scenario import load_scenario, shipped_names


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "scenario",
        nargs="?",
        metavar="SCENARIO",
        help=f"scenario file, or a shipped one: {', '.join(shipped_names())} (default: default)",
    )
    parser.add_argument("--json", type=Path, metavar="PATH", help="write the outcome as JSON")
    parser.add_argument("--run-dir", type=Path, metavar="DIR", help="run folder (default runs/NAME-TIME)")
    parser.add_argument("--port", type=int, help="router port (default 7447, or a free one if taken)")
    parser.add_argument("--root", default="nf", help="key-expression root of the cell (default nf)")
    parser.add_argument("--no-record", action="store_true", help="do not record to MCAP")
    parser.add_argument("--timeout", type=float, metavar="S", help="give up after S seconds")
    parser.add_argument("--quiet", action="store_true", help="no progress line")


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from agents.cell_runner import run_cell

    scenario = load_scenario(args.scenario)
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

    print(f"netfusion up: scenario {scenario.name!r}, {len(scenario.cameras)} cameras, run folder {run_dir}")
    try:
        out = run_cell(
            scenario,
            run_dir,
            port=args.port,
            root=args.root,
            record=not args.no_record,
            timeout_s=args.timeout,
            on_telemetry=show,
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
    for c in out.contractors:
        print(f"  from iteration {c['iteration']}: contractors {', '.join(c['ids']) or 'none'}")
    print(f"  {len(out.events)} events; recording {out.recording or 'off'}; logs {run_dir / 'logs'}")
    if args.json:
        args.json.write_text(out.to_json(), encoding="utf-8")
        print(f"  outcome written to {args.json}")
    return EXIT_OK if out.success else EXIT_FAILED
