"""Image-level camera faults: pure functions on HxWx3 uint8 images, and a small stateful injector."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import cv2
import numpy as np

from protocol.faults import (
    FaultCode,
    FaultError,
    FaultKind,
    FaultLevel,
    default_focal_px,
    fault_params,
)

PixelBox = tuple[int, int, int, int]
"""(x0, y0, x1, y1): columns x0..x1-1 and rows y0..y1-1."""
OCCLUDER_GREY = 128


def _check_image(image: np.ndarray) -> None:
    if not isinstance(image, np.ndarray) or image.ndim != 3 or image.dtype != np.uint8:
        raise ValueError("image must be an HxWxC uint8 array")


def black(image: np.ndarray) -> np.ndarray:
    """An all-black frame of the same shape (a covered lens or a dead sensor)."""
    _check_image(image)
    return np.zeros_like(image)


def noisy(image: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Additive gaussian pixel noise of standard deviation sigma (grey levels), clipped; an image
    operation (the `noisy` fault is position noise: see `jittered`)."""
    _check_image(image)
    if not np.isfinite(sigma) or sigma < 0:
        raise ValueError(f"noise sigma must be >= 0, got {sigma!r}")
    noise = rng.normal(0.0, sigma, image.shape)
    return np.clip(image.astype(np.float64) + noise, 0, 255).round().astype(np.uint8)


def blurred(image: np.ndarray, kernel: int) -> np.ndarray:
    """Gaussian blur with an odd kernel size (pixels); sigma follows OpenCV's rule for the size (an
    image operation: the `blurred` fault takes its sigma in pixels, see `gaussian_blur`)."""
    _check_image(image)
    if int(kernel) != kernel or kernel < 1 or kernel % 2 == 0:
        raise ValueError(f"blur kernel must be an odd positive integer, got {kernel!r}")
    return cv2.GaussianBlur(image, (int(kernel), int(kernel)), 0)


