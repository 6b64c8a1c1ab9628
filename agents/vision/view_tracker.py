"""One camera's image tracking for a sensor unit: the target by the colour the scenario gives,
the tool found from its motion (reference frame against a frame after the robot moved) and then
tracked. Nothing here knows true positions or camera matrices: only pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from agents.vision.motion_detect import MotionDetectionError, detect_moving_object
from agents.vision.tracking import (
    BallTracker,
    ColourSpec,
    Track,
    TrackCode,
    edge_flags,
    search_windows,
    validate_image,
)
from sim.scenario import HsvRange, MarkerSpec, TrackingSpec


def colour_spec(colour: HsvRange) -> ColourSpec:
    return ColourSpec(hue_lo=colour.hue_lo, hue_hi=colour.hue_hi, sat_lo=colour.sat_lo,
                      val_lo=colour.val_lo)


def filled_outline(mask: np.ndarray) -> np.ndarray:
    """The mask with its pieces joined and every outer outline filled: a ring's centroid is
    then its outer edge's, whatever of its inner wall shows through the opening (which slides
    the plain centroid away from the camera)."""
    joined = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    contours, _ = cv2.findContours(joined, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    filled = np.zeros_like(mask)
    cv2.drawContours(filled, contours, -1, 255, cv2.FILLED)
    return filled


MARKER_BIAS = (0.25, 0.30)
"""(t0, t1) of the marker centre's repeating error, per axis: t0 + t1 (1 - quality) r px, r the
radius of a disc of the marker's area and quality its contrast mass against the first: what
hides part of the rim (the arm passing over it) moves the centre by up to its size. Fitted
(maximum likelihood of single frames) over the rigs that fitted the ball's
(`agents.vision.circle_fit.EDGE_BIAS_PER_PX`, bench FIT_SEEDS), with the centre refined along
its unforeshortened axis (`edge_centre`): 1344 tracked frames in 336 views; 2D NEES 1.99 per
frame (99.7th percentile of error / sigma per axis 4.00: heavier tails than a Gaussian's, from
views that see the rim obliquely through blur), 2.22 for a view's mean; on the 6 rigs held out
2.69 and 3.16 (99.7th percentile 6.40 per frame)."""
MARKER_FRAME_NOISE_PX = 0.15
"""The marker centre's frame-to-frame 1-sigma per axis: measured 0.06 RMS, 0.16 at the 99th
percentile of views, over that set; the sensor unit takes its own spread where it is larger."""


def marker_track(centre: tuple[float, float], quality: float, area_px: float) -> Track:
    """A marker's track with its stated error (MARKER_BIAS, MARKER_FRAME_NOISE_PX)."""
    t0, t1 = MARKER_BIAS
    bias = t0 + t1 * (1.0 - quality) * math.sqrt(area_px / math.pi)
    return Track(centre, quality, "ok", noise_px=math.hypot(bias, MARKER_FRAME_NOISE_PX), bias_px=bias)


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
        self.last_marker: Marker | None = None
        """The marker behind the last track by contrast."""

    def update(self, image: np.ndarray, predicted: tuple[float, float] | None) -> Track:
        image = validate_image(image)
        predicted = predicted or self._locate(image)
        by_contrast = self._by_contrast(image, predicted)
        if by_contrast.code in (TrackCode.OK, TrackCode.QUALITY_DROP):
            return by_contrast
        for x0, y0, x1, y1 in search_windows(image.shape, predicted, self.window_px):
            m = cv2.moments(filled_outline(self.spec.mask_bgr(image[y0:y1, x0:x1])), binaryImage=True)
            if m["m00"] >= self.min_pixels:
                break
        else:
            return Track.lost(TrackCode.NO_COLOUR, "no pixel of the target's colour")
        count = m["m00"]
        quality = self._against_first("reference_px", count)
        if quality < self.min_quality:
            return Track.lost(TrackCode.QUALITY_DROP,
                              f"target colour area ratio {quality:.2f} below {self.min_quality}")
        return marker_track((x0 + m["m10"] / count, y0 + m["m01"] / count), quality, count)

    def _by_contrast(self, image: np.ndarray, predicted: tuple[float, float] | None) -> Track:
        self.last_marker = None
        for x0, y0, x1, y1 in search_windows(image.shape, predicted, self.window_px):
            found = marker_contrast(image[y0:y1, x0:x1], self._direction)
            if found is None:
                continue
            at_image, at_window = edge_flags(found.bbox, (x0, y0, x1, y1), image.shape)
            if at_image:  # part of it is cut off, or it is the frame's own edge: no centre
                return Track.lost(TrackCode.AT_IMAGE_BORDER, "the target's marker touches the image border")
            if not at_window:
                break
        else:
            return Track.lost(TrackCode.NO_CONTRAST, "no contrast of the target's colour")
        self.last_marker = found
        (cx, cy), mass = found.centre, found.mass
        quality = self._against_first("reference_contrast", mass)
        if quality < self.min_quality:
            return Track.lost(TrackCode.QUALITY_DROP,
                              f"target contrast ratio {quality:.2f} below {self.min_quality}")
        return marker_track((x0 + cx, y0 + cy), quality, found.area_px)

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
PIECE_PEAK = 0.6
"""A piece of the marker's half-peak blob counts where its own peak is at least this of the
marker's: a rim broken by blur has pieces of about its brightness; the cube's edges are dimmer."""
MIN_CONTRAST = 25.0
"""Least top-hat peak (grey levels along the marker's hue) that is a marker, not sensor noise."""


