"""One iteration of the servo loop, batched: learn from the last move, fuse, decide the next move.

Shared by the single-task servo (no batch axes) and the Monte Carlo (one batch axis of runs).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from netfusion.estimators import Estimator, FilterState, Supplied
from netfusion.fusion import correction
from netfusion.views import Views


@dataclass(frozen=True)
class Iteration:
    filter: FilterState
    views: Views
    used: np.ndarray  # (..., J) views that entered the update
    command_mm: np.ndarray  # (..., 3) next correction, clipped to the step limit
    estimate_mm: np.ndarray  # (...,) estimated remaining distance |D xi|
    sigma_mm: np.ndarray  # (...,) its 1-sigma, sqrt(trace(D P D^T))
    image_motion_px: np.ndarray  # (...,) largest tool motion over the used views in the last move
    nis: np.ndarray | None = None  # (..., J) each view's NIS in this update (for the live view)
    supplied: np.ndarray | None = None  # (..., J) views whose share their own unit computed


def learn(
    estimator: Estimator,
    views: Views,
    *,
    moved_xi: np.ndarray,
    image_motion: np.ndarray,
    seen: np.ndarray,
    test_move: bool,
) -> Views:
    """Test the move against the views' learnt projections (the estimator's motion test), then
    learn from it where the test trusts it: test moves always teach the projections; later
    moves only if the estimator refines."""
    views, trusted = estimator.check_motion(views, moved_xi=moved_xi, image_motion=image_motion, seen=seen)
    if not (test_move or estimator.refines):
        return views
    return views.learn_motion(moved_xi, image_motion, seen & trusted, estimator.forgetting)


def clip_step(step_mm: np.ndarray, max_step_mm: float) -> np.ndarray:
    """Shorten a move to the step limit, keeping its direction."""
    length = np.linalg.norm(step_mm, axis=-1, keepdims=True)
    return step_mm * np.minimum(1.0, max_step_mm / np.maximum(length, 1e-12))


def iterate(
    estimator: Estimator,
    state: FilterState,
    views: Views,
    *,
    D: np.ndarray,
    tool_px: np.ndarray,
    target_px: np.ndarray,
    usable: np.ndarray,
    moved_xi: np.ndarray | None,
    image_motion: np.ndarray | None,
    goal_offset_xi: np.ndarray,
    max_step_mm: float,
    goal_offset_px: np.ndarray | None = None,
    model_px2: np.ndarray | None = None,
    supplied: Supplied | None = None,
) -> Iteration:
    """Fuse the views' residuals into xi (eqs. 7-8) and command the down-scaled correction."""
    state, views, report = estimator.step(
        state,
        views,
        tool_px=tool_px,
        target_px=target_px,
        usable=usable,
        moved_xi=moved_xi,
        goal_offset_xi=goal_offset_xi,
        goal_offset_px=goal_offset_px,
        model_px2=model_px2,
        **({} if supplied is None else {"supplied": supplied}),
    )
    if image_motion is None:
        motion_px = np.full(usable.shape[:-1], np.nan)
    else:
        norms = np.where(report.used, np.linalg.norm(image_motion, axis=-1), -np.inf)
        motion_px = np.max(norms, axis=-1)
    remaining = correction(state.xi, D, 1.0)
    sigma = np.sqrt(np.trace(D @ state.P @ D.T, axis1=-2, axis2=-1))
    return Iteration(
        filter=state,
        views=views,
        used=report.used,
        command_mm=clip_step(estimator.gain * remaining, max_step_mm),
        estimate_mm=np.linalg.norm(remaining, axis=-1),
        sigma_mm=sigma,
        image_motion_px=motion_px,
        nis=report.nis,
        supplied=report.supplied,
    )