def gaussian_blur(image: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian blur given by its standard deviation in pixels (the kernel covers 3 sigma)."""
    _check_image(image)
    if not np.isfinite(sigma_px) or sigma_px < 0:
        raise ValueError(f"blur sigma must be >= 0, got {sigma_px!r}")
    if sigma_px == 0:
        return image.copy()
    return cv2.GaussianBlur(image, (0, 0), sigma_px)


@lru_cache(maxsize=32)
def _distortion_maps(width: int, height: int, focal_px: float, k1: float,
                     k2: float) -> tuple[np.ndarray, np.ndarray]:
    """For every distorted pixel, the undistorted pixel it comes from (for cv2.remap)."""
    cx, cy = (width - 1) / 2, (height - 1) / 2
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    xd, yd = (u - cx) / focal_px, (v - cy) / focal_px
    rd = np.hypot(xd, yd)
    # Newton on r_u (1 + k1 r_u^2 + k2 r_u^4) = r_d, starting from r_u = r_d.
    ru = rd.copy()
    for _ in range(30):
        g = ru * (1 + k1 * ru**2 + k2 * ru**4) - rd
        dg = 1 + 3 * k1 * ru**2 + 5 * k2 * ru**4
        ru = ru - g / np.where(np.abs(dg) < 1e-9, 1e-9, dg)
    solved = np.abs(ru * (1 + k1 * ru**2 + k2 * ru**4) - rd) < 1e-6
    solved &= (1 + 3 * k1 * ru**2 + 5 * k2 * ru**4) > 0
    scale = np.where(rd > 0, ru / np.where(rd > 0, rd, 1.0), 1.0)
    map_x = np.where(solved, cx + xd * scale * focal_px, -1.0).astype(np.float32)
    map_y = np.where(solved, cy + yd * scale * focal_px, -1.0).astype(np.float32)
    map_x.flags.writeable = False
    map_y.flags.writeable = False
    return map_x, map_y


def radial_distort(image: np.ndarray, k1: float, k2: float = 0.0,
                   focal_px: float | None = None) -> np.ndarray:
    """Apply radial lens distortion x_d = x_u (1 + k1 r^2 + k2 r^4) about the image centre.

    k1 < 0 is barrel, k1 > 0 pincushion; pixels with no source become black.
    """
    _check_image(image)
    if not (np.isfinite(k1) and np.isfinite(k2)):
        raise ValueError("distortion coefficients must be finite")
    h, w = image.shape[:2]
    f = default_focal_px(w, h) if focal_px is None else float(focal_px)
    if not np.isfinite(f) or f <= 0:
        raise ValueError(f"focal length must be positive, got {focal_px!r}")
    if k1 == 0 and k2 == 0:
        return image.copy()
    map_x, map_y = _distortion_maps(w, h, f, float(k1), float(k2))
    return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def distorted(image: np.ndarray, k1: float) -> np.ndarray:
    """The distortion fault: radial distortion k1 with the default focal length."""
    return radial_distort(image, k1)


def occluded(image: np.ndarray, box: PixelBox) -> np.ndarray:
    """A grey patch over the pixel box (clipped to the image)."""
    _check_image(image)
    if len(box) != 4 or not all(np.isfinite(b) for b in box):
        raise ValueError(f"occlusion box must be four finite numbers, got {box!r}")
    h, w = image.shape[:2]
    x0, y0, x1, y1 = (int(np.rint(b)) for b in box)
    x0, x1 = sorted((min(max(x0, 0), w), min(max(x1, 0), w)))
    y0, y1 = sorted((min(max(y0, 0), h), min(max(y1, 0), h)))
    out = image.copy()
    out[y0:y1, x0:x1] = OCCLUDER_GREY
    return out


def jittered(image: np.ndarray, du_px: float, dv_px: float) -> np.ndarray:
    """The picture moved by (du, dv) pixels (sub-pixel, bilinear); uncovered pixels are black."""
    _check_image(image)
    if not (np.isfinite(du_px) and np.isfinite(dv_px)):
        raise ValueError("a jitter must be finite")
    h, w = image.shape[:2]
    shift = np.array([[1.0, 0.0, du_px], [0.0, 1.0, dv_px]])
    return cv2.warpAffine(image, shift, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


@dataclass(frozen=True)
class ImageFault:
    """One fault at the image level, its parameters typed by the fault registry (defaults
    filled in); a kind or parameter the registry refuses raises FaultError (a ValueError)."""

    kind: str = "clear"
    params: Mapping[str, float] = field(default_factory=dict)
    settings: Any = field(init=False, compare=False)

    def __post_init__(self) -> None:
        try:
            settings = fault_params(self.kind, self.params, FaultLevel.IMAGE)
        except FaultError as e:
            if e.code is FaultCode.UNKNOWN_KIND:
                raise FaultError(e.code, f"unknown image fault: {e.reason}") from None
            raise
        object.__setattr__(self, "kind", FaultKind(self.kind))
        object.__setattr__(self, "settings", settings)


class FaultInjector:
    """Applies the current fault to each frame; remembers the last frame for 'frozen'."""

    def __init__(self, seed: int | None = None) -> None:
        self.fault = ImageFault()
        self._rng = np.random.default_rng(seed)
        self._last: np.ndarray | None = None

    def set(self, fault: ImageFault) -> None:
        self.fault = fault

    def apply(self, image: np.ndarray, box: PixelBox | None = None) -> np.ndarray | None:
        """The faulty frame, or None when the frame is dropped; box is needed for occlusions."""
        _check_image(image)
        kind = self.fault.kind
        if kind == "frozen":
            if self._last is None:
                self._last = image.copy()
            return self._last.copy()
        self._last = image.copy()
        if kind == "dropped":
            return None
        if kind == "black":
            return black(image)
        p = self.fault.settings
        if kind == "noisy":
            # Position noise of sigma_px: the whole picture jitters by as much each frame.
            du, dv = p.sigma_px * self._rng.standard_normal(2)
            return jittered(image, float(du), float(dv))
        if kind == "blurred":
            return gaussian_blur(image, p.sigma_px)
        if kind == "distorted":
            return distorted(image, p.k1)
        if kind in ("occlude_tool", "occlude_target"):
            if box is None:
                raise ValueError(f"{kind}: the caller must pass the object's pixel box")
            return occluded(image, box)
        return image.copy()
