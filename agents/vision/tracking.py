"""Per-frame image trackers for a sensor unit: colour blobs, colour-difference templates,
position noise and frozen-input detection.

Positions are in pixels with OpenCV's convention: the centre of pixel (col, row) is at
(x=col, y=row). A tracker never returns a stale position: a miss is an explicit LOST track
with a reason.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from enum import StrEnum
from typing import Literal

import cv2
import numpy as np

from agents.vision.circle_fit import (
    CircleFit,
    colour_plane,
    edge_width_px,
    fit_outline,
    outline_points,
    refine_on_edges,
    stated_error,
)

TrackStatus = Literal["ok", "lost"]

MIN_IMAGE_SIDE = 8


class ImageInputError(ValueError):
    """An image, template or prediction that a tracker cannot work on."""


def validate_image(image: object, name: str = "image") -> np.ndarray:
    """Return `image` if it is BGR uint8 of shape (h, w, 3); raise ImageInputError if not."""
    if not isinstance(image, np.ndarray):
        raise ImageInputError(f"{name} must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise ImageInputError(f"{name} must have dtype uint8, got {image.dtype}")
    if image.ndim != 3 or image.shape[2] != 3:
        raise ImageInputError(f"{name} must have shape (height, width, 3), got {image.shape}")
    if min(image.shape[:2]) < MIN_IMAGE_SIDE:
        raise ImageInputError(f"{name} is too small: {image.shape[1]}x{image.shape[0]} px")
    return image


def _validate_point(point: tuple[float, float] | None, name: str) -> tuple[float, float] | None:
    if point is None:
        return None
    try:
        x, y = (float(v) for v in point)
    except (TypeError, ValueError) as exc:
        raise ImageInputError(f"{name} must be a pair of numbers, got {point!r}") from exc
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ImageInputError(f"{name} must be finite, got {point!r}")
    return x, y


class TrackCode(StrEnum):
    """What a track came to: OK, or why it is LOST. Decisions read this, never the reason."""

    OK = "ok"
    NO_WINDOW = "no_window"
    NO_BLOB = "no_blob"
    AT_IMAGE_BORDER = "at_image_border"
    CROSSES_WINDOW = "crosses_window"
    TOO_LITTLE_RIM = "too_little_rim"
    WINDOW_TOO_SMALL = "window_too_small"
    LOW_SCORE = "low_score"
    NO_CONTRAST = "no_contrast"
    NO_COLOUR = "no_colour"
    QUALITY_DROP = "quality_drop"
    NOT_TRACKED = "not_tracked"
    """The object is not this tracker's to find (a target named in one view only)."""
    """Found, but far less of it than at first (occlusion): LOST rather than trusted."""


@dataclass(frozen=True)
class Track:
    """One tracking result: a sub-pixel position and a quality in [0, 1], or LOST with a code and
    a reason; `noise_px` is the position's 1-sigma per axis where the tracker can tell it."""

    position_px: tuple[float, float] | None
    quality: float
    status: TrackStatus
    reason: str = ""
    noise_px: float | None = None
    bias_px: float | None = None
    """The part of `noise_px` that repeats from frame to frame while the object stands still:
    averaging frames shrinks only the rest."""
    code: TrackCode = TrackCode.OK

    def __post_init__(self) -> None:
        if (self.status == "ok") != (self.code is TrackCode.OK):
            raise ValueError(f"a track with status {self.status} cannot have code {self.code}")

    @classmethod
    def lost(cls, code: TrackCode, reason: str) -> Track:
        return cls(position_px=None, quality=0.0, status="lost", reason=reason, code=code)

    @property
    def ok(self) -> bool:
        return self.status == "ok"


