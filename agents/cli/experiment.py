"""`netfusion experiment`: the paper's experiment (section 4) repeated N times.

The runs share one cell of separate processes (as `netfusion up`), the robot reset to each
run's start and target (drawn from the seed) before its task; with `--fresh-cells` each run is
a whole cell of its own, on a fresh port and key root. With `--views random:N` (or the
scenario's `random_views`) a camera rig is drawn for every run, and every rig is a cell of its
own (a running cell's cameras are fixed). The table reports holes found
(final distance to the goal below a threshold), pegs inserted (when the scenario inserts),
distances, iterations, time per iteration and the contractors that served.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from agents.cli import EXIT_FAILED, EXIT_OK, check_seconds
from netfusion.errors import ConfigError
from sim.rigs import MAX_VIEWS
from sim.scenario import (
    Scenario,
    ScriptedFault,
    TargetHint,
    load_scenario,
    parse_scenario,
    shipped_names,
)

MAX_JOBS = 16
"""Cells at once: each holds a router, a recorder, a sim, its units and a manager."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from agents.cell.experiment import DEFAULT_FOUND_MM, DEFAULT_JITTER_MM

    parser.add_argument(
        "--scenario",
        metavar="FILE|NAME",
        help=f"scenario file, or a shipped one: {', '.join(shipped_names())} (default: default)",
    )
    parser.add_argument("--runs", type=int, default=8, metavar="N", help="tasks to run (default 8)")
    parser.add_argument("--seed", type=int, default=0, metavar="S",
                        help="draws starts and targets (default 0; 0 or more)")
    parser.add_argument(
        "--views",
        metavar="random:N",
        help=f"draw N camera views per run (N from 2 to {MAX_VIEWS}) instead of the scenario's cameras: each "
        "from a shell around the scene (distance, elevation from low to steep, azimuth), with its field of "
        "view, resolution, barrel distortion k1, blur and sensor noise drawn too, and kept only "
        "when it sees the target and the tool's working box with a margin. The ranges are the "
        "scenario's random_views ones, else the defaults in sim/rigs.py. Each run's "
        "scenario.yaml holds its drawn cameras, so 'netfusion up RUN/scenario.yaml' "
        "repeats it. The manager contracts every view for the test moves and then keeps the "
        "contracts.max_contractors (3) whose fusion places the goal best; random:4 then keeps "
        "a spare (contracts.audition: false keeps the first three awarded)",
    )
    parser.add_argument(
        "--jitter-mm",
        type=float,
        default=DEFAULT_JITTER_MM,
        metavar="X",
        help=f"start uniform within +-X mm per axis, target within +-X mm in x and y (its height "
        f"is kept; default {DEFAULT_JITTER_MM:g})",
    )
    parser.add_argument(
        "--found-mm",
        type=float,
        default=DEFAULT_FOUND_MM,
        metavar="D",
        help=f"a hole counts as found below D mm to the goal, or off the hole's axis where the "
        f"scenario inserts a peg (default {DEFAULT_FOUND_MM:g})",
    )
    parser.add_argument("--json", type=Path, metavar="PATH", help="write every run and the summary")
    parser.add_argument("--plot", type=Path, metavar="DIR", help="write end-point and view figures")
    parser.add_argument(
        "--out", type=Path, metavar="DIR",
        help="folder of the run folders (default runs/experiment-NAME-TIME)",
    )
    parser.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="CAMERA:FAULT[@ITERATION]",
        help="inject a camera fault in every run after that many corrections (default 0), for "
        "example cam0:frozen@3; repeat for more (added to the scenario's own faults)",
    )
    parser.add_argument(
        "--fresh-cells",
        action="store_true",
        help="start every run as a cell of fresh processes (router, recorder, sim, units, "
        "manager), each recorded into its own run folder. By default the runs share one cell: "
        "its processes start once and the manager resets the robot to each run's start and "
        "target (a fresh world under a new world id; the units drop what they tracked), one "
        "recording in the cell's folder marking every task by its run's id. Runs with drawn "
        "rigs (--views) get a cell each either way: a running cell's cameras are fixed",
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=1,
        metavar="N",
        help=f"run N cells at once (1 to {MAX_JOBS}), each on its own port and key root (default 1: "
        "one after another). Runs of one rig are then cut into N consecutive shares, a cell each. A "
        "rendered cell keeps about 1.3 cores busy (its sim renders and steps the physics, the "
        "units track), so N "
        "up to the number of cores shortens the experiment; each run's figures are those of a "
        "run on a machine that busy",
    )
    parser.add_argument(
        "--target-in", metavar="CAMERA[:U,V|:X0,Y0,X1,Y1]",
        help="name the target in this camera only (a pixel or a box; the camera alone: each run "
        "at its target's true projection, as a user clicking it would); the other units find it "
        "along the epipolar line of the views' pinhole fits, learnt from a survey of known moves",
    )
    parser.add_argument("--timeout", type=float, metavar="S", help="give up a run after S seconds")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _check(args: argparse.Namespace) -> None:
    """What the experiment itself does not check (it checks runs, seed, jitter and distance)."""
    check_seconds(args.timeout, "--timeout")
    if not 1 <= args.jobs <= MAX_JOBS:
        raise ConfigError(f"--jobs must be 1 to {MAX_JOBS} cells at once, got {args.jobs}")
    for name in ("json", "plot"):
        path = getattr(args, name)
        if path is not None and path.exists() and path.is_dir() == (name == "json"):
            kind = "a folder" if name == "json" else "a file"
            raise ConfigError(f"--{name} {path} is {kind}")


