"""Find the tool from motion: the one coloured object that moved between two frames.

Differencing alone cannot tell the object from the background it uncovered: both sit in
the changed region of each frame. Two things set the object apart: its colour is in the
changed region of *both* frames (a cluttered background uncovered in one frame and covered
in the other differs), and that colour is much denser in the change than in the unchanged
rest of the frame (a uniform background, uncovered and covered alike, is everywhere).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from agents.vision.tracking import ColourSpec, ImageInputError, Template, validate_image

HUE_BINS = 36  # 5 units of OpenCV hue (0..179) each
SAT_BINS = 8  # 32 units of saturation each: a dull table and a vivid tool of one hue differ
MAX_OBJECT_FRACTION = 0.25  # a "tool" bigger than this share of the frame is background


class MotionDetectionError(ValueError):
    """No single moving coloured object could be found between the two frames."""


@dataclass(frozen=True)
class LearntObject:
    """What was learnt about the moving object, in the `after` frame."""

    spec: ColourSpec
    template: Template
    position_px: tuple[float, float]
    area_px: float
    bbox: tuple[int, int, int, int]  # x, y, width, height


def change_mask(
    before: np.ndarray, after: np.ndarray, threshold: int = 30, close_px: int = 7
) -> np.ndarray:
    """uint8 mask of pixels whose colour changed by more than `threshold` in any channel."""
    blurred = [cv2.GaussianBlur(img, (5, 5), 0) for img in (before, after)]
    diff = cv2.absdiff(blurred[0], blurred[1]).max(axis=2)
    mask = np.where(diff > threshold, 255, 0).astype(np.uint8)
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (close_px, close_px))
    return cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel)


def _exclusion_mask(
    exclude: ColourSpec | np.ndarray | None, hsv_before: np.ndarray, hsv_after: np.ndarray
) -> np.ndarray:
    """uint8 mask of what must not be taken for the tool (for example the target)."""
    shape = hsv_after.shape[:2]
    if exclude is None:
        return np.zeros(shape, np.uint8)
    if isinstance(exclude, ColourSpec):
        mask = cv2.bitwise_or(exclude.mask(hsv_before), exclude.mask(hsv_after))
        # Dilate so the anti-aliased rim of the excluded object goes too.
        return cv2.dilate(mask, np.ones((5, 5), np.uint8))
    if isinstance(exclude, np.ndarray) and exclude.shape == shape:
        return np.where(exclude.astype(bool), 255, 0).astype(np.uint8)
    raise ImageInputError(
        f"exclude must be a ColourSpec or a mask of shape {shape}, got {type(exclude).__name__}"
    )


def _colour_histogram(hsv: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Hue x saturation counts of the masked pixels."""
    hist = cv2.calcHist([hsv], [0, 1], mask, [HUE_BINS, SAT_BINS], [0, 180, 0, 256])
    # Circular smoothing so a hue split across two bins still forms one peak.
    return hist + 0.5 * (np.roll(hist, 1, axis=0) + np.roll(hist, -1, axis=0))