@dataclass(frozen=True)
class ColourSpec:
    """A box in OpenCV HSV (H 0-179, S and V 0-255); hue_lo > hue_hi wraps through red."""

    hue_lo: int
    hue_hi: int
    sat_lo: int
    val_lo: int
    sat_hi: int = 255
    val_hi: int = 255

    def __post_init__(self) -> None:
        for name in ("hue_lo", "hue_hi"):
            if not 0 <= getattr(self, name) <= 179:
                raise ValueError(f"{name} must be in 0..179, got {getattr(self, name)}")
        for name in ("sat_lo", "sat_hi", "val_lo", "val_hi"):
            if not 0 <= getattr(self, name) <= 255:
                raise ValueError(f"{name} must be in 0..255, got {getattr(self, name)}")
        if self.sat_lo > self.sat_hi or self.val_lo > self.val_hi:
            raise ValueError(f"empty saturation or value range in {self}")

    @classmethod
    def from_bgr(
        cls,
        bgr: tuple[int, int, int],
        hue_tol: int = 10,
        sat_tol: int = 80,
        val_tol: int = 100,
    ) -> ColourSpec:
        """A spec around a reference BGR colour; the tolerances are in HSV units."""
        values = np.array(bgr, dtype=float).reshape(-1)
        if values.shape != (3,) or not np.all(np.isfinite(values)) or np.any(values < 0) \
                or np.any(values > 255):
            raise ValueError(f"reference colour must be three values in 0..255, got {bgr!r}")
        h, s, v = (int(c) for c in cv2.cvtColor(values.astype(np.uint8).reshape(1, 1, 3),
                                                cv2.COLOR_BGR2HSV)[0, 0])
        return cls._around(h, hue_tol, s - sat_tol, s + sat_tol, v - val_tol, v + val_tol)

    @classmethod
    def from_hsv_samples(
        cls,
        hsv: np.ndarray,
        hue_margin: float = 4.0,
        sv_margin: int = 25,
        min_sat: int = 40,
    ) -> ColourSpec:
        """A spec covering HSV samples (N x 3): circular hue mean +- 3 sigma, S/V percentiles."""
        samples = np.asarray(hsv).reshape(-1, 3)
        if samples.shape[0] < 3:
            raise ValueError("need at least 3 HSV samples to learn a colour")
        angles = samples[:, 0].astype(float) * (2.0 * math.pi / 180.0)
        mean_angle = math.atan2(float(np.sin(angles).mean()), float(np.cos(angles).mean()))
        mean_hue = (mean_angle * 180.0 / (2.0 * math.pi)) % 180.0
        deviation = (samples[:, 0] - mean_hue + 90.0) % 180.0 - 90.0
        spread = min(3.0 * float(deviation.std()) + hue_margin, 30.0)
        sat = samples[:, 1].astype(float)
        val = samples[:, 2].astype(float)
        return cls._around(
            round(mean_hue),
            round(spread),
            max(min_sat, round(float(np.percentile(sat, 1))) - sv_margin),
            255,
            round(float(np.percentile(val, 1))) - sv_margin,
            255,
        )

    @classmethod
    def _around(
        cls, hue: int, hue_tol: int, sat_lo: int, sat_hi: int, val_lo: int, val_hi: int
    ) -> ColourSpec:
        tol = max(0, min(int(hue_tol), 89))
        return cls(
            hue_lo=(hue - tol) % 180,
            hue_hi=(hue + tol) % 180,
            sat_lo=max(0, sat_lo),
            sat_hi=min(255, sat_hi),
            val_lo=max(0, val_lo),
            val_hi=min(255, val_hi),
        )

    def mask(self, hsv: np.ndarray) -> np.ndarray:
        """uint8 mask (255 inside the spec) of an HSV image."""
        lo = np.array([self.hue_lo, self.sat_lo, self.val_lo], dtype=np.uint8)
        hi = np.array([self.hue_hi, self.sat_hi, self.val_hi], dtype=np.uint8)
        if self.hue_lo <= self.hue_hi:
            return cv2.inRange(hsv, lo, hi)
        upper = cv2.inRange(hsv, lo, np.array([179, self.sat_hi, self.val_hi], dtype=np.uint8))
        lower = cv2.inRange(hsv, np.array([0, self.sat_lo, self.val_lo], dtype=np.uint8), hi)
        return cv2.bitwise_or(upper, lower)

    def mask_bgr(self, bgr: np.ndarray) -> np.ndarray:
        return self.mask(cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV))


