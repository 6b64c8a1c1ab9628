"""Fiducial tracking: an AprilTag or ArUco marker of one id found with OpenCV's `ArucoDetector`
(the class API; OpenCV 5 has no free detection functions), its corners refined to sub-pixel, and
its centre taken where the diagonals of the four corners cross.

Why the diagonals: a camera maps the marker's plane to the image by a homography, which keeps
lines and their intersections; the square's centre is where its diagonals cross, so the image of
the centre is where the imaged diagonals cross. The mean of the four imaged corners is not the
image of the centre under perspective (it slides towards the nearer edge).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from agents.vision.tracking import (
    Track,
    TrackCode,
    edge_flags,
    search_windows,
    validate_image,
)
from sim.fiducials import aruco_dictionary, marker_cells

REFINEMENT = cv2.aruco.CORNER_REFINE_CONTOUR
"""Sub-pixel corners where the lines fitted to the marker's four edges meet. Measured on 128
rendered marker views (bench/bench_fiducial.py; centre against its true projection): median
0.068 px, 95th percentile 0.154, worst 0.201; CORNER_REFINE_SUBPIX (cornerSubPix at each corner)
median 0.098 but 95th percentile 0.887, worst 1.39 (a corner drawn to a neighbouring cell's
edge); no refinement 0.31 and 0.67; APRILTAG 0.61 and 0.72. Blur moves the fitted edges of a
black square outwards alike, which shifts the corners (median 0.73 px) but not the centre."""
CENTRE_SIGMA_PX = 0.075
"""The centre's stated 1-sigma per axis: the RMS per axis of its error against the true projection
in 184 rendered marker views (bench/bench_fiducial.py; 0.057 px below quality 0.6, 0.078 above
0.8: the foreshortening does not predict it). In a rendered still scene the error repeats from
frame to frame, so all of it is stated as bias: averaging frames does not shrink it."""


def diagonal_centre(corners: np.ndarray) -> tuple[float, float]:
    """Where the diagonals (corner 0 to 2, corner 1 to 3) of a quad (4 x 2) cross: the image of
    a planar square's centre. ValueError for a degenerate quad (parallel diagonals)."""
    c = np.asarray(corners, dtype=float).reshape(4, 2)
    # Lines in homogeneous coordinates: their cross product is their intersection.
    h = np.c_[c, np.ones(4)]
    point = np.cross(np.cross(h[0], h[2]), np.cross(h[1], h[3]))
    if abs(point[2]) < 1e-12:
        raise ValueError("the quad's diagonals are parallel")
    return float(point[0] / point[2]), float(point[1] / point[2])


def quad_quality(corners: np.ndarray) -> float:
    """Shortest side over longest side of the imaged marker, in (0, 1]: 1 seen square on, lower
    the more it is foreshortened (and the less its corners can be trusted)."""
    c = np.asarray(corners, dtype=float).reshape(4, 2)
    sides = np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)
    return float(sides.min() / sides.max()) if sides.max() > 0 else 0.0


RING_TEXELS = 4
"""Texels per cell of the marker's rectified image, in which its border and quiet zone are read."""
RING_TOLERANCE = 0.4
"""Share of the border-to-quiet-zone contrast a ring cell may stray from its ring's median.
Measured in rendered views: a clean marker of 2 px cells, blurred, strays by up to 0.24 (its quiet
zone mixed with the dark table); a border cell a third covered by the tool's flag, by 0.45."""

RING_MIN_CELL_PX = 3.0
"""Cells narrower than this in the image (along the marker's shortest side) blur their rings into
each other (a clean marker of 2 px cells strayed by 0.39): the rings are not read there."""


