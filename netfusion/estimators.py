"""Estimators of the fusion-equation parameters xi: the paper's Kalman filter and netfusion's own.

Each is a small immutable object holding its configuration; its state is a frozen dataclass of
arrays batched over leading axes, so the same code drives one servo or a thousand Monte Carlo runs.
The servo and the Monte Carlo know an estimator only by the `Estimator` protocol, and build it
from its configuration (`EstimatorConfig.build`); a configuration is found by its `kind` when
read back (from a scenario or a recording), so a new estimator needs no change to either.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Annotated, Any, ClassVar, Literal, Protocol

import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, SerializeAsAny

from netfusion import kalman
from netfusion.fusion import fusion_equation, goal_residual
from netfusion.smallmatrix import det3
from netfusion.views import MotionTrail, Views, ViewsConfig


@dataclass(frozen=True)
class FilterState:
    xi: np.ndarray  # (..., 3)
    P: np.ndarray  # (..., 3, 3)


@dataclass(frozen=True)
class StepReport:
    """What one update saw: per view whether it was used, and its NIS."""

    used: np.ndarray  # (..., J) bool
    nis: np.ndarray  # (..., J)
    supplied: np.ndarray | None = None  # (..., J) bool: whose share its own unit computed


@dataclass(frozen=True)
class Supplied:
    """The views' shares of an update as their own units computed them (decentralised fusion),
    each with the prior it was computed at, shapes (J, ...); `given` marks the views that sent one."""

    given: np.ndarray  # (J,) bool
    info: np.ndarray  # (J, 3, 3) I_j
    vector: np.ndarray  # (J, 3) i_j
    nis: np.ndarray  # (J,)
    at_xi: np.ndarray  # (J, 3) the prior's xi
    at_cov: np.ndarray  # (J, 3, 3) and its covariance
    at_offset_px: np.ndarray  # (J, 2) the goal offset's image it took (nan: the parallel model's)
    at_model_px2: np.ndarray  # (J,) the residual's model error it allowed for (0: none)

    def valid_at(
        self, xi: np.ndarray, P: np.ndarray, goal_offset_xi: np.ndarray,
        goal_offset_px: np.ndarray | None, model_px2: np.ndarray | None,
    ) -> np.ndarray:
        """(J,) the given shares computed at exactly this prior: the others are stale (the goal
        was placed anew, or the unit missed a step) and the fusion unit computes them itself."""
        del goal_offset_xi  # fixed by the configuration, the same for every step
        J = self.given.shape[-1]
        offset = np.full((J, 2), np.nan) if goal_offset_px is None else goal_offset_px
        model = np.zeros(J) if model_px2 is None else model_px2
        at = self.at_offset_px
        same_offset = np.all((offset == at) | (np.isnan(offset) & np.isnan(at)), -1)
        return (self.given & np.all(self.at_xi == xi, -1) & np.all(self.at_cov == P, (-2, -1))
                & same_offset & (self.at_model_px2 == model))


class Estimator(Protocol):
    """What the servo and the Monte Carlo ask of an estimator of xi (see netfusion.iteration)."""

    @property
    def config(self) -> EstimatorConfig:
        """The configuration it was built from (recorded, and read for the views' own)."""
        ...

    @property
    def gain(self) -> float:
        """Share of the estimated remaining move commanded (the paper's s)."""
        ...

    @property
    def refines(self) -> bool:
        """Whether the projections learn from corrections too, not only from test moves."""
        ...

    @property
    def forgetting(self) -> float:
        """RLS forgetting factor of the learnt projections (1: none)."""
        ...

    def initial(self, batch: tuple[int, ...]) -> FilterState:
        """The state before the first update, for every entry of the batch."""
        ...

    def check_motion(
        self, views: Views, *, moved_xi: np.ndarray, image_motion: np.ndarray, seen: np.ndarray
    ) -> tuple[Views, np.ndarray]:
        """After an executed move: the views, and which of them (..., J) may learn from it."""
        ...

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
        model_px2: np.ndarray | None = None,
        supplied: Supplied | None = None,
    ) -> tuple[FilterState, Views, StepReport]:
        """One update from the views' residuals (eq. 4): `moved_xi` is the move executed since
        the last update (None before the first), `goal_offset_px` the pinhole images of the goal
        offset where known (nan: project it with the test moves), `model_px2` (..., J) the
        variance per image axis of each residual's own model error where the caller knows it
        (for the innovation test; None: none), `supplied` the views' shares as their own units
        computed them, where they did (decentralised fusion)."""
        ...


