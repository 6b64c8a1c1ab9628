"""All of the paper's tables, vectorised, against the same filter driven run by run.

The vectorised Monte Carlo simulates every (estimator, camera count) once for the full
iteration budget and reads all criteria off that history: 2 estimators x 2 and 3 cameras x the
paper's five criteria (and netfusion's own) x 1000 runs. The baseline drives one FusionServo per
run with the same cameras, noise and iteration budget (a criterion that never fires, so it does
the same work) for a sample of runs per pass, timed in the same process and extrapolated.

Run from the repository root: PYTHONPATH=. python bench/bench_montecarlo.py [--runs N] [--sample N]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from netfusion import Done, FusionServo, Observation
from netfusion.estimators import NetfusionEstimator, NetfusionFilterConfig, PaperEstimator, PaperFilterConfig
from netfusion.montecarlo import MonteCarloConfig, paper_cameras, sweep
from netfusion.servo import ServoConfig
from netfusion.termination import PAPER_CRITERIA, Criterion, parse_criterion

FILTERS = {"paper": PaperFilterConfig(), "netfusion": NetfusionFilterConfig()}
CAMERAS = (2, 3)


def vectorised(config: MonteCarloConfig) -> tuple[float, float, dict[tuple[str, int], float]]:
    """Wall and CPU seconds for all tables, and the mean final distance at the limit per pass."""
    estimators = {
        "paper": PaperEstimator(FILTERS["paper"]),
        "netfusion": NetfusionEstimator(FILTERS["netfusion"]),
    }
    criteria = {c: parse_criterion(c) for c in (*PAPER_CRITERIA, "est1.5mm")}
    criteria["limit"] = Criterion(max_iterations=config.max_iterations)
    started, cpu = time.perf_counter(), time.process_time()
    rows, _ = sweep(estimators, config, cameras=CAMERAS, criteria=criteria)
    elapsed, cpu = time.perf_counter() - started, time.process_time() - cpu
    at_limit = {(r.estimator, r.cameras): r.mean_distance_at_limit_mm for r in rows if r.criterion == "limit"}
    return elapsed, cpu, at_limit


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=1000, help="runs per configuration")
    parser.add_argument("--sample", type=int, default=8, help="runs per pass driven one by one")
    args = parser.parse_args()
    config = MonteCarloConfig(runs=args.runs)

    seconds, cpu, limit_mm = vectorised(config)
    passes = len(FILTERS) * len(CAMERAS)
    print(
        f"vectorised: {passes} passes (2 estimators x 2, 3 cameras) x {args.runs} runs x "
        f"{len(PAPER_CRITERIA) + 1} criteria: {seconds:.2f} s wall, {cpu:.2f} s CPU "
        "(CPU is the figure to trust on a shared machine)"
    )

    rng = np.random.default_rng(1)
    per_run_total = 0.0
    for name in FILTERS:
        for cams in CAMERAS:
            started = time.perf_counter()
            final = [one_run(name, cams, config, rng) for _ in range(args.sample)]
            per_run = (time.perf_counter() - started) / args.sample
            per_run_total += per_run * args.runs
            print(
                f"  per-run loop {name:9s} {cams} cameras: {1e3 * per_run:6.1f} ms/run; final distance "
                f"at the limit {np.mean(final):5.2f} mm ({args.sample} runs) vs "
                f"{limit_mm[(name, cams)]:5.2f} mm vectorised"
            )
    print(f"per-run FusionServo loop, extrapolated to the same work: {per_run_total:.1f} s")
    print(f"ratio: {per_run_total / seconds:.0f}x; target for the vectorised run: <= 3 s")


if __name__ == "__main__":
    main()