def colour_difference_planes(bgr: np.ndarray) -> np.ndarray:
    """The Lab a/b planes (contiguous, h x w x 2): colour without most of the shading."""
    return np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2Lab)[:, :, 1:])


@dataclass(frozen=True)
class Template:
    """A colour-difference patch and the tracked point (anchor, patch pixels) within it."""

    planes: np.ndarray
    anchor: tuple[float, float]

    @classmethod
    def from_bgr(cls, patch: np.ndarray, anchor: tuple[float, float] | None = None) -> Template:
        patch = validate_image(patch, "template patch")
        height, width = patch.shape[:2]
        point = _validate_point(anchor, "template anchor") or ((width - 1) / 2, (height - 1) / 2)
        planes = colour_difference_planes(patch)
        if float(planes.reshape(-1, 2).std(axis=0).max()) < 1.0:
            raise ImageInputError("template patch has no colour contrast to match on")
        return cls(planes=planes, anchor=point)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.planes.shape[1], self.planes.shape[0]


def search_windows(
    shape: tuple[int, ...], predicted: tuple[float, float] | None, window: int
) -> Iterator[tuple[int, int, int, int]]:
    """Windows (x0, y0, x1, y1) around the prediction, doubling until they cover the frame."""
    height, width = shape[:2]
    if predicted is None:
        yield 0, 0, width, height
        return
    x, y = predicted
    size = window
    while True:
        half = size / 2
        x0, y0 = max(0, math.floor(x - half)), max(0, math.floor(y - half))
        x1, y1 = min(width, math.ceil(x + half) + 1), min(height, math.ceil(y + half) + 1)
        if x1 - x0 >= 2 and y1 - y0 >= 2:
            yield x0, y0, x1, y1
        if (x0, y0, x1, y1) == (0, 0, width, height):
            return
        if x1 <= x0 or y1 <= y0 or size > 4 * max(width, height):
            # A prediction far outside the frame: fall back to the whole frame once.
            yield 0, 0, width, height
            return
        size *= 2


@dataclass(frozen=True)
class _Hit:
    """The outcome in one window; `retry` says a bigger window may do better."""

    track: Track
    retry: bool = False


def edge_flags(
    bbox: tuple[int, int, int, int], window: tuple[int, int, int, int], shape: tuple[int, ...]
) -> tuple[bool, bool]:
    """(touches the image border, touches only the window border) for a bbox in window coords."""
    bx0, by0, bx1, by1 = bbox
    x0, y0, x1, y1 = window
    height, width = shape[:2]
    left, top = bx0 <= 0, by0 <= 0
    right, bottom = bx1 >= x1 - x0, by1 >= y1 - y0
    image = (left and x0 == 0) or (top and y0 == 0) or (right and x1 == width) or (
        bottom and y1 == height)
    return image, (left or top or right or bottom) and not image


class _WindowedTracker:
    """Search in growing windows around the prediction until a hit that needs no bigger one."""

    def __init__(self, window: int) -> None:
        if window < 8:
            raise ValueError(f"window must be at least 8 px, got {window}")
        self.window = window

    def update(self, image: np.ndarray, predicted: tuple[float, float] | None = None) -> Track:
        """Track in `image` (BGR uint8), searching around `predicted` (px) or the whole frame."""
        image = validate_image(image)
        point = _validate_point(predicted, "predicted position")
        result = Track.lost(TrackCode.NO_WINDOW, "no search window")
        for win in search_windows(image.shape, point, self._min_window()):
            hit = self._locate(image, win)
            result = hit.track
            if not hit.retry:
                break
        if result.ok:
            self._accept(result)
        return result

    def _min_window(self) -> int:
        return self.window

    def _locate(self, image: np.ndarray, window: tuple[int, int, int, int]) -> _Hit:
        raise NotImplementedError

    def _accept(self, track: Track) -> None:
        """Hook for trackers that adapt to each successful track."""


