"""Estimators of the fusion-equation parameters xi: the paper's Kalman filter and netfusion's own.

Each is a small immutable object holding its configuration; its state is a frozen dataclass of
arrays batched over leading axes, so the same code drives one servo or a thousand Monte Carlo runs.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from netfusion import kalman
from netfusion.fusion import fusion_equation, goal_residual
from netfusion.smallmatrix import det3, inv
from netfusion.views import Views

CHI2_2DOF_999 = 13.815510557964274  # -2 ln(0.001): 0.1 % false alarms per view and step


class PaperFilterConfig(BaseModel):
    """The paper's filter (eq. 8): random walk, diagonal Q, R, P0, xi0 = (1, 1, 1)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    kind: Literal["paper"] = "paper"
    q: float = Field(0.1, gt=0, description="random-walk variance of xi (paper: sigma_Q = 0.1)")
    r: float = Field(0.01, gt=0, description="measurement variance (paper: sigma_R = 0.01)")
    p0: float = Field(5.0, gt=0, description="initial variance of xi (paper: sigma_P = 5.0)")
    xi0: tuple[float, float, float] = (1.0, 1.0, 1.0)
    gain: float = Field(
        0.5, gt=0, le=1, description="the paper's down-scaling s of each correction (reconstructed)"
    )


class NetfusionFilterConfig(BaseModel):
    """netfusion's filter: known-motion prediction, measured R, innovation gate, learnt projections."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    kind: Literal["netfusion"] = "netfusion"
    p0: float = Field(100.0, gt=0, description="prior variance of xi: a start that knows nothing")
    xi0: tuple[float, float, float] = (1.0, 1.0, 1.0)
    q: float = Field(1e-6, ge=0, description="random walk left for model error, xi units^2")
    q_motion: float = Field(0.2, ge=0, description="model error per unit of executed motion")
    noise_prior_px2: float = Field(5.0, gt=0, description="position variance assumed before measured")
    noise_prior_weight: float = Field(3.0, ge=0)
    noise_floor_px2: float = Field(0.01, gt=0)
    gate: float = Field(CHI2_2DOF_999, gt=0, description="NIS threshold per view (chi-square, 2 dof)")
    misfit_limit: int = Field(3, ge=1, description="consecutive gate failures that mark a view faulty")
    noise_outlier_ratio: float = Field(
        25.0, gt=1, description="a view this many times noisier (variance) than the median one is "
        "marked faulty while two others remain (a drifting or failing camera)"
    )
    forgetting: float = Field(1.0, gt=0, le=1, description="RLS forgetting of learnt projections")
    refine: bool = Field(True, description="learn projections from every executed move")
    gain: float = Field(1.0, gt=0, le=1, description="share of the estimated remaining move commanded")


@dataclass(frozen=True)
class FilterState:
    xi: np.ndarray  # (..., 3)
    P: np.ndarray  # (..., 3, 3)


@dataclass(frozen=True)
class StepReport:
    """What one update saw: per view whether it was used, and its NIS."""

    used: np.ndarray  # (..., J) bool
    nis: np.ndarray  # (..., J)


def _initial(config: PaperFilterConfig | NetfusionFilterConfig, batch: tuple[int, ...]) -> FilterState:
    xi = np.broadcast_to(np.asarray(config.xi0, float), (*batch, 3)).copy()
    return FilterState(xi=xi, P=np.broadcast_to(config.p0 * np.eye(3), (*batch, 3, 3)).copy())


@dataclass(frozen=True)
class PaperEstimator:
    """The paper's linear Kalman filter on the stacked fusion equation (eqs. 7-8)."""

    config: PaperFilterConfig = field(default_factory=PaperFilterConfig)

    @property
    def gain(self) -> float:
        return self.config.gain

    @property
    def refines(self) -> bool:
        return False

    @property
    def forgetting(self) -> float:
        return 1.0

    def initial(self, batch: tuple[int, ...]) -> FilterState:
        return _initial(self.config, batch)

    def step(
        self,
        state: FilterState,
        views: Views,
        *,
        tool_px: np.ndarray,
        target_px: np.ndarray,
        usable: np.ndarray,
        moved_xi: np.ndarray | None,
        goal_offset_xi: np.ndarray,
        goal_offset_px: np.ndarray | None = None,
    ) -> tuple[FilterState, Views, StepReport]:
        del moved_xi  # the paper lumps the executed motion into the random walk
        F = views.projections()
        z = goal_residual(tool_px, target_px, F, goal_offset_xi, goal_offset_px)
        H, z = fusion_equation(F, z, usable)
        xi, P = kalman.predict(state.xi, state.P, self.config.q * np.eye(3))
        # R = r I is block-diagonal, so the stacked update equals the sum of per-view information
        # (tests check the two forms agree); its 3x3 inverses are closed-form, unlike a 2J x 2J solve.
        F_used, z_used = H.reshape(F.shape), z.reshape(F.shape[:-1])
        I_j, i_j = kalman.information_contribution(F_used, z_used, self.config.r * np.eye(2))
        xi, P = kalman.information_update(xi, P, I_j.sum(axis=-3), i_j.sum(axis=-2))
        return FilterState(xi, P), views, StepReport(used=usable, nis=np.zeros(usable.shape))