def hidden_cells(grey: np.ndarray, corners: np.ndarray, cells: int) -> int:
    """How many cells of the marker's black border ring, and of the white ring just outside it,
    do not read as they should: a border cell lighter than the border's median by more than
    RING_TOLERANCE of the two rings' contrast, or a quiet-zone cell that much darker than its
    ring's. Something in front of the marker, which a detector may still decode, puts its
    corners on the occluder's edge. Cells outside the image are not counted."""
    s, n = RING_TEXELS, cells + 2
    square = np.array([[s, s], [(n - 1) * s, s], [(n - 1) * s, (n - 1) * s], [s, (n - 1) * s]],
                      dtype=np.float32)
    H = cv2.getPerspectiveTransform(np.asarray(corners, dtype=np.float32), square)
    flat = cv2.warpPerspective(grey.astype(np.float32), H, (n * s, n * s), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
    # Each cell's middle (the half away from its edges: blur mixes the edges with neighbours).
    middle = flat.reshape(n, s, n, s)[:, s // 4: s - s // 4, :, s // 4: s - s // 4]
    known = middle.min(axis=(1, 3)) >= 0
    value = middle.mean(axis=(1, 3))
    ring = np.zeros((n, n), dtype=bool)
    ring[[0, -1], :] = ring[:, [0, -1]] = True
    border = np.zeros((n, n), dtype=bool)
    border[[1, -2], 1:-1] = border[1:-1, [1, -2]] = True
    quiet, black = ring & known, border & known
    if not quiet.any() or not black.any():
        return 0
    dark, light = np.median(value[black]), np.median(value[quiet])
    margin = RING_TOLERANCE * (light - dark)
    return int(np.sum(value[black] > dark + margin) + np.sum(value[quiet] < light - margin))


def aruco_detector(dictionary: str) -> cv2.aruco.ArucoDetector:
    """A detector of an OpenCV dictionary by name ('apriltag_36h11', '4x4_50', ...) whose
    corners are refined to sub-pixel by fitting lines to the marker's contour (REFINEMENT)."""
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = REFINEMENT
    return cv2.aruco.ArucoDetector(aruco_dictionary(dictionary), params)


class FiducialTracker:
    """One marker id in growing windows around the prediction (the whole frame without one).

    quality is `quad_quality`; noise_px and bias_px are CENTRE_SIGMA_PX (all of it repeats).
    LOST when no marker of the id is found, it touches the image border (a cut marker has no
    centre), or something hides part of its border or quiet zone (`hidden_cells`, read where
    its cells are RING_MIN_CELL_PX wide or more)."""

    def __init__(self, dictionary: str, marker_id: int, window_px: int = 96) -> None:
        if window_px < 8:
            raise ValueError(f"window must be at least 8 px, got {window_px}")
        self.detector = aruco_detector(dictionary)
        self.cells = marker_cells(aruco_dictionary(dictionary))
        self.marker_id, self.window_px = int(marker_id), window_px
        self._side_px = 0.0
        self.last_corners: np.ndarray | None = None
        """The refined corners (4 x 2, px) behind the last track."""

    def update(self, image: np.ndarray, predicted: tuple[float, float] | None = None) -> Track:
        image = validate_image(image)
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        # A window wide enough for the marker as last seen, with room for it to move.
        window = max(self.window_px, math.ceil(3 * self._side_px))
        result = Track.lost(TrackCode.NO_BLOB, f"no marker {self.marker_id}")
        for x0, y0, x1, y1 in search_windows(image.shape, predicted, window):
            corners = self._find(grey[y0:y1, x0:x1])
            if corners is None:
                continue
            lo, hi = np.floor(corners.min(axis=0)), np.ceil(corners.max(axis=0))
            bbox = (int(lo[0]) - 1, int(lo[1]) - 1, int(hi[0]) + 2, int(hi[1]) + 2)
            at_image, at_window = edge_flags(bbox, (x0, y0, x1, y1), image.shape)
            if at_image:
                return Track.lost(TrackCode.AT_IMAGE_BORDER,
                                  f"marker {self.marker_id} touches the image border")
            if at_window:
                continue
            return self._track(grey, corners + np.array([x0, y0], dtype=float))
        return result

    def _find(self, grey: np.ndarray) -> np.ndarray | None:
        corners, ids, _ = self.detector.detectMarkers(grey)
        if ids is None:
            return None
        hits = [c.reshape(4, 2) for c, i in zip(corners, ids.ravel(), strict=True) if i == self.marker_id]
        # Two markers of one id: neither can be told to be the one meant.
        return hits[0].astype(float) if len(hits) == 1 else None

    def _track(self, grey: np.ndarray, corners: np.ndarray) -> Track:
        self.last_corners = corners
        sides = np.linalg.norm(corners - np.roll(corners, -1, axis=0), axis=1)
        readable = sides.min() >= RING_MIN_CELL_PX * self.cells
        hidden = hidden_cells(grey, corners, self.cells) if readable else 0
        if hidden:
            return Track.lost(TrackCode.QUALITY_DROP, f"marker {self.marker_id} is partly hidden "
                              f"({hidden} cells of its border or quiet zone)")
        quality = quad_quality(corners)
        self._side_px = float(sides.max())
        try:
            centre = diagonal_centre(corners)
        except ValueError:
            return Track.lost(TrackCode.LOW_SCORE, f"marker {self.marker_id} is degenerate")
        return Track(centre, quality, "ok", noise_px=CENTRE_SIGMA_PX, bias_px=CENTRE_SIGMA_PX)
