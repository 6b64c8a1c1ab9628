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
FRAME_NOISE_SCALE = 1.6
"""A still ball's centre varies from frame to frame (pixel noise moves its outline) by this
times the least-squares 1-sigma of independent rim points (`CircleFit.fit_sigma_px`): the RMS
ratio over the views of the fitted set below. Neighbouring outline points share their error."""
EDGE_BIAS_PER_PX = (0.12, 0.14)
"""(b0, b1) of the centre's repeating error, per axis: edge_px^2 (b0 + b1 h^2) px, h the hidden
over the seen share of the rim. Blur moves where the outline crosses the colour threshold by an
amount that depends on what lies beyond it (background, occluder, shading), unevenly round the
rim; a short arc turns more of that into a shift of its centre. Fitted (maximum likelihood of
the mean of each view's frames) once, over 14 rigs of 4 views drawn by `sim.rigs` (seeds
0-13, blur 0-2 px, pixel noise 0-6 grey levels) with the ball at 3 poses, 4 frames each: 412
tracked frames in 103 views (`bench/bench_tracking_robust.py --calibrate`): 2D NEES 1.48 per
frame (99.7th percentile of error / sigma per axis 2.99), 2.08 for a view's mean of 4 frames;
on 6 rigs held out, 1.37 and 1.84."""
DEFAULT_EDGE_PX = 2.0
"""The blur assumed where the ball is too small to read it: above every width measured there."""
ARC_BIN_PX = 2.0
"""The visible share counts arcs of this length that hold a rim point (an outline pixel steps
by 1 to 1.4 px along the arc)."""
ITERATIONS = 12


@dataclass(frozen=True)
class CircleFit:
    """A circle (px) and what supports it: the share of its circumference seen as rim, the
    rim points' RMS distance from it, and what the centre's error follows."""

    centre: tuple[float, float]
    radius: float
    visible_share: float
    rms_px: float
    rim_points: int
    fit_sigma_px: float = 0.0
    """The centre's 1-sigma per axis were the rim points' errors independent (least squares)."""
    dilution: float = 0.0
    """The centre's 1-sigma per axis for an error of 1 px shared by every rim point in a way the
    radius cannot take up: sqrt(2) for a whole rim, growing fast as the seen arc shrinks."""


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


def edge_width_px(bgr: np.ndarray, mask: np.ndarray) -> float | None:
    """The 1-sigma (px) of the blur across the ball's outline, read from the pixels: a step of
    contrast C blurred by a Gaussian of sigma s has its steepest slope C / (s sqrt(2 pi)). The
    ball's colour is measured along Lab a* (red against the greys around it); None where the
    blob is too small to have an inside and an outside."""
    a = cv2.cvtColor(bgr, cv2.COLOR_BGR2Lab)[:, :, 1].astype(np.float32)
    kernel = np.ones((3, 3), np.uint8)
    inside = cv2.erode(mask, kernel, iterations=2) > 0
    outside = (cv2.dilate(mask, kernel, iterations=4) > 0) & ~(cv2.dilate(mask, kernel, iterations=2) > 0)
    if inside.sum() < 4 or outside.sum() < 4:
        return None
    contrast = float(np.median(a[inside]) - np.median(a[outside]))
    gx, gy = cv2.Sobel(a, cv2.CV_32F, 1, 0) / 8.0, cv2.Sobel(a, cv2.CV_32F, 0, 1) / 8.0
    edge = mask.astype(bool) & ~(cv2.erode(mask, kernel) > 0)
    slope = float(np.percentile(np.hypot(gx, gy)[edge], 90))
    if contrast <= 0 or slope <= 0:
        return None
    return contrast / (slope * math.sqrt(2 * math.pi))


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
    unit = np.linalg.inv(info)
    independent = unit * max(rms, POINT_SIGMA_PX) ** 2
    return CircleFit(
        centre=(float(a), float(b)),
        radius=float(r),
        visible_share=len(bins) / n_bins,
        rms_px=rms,
        rim_points=int(rim.sum()),
        fit_sigma_px=float(np.sqrt((independent[0, 0] + independent[1, 1]) / 2.0)),
        dilution=float(np.sqrt(rim.sum() * (unit[0, 0] + unit[1, 1]) / 2.0)),
    )


@dataclass(frozen=True)
class StatedError:
    """A centre's stated 1-sigma per axis in one frame (px) and the part of it that repeats in
    every frame while the ball stands still."""

    sigma_px: float
    bias_px: float


def stated_error(fit: CircleFit, edge_px: float | None) -> StatedError:
    """The centre's error in one frame: its repeating part from the blur and the share of the rim
    hidden (EDGE_BIAS_PER_PX), its frame noise from the fit (FRAME_NOISE_SCALE)."""
    edge = DEFAULT_EDGE_PX if edge_px is None else edge_px
    hidden = (1.0 - fit.visible_share) / max(fit.visible_share, 1e-3)
    b0, b1 = EDGE_BIAS_PER_PX
    bias = edge * edge * (b0 + b1 * hidden * hidden)
    noise = FRAME_NOISE_SCALE * fit.fit_sigma_px
    return StatedError(math.hypot(bias, noise), bias)
