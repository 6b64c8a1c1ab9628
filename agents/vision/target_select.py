"""A target named in one view only, found in another along the epipolar line of the two views'
learnt pinhole fits (`netfusion.epipolar`), with a template from the first view.

The user gives a pixel (a square patch around it is the template) or a box (the box is the
template, its centre the target). For each point of the first view's ray through the target
(inside the working volume), the template is warped into the second view by the homography of a
plane through that point (the target's surface, facing up by default) and matched there by
normalised cross-correlation, in a small window around the point's image that allows for the
fits' own error across the line. The best score over the sweep wins; its peak is refined to
sub-pixel by a parabola on each axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from netfusion.epipolar import (
    cropped,
    epipolar_line,
    fundamental,
    line_distance,
    plane_homography,
    ray_candidates,
)

DEFAULT_HALF_PX = 20
"""Half the side of the square template around a named pixel."""
SEARCH_HALF_PX = 4
"""How far (px) around each swept point's image the template is matched: the sweep's step and
the fits' error across the epipolar line."""
MIN_SCORE = 0.6
"""Least normalised cross-correlation that counts as found."""


@dataclass(frozen=True)
class Named:
    """The target as the user named it in one view: its pixel and the template box (x0, y0,
    x1, y1), x1 and y1 exclusive."""

    camera: str
    pixel: tuple[float, float]
    box: tuple[int, int, int, int]

    @classmethod
    def at_pixel(cls, camera: str, pixel: tuple[float, float],
                 half_px: int = DEFAULT_HALF_PX) -> Named:
        x, y = (round(v) for v in pixel)
        return cls(camera, (float(pixel[0]), float(pixel[1])),
                   (x - half_px, y - half_px, x + half_px + 1, y + half_px + 1))

    @classmethod
    def in_box(cls, camera: str, box: tuple[int, int, int, int]) -> Named:
        x0, y0, x1, y1 = box
        if x1 - x0 < 5 or y1 - y0 < 5:
            raise ValueError(f"a target box needs at least 5 x 5 px, got {box}")
        return cls(camera, ((x0 + x1 - 1) / 2, (y0 + y1 - 1) / 2), box)


@dataclass(frozen=True)
class Found:
    """The target's pixel in another view, its score, and its distance from the epipolar line
    (px); `ok` False with a reason where it was not found."""

    pixel: tuple[float, float] | None
    score: float
    line_px: float | None
    ok: bool
    reason: str = ""


def _grey(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float32) if image.ndim == 3 \
        else image.astype(np.float32)


def _parabola(a: float, b: float, c: float) -> float:
    """Offset of the vertex of the parabola through (-1, a), (0, b), (1, c)."""
    denominator = a - 2 * b + c
    return 0.0 if denominator >= 0 else float(np.clip(0.5 * (a - c) / denominator, -0.5, 0.5))


