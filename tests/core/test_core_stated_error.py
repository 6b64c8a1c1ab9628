"""Never confidently wrong: the error the servo states where its criterion fires, over drawn rigs.

The servo drives pinhole cameras drawn as `netfusion experiment --views random:N` draws them for
the rendered scene (its 87.5 mm goal offset above the hole, the place where perspective misleads
the parallel model), with the rigs' distortion and tracking noise. Before the goal was placed
with a stated covariance, 24 of 30 such runs ended beyond 3 sigma of the filter's figure.
"""

from __future__ import annotations

from math import comb

import numpy as np
import pytest

from netfusion.projective import fit_projective, locate
from netfusion.servo import Done, DoneCode, FusionServo, Observation
from netfusion.stats import chi2_quantile
from protocol import TaskCode
from sim.kinematic import camera_model
from sim.rigs import draw_views
from sim.scenario import parse_scenario, shipped_scenario
from tests.core.test_core_projective import FIT

RUNS = 40
MOST_BEYOND = 4
"""Runs of RUNS allowed beyond 3 sigma. Were the servo beyond it in 1 % of runs (the issue's
bound), more than this would be seen with chance 4.9e-5: sum_{k>4} C(40,k) 0.01^k 0.99^(40-k)."""


def _rigged(count: int):
    s = shipped_scenario("pybullet")
    data = s.model_dump(mode="json")
    data["cameras"], data["random_views"] = [], {"count": count, "noise_px": (1.5, 3.0)}
    return parse_scenario(data)


def _drive(s, run: int, seed: int, noise_scale: float) -> tuple[Done, float]:
    """One task of the servo alone; (its end, the true distance to the goal, mm)."""
    rng = np.random.default_rng([seed, run])
    cams = {c.id: (camera_model(c), c.noise_px * noise_scale) for c in draw_views(s, seed, run)}
    target = np.array(s.target.position_mm)
    goal = target + np.array(s.servo.goal_offset_mm)
    servo, tool = FusionServo(s.servo), np.array(s.robot.start_mm, dtype=float)
    for _ in range(400):
        seen = {}
        for cid, (cam, sigma) in cams.items():
            t = cam.project(tool) + sigma * rng.standard_normal(2)
            g = cam.project(target) + sigma * rng.standard_normal(2)
            seen[cid] = Observation((float(t[0]), float(t[1])), (float(g[0]), float(g[1])), sigma)
        command = servo.step(seen)
        if isinstance(command, Done):
            return command, float(np.linalg.norm(tool - goal))
        tool = tool + np.asarray(command.displacement_mm)
    raise AssertionError("the servo did not finish")


@pytest.mark.parametrize("count,noise_scale", [(3, 0.15), (4, 0.05)])
def test_where_the_criterion_fires_ground_truth_lies_within_3_sigma_of_the_stated_error(
    count: int, noise_scale: float
) -> None:
    """Tracking noise of 0.2-0.45 px (3 views) or 0.08-0.15 px (4 views): every end where the
    criterion fired states an error that ground truth respects, and what the servo claims
    (CONVERGED: verified, within the criterion's 1 mm) is within 3 mm of the goal."""
    s = _rigged(count)
    ends = [_drive(s, run, seed=count, noise_scale=noise_scale) for run in range(RUNS)]
    fired = [(done, error) for done, error in ends
             if done.code in (DoneCode.CONVERGED, DoneCode.UNVERIFIED)]
    assert len(fired) >= RUNS - 2
    stated = [(done, error) for done, error in fired if np.isfinite(done.sigma_mm)]
    assert len(stated) >= RUNS - 4
    beyond = [(round(error, 2), round(done.sigma_mm, 2)) for done, error in stated
              if error > 3.0 * done.sigma_mm]
    assert len(beyond) <= MOST_BEYOND, beyond
    claimed = [error for done, error in fired if done.code is DoneCode.CONVERGED]
    assert all(error < 3.0 for error in claimed), claimed
    if noise_scale < 0.1:
        assert len(claimed) >= RUNS // 2
    for done, _ in fired:
        assert done.verified == (done.code is DoneCode.CONVERGED) and bool(done.unverified) != done.verified


def test_the_bound_on_runs_beyond_3_sigma_states_its_false_failure_rate() -> None:
    tail = sum(comb(RUNS, k) * 0.01**k * 0.99 ** (RUNS - k) for k in range(MOST_BEYOND + 1, RUNS + 1))
    assert tail < 1e-4


