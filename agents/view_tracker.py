"""One camera's image tracking for a sensor unit: the target by the colour the scenario gives,
the tool found from its motion (reference frame against a frame after the robot moved) and then
tracked. Nothing here knows true positions or camera matrices: only pixels.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from agents.motion_detect import MotionDetectionError, detect_moving_object
from agents.tracking import BlobTracker, ColourSpec, Track, search_windows, validate_image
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
    """Centroid of every pixel of a colour in a window around the prediction: a thin, small
    marker (the rim around the hole) falls apart into pieces, each too small to track alone.
    quality is the pixel count against the first one; a sudden drop (occlusion) is LOST."""

    def __init__(self, spec: ColourSpec, window_px: int = 96, min_quality: float = 0.5,
                 min_pixels: int = 6) -> None:
        self.spec, self.window_px = spec, window_px
        self.min_quality, self.min_pixels = min_quality, min_pixels
        self.reference_px: float | None = None

    def update(self, image: np.ndarray, predicted: tuple[float, float] | None) -> Track:
        image = validate_image(image)
        predicted = predicted or self._locate(image)
        for x0, y0, x1, y1 in search_windows(image.shape, predicted, self.window_px):
            m = cv2.moments(filled_outline(self.spec.mask_bgr(image[y0:y1, x0:x1])), binaryImage=True)
            if m["m00"] >= self.min_pixels:
                break
        else:
            return Track.lost("no pixel of the target's colour")
        count = m["m00"]
        reference = self.reference_px or count
        quality = min(count, reference) / max(count, reference)
        if quality < self.min_quality:
            return Track.lost(f"target colour area ratio {quality:.2f} below {self.min_quality}")
        if self.reference_px is None:
            self.reference_px = count
        return Track((x0 + m["m10"] / count, y0 + m["m01"] / count), quality, "ok")

    def _locate(self, image: np.ndarray) -> tuple[float, float] | None:
        """Where the marker is in the whole frame: its pieces joined, the biggest group wins
        (stray pixels of the colour elsewhere stay out of the window)."""
        joined = cv2.dilate(self.spec.mask_bgr(image), np.ones((7, 7), np.uint8))
        count, _, stats, centroids = cv2.connectedComponentsWithStats(joined, connectivity=8)
        if count <= 1:
            return None
        best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        return float(centroids[best][0]), float(centroids[best][1])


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
        self._tool: BlobTracker | None = None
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
        tool = self._round_centre(image, self._tool.update(image, self._tool_at))
        if tool.ok:
            self._tool_at = tool.position_px
        return ViewTracks(tool, target)

    def _round_centre(self, image: np.ndarray, track: Track) -> Track:
        """A round tool's centre from its rim: the centroid of what is visible slides away from
        whatever hides part of it (the wrist above a ball, in a view from above)."""
        if not track.ok or self._tool is None or track.position_px is None:
            return track
        x, y = track.position_px
        h, w = image.shape[:2]
        half = self.window_px // 2
        x0, y0 = max(0, int(x) - half), max(0, int(y) - half)
        x1, y1 = min(w, int(x) + half + 1), min(h, int(y) + half + 1)
        circle = visible_circle(self._tool.spec.mask_bgr(image[y0:y1, x0:x1]))
        if circle is None:
            return track
        return replace(track, position_px=(x0 + circle[0], y0 + circle[1]))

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
        self._tool = BlobTracker(learnt.spec, window=self.window_px,
                                 expected_area_px=learnt.area_px)
        self._reference = None
        found = self._round_centre(image, Track(learnt.position_px, 1.0, "ok"))
        self._tool_at = found.position_px
        return found
