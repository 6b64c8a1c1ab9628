"""Camera models: pinhole projection, its affine approximation, look-at poses."""

from __future__ import annotations

import numpy as np
import pytest

from netfusion.cameras import ParallelCamera, PinholeCamera, look_at_rotation


def test_look_at_is_a_rotation_that_looks_at_the_target() -> None:
    eye, target = np.array([1000.0, -2000.0, 500.0]), np.array([10.0, 20.0, -30.0])
    R = look_at_rotation(eye, target, np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    ahead = (target - eye) / np.linalg.norm(target - eye)
    np.testing.assert_allclose(R @ ahead, [0.0, 0.0, 1.0], atol=1e-12)


def test_look_at_refuses_up_along_the_view() -> None:
    with pytest.raises(ValueError, match="parallel"):
        look_at_rotation(np.array([0.0, 0.0, 100.0]), np.zeros(3), np.array([0.0, 0.0, 1.0]))


def test_target_projects_to_the_principal_point_and_scale_is_focal_times_pixels() -> None:
    cam = PinholeCamera.looking_at(np.array([0.0, -2000.0, 0.0]), np.zeros(3))
    np.testing.assert_allclose(cam.project(np.zeros(3)), [320.0, 240.0], atol=1e-9)
    # 20 mm focal length, 70 px/mm, 2 m away: 0.7 px per mm at the scene; x right, z up -> v down
    np.testing.assert_allclose(cam.project(np.array([10.0, 0.0, 0.0])) - [320, 240], [7.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(cam.project(np.array([0.0, 0.0, 10.0])) - [320, 240], [0.0, -7.0], atol=1e-9)


def test_affine_camera_matches_the_pinhole_to_first_order() -> None:
    cam = PinholeCamera.looking_at(np.array([1500.0, 800.0, 900.0]), np.array([50.0, 0.0, 20.0]), k1=0.05)
    at = np.array([40.0, -30.0, 60.0])
    par = cam.affine(at)
    assert isinstance(par, ParallelCamera)
    np.testing.assert_allclose(par.project(at), cam.project(at), atol=1e-9)
    for step in (1.0, 10.0):
        d = step * np.array([0.6, -0.48, 0.64])
        err = np.linalg.norm(par.project(at + d) - cam.project(at + d))
        # second-order error: shrinks with the square of the step
        assert err < 1e-3 * step**2
    big = np.linalg.norm(par.project(at + 100 * np.ones(3)) - cam.project(at + 100 * np.ones(3)))
    assert big > 1e-3  # the models do differ away from the point


def test_point_behind_the_camera_is_an_error() -> None:
    cam = PinholeCamera.looking_at(np.array([0.0, -2000.0, 0.0]), np.zeros(3))
    with pytest.raises(ValueError, match="behind"):
        cam.project(np.array([[0.0, 0.0, 0.0], [0.0, -2500.0, 0.0]]))
