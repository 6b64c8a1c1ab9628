"""The fusion equation (eqs. 5-7) and the Kalman filter of eq. (8) in both of its forms."""

from __future__ import annotations

import numpy as np
import pytest

from netfusion import fusion, kalman
from netfusion.errors import ConfigError
from netfusion.estimators import NetfusionEstimator
from netfusion.fusion import correction, fusion_equation, fusion_rank, goal_residual
from netfusion.smallmatrix import inv
from netfusion.views import Views, ViewsConfig

rng = np.random.default_rng(7)


def _spd(n: int, batch: tuple[int, ...] = ()) -> np.ndarray:
    A = rng.standard_normal((*batch, n, n))
    return A @ np.swapaxes(A, -1, -2) + 0.5 * np.eye(n)


def test_projections_from_test_moves_are_the_projected_moves() -> None:
    P = rng.standard_normal((2, 2, 3))  # two parallel cameras
    D = fusion.test_move_matrix(50.0 * np.eye(3))
    positions = [np.zeros(3)]
    for i in range(3):
        positions.append(positions[-1] + D[:, i])
    tool_px = np.stack([np.einsum("jab,b->ja", P, p) for p in positions])  # (4, J, 2)
    F = fusion.test_move_projections(tool_px)
    np.testing.assert_allclose(F, P @ D, atol=1e-12)


def test_fusion_equation_stacks_cameras_and_zeroes_unusable_rows() -> None:
    F = rng.standard_normal((3, 2, 3))
    residual = rng.standard_normal((3, 2))
    H, z = fusion_equation(F, residual, np.array([True, False, True]))
    assert H.shape == (6, 3) and z.shape == (6,)
    np.testing.assert_array_equal(H[0:2], F[0])
    np.testing.assert_array_equal(H[2:4], 0.0)
    np.testing.assert_array_equal(H[4:6], F[2])
    np.testing.assert_array_equal(z, [*residual[0], 0, 0, *residual[2]])


def test_xi_solves_the_fusion_equation_and_the_correction_reaches_the_goal() -> None:
    P = rng.standard_normal((2, 2, 3))
    D = fusion.test_move_matrix(np.diag([50.0, 40.0, 60.0]))
    F = P @ D
    tool, goal = rng.standard_normal(3) * 100, rng.standard_normal(3) * 100
    resid = goal_residual(np.einsum("jab,b->ja", P, tool), np.einsum("jab,b->ja", P, goal), F, np.zeros(3))
    H, z = fusion_equation(F, resid, np.ones(2, dtype=bool))
    xi = np.linalg.lstsq(H, z, rcond=None)[0]
    np.testing.assert_allclose(tool + correction(xi, D, 1.0), goal, atol=1e-9)
    np.testing.assert_allclose(correction(xi, D, 0.5), 0.5 * (goal - tool), atol=1e-9)


def test_rank_needs_two_cameras_that_see_different_planes() -> None:
    xz = np.array([[1.0, 0, 0], [0, 0, 1]])
    yz = np.array([[0, 1.0, 0], [0, 0, 1]])
    F = np.stack([xz, yz, xz])
    assert fusion_rank(F, np.array([True, True, False])) == 3
    assert fusion_rank(F, np.array([True, False, False])) == 2
    assert fusion_rank(F, np.array([True, False, True])) == 2  # the same view twice
    batched = np.array([[True, True, True], [False, True, False]])
    assert fusion_rank(np.stack([F, F]), batched).tolist() == [3, 2]


@pytest.mark.parametrize(
    "moves",
    [np.array([[50.0, 0, 0], [0, 50, 0], [50, 50, 0]]).T, np.full((3, 3), np.nan), np.eye(2)],
)
def test_singular_or_bad_test_moves_are_refused(moves: np.ndarray) -> None:
    with pytest.raises(ConfigError):
        fusion.test_move_matrix(moves)


def test_predict_adds_q_and_the_known_shift() -> None:
    x, P, Q = rng.standard_normal(3), _spd(3), 0.1 * np.eye(3)
    x1, P1 = kalman.predict(x, P, Q)
    np.testing.assert_array_equal(x1, x)
    np.testing.assert_allclose(P1, P + Q)
    x2, _ = kalman.predict(x, P, Q, shift=np.array([1.0, -2.0, 0.5]))
    np.testing.assert_allclose(x2, x + np.array([1.0, -2.0, 0.5]))


