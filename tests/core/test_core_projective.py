"""Pinhole models fitted to the robot's known motion, and the goal offset projected with them."""

from __future__ import annotations

import numpy as np
import pytest

from netfusion import FusionServo
from netfusion.cameras import PinholeCamera
from netfusion.projective import fit_projective, triangulate
from netfusion.servo import ServoConfig
from netfusion.termination import parse_criterion
from tests.core_world import drive

HOLE = np.array([550.0, 100.0, 60.0])
OFFSET = np.array([0.0, 0.0, 87.5])
SERVO = ServoConfig()
FIT = {"min_samples": SERVO.fit_min_samples, "min_spread_mm": SERVO.fit_min_spread_mm}  # the servo's


def _views_from_above(distance_mm: float = 1500.0) -> dict[str, PinholeCamera]:
    """Three cameras about 1.5 m away, looking down on the hole at 25-40 degrees, as in the cell."""
    out = {}
    for name, azimuth, elevation in (("a", -55.0, 25.0), ("b", 15.0, 40.0), ("c", 120.0, 20.0)):
        az, el = np.radians(azimuth), np.radians(elevation)
        eye = HOLE + distance_mm * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        out[name] = PinholeCamera.looking_at(eye, HOLE, focal_mm=20.0, px_per_mm=40.0)
    return out


def _trajectory(rng: np.random.Generator, n: int = 12) -> np.ndarray:
    """Tool positions of a task: a start, three test moves, corrections closing in on the goal,
    and the servo's three test moves again there (it makes them when it has a goal offset)."""
    points = [HOLE + OFFSET + np.array([-80.0, -160.0, 90.0]) + rng.uniform(-25, 25, 3)]
    for d in 50.0 * np.eye(3):
        points.append(points[-1] + d)
    while len(points) < n:
        points.append(points[-1] + 0.6 * (HOLE + OFFSET - points[-1]) + rng.normal(0, 1, 3))
    for d in 50.0 * np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]):
        points.append(points[-1] + d)
    return np.array(points)


def test_a_noise_free_fit_reproduces_the_camera() -> None:
    cam = _views_from_above()["a"]
    X = _trajectory(np.random.default_rng(0))
    model = fit_projective(X, cam.project(X), **FIT)
    assert model is not None and model.rms_px < 1e-6 and model.samples == len(X)
    probe = HOLE + np.array([[0.0, 0.0, 0.0], [30.0, -20.0, 10.0]])
    np.testing.assert_allclose(model.project(probe), cam.project(probe), atol=1e-5)


def test_too_few_flat_or_non_finite_samples_give_no_model() -> None:
    cam = _views_from_above()["b"]
    X = _trajectory(np.random.default_rng(1))
    few = X[: SERVO.fit_min_samples - 1]
    assert fit_projective(few, cam.project(few), **FIT) is None
    flat = X.copy()
    flat[:, 2] = 100.0  # every point in one plane: the projection is not determined
    assert fit_projective(flat, cam.project(flat), **FIT) is None
    bad = cam.project(X)
    bad[3, 0] = np.nan
    assert fit_projective(X, bad, **FIT) is None
    assert fit_projective(X, bad[:, :1], **FIT) is None


def test_triangulation_finds_the_point_seen_by_the_fitted_views() -> None:
    cams = _views_from_above()
    X = _trajectory(np.random.default_rng(2))
    models = [fit_projective(X, c.project(X), **FIT) for c in cams.values()]
    seen = np.array([c.project(HOLE) for c in cams.values()])
    np.testing.assert_allclose(triangulate(models, seen), HOLE, atol=1e-4)
    with pytest.raises(ValueError, match="two views"):
        triangulate(models[:1], seen[:1])


