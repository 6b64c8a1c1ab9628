"""The image of a ball that something in front may partly hide: a circle fitted to the part of
its outline that borders the background, with the covariance of its centre.

Whatever hides part of the ball (the wrist above it, the peg below it, an object in front) only
removes pixels: the visible blob lies inside the ball's true image circle, the outline points
where the ball meets the background lie on that circle, and the points where it meets the
occluder lie inside it. So the fit is one-sided: a point outside the circle counts in full, a
point well inside it counts for nothing. Nothing about the occluder (its colour, its shape, its
side) is assumed, and nothing is tuned per scene.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

BAND_PX = 1.0
"""Outline points within this of the circle are its rim; farther inside they are the occluder's
edge. A digitised edge lies within about half a pixel of the true one; blur and JPEG add a bit."""
MIN_RIM_POINTS = 8
MIN_SPAN_RAD = math.radians(100.0)
"""Less rim than this arc leaves the centre undetermined along the arc's axis: no fit."""
MAX_RMS_PX = 0.8
POINT_SIGMA_PX = 0.35
"""Least 1-sigma of one outline point about the true edge: the pixel grid's quantisation."""
CORRELATED_POINTS = 3.0
"""Neighbouring outline points share their quantisation error over about this many pixels, so
the fit's covariance from N points is that of N / CORRELATED_POINTS independent ones."""
ARC_BIN_PX = 2.0
"""The visible share counts arcs of this length that hold a rim point (an outline pixel steps
by 1 to 1.4 px along the arc)."""
ITERATIONS = 12


@dataclass(frozen=True)
class CircleFit:
    """A circle (px) and what supports it: the share of its circumference seen as rim, the
    rim points' RMS distance from it, and the 1-sigma of its centre per axis (px)."""

    centre: tuple[float, float]
    radius: float
    visible_share: float
    rms_px: float
    sigma_px: float
    rim_points: int


def outline_points(mask: np.ndarray, near: float = 1.5) -> np.ndarray:
    """Outline pixels (N x 2, x y) of the biggest blob of a mask and of the pieces of it that an
    occluder cut off (blobs within `near` of its size of it): the peg splits a thin crescent."""
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return np.zeros((0, 2))
    areas = np.array([cv2.contourArea(c) + len(c) for c in contours])
    biggest = contours[int(np.argmax(areas))].reshape(-1, 2).astype(np.float64)
    centre = biggest.mean(axis=0)
    size = float(np.ptp(biggest, axis=0).max()) + 1.0
    pieces = [c.reshape(-1, 2).astype(np.float64) for c, a in zip(contours, areas, strict=True)
              if a >= 0.1 * areas.max()]
    kept = [p for p in pieces if np.min(np.hypot(*(p - centre).T)) <= near * size]
    return np.vstack(kept)


def _algebraic(points: np.ndarray) -> tuple[float, float, float]:
    """Least-squares circle (x - a)^2 + (y - b)^2 = r^2 through N x 2 points (Kasa)."""
    x, y = points[:, 0], points[:, 1]
    design = np.c_[2 * x, 2 * y, np.ones(len(x))]
    (a, b, c), *_ = np.linalg.lstsq(design, x**2 + y**2, rcond=None)
    return float(a), float(b), float(np.sqrt(max(c + a * a + b * b, 0.0)))


def _hull_points(points: np.ndarray) -> np.ndarray:
    """The corners of the outline's convex hull: the rim and at most the occluder's corners."""
    return cv2.convexHull(points.astype(np.float32)).reshape(-1, 2).astype(np.float64)


def _span(angles: np.ndarray) -> float:
    """The angle the points cover around the centre: 2 pi less the widest gap."""
    a = np.sort(angles)
    gaps = np.diff(np.r_[a, a[0] + 2 * np.pi])
    return float(2 * np.pi - gaps.max())


def fit_visible_circle(mask: np.ndarray, radius_hint: float | None = None) -> CircleFit | None:
    """The circle of a partly hidden ball from its mask (uint8), or None where its visible rim
    is too short or not round. `radius_hint` (px, from earlier frames) only seeds the fit."""
    points = outline_points(mask)
    if len(points) < MIN_RIM_POINTS:
        return None
    seed = _hull_points(points)
    if len(seed) < 3:
        return None
    a, b, r = _algebraic(seed)
    if radius_hint is not None and not 0.5 * radius_hint < r < 2.0 * radius_hint:
        a, b = points.mean(axis=0)
        r = radius_hint
    for _ in range(ITERATIONS):
        dx, dy = points[:, 0] - a, points[:, 1] - b
        dist = np.maximum(np.hypot(dx, dy), 1e-9)
        residual = dist - r
        # One-sided: the rim and anything outside count; the occluder's edge, inside, does not.
        use = residual > -BAND_PX
        if use.sum() < MIN_RIM_POINTS:
            return None
        J = np.c_[-dx[use] / dist[use], -dy[use] / dist[use], -np.ones(int(use.sum()))]
        try:
            step = np.linalg.solve(J.T @ J, -J.T @ residual[use])
        except np.linalg.LinAlgError:
            return None
        a, b, r = a + step[0], b + step[1], r + step[2]
        if not (np.all(np.isfinite((a, b, r))) and r > 1.0):
            return None
        if float(np.abs(step).max()) < 1e-4:
            break
    dx, dy = points[:, 0] - a, points[:, 1] - b
    dist = np.hypot(dx, dy)
    residual = dist - r
    rim = np.abs(residual) <= BAND_PX
    if rim.sum() < MIN_RIM_POINTS or np.any(residual > 2 * BAND_PX):
        return None  # some of the blob lies outside every circle that fits its rim: not round
    angles = np.arctan2(dy[rim], dx[rim])
    if _span(angles) < MIN_SPAN_RAD:
        return None
    rms = float(np.sqrt(np.mean(residual[rim] ** 2)))
    if rms > MAX_RMS_PX:
        return None
    n_bins = max(8, int(2 * np.pi * r / ARC_BIN_PX))
    bins = np.unique(((angles + np.pi) / (2 * np.pi) * n_bins).astype(int) % n_bins)
    J = np.c_[-dx[rim] / dist[rim], -dy[rim] / dist[rim], -np.ones(int(rim.sum()))]
    info = J.T @ J
    if np.linalg.cond(info) > 1e8:
        return None
    cov = np.linalg.inv(info) * max(rms, POINT_SIGMA_PX) ** 2 * CORRELATED_POINTS
    return CircleFit(
        centre=(float(a), float(b)),
        radius=float(r),
        visible_share=len(bins) / n_bins,
        rms_px=rms,
        sigma_px=float(np.sqrt((cov[0, 0] + cov[1, 1]) / 2.0)),
        rim_points=int(rim.sum()),
    )