def test_gain_form_equals_the_sum_of_per_camera_information_contributions() -> None:
    for cams in (2, 3, 5):
        batch = (50,)
        x, P = rng.standard_normal((*batch, 3)), _spd(3, batch)
        F = rng.standard_normal((*batch, cams, 2, 3)) * 20
        z = rng.standard_normal((*batch, cams, 2)) * 10
        R = _spd(2, (*batch, cams))
        # the stacked problem: block-diagonal R
        Rb = np.zeros((*batch, 2 * cams, 2 * cams))
        for j in range(cams):
            Rb[..., 2 * j : 2 * j + 2, 2 * j : 2 * j + 2] = R[..., j, :, :]
        xg, Pg = kalman.update(x, P, F.reshape(*batch, 2 * cams, 3), z.reshape(*batch, 2 * cams), Rb)
        I_j, i_j = kalman.information_contribution(F, z, R)
        xi, Pi = kalman.information_update(x, P, I_j.sum(axis=-3), i_j.sum(axis=-2))
        np.testing.assert_allclose(xi, xg, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(Pi, Pg, rtol=1e-9, atol=1e-9)


def test_update_shrinks_the_covariance_and_keeps_it_symmetric() -> None:
    x, P = np.zeros(3), 5.0 * np.eye(3)
    H = rng.standard_normal((4, 3))
    _, P1 = kalman.update(x, P, H, rng.standard_normal(4), 0.01 * np.eye(4))
    np.testing.assert_array_equal(P1, P1.T)
    assert np.all(np.linalg.eigvalsh(P - P1) > -1e-12)


def test_nis_of_consistent_data_is_chi_square_with_two_degrees_of_freedom() -> None:
    n = 40000
    x, P = rng.standard_normal(3), _spd(3)
    H, R = rng.standard_normal((2, 3)), _spd(2)
    truth = x + rng.standard_normal((n, 3)) @ np.linalg.cholesky(P).T
    z = truth @ H.T + rng.standard_normal((n, 2)) @ np.linalg.cholesky(R).T
    d = kalman.nis(x, P, H, z, R)
    assert d.mean() == pytest.approx(2.0, abs=0.05)
    # chi2(2) is exponential with mean 2: check its CDF at a few points (Kolmogorov bound ~1.6/sqrt n)
    for q in (0.5, 2.0, 6.0):
        assert np.mean(d < q) == pytest.approx(1.0 - np.exp(-q / 2.0), abs=0.01)
    # and data from the wrong model are not
    assert kalman.nis(x, P, H, 3.0 * z, R).mean() > 5.0


def test_closed_form_inverse_matches_lapack() -> None:
    for n in (2, 3, 4):
        A = _spd(n, (20,))
        np.testing.assert_allclose(inv(A), np.linalg.inv(A), rtol=1e-10, atol=1e-12)


def test_netfusion_noise_counts_the_projection_error_at_the_uncertain_state() -> None:
    views = Views.empty((), 2, ViewsConfig())
    for k in range(3):
        views = views.learn_motion(np.eye(3)[k], np.ones((2, 2)), np.ones(2, dtype=bool), 1.0)
    views = views.report_noise(np.array([4.0, 1.0]))
    est = NetfusionEstimator()
    xi, P = np.array([1.0, 2.0, 0.0]), np.diag([0.5, 0.25, 0.25])
    R = est.measurement_noise(views, np.broadcast_to(xi, (2, 3)), P)
    # info = I: 2 var (1 + |xi|^2 + tr P) on each image axis
    np.testing.assert_allclose(R[:, 0, 0], 2.0 * np.array([4.0, 1.0]) * (1 + 5 + 1), rtol=1e-12)
    np.testing.assert_allclose(est.measurement_noise(views, np.broadcast_to(xi, (2, 3)))[:, 1, 1],
                               2.0 * np.array([4.0, 1.0]) * 6)
    np.testing.assert_array_equal(R[:, 0, 1], 0.0)