def parse_views(text: str) -> int:
    """The N of `--views random:N`; ConfigError saying the form otherwise."""
    kind, _, n = text.partition(":")
    try:
        count = int(n)
    except ValueError:
        count = -1
    if kind != "random" or not 2 <= count <= MAX_VIEWS:
        raise ConfigError(f"--views {text!r}: want random:N with N from 2 to {MAX_VIEWS}, "
                          "for example random:4")
    return count


def with_random_views(scenario: Scenario, count: int) -> Scenario:
    """The scenario drawing `count` views per run: its own random_views ranges if it has them,
    else the defaults; its fixed cameras are dropped."""
    data = scenario.model_dump(mode="json")
    data["random_views"] = {**(data.get("random_views") or {}), "count": count}
    data["cameras"] = []
    return parse_scenario(data, f"--views random:{count}")


def _mm(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


def _table(exp) -> str:
    from agents.cell.view_health import HEALTHY_PX, HEALTHY_SIGMAS

    lines = [f"{'run':>4} {'ok':>3} {'it':>4} {'dist mm':>8} {'sigma':>6} {'axis mm':>8} "
             f"{'found':>5} {'peg':>4} {'s/it':>6}  reason"]
    for r in exp.records:
        peg = "-" if r.peg_inserted is None else ("yes" if r.peg_inserted else "no")
        per_it = "-" if r.s_per_iteration is None else f"{r.s_per_iteration:.3f}"
        lines.append(
            f"{r.index:>4} {'yes' if r.success else 'NO':>3} {r.iterations:>4} "
            f"{_mm(r.final_distance_mm):>8} {_mm(r.stated_sigma_mm):>6} {_mm(r.axis_offset_mm):>8} "
            f"{'yes' if r.hole_found else 'no':>5} {peg:>4} "
            f"{per_it:>6}  {r.reason}"
        )
    s = exp.summary
    pegs = "not inserting" if s.pegs_inserted is None else f"{s.pegs_inserted} of {s.runs}"
    per_it = "-" if s.mean_s_per_iteration is None else f"{s.mean_s_per_iteration:.3f} s"
    lines += [
        f"succeeded {s.succeeded} of {s.runs}; holes found (< {s.found_below_mm:g} mm) "
        f"{s.holes_found} of {s.runs}; pegs inserted: {pegs}",
        f"final 3D distance to the goal mean {_mm(s.mean_distance_mm)} mm, max "
        f"{_mm(s.max_distance_mm)} mm; off the hole axis mean {_mm(s.mean_axis_offset_mm)} mm, "
        f"max {_mm(s.max_axis_offset_mm)} mm; "
        f"mean iterations {s.mean_iterations:.1f}; mean time per iteration {per_it}",
        f"wall time {s.total_wall_time_s:.1f} s in all, {s.mean_wall_time_s:.1f} s per run; "
        "contractors (runs served): "
        + (", ".join(f"{u} {n}" for u, n in s.contractors.items()) or "none"),
        f"runs with a contract cancelled during the task: {s.runs_with_cancel} of {s.runs}; "
        f"with a view the filter's tests cancelled while ground truth held it healthy (every "
        f"tracked point near its true image: {HEALTHY_PX:g} px rendered, {HEALTHY_SIGMAS:g} sigma "
        f"of its noise kinematic): {s.runs_with_healthy_cancelled}",
        f"criterion fired in {s.criterion_fired} of {s.runs} runs, {s.unverified} of them "
        f"unverified (each run's reason says why); ground truth beyond 3 sigma of the stated "
        f"error in {s.beyond_3_sigma}; claimed (verified) while more than 3 mm from the goal in "
        f"{s.claimed_beyond_3mm}",
    ]
    if s.target_searches:
        from agents.cell.experiment import TARGET_FOUND_PX

        lines.append(
            f"target named in one view: found in {s.targets_found} of {s.target_searches} other "
            f"views ({s.targets_found / s.target_searches:.1%}; within {TARGET_FOUND_PX:g} px of "
            f"its true projection), by every other view in {s.runs_all_found} of {s.runs} runs; "
            f"error median {_mm(s.target_median_px)} px, max {_mm(s.target_max_px)} px")
    for r in exp.records:
        for c in r.cancelled:
            lines.append(f"  run {r.index}: {c['unit']} cancelled at iteration {c['iteration']}: "
                         f"{c['why']}")
    return "\n".join(lines)


def _plot(exp, folder: Path) -> list[Path]:
    import numpy as np

    from agents.cli.experiment_plots import end_points, view_paths

    written = []
    offsets = [r.end_offset_mm for r in exp.records if r.end_offset_mm is not None]
    if offsets:
        written.append(
            end_points(folder / "end_points.png", f"{exp.scenario}: end points", np.array(offsets))
        )
    paths: dict[str, list] = {}
    for task in exp.tasks:
        for cam, track in task.tracks.items():
            paths.setdefault(cam, []).append((np.array(track.tool_px), np.array(track.target_px)))
    if paths:
        written.append(view_paths(folder / "view_paths.png", f"{exp.scenario}: tool in each view", paths))
    return written


def with_target_hint(scenario: Scenario, text: str) -> Scenario:
    """The scenario with its target named in one view (`TargetHint.parse`'s form), checked."""
    try:
        hint = TargetHint.parse(text)
    except ValueError as e:
        raise ConfigError(f"--target-in {e}") from None
    return parse_scenario({**scenario.model_dump(mode="json"), "target_hint": hint.model_dump(mode="json")},
                          f"--target-in {text}")


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from agents.cell.experiment import run_experiment

    _check(args)
    scenario = load_scenario(args.scenario)
    if args.views is not None:
        scenario = with_random_views(scenario, parse_views(args.views))
    if args.target_in:
        scenario = with_target_hint(scenario, args.target_in)
    if args.fault:
        faults = scenario.faults + tuple(ScriptedFault.parse(f) for f in args.fault)
        scenario = parse_scenario({**scenario.model_dump(), "faults": faults}, "--fault")
    out_dir = args.out or Path("runs") / f"experiment-{scenario.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    print(
        f"netfusion experiment: scenario {scenario.name!r}, {args.runs} runs, seed {args.seed}, "
        f"jitter +-{args.jitter_mm:g} mm, "
        + ("a fresh cell per run, " if args.fresh_cells else "cells shared by the runs of a rig, ")
        + (f"{args.jobs} cells at once, " if args.jobs > 1 else "")
        + (f"{scenario.random_views.count} random views per run, " if scenario.random_views else "")
        + f"run folders in {out_dir}"
    )
    bar = tqdm(total=args.runs, desc="runs", unit="run", disable=args.quiet or None, file=sys.stderr)

    def done(r) -> None:
        bar.update(1)
        bar.set_postfix_str(f"last {_mm(r.final_distance_mm)} mm, {r.iterations} it")

    try:
        exp = run_experiment(
            scenario,
            out_dir,
            runs=args.runs,
            seed=args.seed,
            jitter_mm=args.jitter_mm,
            found_mm=args.found_mm,
            timeout_s=args.timeout,
            fresh_cells=args.fresh_cells,
            jobs=args.jobs,
            on_run=done,
        )
    finally:
        bar.close()
    print(_table(exp))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(exp.to_json(), indent=2), encoding="utf-8")
        print(f"runs and summary written to {args.json}")
    if args.plot:
        for path in _plot(exp, args.plot):
            print(f"figure written to {path}")
    return EXIT_OK if exp.summary.succeeded == exp.summary.runs else EXIT_FAILED
