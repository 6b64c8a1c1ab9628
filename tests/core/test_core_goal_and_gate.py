"""The goal offset on drawn rigs of the rendered scene: the goal placed anew after test moves made
again at the goal, and an innovation test that keeps healthy views and still catches a faulty one.

The servo drives pinhole cameras drawn as `netfusion experiment --views random:N` draws them (the
87.5 mm goal offset above the hole, the rigs' distortion), with 0.2-0.45 px of tracking noise
(the cameras' drawn noise_px scaled by 0.15), as `tests/test_core_stated_error.py` does.
"""

from __future__ import annotations

from math import comb

import numpy as np
import pytest

from netfusion.servo import Done, FusionServo, Observation, _thinned
from sim.kinematic import camera_model
from sim.rigs import draw_views
from sim.scenario import Scenario, parse_scenario, shipped_scenario

RUNS = 40
MOST_CANCELLED = 4
"""Runs of RUNS allowed to end with a healthy view declared faulty. Were the servo to do it in 1 %
of runs, more than this would be seen with chance 4.9e-5. Before the test allowed for the parallel
offset's perspective error, 7 of 30 such runs did (measured now: 0 of these 40; 0 of 100 with
4 views and 1 of 100 with 3 on other seeds)."""


def _rigged(count: int) -> Scenario:
    data = shipped_scenario("pybullet").model_dump(mode="json")
    data["cameras"], data["random_views"] = [], {"count": count}
    return parse_scenario(data)


def _drive(s: Scenario, run: int, *, seed: int = 3, fault: tuple[str, int, float] | None = None,
           **servo: object) -> tuple[FusionServo, Done, float]:
    """One task of the servo alone: (the servo, its end, the true distance to the goal in mm).
    `fault` (camera, step, px) moves that camera's tool image by px along u from that step on."""
    rng = np.random.default_rng([seed, run])
    cams = {c.id: (camera_model(c), 0.15 * c.noise_px) for c in draw_views(s, seed, run)}
    target = np.array(s.target.position_mm)
    goal = target + np.array(s.servo.goal_offset_mm)
    servo_ = FusionServo(s.servo.model_copy(update=servo))
    tool = np.array(s.robot.start_mm, dtype=float)
    for step in range(600):
        seen = {}
        for cid, (cam, sigma) in cams.items():
            t = cam.project(tool) + sigma * rng.standard_normal(2)
            if fault is not None and cid == fault[0] and step >= fault[1]:
                t = t + np.array([fault[2], 0.0])
            g = cam.project(target) + sigma * rng.standard_normal(2)
            seen[cid] = Observation((float(t[0]), float(t[1])), (float(g[0]), float(g[1])), sigma)
        command = servo_.step(seen)
        if isinstance(command, Done):
            return servo_, command, float(np.linalg.norm(tool - goal))
        tool = tool + np.asarray(command.displacement_mm)
    raise AssertionError("the servo did not finish")


def test_the_bound_on_cancelled_healthy_views_states_its_false_failure_rate() -> None:
    tail = sum(comb(RUNS, k) * 0.01**k * 0.99 ** (RUNS - k) for k in range(MOST_CANCELLED + 1, RUNS + 1))
    assert tail < 1e-4


def test_healthy_views_are_kept_where_the_parallel_offset_errs() -> None:
    """Every view is healthy here: any view declared faulty is a false alarm. Before the goal is
    placed, near it, the test moves' parallel image of the offset is 3-7 px off in each view."""
    s = _rigged(4)
    cancelled = [run for run in range(RUNS) if _drive(s, run)[0].faulty]
    assert len(cancelled) <= MOST_CANCELLED, cancelled


@pytest.mark.parametrize(("step", "least_caught"), [(5, 11), (14, 7)])
def test_a_view_that_jumps_is_still_caught(step: int, least_caught: int) -> None:
    """A view whose tool image jumps by 12 px for good (the smallest camera fault the fault matrix
    injects is 10 px), before the goal is placed (step 5) or at the start of test moves made
    again at it (14): it is declared faulty in at least `least_caught` of 12 drawn rigs, and no
    healthy view is declared faulty where it is not. Measured (servo version 6): caught in 12 and
    7 of 12, a healthy view with it in 0 and 2 (version 5: 12 and 8, 0 and 2). The rig version 6
    no longer catches at 14 ends 2.9 mm from the goal, unverified (version 5 caught the view
    after ten more corrections and ended 4.8 mm away): with the jumped view's fit out of the
    placement the other three pinhole fits place the goal, and the jump no longer moves it."""
    s = _rigged(4)
    ends = [_drive(s, run, fault=("cam1", step, 12.0))[0].faulty for run in range(12)]
    assert sum("cam1" in faulty for faulty in ends) >= least_caught, ends
    assert all("cam1" in faulty for faulty in ends if faulty), ends


def test_test_moves_again_at_the_goal_place_it_better() -> None:
    """Over 24 drawn rigs (the same rigs and noise either way), the goal placed anew after up to
    two more sets of test moves at the goal against the goal placed once. Measured: mean
    distance 1.43 against 2.23 mm; the bound asks for a tenth less."""
    s = _rigged(4)
    again = [_drive(s, run)[2] for run in range(24)]
    once = [_drive(s, run, goal_retests=0, replace_goal=False)[2] for run in range(24)]
    assert np.mean(again) < 0.9 * np.mean(once), (np.mean(again), np.mean(once))


def test_thinning_keeps_the_newest_and_the_spread() -> None:
    near = [(np.array([0.0, 0.0, 0.1 * k]), np.zeros(2)) for k in range(10)]
    far = [(np.array([200.0, 0.0, 0.0]), np.ones(2))]
    newest = (np.array([0.0, 0.0, 0.05]), np.full(2, 7.0))
    kept = _thinned([*far, *near, newest], 6)
    assert len(kept) == 6
    assert kept[-1] is newest and kept[0] is far[0]  # the lever arm stays, as does the newest
    assert _thinned(near[:3], 6) == near[:3]


def test_a_set_of_test_moves_at_the_goal_that_did_not_pay_is_not_made_again() -> None:
    """`goal_retest_gain`: another set at the goal only where the last one cut the goal's stated
    error by that share. With a share no set reaches, every drawn rig makes one set at most; with
    none, the same rigs make two (measured: 11 of 12 rigs)."""
    s = _rigged(4)
    unpaid = [_drive(s, run, goal_retest_gain=0.99)[0]._goal_retests for run in range(6)]
    free = [_drive(s, run, goal_retest_gain=0.0)[0]._goal_retests for run in range(6)]
    assert max(unpaid) == 1 and max(free) == 2, (unpaid, free)