NO_BLOB = "no blob of the colour"


class BallTracker(_WindowedTracker):
    """A ball's image centre from the circle through the part of its outline that borders the
    background (`agents.vision.circle_fit`), so that whatever hides part of it does not move the point;
    that outline is found on the colour mask, then where the ball's colour falls steepest across it
    (`refine_on_edges`), so that its shading does not move the point either.

    quality is the share of the circle's circumference seen as rim; `noise_px` and `bias_px`
    are the centre's stated error (`agents.vision.circle_fit.stated_error`), which grows with the blur
    and the occlusion. LOST only when no circle is left to fit: no blob of the
    colour, too short a rim, or a blob that is not round.
    """

    def __init__(self, spec: ColourSpec, window: int = 96, radius_px: float | None = None,
                 min_area_px: int = 6, radius_follow: float = 0.2) -> None:
        super().__init__(window)
        self.spec = spec
        self.radius_px = radius_px
        self.min_area_px = min_area_px
        self.radius_follow = radius_follow
        self._last_radius = 0.0
        self.last_fit: CircleFit | None = None
        """The circle behind the last track (None where none was fitted)."""
        self.last_edge_px: float | None = None
        """The blur across the ball's outline in the last track (`edge_width_px`)."""

    def _min_window(self) -> int:
        return max(self.window, round(6 * (self.radius_px or 0.0)))

    def _locate(self, image: np.ndarray, window: tuple[int, int, int, int]) -> _Hit:
        x0, y0, x1, y1 = window
        mask = self.spec.mask_bgr(image[y0:y1, x0:x1])
        count, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        if count <= 1 or stats[1:, cv2.CC_STAT_AREA].max() < self.min_area_px:
            return _Hit(Track.lost(TrackCode.NO_BLOB, NO_BLOB), retry=True)
        best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        left, top, w, h = (int(v) for v in stats[best, :4])
        at_image, at_window = edge_flags((left, top, left + w, top + h), window, image.shape)
        if at_image:
            return _Hit(Track.lost(TrackCode.AT_IMAGE_BORDER, "blob touches the image border"))
        if at_window:
            return _Hit(Track.lost(TrackCode.CROSSES_WINDOW, "blob crosses the search window"), retry=True)
        points = outline_points(mask)
        fit = fit_outline(points, self.radius_px)
        if fit is None:
            self.last_fit = None
            return _Hit(Track.lost(TrackCode.TOO_LITTLE_RIM, "too little of the ball's rim is visible"))
        plane = colour_plane(image[y0:y1, x0:x1])
        fit = refine_on_edges(fit, plane, points) or fit
        self.last_fit = fit
        self._last_radius = fit.radius
        self.last_edge_px = edge_width_px(plane, mask)
        cx, cy = fit.centre
        error = stated_error(fit, self.last_edge_px)
        return _Hit(Track((cx + x0, cy + y0), fit.visible_share, "ok", noise_px=error.sigma_px,
                          bias_px=error.bias_px))

    def _accept(self, track: Track) -> None:
        # The radius seeds the next fit; a well-seen rim teaches it, a sliver does not.
        if self.radius_px is None:
            self.radius_px = self._last_radius
        elif track.quality >= 0.5:
            self.radius_px += self.radius_follow * (self._last_radius - self.radius_px)


