"""The paper's simulation findings and netfusion's targets, on the vectorised Monte Carlo.

Tables use the paper's 1000 runs (under a second per estimator and camera count). The defect
checks compare effects that differ by factors, so 300 runs leave them far from any boundary.
"""

from __future__ import annotations

import numpy as np
import pytest

from netfusion.estimators import NetfusionEstimator, PaperEstimator
from netfusion.montecarlo import MonteCarloConfig, Row, evaluate, simulate, sweep
from netfusion.termination import PAPER_CRITERIA, parse_criterion

CRITERIA = {c: parse_criterion(c) for c in (*PAPER_CRITERIA, "est1.5mm")}
ESTIMATORS = {"paper": PaperEstimator(), "netfusion": NetfusionEstimator()}


@pytest.fixture(scope="module")
def tables() -> dict[tuple[str, int, str], Row]:
    rows, _ = sweep(ESTIMATORS, MonteCarloConfig(runs=1000), cameras=(2, 3), criteria=CRITERIA)
    return {(r.estimator, r.cameras, r.criterion): r for r in rows}


@pytest.fixture(scope="module")
def defects() -> dict[tuple[str, str], Row]:
    own = {"5px|5mm": CRITERIA["5px|5mm"], "est1.5mm": CRITERIA["est1.5mm"]}
    rows, _ = sweep(
        ESTIMATORS,
        MonteCarloConfig(runs=300, seed=1),
        cameras=(3,),
        criteria=own,
        defects=("none", "same", "constant", "noisy", "noisy-averaged", "dead"),
    )
    mine = {"paper": "5px|5mm", "netfusion": "est1.5mm"}
    return {(r.estimator, r.defect): r for r in rows if r.criterion == mine[r.estimator]}


def test_combined_criterion_terminates_every_run_with_the_fewest_iterations(tables) -> None:
    for cams in (2, 3):
        combined = tables[("paper", cams, "5px|5mm")]
        assert combined.terminated == combined.runs
        others = [tables[("paper", cams, c)].mean_iterations for c in PAPER_CRITERIA[:-1]]
        assert combined.mean_iterations <= min(others)


def test_a_tight_image_criterion_leaves_runs_at_the_iteration_limit(tables) -> None:
    tight = tables[("paper", 3, "2px")]
    assert tight.terminated < tight.runs and tight.mean_distance_at_limit_mm is not None


def test_a_third_camera_lowers_the_combined_criterion_distance_by_a_tenth(tables) -> None:
    for est in ESTIMATORS:
        two, three = tables[(est, 2, "5px|5mm")], tables[(est, 3, "5px|5mm")]
        assert three.mean_distance_mm <= 0.9 * two.mean_distance_mm


def test_netfusion_meets_its_targets(tables) -> None:
    three, two = tables[("netfusion", 3, "est1.5mm")], tables[("netfusion", 2, "est1.5mm")]
    assert three.terminated == three.runs
    assert three.mean_distance_mm <= 1.5 and three.mean_iterations <= 25
    assert two.terminated == two.runs and two.mean_distance_mm <= 2.0
    # and it beats the paper's filter on the same runs
    assert three.mean_distance_mm < tables[("paper", 3, "5px|5mm")].mean_distance_mm / 2


def test_a_camera_that_shows_no_motion_still_lets_the_others_reach_the_target(tables, defects) -> None:
    # (a) and (b): the defective view has zero test-move projections, so it adds nothing and
    # the remaining two cameras do the work: as good as a two-camera set, and as a dead camera.
    for est in ESTIMATORS:
        two = tables[(est, 2, "5px|5mm" if est == "paper" else "est1.5mm")]
        for defect in ("same", "constant"):
            row = defects[(est, defect)]
            assert row.terminated == row.runs and row.blocked == 0
            assert row.mean_distance_mm <= 1.2 * two.mean_distance_mm
            assert row.mean_distance_mm == pytest.approx(defects[(est, "dead")].mean_distance_mm, rel=0.05)


def test_a_noisy_camera_degrades_the_paper_filter_and_averaged_test_moves_stop_divergence(defects) -> None:
    none, noisy, averaged = (defects[("paper", d)] for d in ("none", "noisy", "noisy-averaged"))
    # (c): noisy test moves give wrong projections; some runs diverge to the workspace wall
    assert noisy.blocked > 0.01 * noisy.runs
    assert noisy.terminated < noisy.runs
    # (d): averaged test moves remove the divergence ...
    assert averaged.blocked == 0
    # ... but the paper's filter weighs the noisy view's residuals like the others, so the end
    # points stay spread by its noise (the paper's claim of reaching the target again needs
    # a per-view noise, which netfusion's filter has).
    assert averaged.mean_iterations > none.mean_iterations


def test_netfusion_shrugs_off_every_defect(defects) -> None:
    for defect in ("same", "constant", "noisy", "noisy-averaged", "dead"):
        row = defects[("netfusion", defect)]
        assert row.terminated >= 0.99 * row.runs and row.blocked == 0
        assert row.mean_distance_mm <= 1.6


def test_the_same_seed_gives_the_same_trajectories_and_another_seed_does_not() -> None:
    config = MonteCarloConfig(runs=50, max_iterations=20)
    a = simulate(ESTIMATORS["netfusion"], config, cameras=2)
    b = simulate(ESTIMATORS["netfusion"], config, cameras=2)
    c = simulate(ESTIMATORS["netfusion"], config, cameras=2, seed=5)
    np.testing.assert_array_equal(a.error_mm, b.error_mm)
    assert not np.array_equal(a.error_mm, c.error_mm)


@pytest.mark.parametrize("name, cameras, defect", [("paper", 2, "none"), ("netfusion", 3, "noisy")])
def test_runs_stopped_once_their_criteria_fired_give_the_same_outcomes(name, cameras, defect) -> None:
    config = MonteCarloConfig(runs=200, max_iterations=80)
    full = simulate(ESTIMATORS[name], config, cameras=cameras, defect=defect)
    stopped = simulate(ESTIMATORS[name], config, cameras=cameras, defect=defect, stop_when=CRITERIA.values())
    for criterion in CRITERIA.values():
        a, b = evaluate(full, criterion), evaluate(stopped, criterion)
        for field in ("terminated", "iterations", "error_mm", "blocked"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    # ... and the runs were stopped: after the last criterion fired, nothing was simulated
    last = np.max([evaluate(full, c).iterations for c in CRITERIA.values()], axis=0)
    assert np.any(last < config.max_iterations)
    after = np.arange(config.max_iterations + 1) > last[:, None]
    assert np.all(np.isnan(stopped.distance_mm[after])) and not np.any(np.isnan(stopped.distance_mm[~after]))


def test_parallel_noise_free_simulation_reaches_the_goal() -> None:
    config = MonteCarloConfig(runs=20, noise_var_px2=0.0, camera_model="parallel", max_iterations=60)
    traj = simulate(ESTIMATORS["paper"], config, cameras=2)
    assert np.max(traj.distance_mm[:, -1]) < 1e-6


def test_netfusion_does_not_lose_a_run_to_a_noisy_camera() -> None:
    # With seed 0, run 171 once ended 117 mm away: the noisy view's wrong projections corrupted
    # the first update, the innovation gate then declared a sound view faulty. R_j now counts
    # the uncertainty of xi itself (tr(info^-1 P)) in what a wrong projection makes of it.
    config = MonteCarloConfig(runs=1000, seed=0)
    traj = simulate(ESTIMATORS["netfusion"], config, cameras=3, defect="noisy")
    assert np.max(traj.distance_mm[:, -1]) < 10.0