def hue_direction(spec: ColourSpec) -> np.ndarray:
    """The unit BGR direction of the spec's middle hue at full saturation, less its grey part."""
    lo, hi = spec.hue_lo, spec.hue_hi + (180 if spec.hue_hi < spec.hue_lo else 0)
    hue = round((lo + hi) / 2) % 180
    bgr = cv2.cvtColor(np.uint8([[[hue, 255, 255]]]), cv2.COLOR_HSV2BGR)[0, 0].astype(np.float64)
    chroma = bgr - bgr.mean()
    return chroma / np.linalg.norm(chroma)


@dataclass(frozen=True)
class Marker:
    """A marker found by its contrast: centre (px in its window), top-hat mass, and the pixels
    of its half-peak blob."""

    centre: tuple[float, float]
    mass: float
    area_px: int
    bbox: tuple[int, int, int, int]
    """x0, y0, x1, y1 (x1 and y1 exclusive) of the blob in its window."""


def marker_contrast(window: np.ndarray, direction: np.ndarray) -> Marker | None:
    """Centre (px in the window) and mass of a small marker of the hue `direction` that blur has
    mixed with its surroundings, or None.

    Each pixel's chroma along the hue less its chroma off the hue (so that another vivid colour,
    the red tool, scores low), and the white top-hat of that: what stands above its surroundings
    in a structure smaller than CONTRAST_SE_PX. The centroid of the filled outer outline of the
    top-hat's half-peak blob around its maximum (`filled_outline`): blur spreads the marker's
    colour but keeps its centre. That centre is then refined by the marker's outer edge
    (`edge_centre`), along the outline's longer axis and, where the outline is near round, along
    the shorter one too (`refinement`). Its mass is the top-hat's sum over the blob."""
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
    # Blur and shading break the rim into pieces: keep every bright piece (its own peak at least
    # PIECE_PEAK of the marker's) that reaches into the marker-sized square around the peak, not
    # only the brightest (one piece alone was off by up to 3.7 px, half the rim, in drawn rigs).
    py, px = np.unravel_index(int(np.argmax(top)), top.shape)
    half = CONTRAST_SE_PX // 2
    near = np.unique(labels[max(0, py - half): py + half + 1, max(0, px - half): px + half + 1])
    bright = [k for k in near[near > 0] if float(top[labels == k].max()) >= PIECE_PEAK * peak]
    reach = 2 * half
    around = (slice(max(0, py - reach), py + reach + 1), slice(max(0, px - reach), px + reach + 1))
    blob = np.zeros_like(strong, dtype=bool)
    blob[around] = np.isin(labels[around], bright)  # no farther than a marker's width
    mass = float(top[blob].sum())
    if mass <= 0:
        return None
    # The centre is the filled outer outline's, unweighted: weighing by contrast drew it towards
    # the rim's inner wall seen through the opening and towards its better lit sides (0.60 px RMS
    # across the image, 0.46 filled, over 40 held-out drawn views); then refined across the
    # marker's unforeshortened sides by their outer edges (0.45 -> 0.29 px RMS in u, 672 frames).
    m = cv2.moments(filled_outline(blob.astype(np.uint8) * 255), binaryImage=True)
    ys, xs = np.nonzero(blob)
    bbox = (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1)
    centre = np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]])
    reach = EDGE_REACH * max(bbox[2] - bbox[0], bbox[3] - bbox[1]) + EDGE_MARGIN_PX
    edge = edge_centre(top, centre, reach)
    if edge is not None:
        centre = centre + refinement(m) @ (edge - centre)
    return Marker((float(centre[0]), float(centre[1])), mass, int(blob.sum()), bbox)