def find_in_view(first: np.ndarray, named: Named, P1: np.ndarray, other: np.ndarray,
                 P2: np.ndarray, box_mm: tuple[np.ndarray, np.ndarray],
                 normal: tuple[float, float, float] = (0.0, 0.0, 1.0),
                 search_half_px: int = SEARCH_HALF_PX, min_score: float = MIN_SCORE) -> Found:
    """Find the target named in `first` (BGR) in `other` (BGR), P1 and P2 the views' fitted
    projections, `box_mm` (lo, hi) the working volume in the fits' frame."""
    g1, g2 = _grey(first), _grey(other)
    h2, w2 = g2.shape
    step = max(1.0, search_half_px)  # windows of +-search_half_px overlap at this spacing
    cands = ray_candidates(P1, P2, np.asarray(named.pixel), box_mm[0], box_mm[1], step, (w2, h2))
    if len(cands.pixels) == 0:
        return Found(None, 0.0, None, False, "the ray misses the working volume or the view")
    x0, y0, x1, y1 = named.box
    # Template offsets relative to the target pixel in the other view: the box's shape as it is.
    half_w, half_h = (x1 - x0) // 2, (y1 - y0) // 2
    best: tuple[float, np.ndarray, np.ndarray] | None = None
    for point, centre in zip(cands.points_mm, cands.pixels, strict=True):
        H = plane_homography(P1, P2, point, normal)
        # The template in view 2's geometry: view 2's pixels q around the candidate, sampled in
        # view 1 at H^-1 q.
        cx, cy = round(centre[0]), round(centre[1])
        to_first = np.linalg.inv(H) @ np.array([[1.0, 0, cx - half_w], [0, 1.0, cy - half_h], [0, 0, 1.0]])
        size = (2 * half_w + 1, 2 * half_h + 1)
        template = cv2.warpPerspective(g1, to_first, size, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                       borderValue=np.nan)
        if np.isnan(template).any() or float(template.std()) < 1.0:
            continue  # the warped patch leaves the first view, or has no texture to match
        sx0, sy0 = cx - half_w - search_half_px, cy - half_h - search_half_px
        sx1, sy1 = cx + half_w + search_half_px + 1, cy + half_h + search_half_px + 1
        if sx0 < 0 or sy0 < 0 or sx1 > w2 or sy1 > h2:
            continue
        scores = cv2.matchTemplate(g2[sy0:sy1, sx0:sx1], template, cv2.TM_CCOEFF_NORMED)
        if best is None or float(scores.max()) > best[0]:
            # The template's centre is view 2's pixel (cx, cy); the named pixel maps to `centre`.
            origin = np.array([sx0 + half_w, sy0 + half_h], dtype=float) + centre - np.array([cx, cy])
            best = (float(scores.max()), scores, origin)
    if best is None:
        return Found(None, 0.0, None, False, "no candidate on the epipolar line could be matched")
    score, scores, origin = best
    if score < min_score:
        return Found(None, score, None, False, f"best match {score:.2f} below {min_score}")
    py, px = np.unravel_index(int(np.argmax(scores)), scores.shape)
    dx = _parabola(*scores[py, px - 1: px + 2]) if 0 < px < scores.shape[1] - 1 else 0.0
    dy = _parabola(*scores[py - 1: py + 2, px]) if 0 < py < scores.shape[0] - 1 else 0.0
    pixel = origin + np.array([px + dx, py + dy])
    line = epipolar_line(fundamental(P1, P2), np.asarray(named.pixel))
    return Found((float(pixel[0]), float(pixel[1])), score, line_distance(line, pixel), True)


TEMPLATE_MARGIN = 1.0
"""The patch sent from the named view: the box widened by this share of its size on every
side, since the box warped into another view samples a little around it."""


@dataclass(frozen=True)
class Patch:
    """A grey patch of the named view, its top-left pixel `origin` in that view."""

    image: np.ndarray
    origin: tuple[int, int]


MAX_PATCH_PX = 512
"""Longest side of a patch sent (protocol.target.MAX_TEMPLATE_PX)."""


def margin_px(box: tuple[int, int, int, int], share: float = TEMPLATE_MARGIN) -> int:
    """Pixels around a box that its patch carries (a patch at most MAX_PATCH_PX a side)."""
    side = max(box[2] - box[0], box[3] - box[1])
    return max(0, min(int(np.ceil(share * side)), (MAX_PATCH_PX - side) // 2, 256))


def cut_patch(image: np.ndarray, named: Named, margin: int) -> Patch:
    """The grey patch around `named`'s box, `margin` px more on each side, cut to the image;
    ValueError where the box is not wholly inside it."""
    g = _grey(image)
    h, w = g.shape
    x0, y0, x1, y1 = named.box
    if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
        raise ValueError(f"the target box {named.box} is not inside the {w}x{h} view")
    a, b = max(x0 - margin, 0), max(y0 - margin, 0)
    c, d = min(x1 + margin, w), min(y1 + margin, h)
    return Patch(np.ascontiguousarray(g[b:d, a:c]), (a, b))


def find_from_patch(patch: Patch, named: Named, P1: np.ndarray, other: np.ndarray,
                    P2: np.ndarray, box_mm: tuple[np.ndarray, np.ndarray],
                    normal: tuple[float, float, float] = (0.0, 0.0, 1.0)) -> Found:
    """`find_in_view` with only a patch of the named view: the patch is a view of its own whose
    projection is P1 shifted by the patch's origin (`netfusion.epipolar.cropped`); warps that
    leave it skip their candidate, as they would leave the whole view."""
    ox, oy = patch.origin
    x0, y0, x1, y1 = named.box
    local = Named(named.camera, (named.pixel[0] - ox, named.pixel[1] - oy),
                  (x0 - ox, y0 - oy, x1 - ox, y1 - oy))
    return find_in_view(patch.image, local, cropped(P1, patch.origin), other, P2, box_mm, normal)
