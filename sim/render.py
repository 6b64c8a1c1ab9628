"""Cameras of the cell: configuration, PyBullet rendering (EGL or TinyRenderer) and optics effects.

Pixel convention everywhere: OpenCV's, the centre of the pixel in row r, column c is (c, r).
The numpy projection here is ground truth for tests and evaluation; the method never uses it.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from dataclasses import dataclass
from functools import cache
from typing import Literal

import numpy as np
import pybullet as p

from sim.image_faults import PixelBox, gaussian_blur, radial_distort
from sim.scenario import FOV_MAX_DEG, FOV_MIN_DEG, view_refusal

MM = 1e-3
Backend = Literal["egl", "tiny"]
TINY_SHIFT_PX = (0.5, -0.5)
"""Measured: TinyRenderer draws the scene this far off the matrices' projection (columns, rows)."""
LIGHT_DIRECTION = (0.4, -0.3, 1.0)
NOISE_MARGIN_PX = 64


@dataclass(frozen=True)
class CameraConfig:
    """A pinhole camera in the robot frame (mm): pose by eye, look-at point and up vector."""

    name: str
    position_mm: tuple[float, float, float]
    look_at_mm: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    width: int = 640
    height: int = 480
    fov_deg: float = 32.0
    """Vertical field of view."""
    k1: float = 0.0
    k2: float = 0.0
    blur_sigma_px: float = 0.0
    noise_sigma: float = 0.0
    near_mm: float = 100.0
    far_mm: float = 5000.0

    def __post_init__(self) -> None:
        why = view_refusal(self.position_mm, self.look_at_mm, self.up)
        if why:
            raise ValueError(f"camera {self.name}: {why}")
        if not (8 <= self.width <= 8192 and 8 <= self.height <= 8192):
            raise ValueError(f"camera {self.name}: resolution {self.width}x{self.height} invalid")
        if not FOV_MIN_DEG <= self.fov_deg <= FOV_MAX_DEG:
            raise ValueError(f"camera {self.name}: field of view must be "
                             f"{FOV_MIN_DEG:g}..{FOV_MAX_DEG:g} degrees")
        if not (np.isfinite(self.k1) and np.isfinite(self.k2)):
            raise ValueError(f"camera {self.name}: distortion must be finite")
        for name in ("blur_sigma_px", "noise_sigma"):
            if not np.isfinite(getattr(self, name)) or getattr(self, name) < 0:
                raise ValueError(f"camera {self.name}: {name} must be >= 0")
        if not 0 < self.near_mm < self.far_mm:
            raise ValueError(f"camera {self.name}: need 0 < near < far")

    @property
    def focal_px(self) -> float:
        return self.height / 2 / np.tan(np.radians(self.fov_deg) / 2)


def orbit_camera(name: str, centre_mm: tuple[float, float, float], distance_mm: float,
                 azimuth_deg: float, elevation_deg: float, **options: float) -> CameraConfig:
    """A camera looking at centre from a distance, azimuth about z from +x, and elevation."""
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    direction = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    eye = np.asarray(centre_mm, dtype=float) + distance_mm * direction
    return CameraConfig(name, tuple(eye.tolist()), centre_mm, **options)  # type: ignore[arg-type]


SCENE_CENTRE_MM = (520.0, 30.0, 150.0)
"""Between the default start pose and the default target."""


def default_cameras() -> list[CameraConfig]:
    """Three arbitrary undistorted views about 1.5 m from the scene, 640x480."""
    c = SCENE_CENTRE_MM
    return [
        orbit_camera("cam0", c, 1500.0, -55.0, 25.0),
        orbit_camera("cam1", c, 1500.0, 15.0, 35.0),
        orbit_camera("cam2", c, 1450.0, 70.0, 20.0),
    ]