@dataclass(frozen=True)
class NetfusionEstimator:
    """Kalman filter that knows the executed correction, with per-view R and an innovation gate.

    Prediction: xi shrinks by the executed move in test-move coefficients, and the random walk keeps
    only model error (growing with the motion). R_j is twice the view's measured position variance
    (tool and target), inflated by the uncertainty of the learnt projections at the current xi.
    Each view's residual is gated by its NIS against chi-square(2) before it enters the update,
    which is written in information form: a sum of per-view contributions.
    """

    config: NetfusionFilterConfig = field(default_factory=NetfusionFilterConfig)

    @property
    def gain(self) -> float:
        return self.config.gain

    @property
    def refines(self) -> bool:
        return self.config.refine

    @property
    def forgetting(self) -> float:
        return self.config.forgetting

    def initial(self, batch: tuple[int, ...]) -> FilterState:
        return _initial(self.config, batch)

    def measurement_noise(self, views: Views, xi_rel: np.ndarray, P: np.ndarray | None = None) -> np.ndarray:
        """R_j (..., J, 2, 2) at the error coefficients xi_rel, known with covariance P.

        A learnt projection F_j is off by noise of variance var_j info_j^-1 per image axis, so
        F_j xi is off by var_j E[xi^T info_j^-1 xi] = var_j (xi^T info_j^-1 xi + tr(info_j^-1 P)):
        while xi is still uncertain, so is what a wrong F_j makes of it.
        """
        c = self.config
        var = views.position_variance(c.noise_prior_px2, c.noise_prior_weight, c.noise_floor_px2)
        learnt = views.learnt()
        A = inv(np.where(learnt[..., None, None], views.info, np.eye(3)))
        v = np.broadcast_to(xi_rel[..., None, :], A.shape[:-1])
        spread = np.einsum("...i,...ij,...j->...", v, A, v)
        if P is not None:
            spread = spread + np.einsum("...ij,...ji->...", A, P[..., None, :, :])
        return (2.0 * var * (1.0 + spread))[..., None, None] * np.eye(2)

    def step(
        self,
        state: FilterState,
        views: Views,
        *,
        tool_px: np.ndarray,
        target_px: np.ndarray,
        usable: np.ndarray,
        moved_xi: np.ndarray | None,
        goal_offset_xi: np.ndarray,
        goal_offset_px: np.ndarray | None = None,
    ) -> tuple[FilterState, Views, StepReport]:
        c = self.config
        xi, P = state.xi, state.P
        if moved_xi is not None:
            motion = np.sum(moved_xi**2, axis=-1)[..., None, None]
            Q = (c.q + c.q_motion**2 * motion) * np.eye(3)
            xi, P = kalman.predict(xi, P, Q, shift=-moved_xi)
        F = views.projections()
        z = goal_residual(tool_px, target_px, F, goal_offset_xi, goal_offset_px)
        R = self.measurement_noise(views, xi - goal_offset_xi, P)
        nis = kalman.nis(xi[..., None, :], P[..., None, :, :], F, z, R)
        fits = usable & (nis < c.gate)
        I_j, i_j = kalman.information_contribution(F, z, R)
        # Views that fit must still determine xi on their own; if they do not, the filter rather
        # than the views is off, and all usable views are taken.
        used = np.where(_determined(I_j, fits)[..., None], fits, usable)
        misfits = np.where(usable & ~fits, views.misfits + 1, np.where(usable, 0, views.misfits))
        var = views.position_variance(c.noise_prior_px2, c.noise_prior_weight, c.noise_floor_px2)
        outliers = _noise_outliers(var, usable, c.noise_outlier_ratio)
        faulty = views.faulty | (misfits >= c.misfit_limit) | outliers
        w = used[..., None]
        xi, P = kalman.information_update(
            xi, P, np.sum(I_j * w[..., None], axis=-3), np.sum(i_j * w, axis=-2)
        )
        views = replace(views, misfits=misfits, faulty=faulty)
        return FilterState(xi, P), views, StepReport(used=used, nis=nis)


def _noise_outliers(var: np.ndarray, usable: np.ndarray, ratio: float) -> np.ndarray:
    """Usable views whose position variance is `ratio` times the usable views' median, where at
    least three are usable (so that dropping one leaves the fusion equation two views). The
    median, not the best, so that one view's lucky low figure does not condemn the others."""
    count = np.sum(usable, axis=-1, keepdims=True)
    ranked = np.sort(np.where(usable, var, np.inf), axis=-1)
    typical = np.take_along_axis(ranked, np.minimum(count // 2, var.shape[-1] - 1), axis=-1)
    return usable & (count >= 3) & (var > ratio * typical)


def _determined(info: np.ndarray, use: np.ndarray) -> np.ndarray:
    """Whether the views in `use` give a well-conditioned information matrix (rank 3)."""
    total = np.sum(info * use[..., None, None], axis=-3)
    scale = np.trace(total, axis1=-2, axis2=-1) / 3.0
    return det3(total) > 1e-9 * np.maximum(scale, 1e-300) ** 3


Estimator = PaperEstimator | NetfusionEstimator


def make_estimator(config: PaperFilterConfig | NetfusionFilterConfig) -> Estimator:
    if isinstance(config, PaperFilterConfig):
        return PaperEstimator(config)
    return NetfusionEstimator(config)
