"""Camera models: the parallel (affine) model of eqs. (2)-(4) and a pinhole model for simulation."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def look_at_rotation(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """World-to-camera rotation for a camera at `eye` looking at `target` (x right, y down, z ahead)."""
    ahead = np.asarray(target, float) - np.asarray(eye, float)
    ahead /= np.linalg.norm(ahead)
    right = np.cross(ahead, np.asarray(up, float))
    if np.linalg.norm(right) < 1e-9:
        raise ValueError("camera 'up' vector is parallel to its viewing direction")
    right /= np.linalg.norm(right)
    down = np.cross(ahead, right)
    return np.stack([right, down, ahead])


@dataclass(frozen=True)
class ParallelCamera:
    """Parallel projection u = P m + o (eq. 2); P is the first two rows of the world-to-camera map."""

    P: np.ndarray
    offset: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def project(self, points_mm: np.ndarray) -> np.ndarray:
        return np.asarray(points_mm) @ self.P.T + self.offset


@dataclass(frozen=True)
class PinholeCamera:
    """Pinhole camera with radial distortion; x_cam = R x_world + t, all lengths in mm."""

    R: np.ndarray
    t: np.ndarray
    focal_mm: float = 20.0
    px_per_mm: float = 70.0
    principal_px: tuple[float, float] = (320.0, 240.0)
    k1: float = 0.0
    k2: float = 0.0

    @classmethod
    def looking_at(
        cls,
        eye_mm: np.ndarray,
        target_mm: np.ndarray,
        up: tuple[float, float, float] = (0.0, 0.0, 1.0),
        **intrinsics: float,
    ) -> PinholeCamera:
        R = look_at_rotation(eye_mm, target_mm, np.asarray(up, float))
        return cls(R=R, t=-R @ np.asarray(eye_mm, float), **intrinsics)

    def project(self, points_mm: np.ndarray) -> np.ndarray:
        cam = np.asarray(points_mm) @ self.R.T + self.t
        depth = cam[..., 2:3]
        if np.any(depth <= 0):
            raise ValueError("a point lies behind the camera")
        xy = cam[..., :2] / depth
        r2 = np.sum(xy**2, axis=-1, keepdims=True)
        xy = xy * (1.0 + self.k1 * r2 + self.k2 * r2**2)
        return xy * (self.focal_mm * self.px_per_mm) + np.asarray(self.principal_px)

    def affine(self, at_mm: np.ndarray) -> ParallelCamera:
        """The parallel camera that matches this one to first order at a point (its image Jacobian)."""
        at = np.asarray(at_mm, float)
        eps = 1e-3
        J = np.stack(
            [(self.project(at + eps * e) - self.project(at - eps * e)) / (2 * eps) for e in np.eye(3)],
            axis=1,
        )
        return ParallelCamera(P=J, offset=self.project(at) - J @ at)
