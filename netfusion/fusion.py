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


def fusion_covariance_mm2(
    F: np.ndarray, variance_px2: np.ndarray, D: np.ndarray, usable: np.ndarray
) -> np.ndarray:
    """Covariance (3 x 3, mm^2) of the move eq. (7) solves from one image of each usable view:
    D (sum_j F_j' F_j / sigma_j^2)^-1 D', each view weighed by its image noise (infinite where
    the usable views leave xi undetermined)."""
    w = np.where(usable, 1.0 / np.maximum(np.asarray(variance_px2, dtype=float), 1e-12), 0.0)
    info = np.einsum("j,jab,jac->bc", w, F, F)
    if np.linalg.matrix_rank(info, tol=1e-9 * max(np.abs(info).max(), 1e-300)) < 3:
        return np.full((3, 3), np.inf)
    return D @ np.linalg.inv(info) @ D.T


def best_views(F: np.ndarray, variance_px2: np.ndarray, D: np.ndarray, usable: np.ndarray,
               keep: int) -> np.ndarray:
    """The `keep` usable views (a J mask) whose fusion places the goal best: the least trace of
    `fusion_covariance_mm2`, the mean squared 3D error one image of each gives. Views that look
    along nearly the same direction leave the depth between them poorly known, however many
    they are; one more apart does not. By backward elimination, the view whose loss costs least
    going first (exact where one view goes; of views that cost alike, the later goes). All the
    usable views where they are `keep` or fewer."""
    if keep < 1:
        raise ConfigError(f"keep must be at least 1, got {keep}")
    kept = np.asarray(usable, dtype=bool).copy()
    while kept.sum() > keep:
        cost = {}
        for j in np.flatnonzero(kept):
            without = kept.copy()
            without[j] = False
            cost[int(j)] = float(np.trace(fusion_covariance_mm2(F, variance_px2, D, without)))
        kept[min(cost, key=lambda j: (cost[j], -j))] = False
    return kept