class EstimatorConfig(BaseModel):
    """The configuration of an estimator: a subclass fixes `kind` (a Literal with a default),
    which registers it, and builds its estimator."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
    kind: str
    views: ViewsConfig = Field(
        default_factory=ViewsConfig, description="how each view's projections and noise are learnt"
    )
    _kinds: ClassVar[dict[str, type[EstimatorConfig]]] = {}

    @classmethod
    def __pydantic_init_subclass__(cls, **kwargs: Any) -> None:
        super().__pydantic_init_subclass__(**kwargs)
        kind = cls.model_fields["kind"].default
        if not isinstance(kind, str):
            raise TypeError(f"{cls.__name__} must give `kind` a default (its registered name)")
        known = EstimatorConfig._kinds.setdefault(kind, cls)
        if known.__qualname__ != cls.__qualname__ or known.__module__ != cls.__module__:
            raise TypeError(f"estimator kind {kind!r} is taken by {known.__qualname__}")
        EstimatorConfig._kinds[kind] = cls

    @classmethod
    def of_kind(cls, data: object) -> object:
        """A mapping read back (scenario, recording) as the configuration of its `kind`."""
        if not isinstance(data, Mapping):
            return data
        kind = data.get("kind")
        known = cls._kinds.get(kind) if isinstance(kind, str) else None
        if known is None:
            raise ValueError(f"unknown estimator kind {kind!r}; known: {', '.join(sorted(cls._kinds))}")
        return known.model_validate(data)

    def build(self) -> Estimator:
        raise NotImplementedError(f"{type(self).__name__} does not build an estimator")


AnyEstimatorConfig = Annotated[SerializeAsAny[EstimatorConfig], BeforeValidator(EstimatorConfig.of_kind)]
"""A field holding any registered estimator's configuration, dumped with all of its fields."""


class PaperFilterConfig(EstimatorConfig):
    """The paper's filter (eq. 8): random walk, diagonal Q, R, P0, xi0 = (1, 1, 1)."""

    kind: Literal["paper"] = "paper"
    q: float = Field(0.1, gt=0, description="random-walk variance of xi (paper: sigma_Q = 0.1)")
    r: float = Field(0.01, gt=0, description="measurement variance (paper: sigma_R = 0.01)")
    p0: float = Field(5.0, gt=0, description="initial variance of xi (paper: sigma_P = 5.0)")
    xi0: tuple[float, float, float] = Field(
        (1.0, 1.0, 1.0), description="initial xi, in test-move coefficients (paper: (1, 1, 1))"
    )
    gain: float = Field(
        0.5, gt=0, le=1, description="the paper's down-scaling s of each correction (reconstructed)"
    )

    def build(self) -> PaperEstimator:
        return PaperEstimator(self)