def six_cameras() -> list[CameraConfig]:
    """Six arbitrary views; cam3 has strong barrel distortion, cam4 is strongly blurred."""
    c = SCENE_CENTRE_MM
    return [
        *default_cameras(),
        orbit_camera("cam3", c, 1400.0, -85.0, 50.0, fov_deg=40.0, k1=-0.35, k2=0.08),
        orbit_camera("cam4", c, 1600.0, 40.0, 45.0, blur_sigma_px=3.0),
        orbit_camera("cam5", c, 1550.0, -20.0, 12.0, noise_sigma=4.0),
    ]


def view_matrix(cam: CameraConfig) -> np.ndarray:
    """4x4 world(m)-to-eye transform, OpenGL convention (camera looks down -z)."""
    eye, at = np.asarray(cam.position_mm) * MM, np.asarray(cam.look_at_mm) * MM
    f = (at - eye) / np.linalg.norm(at - eye)
    s = np.cross(f, cam.up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    m[:3, 3] = -m[:3, :3] @ eye
    return m


def projection_matrix(cam: CameraConfig, shift_px: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """OpenGL perspective matrix; shift_px moves the image content right/down by that much."""
    n, f = cam.near_mm * MM, cam.far_mm * MM
    t = 1 / np.tan(np.radians(cam.fov_deg) / 2)
    m = np.zeros((4, 4))
    m[0, 0], m[1, 1] = t * cam.height / cam.width, t
    m[2, 2], m[2, 3], m[3, 2] = (f + n) / (n - f), 2 * f * n / (n - f), -1.0
    # A shift in normalised device coordinates, written into the w-column so it is exact.
    m[0, 2] = -2 * shift_px[0] / cam.width
    m[1, 2] = 2 * shift_px[1] / cam.height
    return m


def project_mm(cam: CameraConfig, points_mm: np.ndarray) -> np.ndarray:
    """Pixel coordinates (N x 2) of robot-frame points, with the camera's radial distortion."""
    pts = np.atleast_2d(np.asarray(points_mm, dtype=float))
    if pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
        raise ValueError("project_mm needs finite N x 3 points")
    eye = (view_matrix(cam) @ np.c_[pts * MM, np.ones(len(pts))].T)[:3]
    if np.any(eye[2] >= 0):
        raise ValueError(f"camera {cam.name}: a point is behind the camera")
    x, y = eye[0] / -eye[2], -eye[1] / -eye[2]  # image y runs down
    r2 = x**2 + y**2
    scale = 1 + cam.k1 * r2 + cam.k2 * r2**2
    cx, cy = (cam.width - 1) / 2, (cam.height - 1) / 2
    return np.c_[cx + cam.focal_px * x * scale, cy + cam.focal_px * y * scale]


def projected_box(cam: CameraConfig, points_mm: np.ndarray, margin_px: int = 4) -> PixelBox:
    """Pixel box around the projections of points (for occlusion faults and evaluation)."""
    uv = project_mm(cam, points_mm)
    lo, hi = np.floor(uv.min(axis=0)) - margin_px, np.ceil(uv.max(axis=0)) + margin_px + 1
    return (int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1]))


_PROBE = """
import importlib.util, pybullet as p
c = p.connect(p.DIRECT)
egl = importlib.util.find_spec("eglRenderer")
if egl is None or p.loadPlugin(egl.origin, "_eglRendererPlugin") < 0:
    raise SystemExit(3)
w, h, rgb, _, _ = p.getCameraImage(16, 16, renderer=p.ER_BULLET_HARDWARE_OPENGL)
print("ok", w, h)
"""


@cache
def egl_available() -> bool:
    """Whether the EGL plugin renders here; probed in a child since a failure kills the process."""
    try:
        run = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True,
                             timeout=60, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return run.returncode == 0 and "ok 16 16" in run.stdout.splitlines()


def attach_renderer(client: int, want: Literal["auto", "egl", "tiny"] = "auto") -> Backend:
    """Choose the backend of a client; call it before any body exists (EGL only sees later ones)."""
    if want not in ("auto", "egl", "tiny"):
        raise ValueError(f"renderer must be 'auto', 'egl' or 'tiny', got {want!r}")
    if want != "tiny" and egl_available():
        # find_spec, not pkgutil.get_loader: that is gone in Python 3.14
        plugin = importlib.util.find_spec("eglRenderer")
        if plugin is not None and plugin.origin and p.loadPlugin(plugin.origin, "_eglRendererPlugin",
                                               physicsClientId=client) >= 0:
            return "egl"
    if want == "egl":
        raise RuntimeError("EGL rendering was requested but is not available here")
    return "tiny"


