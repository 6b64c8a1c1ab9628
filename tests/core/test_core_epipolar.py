"""Two-view geometry of pinhole fits: rays, epipolar lines, the swept ray and plane homographies."""

from __future__ import annotations

import numpy as np
import pytest

from netfusion.epipolar import (
    apply_homography,
    back_ray,
    camera_centre,
    epipolar_line,
    fundamental,
    line_distance,
    plane_homography,
    ray_candidates,
    ray_in_box,
)
from netfusion.projective import _project, fit_projective


def look_at(eye: np.ndarray, at: np.ndarray, f: float = 800.0) -> np.ndarray:
    """A 640x480 pinhole P (3 x 4, mm -> px) at `eye` looking at `at`, z up."""
    forward = (at - eye) / np.linalg.norm(at - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    K = np.array([[f, 0.0, 319.5], [0.0, f, 239.5], [0.0, 0.0, 1.0]])
    return K @ np.c_[R, -R @ eye]


AT = np.array([550.0, 50.0, 100.0])
P1 = look_at(np.array([1300.0, -600.0, 900.0]), AT)
P2 = look_at(np.array([1200.0, 700.0, 800.0]), AT)
BOX = (np.array([200.0, -450.0, -100.0]), np.array([850.0, 450.0, 650.0]))


def test_centre_and_back_ray_invert_the_projection() -> None:
    assert np.allclose(camera_centre(P1), [1300.0, -600.0, 900.0])
    X = np.array([520.0, 80.0, 60.0])
    u = _project(P1, X)
    C, d = back_ray(P1, u)
    assert np.isclose(np.linalg.norm(d), 1.0)
    for t in (200.0, 900.0, 1500.0):
        assert np.allclose(_project(P1, C + t * d), u, atol=1e-9)
    # The ray passes through X itself.
    assert np.linalg.norm(np.cross(X - C, d)) < 1e-9


def test_the_match_of_a_point_lies_on_its_epipolar_line() -> None:
    rng = np.random.default_rng(1)
    F = fundamental(P1, P2)
    for X in rng.uniform([400, -100, 0], [700, 200, 300], (20, 3)):
        line = epipolar_line(F, _project(P1, X))
        assert abs(line_distance(line, _project(P2, X))) < 1e-6
    # A point off the ray is off the line.
    u1 = _project(P1, AT)
    assert abs(line_distance(epipolar_line(F, u1), _project(P2, AT + np.array([0.0, 0.0, 30.0])))) > 1.0


def test_the_ray_in_a_box() -> None:
    lo, hi = np.zeros(3), np.ones(3)
    assert ray_in_box(np.array([-1.0, 0.5, 0.5]), np.array([1.0, 0.0, 0.0]), lo, hi) == (1.0, 2.0)
    assert ray_in_box(np.array([-1.0, 2.0, 0.5]), np.array([1.0, 0.0, 0.0]), lo, hi) is None
    t0, t1 = ray_in_box(np.array([-1.0, -1.0, 0.5]), np.array([1.0, 1.0, 0.0]) / np.sqrt(2), lo, hi)
    assert np.isclose(t0, np.sqrt(2)) and np.isclose(t1, 2 * np.sqrt(2))


def test_the_swept_ray_covers_the_line_in_steps_and_holds_the_point() -> None:
    X = np.array([540.0, 70.0, 60.0])
    cands = ray_candidates(P1, P2, _project(P1, X), *BOX, step_px=2.0, size=(640, 480))
    steps = np.linalg.norm(np.diff(cands.pixels, axis=0), axis=1)
    assert len(cands.pixels) > 10 and steps.max() <= 2.0
    assert np.all((cands.points_mm >= BOX[0] - 1e-6) & (cands.points_mm <= BOX[1] + 1e-6))
    assert np.all((cands.pixels >= 0) & (cands.pixels <= [639, 479]))
    assert np.min(np.linalg.norm(cands.pixels - _project(P2, X), axis=1)) <= 1.0
    # Every candidate is on the ray: its image in view 1 is the pixel.
    assert np.allclose(_project(P1, cands.points_mm), _project(P1, X), atol=1e-6)
    with pytest.raises(ValueError):
        ray_candidates(P1, P2, _project(P1, X), *BOX, step_px=0.0)


def test_a_plane_homography_maps_the_plane_and_only_it() -> None:
    X = np.array([540.0, 70.0, 60.0])
    H = plane_homography(P1, P2, X)
    rng = np.random.default_rng(2)
    on = X + np.c_[rng.uniform(-40, 40, (10, 2)), np.zeros(10)]
    assert np.allclose(apply_homography(H, _project(P1, on)), _project(P2, on), atol=1e-6)
    off = X + np.array([20.0, 0.0, 30.0])
    assert np.linalg.norm(apply_homography(H, _project(P1, off)) - _project(P2, off)) > 1.0
    tilted = plane_homography(P1, P2, X, normal=(1.0, 0.0, 0.0))
    wall = X + np.c_[np.zeros(10), rng.uniform(-40, 40, (10, 2))]
    assert np.allclose(apply_homography(tilted, _project(P1, wall)), _project(P2, wall), atol=1e-6)


def test_fits_learnt_from_known_moves_give_the_epipolar_geometry() -> None:
    """DLT fits of the tool's images at known positions (noise 0.1 px) put the match of a target
    within a pixel of its epipolar line, in a frame shifted by the tool point's unknown offset."""
    rng = np.random.default_rng(3)
    offset = np.array([70.0, 0.0, 62.5])  # the tracked point, unknown to the fit
    tcp = AT + rng.uniform(-30, 30, (9, 3))
    fits = [fit_projective(tcp, _project(P, tcp + offset) + rng.normal(0, 0.1, (9, 2)),
                           min_samples=8, min_spread_mm=5.0) for P in (P1, P2)]
    assert all(f is not None for f in fits)
    target = np.array([530.0, 90.0, 60.0])
    u1, u2 = _project(P1, target), _project(P2, target)
    line = epipolar_line(fundamental(fits[0].matrix, fits[1].matrix), u1)
    assert abs(line_distance(line, u2)) < 1.0
    cands = ray_candidates(fits[0].matrix, fits[1].matrix, u1, *BOX, step_px=1.0)
    assert np.min(np.linalg.norm(cands.pixels - u2, axis=1)) < 1.5
