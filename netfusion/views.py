"""What the fusion unit learns about each view, in three parts with one job each.

- `ProjectionFit`: the test-move projections F_j = [f1 f2 f3] (eq. 6), a recursive least-squares
  fit of image motion against the executed move in test-move coefficients: the three test moves
  are the first three samples (unit coefficients), and every later move known from odometry can
  be another.
- `NoiseStats`: each view's image-position noise, from the static target's spread or the sensor.
- `MotionTrail`: the state of netfusion's motion test, the executed moves and the tool's image
  motion since the last two positions where the tool agreed with its projection.

`Views` holds the three and the verdicts on each view (innovation-test failures, faulty). Every
array is batched over leading axes and stacked over cameras on the axis after them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields, is_dataclass, replace
from functools import cached_property
from typing import Any, TypeVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from netfusion.smallmatrix import inv, positive_definite_above


class ViewsConfig(BaseModel):
    """How each view's projections and noise are learnt."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
    learnt_eigenvalue_moves2: float = Field(
        0.5, gt=0, description="smallest eigenvalue of a view's learnt motion (the sum of c c^T, c "
        "in test-move coefficients) from which its projections count as determined: about one "
        "test move's worth of motion each way"
    )
    noise_prior_px2: float = Field(
        5.0, gt=0, description="variance of one image position assumed before it is measured"
    )
    noise_prior_dof: float = Field(
        3.0, ge=0, description="degrees of freedom (observations' worth) the prior variance counts for"
    )
    noise_floor_px2: float = Field(
        0.01, gt=0, description="least variance of one image position a view is taken to have"
    )


@dataclass(frozen=True)
class ProjectionFit:
    """RLS fit of each view's test-move projections, shapes (..., J, ...)."""

    info: np.ndarray  # (..., J, 3, 3) sum of c c^T over learnt moves
    moments: np.ndarray  # (..., J, 3, 2) sum of c du^T
    config: ViewsConfig

    @classmethod
    def empty(cls, shape: tuple[int, ...], config: ViewsConfig) -> ProjectionFit:
        return cls(info=np.zeros((*shape, 3, 3)), moments=np.zeros((*shape, 3, 2)), config=config)

    # Cached: the fusion asks for these several times per iteration of the same (immutable) fit.
    @cached_property
    def learnt(self) -> np.ndarray:
        """(..., J) whether the projections are determined: moves spanning 3D, enough each way."""
        return positive_definite_above(self.info, self.config.learnt_eigenvalue_moves2)

    @cached_property
    def info_inverse(self) -> np.ndarray:
        """info_j^-1 (..., J, 3, 3), identity where not learnt: F_j's error covariance per unit
        of image-motion noise."""
        return inv(np.where(self.learnt[..., None, None], self.info, np.eye(3)))

    @cached_property
    def projections(self) -> np.ndarray:
        """F_j (..., J, 2, 3); zero for a view that has not learnt enough motion to be determined."""
        Ft = self.info_inverse @ self.moments
        return np.where(self.learnt[..., None, None], np.swapaxes(Ft, -1, -2), 0.0)

    def learn(
        self, coefficients: np.ndarray, image_motion: np.ndarray, seen: np.ndarray, forgetting: float
    ) -> ProjectionFit:
        """RLS step: the tool moved by `coefficients` (..., 3) and by `image_motion` (..., J, 2)."""
        c = np.broadcast_to(coefficients[..., None, :], (*image_motion.shape[:-1], 3))
        w = seen[..., None, None]
        cc = c[..., :, None] * c[..., None, :]
        cu = c[..., :, None] * np.where(seen[..., None], image_motion, 0.0)[..., None, :]
        return replace(
            self,
            info=np.where(w, forgetting * self.info + cc, self.info),
            moments=np.where(w, forgetting * self.moments + cu, self.moments),
        )


