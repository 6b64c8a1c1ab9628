"""Pinhole models learnt from the robot's known motion (the paper's future work, section 5).

The parallel model (eq. 2) projects a goal offset with one image Jacobian. Perspective makes that
Jacobian change along the offset: about 4 % over the 87.5 mm from a hole to the point above it, seen
from 1.5 m, which is 3-4 mm of error. Every executed move is a known 3D displacement of the tool, so
a camera's 3x4 projection can be fitted to the tool's image positions (direct linear transform) and
the offset projected with it. Nothing here is calibrated beforehand: the model is learnt online, per
camera, from the task's own moves, and says how well it knows what it projects.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np

DLT_MIN_POINTS = 6
"""Points that determine a 3x4 projection's 11 parameters (two equations each): the fewest a fit
takes whatever it is asked for."""


@dataclass(frozen=True, eq=False)
class ProjectiveModel:
    """u ~ P [x; 1] for robot-frame points x (mm), P = U^-1 P_n T with P_n fitted to normalised
    data (`matrix` is P); `cov` is P_n's covariance (12 x 12, row-major), `rms_px` the
    reprojection error."""

    P_n: np.ndarray
    T: np.ndarray
    U: np.ndarray
    cov: np.ndarray
    rms_px: float
    samples: int

    @cached_property
    def matrix(self) -> np.ndarray:
        """P, scaled so its third row's direction part is a unit vector."""
        P = self._unscaled
        return P / np.linalg.norm(P[2, :3])

    def project(self, points_mm: np.ndarray) -> np.ndarray:
        return _project(self.matrix, points_mm)

    def difference_cov(self, a_mm: np.ndarray, b_mm: np.ndarray) -> np.ndarray:
        """Covariance (2 x 2, px^2) of the image of b minus the image of a, from the fit's."""
        P = self._unscaled
        return self._image_cov(_image_jacobian(P, b_mm) - _image_jacobian(P, a_mm))

    def point_cov(self, x_mm: np.ndarray) -> np.ndarray:
        """Covariance (2 x 2, px^2) of the image of the point x, from the fit's."""
        return self._image_cov(_image_jacobian(self._unscaled, x_mm))

    def point_jacobian(self, x_mm: np.ndarray) -> np.ndarray:
        """d(image)/dx (2 x 3, px per mm) at the point x."""
        P = self.matrix
        h = P[:, :3] @ np.asarray(x_mm, dtype=float) + P[:, 3]
        return (P[:2, :3] - np.outer(h[:2] / h[2], P[2, :3])) / h[2]

    @cached_property
    def _unscaled(self) -> np.ndarray:
        """P = U^-1 P_n T as the fit gives it (an image does not depend on P's scale)."""
        return np.linalg.solve(self.U, self.P_n @ self.T)

    @cached_property
    def _of_fit(self) -> np.ndarray:
        """d vec(P) / d vec(P_n) (12 x 12, row-major vec): P = U^-1 P_n T is linear in P_n."""
        return np.kron(np.linalg.inv(self.U), self.T.T)

    def _image_cov(self, jacobian_P: np.ndarray) -> np.ndarray:
        """Covariance of an image through the fit's parameter covariance, by its Jacobian in P
        (2 x 12, row-major) chained to P_n (first order, exact derivatives)."""
        J = jacobian_P @ self._of_fit
        return J @ self.cov @ J.T


def _image_jacobian(P: np.ndarray, x_mm: np.ndarray) -> np.ndarray:
    """d(image of x)/d vec(P) (2 x 12, row-major vec) for u = (h0, h1) / h2, h = P [x; 1]."""
    xh = np.append(np.asarray(x_mm, dtype=float), 1.0)
    h = P @ xh
    J = np.zeros((2, 12))
    J[0, 0:4] = xh / h[2]
    J[1, 4:8] = xh / h[2]
    J[:, 8:12] = -np.outer(h[:2] / h[2], xh) / h[2]
    return J


def _project(P: np.ndarray, points_mm: np.ndarray) -> np.ndarray:
    """Pixel positions (..., 2) of points (..., 3) under the 3x4 projection P."""
    x = np.asarray(points_mm, dtype=float)
    h = x @ P[:, :3].T + P[:, 3]
    return h[..., :2] / h[..., 2:3]


def _normaliser(points: np.ndarray) -> np.ndarray:
    """Similarity moving the points' centroid to 0 and their mean distance to sqrt(dim) (Hartley)."""
    dim = points.shape[1]
    centre = points.mean(axis=0)
    spread = np.mean(np.linalg.norm(points - centre, axis=1))
    s = np.sqrt(dim) / spread
    T = np.eye(dim + 1)
    T[:dim, :dim] *= s
    T[:dim, dim] = -s * centre
    return T


