"""`netfusion montecarlo` with its defaults, beside the same work done the slow ways, in one run.

1. The command as a user runs it, `netfusion montecarlo --no-progress` (the paper's tables and the
   camera defects, 1000 runs), as a process: wall and CPU seconds, once with `--workers 1` and once
   with the default (one worker per usable CPU); both must print the same figures.
2. Floor: every pass of that command simulated for the full iteration budget in this process
   (what the command did before a run stopped once its criteria had fired); its figures must be
   the same as those of the early-stopping passes.
3. Floor of the vectorisation: the four table passes for the full budget against one FusionServo
   per run with the same cameras, noise and budget (a criterion that never fires), timed for a
   sample of runs per pass and extrapolated.

`--hog` runs one busy-looping process beside all of it (a machine with one core taken).
Run from the repository root: PYTHONPATH=. python bench/bench_montecarlo.py [--sample N] [--hog]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from agents.cli import montecarlo as cli
from netfusion import Done, FusionServo, Observation
from netfusion.estimators import NetfusionEstimator, NetfusionFilterConfig, PaperEstimator, PaperFilterConfig
from netfusion.montecarlo import (
    MonteCarloConfig,
    Pass,
    Row,
    evaluate,
    paper_cameras,
    run_passes,
    simulate,
    summarise,
)
from netfusion.servo import ServoConfig
from netfusion.termination import Criterion

FILTERS = {"paper": PaperFilterConfig(), "netfusion": NetfusionFilterConfig()}
CAMERAS = (2, 3)


def command(workers: int | None) -> tuple[float, float, list[dict]]:
    """Wall and CPU seconds (its worker processes included) of the default command, and its rows."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "mc.json"
        argv = [sys.executable, "-m", "agents.cli", "montecarlo", "--no-progress", "--json", str(out)]
        argv += [] if workers is None else ["--workers", str(workers)]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        started = time.perf_counter()
        subprocess.run(argv, check=True, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - started
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
        return wall, cpu, json.loads(out.read_text())["rows"]


def default_passes() -> tuple[MonteCarloConfig, list[Pass]]:
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    plan = cli.plan(parser.parse_args([]))
    return plan.config, plan.passes


def full_budget(config: MonteCarloConfig, todo: list[Pass]) -> tuple[float, float, list[Row]]:
    """Every pass simulated for the whole iteration budget, one after another."""
    started, cpu = time.perf_counter(), time.process_time()
    rows = []
    for p in todo:
        traj = simulate(p.estimator, config, cameras=p.cameras, defect=p.defect)
        for name, crit in p.criteria.items():
            o = evaluate(traj, crit)
            rows.append(summarise(o, estimator=p.name, cameras=p.cameras, criterion=name, defect=p.defect))
    return time.perf_counter() - started, time.process_time() - cpu, rows


def tables_at_limit(config: MonteCarloConfig) -> tuple[float, dict[tuple[str, int], float]]:
    """Wall seconds of the four table passes for the full budget, and their mean final distance."""
    estimators = {
        "paper": PaperEstimator(FILTERS["paper"]),
        "netfusion": NetfusionEstimator(FILTERS["netfusion"]),
    }
    limit = {"limit": Criterion(max_iterations=config.max_iterations)}
    todo = [Pass(n, e, J, "none", limit) for n, e in estimators.items() for J in CAMERAS]
    started = time.perf_counter()
    rows, _ = run_passes(config, todo)
    seconds = time.perf_counter() - started
    return seconds, {(r.estimator, r.cameras): r.mean_distance_at_limit_mm for r in rows}


def one_run(name: str, cameras: int, config: MonteCarloConfig, rng: np.random.Generator) -> float:
    """One task with a FusionServo, like one row of the vectorised run; returns the final distance."""
    cams = paper_cameras(config, cameras)
    servo = FusionServo(
        ServoConfig(
            estimator=FILTERS[name],
            test_moves_mm=tuple(tuple(r) for r in (config.test_move_mm * np.eye(3)).tolist()),
            criterion=Criterion(max_iterations=config.max_iterations),
            max_step_mm=config.max_step_mm,
        )
    )
    sd = np.sqrt(config.noise_var_px2)
    goal = rng.uniform(-config.goal_spread_mm, config.goal_spread_mm, 3)
    direction = rng.standard_normal(3)
    tool = goal + config.distance_mm * direction / np.linalg.norm(direction)
    while True:
        obs = {}
        for j, cam in enumerate(cams):
            t = cam.project(tool) + sd * rng.standard_normal(2)
            g = cam.project(goal) + sd * rng.standard_normal(2)
            obs[f"cam{j}"] = Observation(tool_px=(t[0], t[1]), target_px=(g[0], g[1]))
        command = servo.step(obs)
        if isinstance(command, Done):
            return float(np.linalg.norm(tool - goal))
        tool = np.clip(tool + np.asarray(command.displacement_mm), -config.workspace_mm, config.workspace_mm)


def _bare(row: dict) -> dict:
    return {k: v for k, v in row.items() if not k.startswith("paper_")}


@contextmanager
def hog(enabled: bool) -> Iterator[None]:
    """One process that keeps a core busy while the block runs."""
    if not enabled:
        yield
        return
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        yield
    finally:
        busy.kill()
        busy.wait()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sample", type=int, default=8, help="runs per table pass driven one by one")
    parser.add_argument("--hog", action="store_true", help="keep one core busy meanwhile")
    args = parser.parse_args()
    print(f"load average {os.getloadavg()[0]:.1f}; {cli._usable_cpus()} usable CPUs; hog: {args.hog}")
    with hog(args.hog):
        serial = command(1)
        default = command(None)
        config, todo = default_passes()
        floor = full_budget(config, todo)
        tables = tables_at_limit(config)
        rng = np.random.default_rng(1)
        per_run = {}
        for name in FILTERS:
            for cams in CAMERAS:
                started = time.perf_counter()
                final = [one_run(name, cams, config, rng) for _ in range(args.sample)]
                per_run[(name, cams)] = ((time.perf_counter() - started) / args.sample, float(np.mean(final)))

    same = serial[2] == default[2]
    # The command's JSON rows carry the paper's figures too; the floor's rows are bare.
    floor_rows = [_bare({k: cli._plain(v) for k, v in vars(r).items()}) for r in floor[2]]
    own_rows = [_bare(r) for r in default[2]]
    print(
        f"netfusion montecarlo (defaults: {len(todo)} passes, {config.runs} runs, tables and defects):\n"
        f"  --workers 1:  {serial[0]:5.2f} s wall, {serial[1]:5.2f} s CPU\n"
        f"  default:      {default[0]:5.2f} s wall, {default[1]:5.2f} s CPU "
        f"(same figures as --workers 1: {same}); target <= 5 s wall"
    )
    print(
        f"floor: the same passes for the full budget, one process: {floor[0]:5.2f} s wall, "
        f"{floor[1]:5.2f} s CPU "
        f"(same figures: {floor_rows == own_rows})\n"
        f"  ratio: {floor[0] / serial[0]:.1f}x (--workers 1), {floor[0] / default[0]:.1f}x (default)"
    )
    extrapolated = sum(seconds * config.runs for seconds, _ in per_run.values())
    print(f"vectorised tables for the full budget (4 passes): {tables[0]:.2f} s wall")
    for (name, cams), (seconds, final) in per_run.items():
        print(
            f"  per-run loop {name:9s} {cams} cameras: {1e3 * seconds:6.1f} ms/run; final distance at the "
            f"limit {final:5.2f} mm ({args.sample} runs) vs {tables[1][(name, cams)]:5.2f} mm vectorised"
        )
    print(f"floor: per-run FusionServo loop, extrapolated to the same work: {extrapolated:.1f} s")
    print(f"  ratio: {extrapolated / tables[0]:.0f}x")


if __name__ == "__main__":
    main()