class TemplateTracker(_WindowedTracker):
    """TM_CCOEFF_NORMED on Lab a/b planes with a parabolic sub-pixel peak; quality = score."""

    def __init__(self, template: Template, window: int = 96, min_score: float = 0.6) -> None:
        super().__init__(window)
        if not 0.0 < min_score <= 1.0:
            raise ValueError(f"min_score must be in (0, 1], got {min_score}")
        self.template = template
        self.min_score = min_score

    def _min_window(self) -> int:
        return max(self.window, 2 * max(self.template.size))

    def _locate(self, image: np.ndarray, window: tuple[int, int, int, int]) -> _Hit:
        x0, y0, x1, y1 = window
        tw, th = self.template.size
        if x1 - x0 < tw + 2 or y1 - y0 < th + 2:
            too_small = Track.lost(TrackCode.WINDOW_TOO_SMALL, "window smaller than the template")
            return _Hit(too_small, retry=True)
        planes = colour_difference_planes(image[y0:y1, x0:x1])
        scores = np.nan_to_num(
            cv2.matchTemplate(planes, self.template.planes, cv2.TM_CCOEFF_NORMED), nan=-1.0
        )
        _, best, _, (px, py) = cv2.minMaxLoc(scores)
        if best < self.min_score:
            low = Track.lost(TrackCode.LOW_SCORE, f"match score {best:.2f} below {self.min_score}")
            return _Hit(low, retry=True)
        at_image, at_window = edge_flags((px, py, px + tw, py + th), window, image.shape)
        if at_image:
            return _Hit(Track.lost(TrackCode.AT_IMAGE_BORDER, "match touches the image border"))
        dx = _parabola_offset(scores[py, px - 1: px + 2]) if 0 < px < scores.shape[1] - 1 else 0.0
        dy = _parabola_offset(scores[py - 1: py + 2, px]) if 0 < py < scores.shape[0] - 1 else 0.0
        ax, ay = self.template.anchor
        position = (x0 + px + dx + ax, y0 + py + dy + ay)
        return _Hit(Track(position, float(min(1.0, best)), "ok"), at_window)


def _parabola_offset(values: np.ndarray) -> float:
    """Sub-sample offset of the peak of a parabola through three samples around the maximum."""
    left, centre, right = (float(v) for v in values)
    curvature = left - 2.0 * centre + right
    if curvature >= 0.0:
        return 0.0
    return max(-0.5, min(0.5, 0.5 * (left - right) / curvature))


class PositionNoise:
    """Running mean and variance (Welford) of a static object's tracked position."""

    def __init__(self) -> None:
        self.count = 0
        self._mean = np.zeros(2)
        self._m2 = np.zeros(2)

    def add(self, track: Track) -> None:
        """Fold in one track; LOST tracks carry no position and are skipped."""
        if not track.ok or track.position_px is None:
            return
        self.count += 1
        point = np.asarray(track.position_px, dtype=float)
        delta = point - self._mean
        self._mean += delta / self.count
        self._m2 += delta * (point - self._mean)

    @property
    def mean_px(self) -> tuple[float, float] | None:
        return (float(self._mean[0]), float(self._mean[1])) if self.count else None

    @property
    def variance_px2(self) -> tuple[float, float] | None:
        """Sample variance per image axis, or None before two positions."""
        if self.count < 2:
            return None
        var = self._m2 / (self.count - 1)
        return float(var[0]), float(var[1])

    @property
    def noise_px(self) -> float | None:
        """RMS standard deviation over the two axes, or None before two positions."""
        var = self.variance_px2
        return None if var is None else math.sqrt((var[0] + var[1]) / 2.0)


class FrozenInputDetector:
    """Reports frozen input once `frames` consecutive frames were bit-identical.

    A rendered static scene is bit-identical too: only trust it while the scene should change
    or the camera has sensor noise.
    """

    def __init__(self, frames: int = 5) -> None:
        if frames < 2:
            raise ValueError(f"frames must be at least 2, got {frames}")
        self.frames = frames
        self._previous: np.ndarray | None = None
        self._identical = 1

    def update(self, image: np.ndarray) -> bool:
        """Feed one frame; True while the last `frames` frames were identical."""
        image = validate_image(image)
        if self._previous is not None and np.array_equal(image, self._previous):
            self._identical += 1
        else:
            self._identical = 1
            self._previous = image.copy()
        return self._identical >= self.frames
