"""What the fusion unit learns about each view: its test-move projections and its noise.

Both are batched over leading axes and stacked over cameras on the axis before the matrix axes.
The test-move projections F_j = [f1 f2 f3] (eq. 6) are kept as a recursive least-squares fit of
image motion against the executed move in test-move coefficients: the three test moves are the
first three samples (unit coefficients), and every later move known from odometry can be another.
Each view also keeps, for the motion test of netfusion's estimator, the executed moves and its
tool's image motion since the last two positions where the tool agreed with its projection.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np

from netfusion.smallmatrix import inv, positive_definite_above

LEARNT_EIGENVALUE = 0.5  # in test-move units: about one test move's worth of motion each way


@dataclass(frozen=True)
class Views:
    """Per-camera learnt state, shapes (..., J, ...)."""

    info: np.ndarray  # (..., J, 3, 3) sum of c c^T over learnt moves
    moments: np.ndarray  # (..., J, 3, 2) sum of c du^T
    noise_n: np.ndarray  # (..., J) target observations counted
    noise_mean: np.ndarray  # (..., J, 2)
    noise_m2: np.ndarray  # (..., J, 2) Welford sums of squared deviations
    misfits: np.ndarray  # (..., J) consecutive innovation-test failures
    faulty: np.ndarray  # (..., J) bool, declared failed by the innovation or the motion test
    reported_px2: np.ndarray  # (..., J) position variance the sensor reported, nan where none
    lag_xi: np.ndarray  # (..., J, 3) executed moves (test-move coefficients) since the tool last agreed
    lag_px: np.ndarray  # (..., J, 2) the tool's image motion since then
    agreed_xi: np.ndarray  # (..., J, 3) executed moves between its two last agreeing positions
    agreed_px: np.ndarray  # (..., J, 2) the tool's image motion between them
    motion_misfits: np.ndarray  # (..., J) consecutive motion-test failures

    @classmethod
    def empty(cls, batch: tuple[int, ...], cameras: int) -> Views:
        s = (*batch, cameras)
        return cls(
            info=np.zeros((*s, 3, 3)),
            moments=np.zeros((*s, 3, 2)),
            noise_n=np.zeros(s),
            noise_mean=np.zeros((*s, 2)),
            noise_m2=np.zeros((*s, 2)),
            misfits=np.zeros(s, dtype=int),
            faulty=np.zeros(s, dtype=bool),
            reported_px2=np.full(s, np.nan),
            lag_xi=np.zeros((*s, 3)),
            lag_px=np.zeros((*s, 2)),
            agreed_xi=np.zeros((*s, 3)),
            agreed_px=np.zeros((*s, 2)),
            motion_misfits=np.zeros(s, dtype=int),
        )

    def projections(self) -> np.ndarray:
        """F_j (..., J, 2, 3); zero for a view that has not learnt enough motion to be determined."""
        return self._projections

    def learnt(self, min_eigenvalue: float = LEARNT_EIGENVALUE) -> np.ndarray:
        """Views whose projections are determined: moves spanning 3D, about a test move's worth each way."""
        if min_eigenvalue == LEARNT_EIGENVALUE:
            return self._learnt
        return positive_definite_above(self.info, min_eigenvalue)

    def update(self, **changes: np.ndarray) -> Views:
        """`dataclasses.replace`, keeping the cached fit (learnt, info^-1, F) when neither info
        nor moments change: the filter and the motion test read it again after each update."""
        new = replace(self, **changes)
        if not {"info", "moments"} & changes.keys():
            for name in ("_learnt", "_info_inverse", "_projections"):
                if name in self.__dict__:
                    new.__dict__[name] = self.__dict__[name]
        return new

    def info_inverse(self) -> np.ndarray:
        """info_j^-1 (..., J, 3, 3), identity where not learnt: F_j's error covariance per unit
        of image-motion noise."""
        return self._info_inverse

    # The fusion asks for these several times per iteration of the same (immutable) state.
    @cached_property
    def _learnt(self) -> np.ndarray:
        return positive_definite_above(self.info, LEARNT_EIGENVALUE)

    @cached_property
    def _info_inverse(self) -> np.ndarray:
        return inv(np.where(self._learnt[..., None, None], self.info, np.eye(3)))

    @cached_property
    def _projections(self) -> np.ndarray:
        Ft = self._info_inverse @ self.moments
        return np.where(self._learnt[..., None, None], np.swapaxes(Ft, -1, -2), 0.0)

    def usable(self, seen: np.ndarray) -> np.ndarray:
        """Views that enter the fusion now: seen, with determined projections, not declared faulty."""
        return seen & self.learnt() & ~self.faulty

    def learn_motion(
        self, coefficients: np.ndarray, image_motion: np.ndarray, seen: np.ndarray, forgetting: float
    ) -> Views:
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

    def observe_target(self, target_px: np.ndarray, seen: np.ndarray) -> Views:
        """Welford update of the (static) target's image position: its spread is the view's noise."""
        n = self.noise_n + seen
        delta = target_px - self.noise_mean
        mean = self.noise_mean + np.where(seen[..., None], delta / np.maximum(n, 1)[..., None], 0.0)
        m2 = self.noise_m2 + np.where(seen[..., None], delta * (target_px - mean), 0.0)
        return self.update(noise_n=n, noise_mean=mean, noise_m2=m2)

    def report_noise(self, variance_px2: np.ndarray) -> Views:
        """Take the sensors' own noise estimates where they give one (nan: keep the previous)."""
        return self.update(reported_px2=np.where(np.isnan(variance_px2), self.reported_px2, variance_px2))

    def position_variance(self, prior_px2: float, prior_weight: float, floor_px2: float) -> np.ndarray:
        """Per-view variance of one image position (px^2): the sensor's own figure where it gave
        one, else the target's measured spread shrunk towards a prior while data are few."""
        dof = np.maximum(self.noise_n - 1, 0)
        var = (prior_weight * prior_px2 + self.noise_m2.mean(axis=-1)) / (prior_weight + dof)
        var = np.where(np.isnan(self.reported_px2), var, self.reported_px2)
        return np.maximum(var, floor_px2)
