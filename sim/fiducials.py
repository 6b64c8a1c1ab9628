"""Fiducial marker images (AprilTag or ArUco, as OpenCV draws them): the dictionary a scenario
names and the texture of one marker with its quiet zone. OpenCV only, so that a sensor unit and
the scenario check can use it without the renderer.
"""

from __future__ import annotations

import cv2
import numpy as np

QUIET_CELLS = 1
"""White cells around the marker's black border: a detector needs contrast outside it."""
CELL_TEXELS = 24


def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    """The OpenCV dictionary a MarkerSpec names ('apriltag_36h11' -> DICT_APRILTAG_36h11)."""
    key = "DICT_" + name.upper()
    if not hasattr(cv2.aruco, key):
        raise ValueError(f"OpenCV has no marker dictionary {name!r} (apriltag_36h11, 4x4_50, ...)")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, key))


def marker_cells(dictionary: cv2.aruco.Dictionary) -> int:
    """Cells across a marker, its black border included."""
    return int(dictionary.markerSize) + 2


def marker_texture(dictionary: cv2.aruco.Dictionary, marker_id: int) -> np.ndarray:
    """Grey image of the marker with a white quiet zone of QUIET_CELLS, CELL_TEXELS per cell
    (row 0 the marker's top as OpenCV draws it)."""
    cells = marker_cells(dictionary)
    inner = cv2.aruco.generateImageMarker(dictionary, marker_id, cells * CELL_TEXELS, borderBits=1)
    pad = QUIET_CELLS * CELL_TEXELS
    return cv2.copyMakeBorder(inner, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)