EDGE_RAYS = 72
"""Rays from the outline's centre along which the marker's outer edge is found (`edge_centre`)."""
EDGE_STEP_PX = 0.25
"""Sampling step along a ray (bilinear)."""
EDGE_REACH = 0.75
EDGE_MARGIN_PX = 3.0
"""A ray reaches EDGE_REACH of the blob's larger side plus EDGE_MARGIN_PX: past its outer edge
from a centre anywhere in the opening."""


def edge_centre(top: np.ndarray, centre: np.ndarray, reach_px: float) -> np.ndarray | None:
    """The centroid of the marker's outer edge, found on each ray from `centre` where the top-hat
    falls to half of that ray's own peak (sub-pixel, linear between samples); None where a ray
    has no peak or no fall within `reach_px`.

    Half of the ray's own peak, not of the marker's: a rim a few pixels wide is drawn thicker or
    thinner by a pixel as it falls on the pixel grid, and blur lowers its thin sides' peaks, so
    that one threshold for the whole marker cuts its sides unequally (the outline's centre was
    0.45 px RMS off across the image in 672 frames of 14 drawn rigs; 0.29 by the rays)."""
    theta = np.arange(EDGE_RAYS) * (2.0 * np.pi / EDGE_RAYS)
    t = np.arange(0.0, reach_px, EDGE_STEP_PX)
    if t.size < 2:
        return None
    cos, sin = np.cos(theta)[:, None], np.sin(theta)[:, None]
    xs, ys = (centre[0] + cos * t).astype(np.float32), (centre[1] + sin * t).astype(np.float32)
    profile = cv2.remap(top.astype(np.float32, copy=False), xs, ys, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    rows = np.arange(EDGE_RAYS)
    at = np.argmax(profile, axis=1)
    half = 0.5 * profile[rows, at]
    beyond = (np.arange(t.size)[None, :] > at[:, None]) & (profile <= half[:, None])
    if np.any(half <= 0) or not np.all(beyond.any(axis=1)):
        return None
    j = np.argmax(beyond, axis=1)  # the first sample at or below half past the peak
    inner, outer = profile[rows, j - 1], profile[rows, j]
    r = t[j - 1] + (inner - half) / np.maximum(inner - outer, 1e-9) * EDGE_STEP_PX
    polygon = np.column_stack([centre[0] + r * cos[:, 0], centre[1] + r * sin[:, 0]]).astype(np.float32)
    moments = cv2.moments(polygon)
    if moments["m00"] <= 0:
        return None
    return np.array([moments["m10"] / moments["m00"], moments["m01"] / moments["m00"]])


ROUND_FROM = 0.7
"""Ratio of the outline's second moments (shorter over longer axis) from which its shorter axis
is refined too, all of it at 1 (round): a flat rim seen at elevation e has the ratio sin(e)^2,
so 0.7 is about 57 degrees (the drawn rigs' views stand at most 45 degrees high)."""


def refinement(moments: dict[str, float]) -> np.ndarray:
    """The 2 x 2 share of the edge centre's offset that moves the outline's centre: all of it
    along the outline's longer axis, across the marker's unforeshortened sides, which look alike
    (same width, same blur), so that their edges at half their own peaks centre it. Along the
    shorter axis the near side is foreshortened and the far one shows the opening's inner wall,
    so edges found alike there are not alike (the rays' centre sat 0.27 px towards the near side
    on average over 319 views of 28 drawn rigs, the filled outline's 0.13): none of it there
    while the outline is elongated, rising to all of it as the outline turns round (ROUND_FROM).
    A rim seen head-on has no near or far side, and the axes of a near-round outline swing with
    a pixel; the share must not."""
    cov = np.array([[moments["mu20"], moments["mu11"]], [moments["mu11"], moments["mu02"]]])
    values, vectors = np.linalg.eigh(cov)
    ratio = values[0] / values[1] if values[1] > 0 else 1.0
    share = float(np.clip((ratio - ROUND_FROM) / (1.0 - ROUND_FROM), 0.0, 1.0))
    longer, shorter = vectors[:, 1], vectors[:, 0]
    return np.outer(longer, longer) + share * np.outer(shorter, shorter)


class PointTracker(Protocol):
    """What a view tracker asks of the tracker of one object."""

    def update(self, image: np.ndarray, predicted: tuple[float, float] | None) -> Track: ...


class Untracked:
    """A target named in one view only: no unit tracks it by colour or marker; the named
    pixel, or the one found along the epipolar line, stands in for it."""

    def update(self, image: np.ndarray, predicted: tuple[float, float] | None) -> Track:
        return Track.lost(TrackCode.NOT_TRACKED, "the target is named, not tracked")


def view_tracker(tracking: TrackingSpec, markers: MarkerSpec | None = None, *,
                 track_target: bool = True) -> ViewTracker:
    """The view tracker a scenario's tracking asks for: colour and motion, or markers; with
    `track_target` False the target is not tracked at all (`Untracked`)."""
    from agents.vision.fiducial import FiducialTracker  # OpenCV's aruco, only where asked

    def marker(kind: str, which: str) -> FiducialTracker | None:
        if kind != "marker":
            return None
        if markers is None:
            raise ValueError(f"tracking.{which} is marker, but the scenario has no markers")
        return FiducialTracker(markers.dictionary, getattr(markers, f"{which}_id"), tracking.window_px)

    return ViewTracker(colour_spec(tracking.target_colour), tracking.window_px,
                       target_tracker=marker(tracking.target, "target") if track_target else Untracked(),
                       tool_tracker=marker(tracking.tool, "tool"))


@dataclass(frozen=True)
class ViewTracks:
    """One frame's tracks; `tool` is None while the tool has not been found."""

    tool: Track | None
    target: Track


class ViewTracker:
    """Tracks target and tool in successive frames of one camera (not thread-safe)."""

    def __init__(self, target_colour: ColourSpec, window_px: int = 96, *,
                 target_tracker: PointTracker | None = None,
                 tool_tracker: PointTracker | None = None) -> None:
        """The target by its colour and the tool from its motion, unless trackers for them are
        given (a marker's: the tool is then known from the first frame)."""
        self.target_colour = target_colour
        self.window_px = window_px
        self.target_tracker: PointTracker = target_tracker or ColourCentroid(target_colour, window_px)
        self.tool_tracker: PointTracker | None = tool_tracker
        self._reference: np.ndarray | None = None
        self._target_at: tuple[float, float] | None = None
        self._tool_at: tuple[float, float] | None = None
        self.search_reason = "no frame yet"

    @property
    def tool_known(self) -> bool:
        return self.tool_tracker is not None

    def update(self, image: np.ndarray) -> ViewTracks:
        """Track in one BGR frame (raises ImageInputError for an unusable image)."""
        target = self.target_tracker.update(image, self._target_at)
        self._target_at = target.position_px if target.ok else None
        if self.tool_tracker is None:
            return ViewTracks(self._discover(image), target)
        tool = self.tool_tracker.update(image, self._tool_at)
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
        self.tool_tracker = BallTracker(learnt.spec, window=self.window_px)
        self._reference = None
        found = self.tool_tracker.update(image, learnt.position_px)
        self._tool_at = found.position_px if found.ok else learnt.position_px
        return found