def detect_moving_object(
    before: np.ndarray,
    after: np.ndarray,
    exclude: ColourSpec | np.ndarray | None = None,
    *,
    diff_threshold: int = 30,
    min_area_px: int = 30,
    min_saturation: int = 60,
    min_value: int = 40,
    min_density_ratio: float = 4.0,
) -> LearntObject:
    """Find the coloured object that moved from `before` to `after` and learn its appearance.

    `exclude` (a colour spec or a mask) removes what must never be taken for it, such as
    the target. Unsaturated movers (a grey arm) are ignored. Raises MotionDetectionError
    with the reason when nothing suitable moved.
    """
    before = validate_image(before, "before")
    after = validate_image(after, "after")
    if before.shape != after.shape:
        raise ImageInputError(f"frames differ in shape: {before.shape} vs {after.shape}")
    hsv_before = cv2.cvtColor(before, cv2.COLOR_BGR2HSV)
    hsv_after = cv2.cvtColor(after, cv2.COLOR_BGR2HSV)
    excluded = _exclusion_mask(exclude, hsv_before, hsv_after)
    changed = cv2.bitwise_and(change_mask(before, after, diff_threshold),
                              cv2.bitwise_not(excluded))
    if cv2.countNonZero(changed) < min_area_px:
        raise MotionDetectionError("nothing moved between the two frames")

    # Colour statistics only from the core of the change: the blurred difference reaches a
    # few pixels past it, onto unchanged background on both frames.
    core = cv2.erode(changed, np.ones((5, 5), np.uint8))
    lo = np.array([0, min_saturation, min_value], np.uint8)
    hi = np.array([179, 255, 255], np.uint8)
    colourful_after = cv2.inRange(hsv_after, lo, hi)
    coloured_after = cv2.bitwise_and(core, colourful_after)
    coloured_before = cv2.bitwise_and(core, cv2.inRange(hsv_before, lo, hi))
    both = np.sqrt(_colour_histogram(hsv_after, coloured_after)
                   * _colour_histogram(hsv_before, coloured_before))
    if float(both.max()) < min_area_px:
        raise MotionDetectionError("no coloured object is in the changed region of both frames")
    # A uniform background (the table) is both uncovered and covered by the arm, so it is
    # in the change of both frames too; unlike the tool it is as common in the unchanged rest.
    # Rank the hues by how much denser they are in the change than in the rest.
    unchanged = cv2.bitwise_and(cv2.bitwise_not(cv2.dilate(changed, np.ones((9, 9), np.uint8))),
                                cv2.bitwise_not(excluded))
    still = _colour_histogram(hsv_after, cv2.bitwise_and(unchanged, colourful_after))
    density_ratio = (both / max(1, cv2.countNonZero(core))) / (
        (still + 1.0) / max(1, cv2.countNonZero(unchanged)))
    density_ratio[both < min_area_px] = 0.0
    peak = np.unravel_index(int(np.argmax(density_ratio)), density_ratio.shape)
    if density_ratio[peak] < min_density_ratio:
        raise MotionDetectionError("the only colours that moved are as common in the static "
                                   "background")

    hue_width, sat_width = 180 // HUE_BINS, 256 // SAT_BINS
    hue_offset = (hsv_after[:, :, 0].astype(np.int16) - (peak[0] * hue_width + hue_width // 2)
                  + 90) % 180 - 90
    sat_offset = hsv_after[:, :, 1].astype(np.int16) - (peak[1] * sat_width + sat_width // 2)
    seeds = (coloured_after > 0) & (np.abs(hue_offset) <= hue_width) \
        & (np.abs(sat_offset) <= sat_width)
    spec = ColourSpec.from_hsv_samples(hsv_after[seeds], min_sat=min_saturation)

    # The object may overlap its old place, where nothing changed: take the whole blob of
    # its colour that holds the most seed pixels.
    object_mask = cv2.bitwise_and(spec.mask(hsv_after), cv2.bitwise_not(excluded))
    count, labels, stats, centroids = cv2.connectedComponentsWithStats(object_mask, connectivity=8)
    if count <= 1:
        raise MotionDetectionError("the moving colour forms no blob in the after frame")
    seed_counts = np.bincount(labels[seeds], minlength=count)
    seed_counts[0] = 0
    best = int(np.argmax(seed_counts))
    area = float(stats[best, cv2.CC_STAT_AREA])
    if seed_counts[best] == 0 or area < min_area_px:
        raise MotionDetectionError(f"the moving blob is too small ({area:.0f} px)")
    if area > MAX_OBJECT_FRACTION * before.shape[0] * before.shape[1]:
        raise MotionDetectionError(f"the moving colour covers {area:.0f} px: background, no tool")
    x, y, w, h = (int(v) for v in stats[best, :4])
    cx, cy = (float(v) for v in centroids[best])
    return LearntObject(
        spec=spec,
        template=_template_around(after, (x, y, w, h), (cx, cy)),
        position_px=(cx, cy),
        area_px=area,
        bbox=(x, y, w, h),
    )


def _template_around(
    image: np.ndarray, bbox: tuple[int, int, int, int], centre: tuple[float, float]
) -> Template:
    """A template of the bbox with a margin of background, anchored at the blob centroid."""
    x, y, w, h = bbox
    margin = max(4, max(w, h) // 4)
    x0, y0 = max(0, x - margin), max(0, y - margin)
    x1, y1 = min(image.shape[1], x + w + margin), min(image.shape[0], y + h + margin)
    try:
        return Template.from_bgr(image[y0:y1, x0:x1], anchor=(centre[0] - x0, centre[1] - y0))
    except ImageInputError as exc:
        raise MotionDetectionError(f"cannot learn a template of the moving object: {exc}") from exc
