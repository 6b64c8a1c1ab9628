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
EDGE_BIAS_PER_PX = (0.060, 0.13)
"""(b0, b1) of the centre's repeating error, per axis: b0 edge_px^2 + b1 h^2 px, h the hidden
over the seen share of the rim. Blur leaves the outline's place uncertain by an amount that
depends on what lies beyond it (background, occluder, shading), unevenly round the rim; a short
arc turns what error its ends have into a shift of its centre, blurred or not. Fitted (maximum
likelihood of the mean of each view's frames; this form fits them better than
edge_px^2 (b0 + b1 h^2) with as many constants) once, with the edges refined
(`refine_on_edges`), over 28 rigs of 4 views drawn by `sim.rigs` (seeds 0-27, blur 0-2 px,
pixel noise 0-6 grey levels) with the ball at 3 poses, 4 frames each; the figures on the fitted
set and on 6 rigs held out are in `bench/bench_tracking_robust.py` (`--calibrate`)."""
DEFAULT_EDGE_PX = 2.0
"""The blur assumed where the ball is too small to read it: above every width measured there."""
ARC_BIN_PX = 2.0
"""The visible share counts arcs of this length that hold a rim point (an outline pixel steps
by 1 to 1.4 px along the arc)."""
ITERATIONS = 12
RAY_SPACING_PX = 1.0
"""Rays for the edge refinement, one per this much of the circumference."""
RAY_REACH_PX = 4.0
"""How far each ray reaches either side of the mask's circle: the mask's outline lies inside the
true edge by up to about 2.5 px at the blur a rig draws (half a pixel for the outline pixels'
centres, the rest the blur below the colour threshold)."""
RAY_STEP_PX = 0.25
SMOOTH_PX = 1.0
"""The Gaussian (1-sigma) the colour plane is smoothed with before the rays read it."""
MIN_FALL_SHARE = 0.3
"""A ray counts where its steepest fall is at least this share of the rays' median: weaker ones
cross background that looks like the ball."""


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


def colour_plane(bgr: np.ndarray) -> np.ndarray:
    """The ball's colour against the greys around it: Lab a* (float32), high on the red ball."""
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2Lab)[:, :, 1].astype(np.float32)


def edge_width_px(plane: np.ndarray, mask: np.ndarray) -> float | None:
    """The 1-sigma (px) of the blur across the ball's outline, read from the pixels: a step of
    contrast C blurred by a Gaussian of sigma s has its steepest slope C / (s sqrt(2 pi)). The
    ball's colour is measured on its `colour_plane`; None where the blob is too small to have an
    inside and an outside."""
    kernel = np.ones((3, 3), np.uint8)
    inside = cv2.erode(mask, kernel, iterations=2) > 0
    outside = (cv2.dilate(mask, kernel, iterations=4) > 0) & ~(cv2.dilate(mask, kernel, iterations=2) > 0)
    if inside.sum() < 4 or outside.sum() < 4:
        return None
    contrast = float(np.median(plane[inside]) - np.median(plane[outside]))
    gx, gy = cv2.Sobel(plane, cv2.CV_32F, 1, 0) / 8.0, cv2.Sobel(plane, cv2.CV_32F, 0, 1) / 8.0
    edge = mask.astype(bool) & ~(cv2.erode(mask, kernel) > 0)
    slope = float(np.percentile(np.hypot(gx, gy)[edge], 90))
    if contrast <= 0 or slope <= 0:
        return None
    return contrast / (slope * math.sqrt(2 * math.pi))


def fit_visible_circle(mask: np.ndarray, radius_hint: float | None = None) -> CircleFit | None:
    """The circle of a partly hidden ball from its mask (uint8), or None where its visible rim
    is too short or not round. `radius_hint` (px, from earlier frames) only seeds the fit."""
    return fit_outline(outline_points(mask), radius_hint)