class Renderer:
    """Renders a PyBullet client's scene through configured cameras."""

    def __init__(self, client: int, cameras: list[CameraConfig], backend: Backend,
                 seed: int | None = None) -> None:
        names = [c.name for c in cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"camera names must be unique, got {names}")
        self.client = client
        self.backend = backend
        self.cameras: dict[str, CameraConfig] = {}
        self._rng = np.random.default_rng(seed)
        self._noise: dict[str, np.ndarray] = {}
        self._matrices: dict[str, tuple[list[float], list[float]]] = {}
        for cam in cameras:
            self.set_camera(cam)

    def set_camera(self, cam: CameraConfig) -> None:
        """Add or replace a camera (PyBullet takes column-major matrices)."""
        shift = (0.0, 0.0) if self.backend == "egl" else (-TINY_SHIFT_PX[0], -TINY_SHIFT_PX[1])
        self.cameras[cam.name] = cam
        self._noise.pop(cam.name, None)
        self._matrices[cam.name] = (view_matrix(cam).T.ravel().tolist(),
                                    projection_matrix(cam, shift).T.ravel().tolist())

    def render_bare(self, name: str) -> np.ndarray:
        """The renderer's RGB image (H x W x 3 uint8), shift-corrected, with no optics effects."""
        cam = self._camera(name)
        view, proj = self._matrices[name]
        renderer = p.ER_BULLET_HARDWARE_OPENGL if self.backend == "egl" else p.ER_TINY_RENDERER
        _, _, rgba, _, _ = p.getCameraImage(cam.width, cam.height, view, proj, shadow=0,
                                            lightDirection=LIGHT_DIRECTION, renderer=renderer,
                                            flags=p.ER_NO_SEGMENTATION_MASK,
                                            physicsClientId=self.client)
        return np.reshape(np.asarray(rgba, dtype=np.uint8), (cam.height, cam.width, 4))[..., :3]

    def render(self, name: str) -> np.ndarray:
        """The camera's image: render, then lens distortion, blur and pixel noise."""
        cam = self._camera(name)
        image = self.render_bare(name)
        if cam.k1 or cam.k2:
            image = radial_distort(image, cam.k1, cam.k2, cam.focal_px)
        if cam.blur_sigma_px:
            image = gaussian_blur(image, cam.blur_sigma_px)
        if cam.noise_sigma:
            image = self._sensor_noise(cam, image)
        return image

    def _sensor_noise(self, cam: CameraConfig, image: np.ndarray) -> np.ndarray:
        """Gaussian pixel noise, i.i.d. within a frame: a window at a random offset into a field
        of noise drawn once per camera. Drawing 0.9 million normals per frame took 16 ms, more
        than a third of the render; a window is a fraction of a millisecond, and two frames
        share a window's offset with a chance of one in NOISE_MARGIN_PX squared."""
        h, w = image.shape[:2]
        field = self._noise.get(cam.name)
        if field is None or field.shape[:2] != (h + NOISE_MARGIN_PX, w + NOISE_MARGIN_PX):
            shape = (h + NOISE_MARGIN_PX, w + NOISE_MARGIN_PX, image.shape[2])
            field = np.round(self._rng.normal(0.0, cam.noise_sigma, shape)).astype(np.int16)
            self._noise[cam.name] = field
        dy, dx = self._rng.integers(0, NOISE_MARGIN_PX, 2)
        return np.clip(image + field[dy:dy + h, dx:dx + w], 0, 255).astype(np.uint8)

    def _camera(self, name: str) -> CameraConfig:
        if name not in self.cameras:
            raise KeyError(f"unknown camera {name!r}; known: {', '.join(self.cameras)}")
        return self.cameras[name]