class NetfusionFilterConfig(EstimatorConfig):
    """netfusion's filter: known-motion prediction, measured R, innovation gate, learnt projections."""

    kind: Literal["netfusion"] = "netfusion"
    p0: float = Field(100.0, gt=0, description="prior variance of xi: a start that knows nothing")
    xi0: tuple[float, float, float] = Field(
        (1.0, 1.0, 1.0), description="initial xi, in test-move coefficients"
    )
    q: float = Field(1e-6, ge=0, description="random walk left for model error, xi units^2")
    q_motion: float = Field(0.2, ge=0, description="model error per unit of executed motion")
    gate: float = Field(
        13.815510557964274, gt=0, description="NIS threshold per view, of the innovation and of "
        "the motion test: -2 ln(0.001), the chi-square (2 dof) quantile of 0.1 % false alarms per "
        "view and step"
    )
    misfit_limit: int = Field(
        3, ge=1, description="consecutive failures of either test that mark a view faulty"
    )
    noise_outlier_ratio: float = Field(
        25.0, gt=1, description="a view this many times noisier (variance) than the median one is "
        "marked faulty while two others remain (a drifting or failing camera)"
    )
    forgetting: float = Field(1.0, gt=0, le=1, description="RLS forgetting of learnt projections")
    refine: bool = Field(True, description="learn projections from every executed move")
    gain: float = Field(1.0, gt=0, le=1, description="share of the estimated remaining move commanded")

    def build(self) -> NetfusionEstimator:
        return NetfusionEstimator(self)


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

    def check_motion(
        self, views: Views, *, moved_xi: np.ndarray, image_motion: np.ndarray, seen: np.ndarray
    ) -> tuple[Views, np.ndarray]:
        """The paper has no motion test: every view is kept, and learns from every test move."""
        del moved_xi, image_motion
        return views, np.ones(seen.shape, dtype=bool)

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
        model_px2: np.ndarray | None = None,
        supplied: Supplied | None = None,
    ) -> tuple[FilterState, Views, StepReport]:
        if supplied is not None:
            raise ValueError("the paper's filter has no per-view shares: decentralised fusion needs "
                             "the netfusion estimator")
        del moved_xi, model_px2  # the paper lumps the executed motion into the random walk, and
        # has no innovation test
        F = views.fit.projections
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
    which is written in information form: a sum of per-view contributions. After every executed
    move, each view's tool motion is tested against its learnt projection (`check_motion`).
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
        """R_j (..., J, 2, 2) at each view's error coefficients xi_rel (..., J, 3), known with
        covariance P (..., 3, 3).

        A learnt projection F_j is off by noise of variance var_j info_j^-1 per image axis, so
        F_j xi is off by var_j E[xi^T info_j^-1 xi] = var_j (xi^T info_j^-1 xi + tr(info_j^-1 P)):
        while xi is still uncertain, so is what a wrong F_j makes of it.
        """
        P_j = None if P is None else P[..., None, :, :]
        return self._view_noise(views, xi_rel, P_j)[..., None, None] * np.eye(2)

    def _view_noise(self, views: Views, v: np.ndarray, P: np.ndarray | None) -> np.ndarray:
        """2 var_j (1 + v_j^T info_j^-1 v_j + tr(info_j^-1 P_j)) (..., J), the variance per image
        axis of a difference of two image positions against F_j v_j, with v_j (..., J, 3) known
        with covariance P_j (or exactly)."""
        var, A = views.noise.variance_px2, views.fit.info_inverse
        v = np.broadcast_to(v, np.broadcast_shapes(v.shape, A.shape[:-1]))
        spread = np.einsum("...i,...ij,...j->...", v, A, v)
        if P is not None:
            spread = spread + np.einsum("...ij,...ji->...", A, P)
        return 2.0 * var * (1.0 + spread)

    def motion_error(self, moved_xi: np.ndarray) -> np.ndarray:
        """q(c) = q + q_motion^2 |c|^2 (...): the variance per axis, Q = q(c) I, by which an executed
        move c takes xi from where the known-motion model says; model error grows with the motion."""
        c = self.config
        return c.q + c.q_motion**2 * _dot(moved_xi, moved_xi)

    def check_motion(
        self, views: Views, *, moved_xi: np.ndarray, image_motion: np.ndarray, seen: np.ndarray
    ) -> tuple[Views, np.ndarray]:
        """Motion test: a view's tool must follow the robot's executed moves. Returns the views
        and which of them may learn from the move.

        Since a position where the view's tool agreed, the robot moved by C_j (test-move
        coefficients, this move `moved_xi` included) and the tool's image by m_j (this move's
        `image_motion` included); the learnt projection predicts F_j C_j. The innovation
        nu_j = m_j - F_j C_j has covariance F_j Q(C_j) F_j^T + R_j(C_j): the move known up to the
        filter's model error, two image positions of the view's variance, F_j's own uncertainty
        along C_j. The move fails when the NIS exceeds the chi-square(2) gate both from the last
        agreeing position and from the one before it (one wild position that happened to pass
        must not become the reference). Only views with learnt projections whose tool was seen
        before and after the move (`seen`) are tested; `misfit_limit` failures in a row mark the
        view faulty. While a view fails its reference stays, so a tool that jumped and then
        stands still keeps failing, while one wild position passes once the next agrees. A tested
        view learns from the move only where both of its positions agreed (gated least squares):
        a frozen tool's moves would otherwise teach its projection that the tool does not move.
        """
        c = self.config
        t = views.trail
        C_last, m_last = t.lag_xi + moved_xi[..., None, :], t.lag_px + image_motion
        C_before, m_before = C_last + t.agreed_xi, m_last + t.agreed_px
        C, m = np.stack([C_last, C_before]), np.stack([m_last, m_before])  # both stretches at once
        F = views.fit.projections
        nu = m - (F @ C[..., None])[..., 0]
        # S = r I + q F F^T with scalar r and q: only the Gram matrix of F's two rows is needed.
        r, q = self._view_noise(views, C, None), self.motion_error(C)
        u, v = F[..., 0, :], F[..., 1, :]
        nis_last, nis_before = _nis_2x2(nu, r + q * _dot(u, u), q * _dot(u, v), r + q * _dot(v, v))
        last_agrees = nis_last < c.gate
        checked = views.usable(seen)
        fails = checked & ~last_agrees & (nis_before >= c.gate)

        def follow(last: np.ndarray, before: np.ndarray, agreed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            """(lag, agreed) after the move, of the moves or of the image motion: after a pass this
            position is the reference and the stretch that agreed leads to it; after a failure
            both references stay; an untested move breaks the chain of positions."""
            stretch = np.where(last_agrees[..., None], last, before)
            hold, kept = fails[..., None], checked[..., None]
            return np.where(hold, last, 0.0), np.where(hold, agreed, np.where(kept, stretch, 0.0))

        lag_xi, agreed_xi = follow(C_last, C_before, t.agreed_xi)
        lag_px, agreed_px = follow(m_last, m_before, t.agreed_px)
        misfits = np.where(checked, np.where(fails, t.misfits + 1, 0), t.misfits)
        # Something carried means the last move failed: the position it ended at is suspect.
        carried = np.any(t.lag_xi != 0.0, axis=-1) | np.any(t.lag_px != 0.0, axis=-1)
        trusted = ~checked | (last_agrees & ~carried)
        trail = MotionTrail(
            lag_xi=lag_xi, lag_px=lag_px, agreed_xi=agreed_xi, agreed_px=agreed_px, misfits=misfits
        )
        return replace(views, trail=trail, faulty=views.faulty | (misfits >= c.misfit_limit)), trusted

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
        model_px2: np.ndarray | None = None,
        supplied: Supplied | None = None,
    ) -> tuple[FilterState, Views, StepReport]:
        xi, P = self.prior(state, moved_xi)
        I_j, i_j, nis = self.contributions(
            views, xi, P, tool_px=tool_px, target_px=target_px, goal_offset_xi=goal_offset_xi,
            goal_offset_px=goal_offset_px, model_px2=model_px2,
        )
        given = None
        if supplied is not None:
            # Where a view's own unit computed its share at the prior used here, the sum takes
            # its figures (decentralised fusion); elsewhere the fusion unit's own.
            given = supplied.valid_at(xi, P, goal_offset_xi, goal_offset_px, model_px2)
            w = given[..., None]
            I_j = np.where(w[..., None], supplied.info, I_j)
            i_j = np.where(w, supplied.vector, i_j)
            nis = np.where(given, supplied.nis, nis)
        state, views, report = self.combine(xi, P, views, usable=usable, info=I_j, vector=i_j, nis=nis)
        return state, views, replace(report, supplied=given)

    def prior(self, state: FilterState, moved_xi: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """The known-motion prediction: xi less the executed move, P grown by its model error."""
        if moved_xi is None:
            return state.xi, state.P
        Q = self.motion_error(moved_xi)[..., None, None] * np.eye(3)
        return kalman.predict(state.xi, state.P, Q, shift=-moved_xi)

    def contributions(
        self,
        views: Views,
        xi: np.ndarray,
        P: np.ndarray,
        *,
        tool_px: np.ndarray,
        target_px: np.ndarray,
        goal_offset_xi: np.ndarray,
        goal_offset_px: np.ndarray | None = None,
        model_px2: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each view's share of the update at the prior (xi, P): its information (I_j, i_j)
        (eq. 8 in information form, with its own R_j) and its NIS against the prior. Every
        figure of view j depends on view j's model and residual only, so a unit can compute its
        own (netfusion.view_model) and the fusion unit sum them."""
        F = views.fit.projections
        z = goal_residual(tool_px, target_px, F, goal_offset_xi, goal_offset_px)
        # A learnt projection's error reaches the residual through what it projects: the
        # remaining move and, where it also projects the goal offset, less that offset.
        xi_rel = np.broadcast_to((xi - goal_offset_xi)[..., None, :], (*F.shape[:-2], 3))
        if goal_offset_px is not None:
            pinhole = np.isfinite(goal_offset_px[..., :1])
            xi_rel = np.where(pinhole, xi[..., None, :], xi_rel)
        R = self.measurement_noise(views, xi_rel, P)
        # The innovation test allows for a residual's known model error (the parallel model's
        # perspective error of a goal offset): a healthy view's residual carries it, so it is no
        # sign of a fault. The update's weights stay the views' noise.
        R_test = R if model_px2 is None else R + model_px2[..., None, None] * np.eye(2)
        nis = kalman.nis(xi[..., None, :], P[..., None, :, :], F, z, R_test)
        I_j, i_j = kalman.information_contribution(F, z, R)
        return I_j, i_j, nis

    def combine(
        self,
        xi: np.ndarray,
        P: np.ndarray,
        views: Views,
        *,
        usable: np.ndarray,
        info: np.ndarray,
        vector: np.ndarray,
        nis: np.ndarray,
    ) -> tuple[FilterState, Views, StepReport]:
        """The fusion unit's part: gate the views' contributions by their NIS, decide which
        enter and which are faulty (this needs all of them), and sum the used ones."""
        c = self.config
        I_j, i_j = info, vector
        fits = usable & (nis < c.gate)
        # Views that fit must still determine xi on their own; if they do not, the filter rather
        # than the views is off, and all usable views are taken.
        determined = _determined(I_j, fits)[..., None]
        used = np.where(determined, fits, usable)
        # A view is blamed for a failed test only where the views that pass outvote it; where
        # they cannot, nobody is (several healthy views failing together is the filter's fault).
        misfits = np.where(
            usable & ~fits, np.where(determined, views.misfits + 1, views.misfits),
            np.where(usable, 0, views.misfits),
        )
        outliers = _noise_outliers(views.noise.variance_px2, usable, c.noise_outlier_ratio)
        faulty = views.faulty | (misfits >= c.misfit_limit) | outliers
        w = used[..., None]
        xi, P = kalman.information_update(
            xi, P, np.sum(I_j * w[..., None], axis=-3), np.sum(i_j * w, axis=-2)
        )
        views = replace(views, misfits=misfits, faulty=faulty)
        return FilterState(xi, P), views, StepReport(used=used, nis=nis)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Dot products over the last axis (einsum is the quickest for these three-element axes)."""
    return np.einsum("...i,...i->...", a, b)


def _nis_2x2(nu: np.ndarray, s11: np.ndarray, s12: np.ndarray, s22: np.ndarray) -> np.ndarray:
    """nu^T S^-1 nu for the symmetric 2x2 S = [[s11, s12], [s12, s22]], in closed form."""
    x, y = nu[..., 0], nu[..., 1]
    return (s22 * x * x - 2.0 * s12 * x * y + s11 * y * y) / (s11 * s22 - s12 * s12)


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


