"""One camera's image tracking for a sensor unit: the target by the colour the scenario gives,
the tool found from its motion (reference frame against a frame after the robot moved) and then
tracked. Nothing here knows true positions or camera matrices: only pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from agents.motion_detect import MotionDetectionError, detect_moving_object
from agents.tracking import BallTracker, ColourSpec, Track, search_windows, validate_image
from netfusion.scenario import HsvRange


def colour_spec(colour: HsvRange) -> ColourSpec:
    return ColourSpec(hue_lo=colour.hue_lo, hue_hi=colour.hue_hi, sat_lo=colour.sat_lo,
                      val_lo=colour.val_lo)


def visible_circle(mask: np.ndarray, max_rms_px: float = 0.7) -> tuple[float, float, float] | None:
    """Centre and radius (px) of the biggest blob of a mask read as a disc that something in
    front may cut: the occluder's edge bites into the disc, so only outline points on the blob's
    convex hull are the disc's own rim. None when those points are no circle (a blob that is not
    round, or too little of its rim visible)."""
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    outline = max(contours, key=cv2.contourArea).reshape(-1, 2).astype(np.float64)
    if len(outline) < MIN_RIM_POINTS:
        return None
    hull = cv2.convexHull(outline.astype(np.float32))
    inside = np.array([cv2.pointPolygonTest(hull, (float(x), float(y)), True) for x, y in outline])
    on_hull = outline[inside < HULL_TOLERANCE_PX]
    rim = on_hull
    for _ in range(3):  # drop the occluder's corners, which the hull still touches
        if len(rim) < MIN_RIM_POINTS:
            return None
        cx, cy, r = _fit_circle(rim)
        residual = np.hypot(rim[:, 0] - cx, rim[:, 1] - cy) - r
        rim = rim[np.abs(residual) < 1.0]
    if len(rim) < max(MIN_RIM_POINTS, ROUND_SHARE * len(on_hull)) or _arc_span(rim, cx, cy) < np.pi:
        return None  # a corner-cut blob: too few of its hull points lie on one circle
    residual = np.hypot(rim[:, 0] - cx, rim[:, 1] - cy) - r
    if float(np.sqrt(np.mean(residual**2))) > max_rms_px:
        return None
    return float(cx), float(cy), float(r)


MIN_RIM_POINTS = 12
HULL_TOLERANCE_PX = 0.75  # a pixelated arc lies within about half a pixel of its hull
ROUND_SHARE = 0.55  # of the hull's outline points, the share a round blob keeps on its circle


def _fit_circle(points: np.ndarray) -> tuple[float, float, float]:
    """Algebraic least-squares circle (x - a)^2 + (y - b)^2 = r^2 through N x 2 points."""
    x, y = points[:, 0], points[:, 1]
    design = np.c_[2 * x, 2 * y, np.ones(len(x))]
    (a, b, c), *_ = np.linalg.lstsq(design, x**2 + y**2, rcond=None)
    return float(a), float(b), float(np.sqrt(max(c + a * a + b * b, 0.0)))


def _arc_span(points: np.ndarray, cx: float, cy: float) -> float:
    """The angle (rad) the points cover around a centre: 2 pi less the widest gap."""
    angles = np.sort(np.arctan2(points[:, 1] - cy, points[:, 0] - cx))
    gaps = np.diff(np.r_[angles, angles[0] + 2 * np.pi])
    return float(2 * np.pi - gaps.max())


def filled_outline(mask: np.ndarray) -> np.ndarray:
    """The mask with its pieces joined and every outer outline filled: a ring's centroid is
    then its outer edge's, whatever of its inner wall shows through the opening (which slides
    the plain centroid away from the camera)."""
    joined = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    contours, _ = cv2.findContours(joined, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    filled = np.zeros_like(mask)
    cv2.drawContours(filled, contours, -1, 255, cv2.FILLED)
    return filled


class ColourCentroid:
    """A small marker of a colour (the rim around the hole) in a window around the prediction.

    Found by its contrast along its hue (`marker_contrast`): blur and distance mix the thin rim
    with the cube around it, so that few or none of its pixels pass the colour box, and the
    centroid of the few that do is off by pixels (3.6 px at 1 px blur, 2 m away, measured). Where
    no contrast stands out, the centroid of every pixel in the colour box (filled outline), as a
    thin marker falls apart into pieces too small to track alone. quality is the contrast mass
    (or pixel count) against the first one; a sudden drop (occlusion) is LOST."""

    def __init__(self, spec: ColourSpec, window_px: int = 96, min_quality: float = 0.5,
                 min_pixels: int = 6) -> None:
        self.spec, self.window_px = spec, window_px
        self.min_quality, self.min_pixels = min_quality, min_pixels
        self.reference_px: float | None = None
        self.reference_contrast: float | None = None
        self._direction = hue_direction(spec)

    def update(self, image: np.ndarray, predicted: tuple[float, float] | None) -> Track:
        image = validate_image(image)
        predicted = predicted or self._locate(image)
        by_contrast = self._by_contrast(image, predicted)
        if by_contrast.ok or "ratio" in by_contrast.reason:
            return by_contrast
        for x0, y0, x1, y1 in search_windows(image.shape, predicted, self.window_px):
            m = cv2.moments(filled_outline(self.spec.mask_bgr(image[y0:y1, x0:x1])), binaryImage=True)
            if m["m00"] >= self.min_pixels:
                break
        else:
            return Track.lost("no pixel of the target's colour")
        count = m["m00"]
        quality = self._against_first("reference_px", count)
        if quality < self.min_quality:
            return Track.lost(f"target colour area ratio {quality:.2f} below {self.min_quality}")
        return Track((x0 + m["m10"] / count, y0 + m["m01"] / count), quality, "ok")

    def _by_contrast(self, image: np.ndarray, predicted: tuple[float, float] | None) -> Track:
        for x0, y0, x1, y1 in search_windows(image.shape, predicted, self.window_px):
            found = marker_contrast(image[y0:y1, x0:x1], self._direction)
            if found is not None:
                break
        else:
            return Track.lost("no contrast of the target's colour")
        (cx, cy), mass = found
        quality = self._against_first("reference_contrast", mass)
        if quality < self.min_quality:
            return Track.lost(f"target contrast ratio {quality:.2f} below {self.min_quality}")
        return Track((x0 + cx, y0 + cy), quality, "ok")

    def _against_first(self, name: str, amount: float) -> float:
        """amount against the first one kept under `name`, as a ratio in (0, 1]; the first
        acceptable amount becomes the reference."""
        reference = getattr(self, name) or amount
        quality = min(amount, reference) / max(amount, reference)
        if getattr(self, name) is None and quality >= self.min_quality:
            setattr(self, name, amount)
        return quality

    def _locate(self, image: np.ndarray) -> tuple[float, float] | None:
        """Where the marker is in the whole frame: its pieces joined, the biggest group wins
        (stray pixels of the colour elsewhere stay out of the window)."""
        joined = cv2.dilate(self.spec.mask_bgr(image), np.ones((7, 7), np.uint8))
        count, _, stats, centroids = cv2.connectedComponentsWithStats(joined, connectivity=8)
        if count <= 1:
            return None
        best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        return float(centroids[best][0]), float(centroids[best][1])


CONTRAST_SE_PX = 25
"""The top-hat's square (separable, so cheap): wider than the blurred marker (the rim with its
hole, 8 to 24 px in the views a rig draws), narrower than the big regions around it (the cube's
top, the table)."""
MIN_CONTRAST = 25.0
"""Least top-hat peak (grey levels along the marker's hue) that is a marker, not sensor noise."""


def hue_direction(spec: ColourSpec) -> np.ndarray:
    """The unit BGR direction of the spec's middle hue at full saturation, less its grey part."""
    lo, hi = spec.hue_lo, spec.hue_hi + (180 if spec.hue_hi < spec.hue_lo else 0)
    hue = round((lo + hi) / 2) % 180
    bgr = cv2.cvtColor(np.uint8([[[hue, 255, 255]]]), cv2.COLOR_HSV2BGR)[0, 0].astype(np.float64)
    chroma = bgr - bgr.mean()
    return chroma / np.linalg.norm(chroma)


def marker_contrast(window: np.ndarray, direction: np.ndarray) -> tuple[tuple[float, float], float] | None:
    """Centre (px in the window) and mass of a small marker of the hue `direction` that blur has
    mixed with its surroundings, or None.

    Each pixel's chroma along the hue less its chroma off the hue (so that another vivid colour,
    the red tool, scores low), and the white top-hat of that: what stands above its surroundings
    in a structure smaller than CONTRAST_SE_PX. The weighted centroid of the top-hat's half-peak
    blob around its maximum: blur spreads the marker's colour but keeps its centroid."""
    bgr = window.astype(np.float32)
    chroma = bgr - bgr.mean(axis=2, keepdims=True)
    along = chroma @ direction.astype(np.float32)
    off = np.sqrt(np.maximum((chroma * chroma).sum(axis=2) - along * along, 0.0))
    score = along - off
    square = np.ones((CONTRAST_SE_PX, CONTRAST_SE_PX), np.uint8)
    top = score - cv2.morphologyEx(score, cv2.MORPH_OPEN, square)
    peak = float(top.max())
    if peak < MIN_CONTRAST:
        return None
    strong = (top > 0.5 * peak).astype(np.uint8)
    _, labels = cv2.connectedComponents(strong, connectivity=8)
    blob = labels == labels[np.unravel_index(int(np.argmax(top)), top.shape)]
    weights = np.where(blob, top, 0.0).astype(np.float32)
    m = cv2.moments(weights)
    if m["m00"] <= 0:
        return None
    return (m["m10"] / m["m00"], m["m01"] / m["m00"]), float(m["m00"])


@dataclass(frozen=True)
class ViewTracks:
    """One frame's tracks; `tool` is None while the tool has not been found."""

    tool: Track | None
    target: Track


class ViewTracker:
    """Tracks target and tool in successive frames of one camera (not thread-safe)."""

    def __init__(self, target_colour: ColourSpec, window_px: int = 96) -> None:
        self.target_colour = target_colour
        self.window_px = window_px
        self._target = ColourCentroid(target_colour, window_px)
        self._tool: BallTracker | None = None
        self._reference: np.ndarray | None = None
        self._target_at: tuple[float, float] | None = None
        self._tool_at: tuple[float, float] | None = None
        self.search_reason = "no frame yet"

    @property
    def tool_known(self) -> bool:
        return self._tool is not None

    def update(self, image: np.ndarray) -> ViewTracks:
        """Track in one BGR frame (raises ImageInputError for an unusable image)."""
        target = self._target.update(image, self._target_at)
        self._target_at = target.position_px if target.ok else None
        if self._tool is None:
            return ViewTracks(self._discover(image), target)
        tool = self._tool.update(image, self._tool_at)
        if tool.ok:
            self._tool_at = tool.position_px
        return ViewTracks(tool, target)

    def _discover(self, image: np.ndarray) -> Track | None:
        """Compare with the reference frame; learn the tool's appearance once it has moved."""
        if self._reference is None:
            self._reference = image.copy()
            self.search_reason = "waiting for the tool to move"
            return None
        try:
            learnt = detect_moving_object(self._reference, image, exclude=self.target_colour)
        except MotionDetectionError as e:
            self.search_reason = str(e)
            return None
        self._tool = BallTracker(learnt.spec, window=self.window_px)
        self._reference = None
        found = self._tool.update(image, learnt.position_px)
        self._tool_at = found.position_px if found.ok else learnt.position_px
        return found