def fit_outline(points: np.ndarray, radius_hint: float | None = None) -> CircleFit | None:
    """`fit_visible_circle` from the mask's `outline_points`."""
    if len(points) < MIN_RIM_POINTS:
        return None
    seed = _hull_points(points)
    if len(seed) < 3:
        return None
    a, b, r = _algebraic(seed)
    if radius_hint is not None and not 0.5 * radius_hint < r < 2.0 * radius_hint:
        a, b = points.mean(axis=0)
        r = radius_hint
    return _fit_points(points, a, b, r)


def refine_on_edges(fit: CircleFit, plane: np.ndarray, points: np.ndarray) -> CircleFit | None:
    """The circle fitted again to where the ball's outline really is: along each ray through a
    stretch of the rim the mask saw (its `outline_points`), the steepest fall of `plane` (the
    ball's `colour_plane`), to a sub-pixel by a parabola through its peak.

    A colour threshold cuts a blurred edge where the contrast falls below its level, and the
    contrast falls off round the ball with its shading: the shaded side's outline recedes, and
    the centre moves towards the lit side (0.5 px at 1.8 px blur). The steepest fall of a
    blurred step lies on the step whatever its height. Rays only cross rim the mask saw, so an
    occluder's edge stays out; None where too few rays find an edge (keep `fit` then)."""
    cx, cy = fit.centre
    rim = np.abs(np.hypot(points[:, 0] - cx, points[:, 1] - cy) - fit.radius) <= BAND_PX
    n_rays = max(MIN_RIM_POINTS, round(2 * np.pi * fit.radius / RAY_SPACING_PX))
    rays = np.unique(((np.arctan2(points[rim, 1] - cy, points[rim, 0] - cx) + np.pi)
                      / (2 * np.pi) * n_rays).astype(int) % n_rays)
    if len(rays) < MIN_RIM_POINTS:
        return None
    theta = (rays + 0.5) / n_rays * 2 * np.pi - np.pi
    t = np.arange(-RAY_REACH_PX, RAY_REACH_PX + RAY_STEP_PX / 2, RAY_STEP_PX)
    radius = fit.radius + t[None, :]
    xs = (cx + radius * np.cos(theta)[:, None]).astype(np.float32)
    ys = (cy + radius * np.sin(theta)[:, None]).astype(np.float32)
    # Smoothing a blurred step keeps its steepest fall in place and quiets the sensor's noise,
    # which a derivative would raise.
    smooth = cv2.GaussianBlur(plane, (0, 0), SMOOTH_PX)
    profile = cv2.remap(smooth, xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    fall = (profile[:, :-2] - profile[:, 2:]) / (2 * RAY_STEP_PX)  # central differences at t[1:-1]
    k = np.argmax(fall, axis=1)
    row = np.arange(len(k))
    peak = fall[row, k]
    ok = (k > 0) & (k < fall.shape[1] - 1) & (peak > MIN_FALL_SHARE * max(float(np.median(peak)), 1e-9))
    row, k = row[ok], k[ok]
    before, at, after = fall[row, k - 1], fall[row, k], fall[row, k + 1]
    curve = before - 2 * at + after
    shift = np.where(curve < 0, 0.5 * (before - after) / np.where(curve < 0, curve, -1.0), 0.0)
    edge = fit.radius + t[1:-1][k] + np.clip(shift, -0.5, 0.5) * RAY_STEP_PX
    found = np.c_[cx + edge * np.cos(theta[ok]), cy + edge * np.sin(theta[ok])]
    if len(found) < MIN_RIM_POINTS:
        return None
    return _fit_points(found, cx, cy, fit.radius)


def _fit_points(points: np.ndarray, a: float, b: float, r: float) -> CircleFit | None:
    """The one-sided fit from the seed circle (a, b, r) and what supports it, or None."""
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
    bias = b0 * edge * edge + b1 * hidden * hidden
    noise = FRAME_NOISE_SCALE * fit.fit_sigma_px
    return StatedError(math.hypot(bias, noise), bias)