def fit_projective(
    points_mm: np.ndarray, pixels: np.ndarray, *, min_samples: int, min_spread_mm: float
) -> ProjectiveModel | None:
    """Normalised DLT of a 3x4 projection from N >= `min_samples` point/pixel pairs (and at least
    DLT_MIN_POINTS).

    None when there are fewer, the data are not finite, or the points' RMS spread in their
    thinnest direction is below `min_spread_mm` (nearly coplanar points leave the projection
    undetermined). The parameters' covariance is the algebraic residual's variance through the
    pseudo-inverse of the design matrix, on the unit sphere the solution is constrained to.
    """
    X = np.asarray(points_mm, dtype=float)
    u = np.asarray(pixels, dtype=float)
    if X.ndim != 2 or X.shape[1] != 3 or u.shape != (len(X), 2) or len(X) < max(min_samples, DLT_MIN_POINTS):
        return None
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(u))):
        return None
    if np.linalg.svd(X - X.mean(axis=0), compute_uv=False)[-1] / np.sqrt(len(X)) < min_spread_mm:
        return None
    if np.ptp(u, axis=0).max() <= 0:
        return None
    T, U = _normaliser(X), _normaliser(u)
    Xh = np.c_[X, np.ones(len(X))] @ T.T
    uh = np.c_[u, np.ones(len(u))] @ U.T
    zero = np.zeros_like(Xh)
    A = np.concatenate([np.c_[Xh, zero, -uh[:, :1] * Xh], np.c_[zero, Xh, -uh[:, 1:2] * Xh]])
    _, s, Vt = np.linalg.svd(A, full_matrices=False)
    p = Vt[-1]
    if s[-2] <= 1e-9 * s[0]:
        return None  # more than one solution: the points do not determine the projection
    residual_var = float(np.sum((A @ p) ** 2)) / (len(A) - 11)
    cov = residual_var * (Vt[:-1].T / s[:-1] ** 2) @ Vt[:-1]
    model = ProjectiveModel(P_n=p.reshape(3, 4), T=T, U=U, cov=cov, rms_px=0.0, samples=len(X))
    depth = np.c_[X, np.ones(len(X))] @ model.matrix[2]
    if np.any(depth == 0) or np.any(np.sign(depth) != np.sign(depth[0])):
        return None  # some sample would lie on or behind the fitted camera's focal plane
    rms = float(np.sqrt(np.mean(np.sum((model.project(X) - u) ** 2, axis=1))))
    return replace(model, rms_px=rms)


def triangulate(models: list[ProjectiveModel], pixels: np.ndarray) -> np.ndarray:
    """The robot-frame point (mm) whose images best match `pixels` (K x 2), K >= 2 models (linear
    least squares; each model is scaled so its rows weigh a pixel alike at similar depths)."""
    if len(models) < 2:
        raise ValueError("triangulation needs two views")
    rows, rhs = [], []
    for m, (a, b) in zip(models, np.asarray(pixels, dtype=float), strict=True):
        P = m.matrix
        for r in (a * P[2] - P[0], b * P[2] - P[1]):
            rows.append(r[:3])
            rhs.append(-r[3])
    x, *_ = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)
    return x


@dataclass(frozen=True)
class Located:
    """A point placed by several fitted views: where, how well (3 x 3 covariance, mm^2), and the
    weighted residual's chi-square (2K - 3 degrees of freedom) that tests the views' agreement."""

    point_mm: np.ndarray
    cov_mm2: np.ndarray
    chi2: float
    dof: int
    fit_cov_mm2: np.ndarray
    """The part of `cov_mm2` that comes from the fits' own image covariances, not from the
    pixels': an error the pixels share with any other use of them is not the fits' to answer for."""


def locate(
    models: list[ProjectiveModel], pixels: np.ndarray, pixel_cov: np.ndarray, *, iterations: int = 10
) -> Located:
    """The robot-frame point whose images best match `pixels` (K x 2), each known with covariance
    `pixel_cov` (K x 2 x 2) and each fit with its own (the fit's image covariance at the point):
    weighted least squares by Gauss-Newton from the linear triangulation. Its covariance is the
    inverse of the summed information, so a point the fits only reach by extrapolation is stated
    to be known that much worse."""
    x = triangulate(models, pixels)
    for _ in range(iterations):
        A, b, chi2, from_fits = np.zeros((3, 3)), np.zeros(3), 0.0, np.zeros((3, 3))
        for m, u, c in zip(models, np.asarray(pixels, dtype=float), pixel_cov, strict=True):
            J = m.point_jacobian(x)
            fit_cov = m.point_cov(x)
            W = np.linalg.inv(fit_cov + c)
            r = u - m.project(x)
            A, b, chi2 = A + J.T @ W @ J, b + J.T @ W @ r, chi2 + float(r @ W @ r)
            from_fits += J.T @ W @ fit_cov @ W @ J
        step = np.linalg.solve(A, b)
        x = x + step
        if np.linalg.norm(step) < 1e-6:
            break
    cov = np.linalg.inv(A)
    # The estimator is linear in the pixels' and the fits' image errors: its covariance splits
    # into their sandwiches, which sum to inv(A).
    return Located(point_mm=x, cov_mm2=cov, chi2=chi2, dof=2 * len(models) - 3,
                   fit_cov_mm2=cov @ from_fits @ cov)
