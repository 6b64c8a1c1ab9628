"""The fusion equation, eqs. (5)-(7): three test moves, per-camera projections, one 3-vector xi."""

from __future__ import annotations

import numpy as np

from netfusion.errors import ConfigError

PAPER_TEST_MOVES_MM = 50.0 * np.eye(3)


def test_move_matrix(test_moves_mm: np.ndarray) -> np.ndarray:
    """D = [d1 d2 d3] with the test moves as columns; refuses a (nearly) singular set."""
    D = np.asarray(test_moves_mm, dtype=float)
    if D.shape != (3, 3) or not np.all(np.isfinite(D)):
        raise ConfigError("test moves must be three finite 3-vectors")
    if np.linalg.cond(D) > 1e6:
        raise ConfigError("test moves are not linearly independent: the fusion equation has no solution")
    return D


def test_move_projections(tool_px: np.ndarray) -> np.ndarray:
    """F_j = [f1 f2 f3] (..., J, 2, 3) from tool positions before and after each test move (..., 4, J, 2)."""
    return np.moveaxis(np.diff(tool_px, axis=-3), -3, -1)


def parallel_offset(F: np.ndarray, goal_offset_xi: np.ndarray) -> np.ndarray:
    """The robot-frame goal offset's image in each view by the parallel model, F_j xi_goal (eq. 4)."""
    return np.einsum("...jab,...b->...ja", F, goal_offset_xi)


def goal_residual(
    tool_px: np.ndarray,
    target_px: np.ndarray,
    F: np.ndarray,
    goal_offset_xi: np.ndarray,
    goal_offset_px: np.ndarray | None = None,
) -> np.ndarray:
    """f_e^j: target minus tool, plus the goal offset's image (eq. 4).

    The offset is projected by the parallel model, F_j xi_goal, except in views where
    `goal_offset_px` (..., J, 2) gives a finite image of it (a pinhole fit's, netfusion.projective).
    """
    offset = parallel_offset(F, goal_offset_xi)
    if goal_offset_px is not None:
        offset = np.where(np.isfinite(goal_offset_px), goal_offset_px, offset)
    return target_px - tool_px + offset


def fusion_equation(F: np.ndarray, residual: np.ndarray, usable: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Stack eq. (6) over cameras into eq. (7): H (..., 2J, 3), z (..., 2J); unusable rows are zero."""
    w = usable[..., None].astype(float)
    H = (F * w[..., None]).reshape(*F.shape[:-3], -1, 3)
    z = (residual * w).reshape(*residual.shape[:-2], -1)
    return H, z


def _singular_values(F: np.ndarray, usable: np.ndarray) -> np.ndarray:
    H, _ = fusion_equation(F, np.zeros(F.shape[:-1]), usable)
    return np.linalg.svd(H, compute_uv=False)


def fusion_rank(F: np.ndarray, usable: np.ndarray) -> np.ndarray:
    """Rank of the fusion equation: 3 is needed to determine xi."""
    sv = _singular_values(F, usable)
    return np.sum(sv > 1e-6 * np.maximum(sv[..., :1], 1e-12), axis=-1)


def fusion_condition(F: np.ndarray, usable: np.ndarray) -> np.ndarray:
    """Condition number of the fusion equation: large where the views barely see one direction
    (two cameras looking along the same axis); infinite where they do not see it at all."""
    sv = _singular_values(F, usable)
    determined = sv[..., -1] > 1e-6 * sv[..., 0]
    return np.where(determined, sv[..., 0] / np.where(determined, sv[..., -1], 1.0), np.inf)


def correction(xi: np.ndarray, D: np.ndarray, scale: float) -> np.ndarray:
    """Down-scaled Cartesian correction d = s (xi1 d1 + xi2 d2 + xi3 d3)."""
    return scale * np.einsum("ab,...b->...a", D, xi)