def test_noisy_fits_project_the_goal_offset_better_than_the_test_moves() -> None:
    """With 0.15 px of tracking noise, the offset's image from the fits is off by a fraction of
    what the parallel model of the test moves leaves (2 px and more here)."""
    rng = np.random.default_rng(3)
    cams = _views_from_above()
    pinhole_err, parallel_err = [], []
    for _ in range(50):
        X = _trajectory(rng)
        for cam in cams.values():
            u = cam.project(X) + rng.normal(0.0, 0.15, (len(X), 2))
            model = fit_projective(X, u, **FIT)
            assert model is not None and model.rms_px < 0.3
            true = cam.project(HOLE + OFFSET) - cam.project(HOLE)
            pinhole_err.append(np.linalg.norm(model.project(HOLE + OFFSET) - model.project(HOLE) - true))
            F = np.diff(u[-4:], axis=0).T[:, [1, 2, 0]] / 50.0  # the last test moves' model (eq. 2)
            parallel_err.append(np.linalg.norm(F @ OFFSET - true))
    assert np.mean(parallel_err) > 1.0
    assert np.mean(pinhole_err) < 0.25 * np.mean(parallel_err)


def test_the_fit_knows_how_well_it_projects_the_offset() -> None:
    """The offset image's covariance from the fit matches its real scatter (mean NIS ~ 2 for
    2 dof), and fewer samples near the goal make it larger."""
    rng = np.random.default_rng(4)
    cams = _views_from_above()
    nis, sigma = [], {}
    for n in (8, 14):
        for _ in range(60):
            X = _trajectory(rng, n=n)
            for cam in cams.values():
                u = cam.project(X) + rng.normal(0.0, 0.15, (len(X), 2))
                model = fit_projective(X, u, **FIT)
                error = (model.project(HOLE + OFFSET) - model.project(HOLE)
                         - (cam.project(HOLE + OFFSET) - cam.project(HOLE)))
                C = model.difference_cov(HOLE, HOLE + OFFSET)
                nis.append(error @ np.linalg.solve(C, error))
                sigma.setdefault(n, []).append(np.sqrt(np.trace(C)))
    assert 1.5 < np.mean(nis) < 2.8
    assert np.median(sigma[8]) > np.median(sigma[14])


@pytest.mark.parametrize("model", ["parallel", "pinhole"])
def test_the_servo_reaches_a_goal_above_the_target(model: str) -> None:
    """Noise-free pinhole cameras: the pinhole offset model brings the tool to the goal to well
    under a millimetre, the parallel one leaves perspective's error along the offset."""
    config = ServoConfig(goal_offset_mm=tuple(OFFSET), offset_model=model,
                         criterion=parse_criterion("0.01mm"))
    servo = FusionServo(config)
    start = HOLE + OFFSET + np.array([-80.0, -160.0, 90.0])
    done, tool, _ = drive(servo, _views_from_above(), start, HOLE)
    error = np.linalg.norm(tool - (HOLE + OFFSET))
    assert done.converged
    if model == "pinhole":
        assert error < 0.1 and set(servo.pinhole_offset) == {"a", "b", "c"}
    else:
        assert error > 1.0 and servo.pinhole_offset == ()


def test_a_view_that_joined_late_takes_the_goal_image_from_its_own_fit() -> None:
    """A view that missed the first test moves has few samples far from the goal, but its fit
    knows the goal, where the tool has been: with 0.15 px of tracking noise the servo ends
    1.3 mm from the goal (the parallel model: 5 mm; over six seeds 0.3-2.5 mm, mean 1.2), within
    the error it states. Unreported noise is taken from the target's spread shrunk towards a
    5 px^2 prior, so the stated error (2.6 mm) is above the criterion: the end is unverified.
    Every set of test moves at the goal that the servo may make is made (goal_retest_gain 0): the
    late view's fit needs their samples. With the default gain, the second set is left out where
    the first barely helped, and the view may end on the parallel model (seed 0: 1.06 mm)."""
    rng = np.random.default_rng(0)
    servo = FusionServo(ServoConfig(goal_offset_mm=tuple(OFFSET), goal_retest_gain=0.0))
    start = HOLE + OFFSET + np.array([-80.0, -160.0, 90.0])
    done, tool, _ = drive(servo, _views_from_above(), start, HOLE,
                          noise=lambda: rng.normal(0.0, 0.15, 2),
                          visible=lambda step: {"a", "b"} | ({"c"} if step >= 3 else set()))
    assert done.converged and "c" in servo.pinhole_offset
    error = np.linalg.norm(tool - (HOLE + OFFSET))
    assert error < 2.0 and error < 3.0 * done.sigma_mm
