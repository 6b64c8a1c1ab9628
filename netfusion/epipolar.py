"""Two-view geometry of learnt pinhole fits, for a target named in one view only (the paper's
future work, section 5): where in another view the named pixel can be, and how a patch around it
looks there.

Each view's 3x4 projection P is the one `netfusion.projective.fit_projective` learns from the
tool's known moves, in the robot frame (shifted by the tool point's unknown offset, alike for
every view). A pixel u1 of view 1 is the image of a ray of points; view 2 sees that ray as the
epipolar line of u1. The target lies on the ray's piece inside the working volume; sweeping that
piece, each point X gives the target's image P2 X in view 2, and a plane through X (the target's
surface, facing up in the robot frame by default) maps view 1's patch around u1 into view 2 by a
homography. Pure numpy: the shell warps and matches images.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from netfusion.projective import _project as project  # one projection rule for the core


def camera_centre(P: np.ndarray) -> np.ndarray:
    """The centre C (3,) of a finite projection P (3 x 4): P [C; 1] = 0."""
    C = np.linalg.svd(np.asarray(P, dtype=float))[2][-1]
    if abs(C[3]) < 1e-12:
        raise ValueError("the projection has its centre at infinity")
    return C[:3] / C[3]


def back_ray(P: np.ndarray, pixel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(C, d): the ray of points C + t d (d a unit vector) that P images at `pixel`."""
    P = np.asarray(P, dtype=float)
    u = np.array([*np.asarray(pixel, dtype=float), 1.0])
    d = np.linalg.solve(P[:, :3], u)  # P [C + d; 1] = M d = u up to scale
    return camera_centre(P), d / np.linalg.norm(d)


def fundamental(P1: np.ndarray, P2: np.ndarray) -> np.ndarray:
    """F (3 x 3) with u2^T F u1 = 0 for the images u1, u2 of one point: F = [e2]x P2 P1^+,
    e2 = P2 C1 the epipole (Hartley & Zisserman, eq. 9.1)."""
    P1, P2 = np.asarray(P1, dtype=float), np.asarray(P2, dtype=float)
    e2 = P2 @ np.r_[camera_centre(P1), 1.0]
    cross = np.array([[0.0, -e2[2], e2[1]], [e2[2], 0.0, -e2[0]], [-e2[1], e2[0], 0.0]])
    return cross @ P2 @ np.linalg.pinv(P1)


def epipolar_line(F: np.ndarray, pixel: np.ndarray) -> np.ndarray:
    """The line (a, b, c), a^2 + b^2 = 1, of view 2 on which the match of view 1's pixel lies:
    a x + b y + c is the signed distance (px) of (x, y) from it."""
    line = np.asarray(F, dtype=float) @ np.array([*np.asarray(pixel, dtype=float), 1.0])
    return line / np.hypot(line[0], line[1])


def line_distance(line: np.ndarray, pixel: np.ndarray) -> float:
    """Signed distance (px) of a pixel from a normalised line."""
    return float(line[0] * pixel[0] + line[1] * pixel[1] + line[2])


def ray_in_box(centre: np.ndarray, direction: np.ndarray, lo: np.ndarray,
               hi: np.ndarray) -> tuple[float, float] | None:
    """The ray parameters (t0, t1), t0 <= t1, between which C + t d lies inside the box
    [lo, hi] (slab method); None where the line misses the box."""
    c, d = np.asarray(centre, dtype=float), np.asarray(direction, dtype=float)
    t0, t1 = -np.inf, np.inf
    for k in range(3):
        if abs(d[k]) < 1e-15:
            if not lo[k] <= c[k] <= hi[k]:
                return None
            continue
        a, b = sorted(((lo[k] - c[k]) / d[k], (hi[k] - c[k]) / d[k]))
        t0, t1 = max(t0, a), min(t1, b)
    return (float(t0), float(t1)) if t0 <= t1 else None


@dataclass(frozen=True)
class Candidates:
    """Points on view 1's ray (N x 3, mm, in the fits' frame) and their images in view 2 (N x 2),
    consecutive images at most the asked step apart."""

    points_mm: np.ndarray
    pixels: np.ndarray


def ray_candidates(P1: np.ndarray, P2: np.ndarray, pixel: np.ndarray, lo: np.ndarray,
                   hi: np.ndarray, step_px: float, size: tuple[int, int] | None = None) -> Candidates:
    """Points along view 1's ray through `pixel` inside the box [lo, hi], spaced so that their
    images in view 2 are at most `step_px` apart; with `size` (width, height), only those
    whose image lies inside view 2's frame. Empty where the ray misses the box."""
    if step_px <= 0:
        raise ValueError(f"step_px must be positive, got {step_px}")
    C, d = back_ray(P1, pixel)
    span = ray_in_box(C, d, np.asarray(lo, dtype=float), np.asarray(hi, dtype=float))
    if span is None:
        return Candidates(np.zeros((0, 3)), np.zeros((0, 2)))
    t0, t1 = span
    ends = project(P2, np.array([C + t0 * d, C + t1 * d]))
    # The image of a segment is at most as long as its end points apart plus perspective's
    # stretch: over-sample by 2 and the steps stay below step_px where the segment is in front.
    n = max(2, int(np.ceil(2 * np.linalg.norm(ends[1] - ends[0]) / step_px)) + 1)
    points = C + np.linspace(t0, t1, n)[:, None] * d
    depth = points @ np.asarray(P2, dtype=float)[2, :3] + np.asarray(P2, dtype=float)[2, 3]
    points = points[np.abs(depth) > 1e-9]
    pixels = project(P2, points)
    if size is not None:
        inside = np.all((pixels >= 0) & (pixels <= np.asarray(size, dtype=float) - 1), axis=1)
        points, pixels = points[inside], pixels[inside]
    return Candidates(points, pixels)


def plane_homography(P1: np.ndarray, P2: np.ndarray, point_mm: np.ndarray,
                     normal: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """H (3 x 3) mapping view 1's pixels to view 2's for points on the plane through `point_mm`
    with `normal`: H = (P2 B) (P1 B)^-1, B the plane's 4 x 3 parametrisation
    [e1 e2 X0; 0 0 1]."""
    n = np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
    e1 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    B = np.zeros((4, 3))
    B[:3, 0], B[:3, 1], B[:3, 2], B[3, 2] = e1, e2, np.asarray(point_mm, dtype=float), 1.0
    A1, A2 = np.asarray(P1, dtype=float) @ B, np.asarray(P2, dtype=float) @ B
    H = A2 @ np.linalg.inv(A1)
    return H / H[2, 2]


def apply_homography(H: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """Pixels (..., 2) mapped by H."""
    u = np.asarray(pixels, dtype=float)
    h = u @ H[:, :2].T + H[:, 2]
    return h[..., :2] / h[..., 2:3]


def cropped(P: np.ndarray, origin: tuple[float, float]) -> np.ndarray:
    """The projection of a crop of P's image whose top-left pixel is `origin`: pixels shift by
    -origin, so P' = T P with T the translation (the same rays, the crop's own pixels)."""
    T = np.array([[1.0, 0.0, -origin[0]], [0.0, 1.0, -origin[1]], [0.0, 0.0, 1.0]])
    return T @ np.asarray(P, dtype=float)