@dataclass(frozen=True)
class NoiseStats:
    """Each view's image-position noise: the (static) target's spread, or the sensor's own figure."""

    n: np.ndarray  # (..., J) target observations counted
    mean: np.ndarray  # (..., J, 2) the target's mean image position
    m2: np.ndarray  # (..., J, 2) Welford sums of squared deviations
    reported_px2: np.ndarray  # (..., J) position variance the sensor reported, nan where none
    config: ViewsConfig

    @classmethod
    def empty(cls, shape: tuple[int, ...], config: ViewsConfig) -> NoiseStats:
        return cls(
            n=np.zeros(shape), mean=np.zeros((*shape, 2)), m2=np.zeros((*shape, 2)),
            reported_px2=np.full(shape, np.nan), config=config,
        )

    def observe(self, target_px: np.ndarray, seen: np.ndarray) -> NoiseStats:
        """Welford update of the target's image position: its spread is the view's noise."""
        n = self.n + seen
        delta = target_px - self.mean
        mean = self.mean + np.where(seen[..., None], delta / np.maximum(n, 1)[..., None], 0.0)
        m2 = self.m2 + np.where(seen[..., None], delta * (target_px - mean), 0.0)
        return replace(self, n=n, mean=mean, m2=m2)

    def report(self, variance_px2: np.ndarray) -> NoiseStats:
        """Take the sensors' own noise estimates where they give one (nan: keep the previous)."""
        return replace(self, reported_px2=np.where(np.isnan(variance_px2), self.reported_px2, variance_px2))

    @cached_property
    def variance_px2(self) -> np.ndarray:
        """Per-view variance of one image position (..., J): the sensor's own figure where it gave
        one, else the target's measured spread shrunk towards the prior while data are few."""
        c = self.config
        dof = np.maximum(self.n - 1, 0)
        var = (c.noise_prior_dof * c.noise_prior_px2 + self.m2.mean(axis=-1)) / (c.noise_prior_dof + dof)
        var = np.where(np.isnan(self.reported_px2), var, self.reported_px2)
        return np.maximum(var, c.noise_floor_px2)


@dataclass(frozen=True)
class MotionTrail:
    """The motion test's state per view (netfusion.estimators.NetfusionEstimator.check_motion)."""

    lag_xi: np.ndarray  # (..., J, 3) executed moves (test-move coefficients) since the tool last agreed
    lag_px: np.ndarray  # (..., J, 2) the tool's image motion since then
    agreed_xi: np.ndarray  # (..., J, 3) executed moves between its two last agreeing positions
    agreed_px: np.ndarray  # (..., J, 2) the tool's image motion between them
    misfits: np.ndarray  # (..., J) consecutive motion-test failures

    @classmethod
    def empty(cls, shape: tuple[int, ...]) -> MotionTrail:
        return cls(
            lag_xi=np.zeros((*shape, 3)), lag_px=np.zeros((*shape, 2)), agreed_xi=np.zeros((*shape, 3)),
            agreed_px=np.zeros((*shape, 2)), misfits=np.zeros(shape, dtype=int),
        )


@dataclass(frozen=True)
class Views:
    """Per-camera learnt state: the three parts and the verdicts, shapes (..., J, ...)."""

    fit: ProjectionFit
    noise: NoiseStats
    trail: MotionTrail
    misfits: np.ndarray  # (..., J) consecutive innovation-test failures
    faulty: np.ndarray  # (..., J) bool, declared failed by the innovation or the motion test

    @classmethod
    def empty(cls, batch: tuple[int, ...], cameras: int, config: ViewsConfig) -> Views:
        s = (*batch, cameras)
        return cls(
            fit=ProjectionFit.empty(s, config),
            noise=NoiseStats.empty(s, config),
            trail=MotionTrail.empty(s),
            misfits=np.zeros(s, dtype=int),
            faulty=np.zeros(s, dtype=bool),
        )

    def usable(self, seen: np.ndarray) -> np.ndarray:
        """Views that enter the fusion now: seen, with determined projections, not declared faulty."""
        return seen & self.fit.learnt & ~self.faulty

    def learn_motion(
        self, coefficients: np.ndarray, image_motion: np.ndarray, seen: np.ndarray, forgetting: float
    ) -> Views:
        return replace(self, fit=self.fit.learn(coefficients, image_motion, seen, forgetting))

    def observe_target(self, target_px: np.ndarray, seen: np.ndarray) -> Views:
        return replace(self, noise=self.noise.observe(target_px, seen))

    def report_noise(self, variance_px2: np.ndarray) -> Views:
        return replace(self, noise=self.noise.report(variance_px2))

    def forget_projections(self) -> Views:
        """The views with their projections to be learnt again (the noise and verdicts stay)."""
        return replace(self, fit=ProjectionFit.empty(self.faulty.shape, self.fit.config))

    def grow(self, cameras: int) -> Views:
        """The views with `cameras` new, empty ones after them."""
        batch = self.faulty.shape[:-1]
        new = Views.empty(batch, cameras, self.fit.config)
        return _per_array(lambda a, b: np.concatenate([a, b], axis=len(batch)), self, new)

    def take(self, keep: np.ndarray) -> Views:
        """The views of the batch entries `keep` only."""
        return _per_array(lambda a: a[keep], self)


P = TypeVar("P")


def _per_array(fn: Callable[..., np.ndarray], first: P, *others: Any) -> P:
    """`first` with each of its arrays, its parts' included, replaced by `fn` of it and of the
    same arrays of `others`."""
    changes = {}
    for f in fields(first):
        value, rest = getattr(first, f.name), [getattr(o, f.name) for o in others]
        if isinstance(value, np.ndarray):
            changes[f.name] = fn(value, *rest)
        elif is_dataclass(value):
            changes[f.name] = _per_array(fn, value, *rest)
    return replace(first, **changes)