def test_two_views_left_are_unverified_and_say_why() -> None:
    s = _rigged(2)
    done, _ = _drive(s, 0, seed=7, noise_scale=0.05)
    assert done.code is DoneCode.UNVERIFIED and not done.verified
    assert "2 views cannot check each other" in done.unverified


def test_three_views_that_agree_are_verified() -> None:
    s = _rigged(3)
    ends = [_drive(s, run, seed=11, noise_scale=0.05)[0] for run in range(4)]
    assert any(d.verified and not d.unverified for d in ends if d.code is DoneCode.CONVERGED)


def test_every_servo_end_is_a_task_result_code() -> None:
    assert {c.value for c in DoneCode} <= {c.value for c in TaskCode}


@pytest.mark.parametrize("dof,p,want", [(1, 0.999, 10.828), (2, 0.999, 13.816), (3, 0.999, 16.266),
                                        (5, 0.999, 20.515), (10, 0.999, 29.588), (3, 0.99, 11.345)])
def test_chi2_quantile(dof: int, p: float, want: float) -> None:
    assert want * 0.9999 <= chi2_quantile(dof, p) <= want * 1.02


def test_a_located_point_is_as_far_off_as_its_covariance_says() -> None:
    """Three fits learnt 90-130 mm above a point place it by extrapolation; its normalised error
    is chi-square(3) were the covariance exact. Over 150 draws its mean is measured at 3.4 (the
    fits' covariance is first-order); the band [2.4, 4.5] holds the mean of 150 draws of a
    chi-square(3) scaled by up to 1.15 beyond 5 sigma of that mean (sd 0.2 per draw of 150)."""
    rng = np.random.default_rng(5)
    target = np.array([550.0, 100.0, 60.0])
    above = target + np.array([0.0, 0.0, 130.0])
    eyes = ((1800, -900, 700), (1900, 800, 900), (900, 1400, 500))
    cams = [camera_model_at(eye, above) for eye in eyes]
    nees = []
    for _ in range(150):
        points = above + rng.uniform(-50.0, 50.0, (30, 3))
        fits = [
            fit_projective(points, c.project(points) + rng.normal(0.0, 0.3, (30, 2)), **FIT) for c in cams
        ]
        pixels = np.array([c.project(target) + rng.normal(0.0, 0.1, 2) for c in cams])
        where = locate(fits, pixels, np.array([0.01 * np.eye(2)] * 3))
        e = where.point_mm - target
        nees.append(e @ np.linalg.solve(where.cov_mm2, e))
    assert 2.4 < np.mean(nees) < 4.5


def test_a_located_points_covariance_splits_into_the_fits_and_the_pixels_shares() -> None:
    """`Located.fit_cov_mm2` is the fits' share of the placement's covariance: without pixel
    error it is all of it, with it it is less by a positive semi-definite part, and the pixels'
    share grows with their covariance."""
    rng = np.random.default_rng(7)
    target = np.array([550.0, 100.0, 60.0])
    above = target + np.array([0.0, 0.0, 130.0])
    eyes = ((1800, -900, 700), (1900, 800, 900), (900, 1400, 500))
    cams = [camera_model_at(eye, above) for eye in eyes]
    points = above + rng.uniform(-50.0, 50.0, (30, 3))
    fits = [fit_projective(points, c.project(points) + rng.normal(0.0, 0.3, (30, 2)), **FIT) for c in cams]
    pixels = np.array([c.project(target) for c in cams])
    exact = locate(fits, pixels, np.zeros((3, 2, 2)))
    assert np.allclose(exact.fit_cov_mm2, exact.cov_mm2, rtol=1e-9, atol=1e-12)
    shares = []
    for var in (0.01, 0.25):
        where = locate(fits, pixels, np.array([var * np.eye(2)] * 3))
        rest = where.cov_mm2 - where.fit_cov_mm2
        assert np.linalg.eigvalsh(rest).min() > -1e-9 * np.trace(where.cov_mm2)
        shares.append(np.trace(rest) / np.trace(where.cov_mm2))
    assert 0 < shares[0] < shares[1] < 1, shares


def camera_model_at(eye: tuple[float, float, float], look_at: np.ndarray):
    from netfusion.cameras import PinholeCamera

    return PinholeCamera.looking_at(np.array(eye, dtype=float), look_at, (0.0, 0.0, 1.0))
