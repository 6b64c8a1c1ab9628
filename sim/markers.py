"""Fiducial markers in the rendered world: an AprilTag/ArUco image made with OpenCV, put as a
texture on a flat quad, one on a flag carried by the tool and one on a plate on the table beside
the target cube.

Each marker's centre is a point the world knows: the tool's at a fixed offset from the peg tip
(the peg is held pointing down, so the offset is fixed in the robot frame), the target's at a
fixed offset from the hole centre (turned with the cube's yaw). Truth is these points.
The quads are visual only (no collision, no mass): the tool's is placed at the tool before
every render.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass

import cv2
import numpy as np
import pybullet as p

from sim.fiducials import QUIET_CELLS, aruco_dictionary, marker_cells, marker_texture
from sim.scenario import MarkerSpec

MM = 1e-3
STAND_RGBA = (0.55, 0.55, 0.55, 1.0)


def quad_side_mm(spec_size_mm: float, dictionary: cv2.aruco.Dictionary) -> float:
    """The quad's side: the marker (black border to black border) and its quiet zone."""
    cells = marker_cells(dictionary)
    return spec_size_mm * (cells + 2 * QUIET_CELLS) / cells


def marker_corners_local_mm(size_mm: float) -> np.ndarray:
    """The marker's black corners (4 x 3) in its quad's frame, in OpenCV's order (top-left,
    top-right, bottom-right, bottom-left of the image), the quad facing +z, the image's top
    towards +y."""
    h = size_mm / 2
    return np.array([(-h, h, 0.0), (h, h, 0.0), (h, -h, 0.0), (-h, -h, 0.0)])


def quad_obj(side_mm: float) -> str:
    """Wavefront OBJ text of a square of side `side_mm` (in metres) facing +z, the texture's
    first row (its top) along +y: the renderers map an OBJ's own texture coordinates, where
    their box mesh shows only part of the image on a face."""
    h = side_mm * MM / 2
    return ("".join(f"v {x:.9g} {y:.9g} 0\n" for x, y in ((-h, -h), (h, -h), (h, h), (-h, h)))
            + "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvn 0 0 1\n"
            + "f 1/1/1 2/2/1 3/3/1\nf 1/1/1 3/3/1 4/4/1\n")


def _quad_body(client: int, side_mm: float, texture: np.ndarray, folder: str, name: str) -> int:
    """A visual-only quad of side `side_mm` facing +z with the texture on it (image top at +y)."""
    mesh = os.path.join(folder, f"{name}.obj")
    with open(mesh, "w", encoding="utf-8") as f:
        f.write(quad_obj(side_mm))
    shape = p.createVisualShape(p.GEOM_MESH, fileName=mesh, rgbaColor=(1, 1, 1, 1),
                                specularColor=(0, 0, 0), physicsClientId=client)
    body = p.createMultiBody(0, -1, shape, physicsClientId=client)
    path = os.path.join(folder, f"{name}.png")
    cv2.imwrite(path, cv2.cvtColor(texture, cv2.COLOR_GRAY2BGR))
    tex = p.loadTexture(path, physicsClientId=client)
    p.changeVisualShape(body, -1, textureUniqueId=tex, rgbaColor=(1, 1, 1, 1),
                        specularColor=(0, 0, 0), physicsClientId=client)
    return body


@dataclass(frozen=True)
class MarkerPoses:
    """Where the two markers' centres are (mm, robot frame) and their corners (4 x 3 each)."""

    tool_mm: np.ndarray
    target_mm: np.ndarray
    tool_corners_mm: np.ndarray
    target_corners_mm: np.ndarray


def tool_marker_mm(spec: MarkerSpec, tcp_mm: np.ndarray) -> np.ndarray:
    """The tool marker's centre: the peg tip plus the fixed offset (the peg points down)."""
    return np.asarray(tcp_mm, dtype=float) + np.asarray(spec.tool_offset_mm, dtype=float)


def target_marker_mm(spec: MarkerSpec, hole_mm: np.ndarray, yaw_rad: float) -> np.ndarray:
    """The target marker's centre: the hole centre plus the offset turned with the cube."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    dx, dy, dz = spec.target_offset_mm
    return np.asarray(hole_mm, dtype=float) + np.array([c * dx - s * dy, s * dx + c * dy, dz])


class WorldMarkers:
    """The two textured marker quads of a PyBullet client and where they are."""

    def __init__(self, client: int, spec: MarkerSpec, hole_z_mm: float) -> None:
        self.client, self.spec, self._hole_z = client, spec, float(hole_z_mm)
        self.dictionary = aruco_dictionary(spec.dictionary)
        with tempfile.TemporaryDirectory() as folder:
            self.tool_body = _quad_body(
                client, quad_side_mm(spec.tool_size_mm, self.dictionary),
                marker_texture(self.dictionary, spec.tool_id), folder, "tool")
            self.target_body = _quad_body(
                client, quad_side_mm(spec.target_size_mm, self.dictionary),
                marker_texture(self.dictionary, spec.target_id), folder, "target")
        self._yaw = 0.0
        self.stand_body = self._stand(client, quad_side_mm(spec.target_size_mm, self.dictionary))

    def _stand(self, client: int, side_mm: float) -> int | None:
        """A grey block from the table up to the target's plate (None where the plate lies on
        the table): the plate sits on something, and what it sits on is seen as it is."""
        height_mm = self.plate_height_mm()
        if height_mm <= 1.0:
            return None
        half = (side_mm * MM / 2, side_mm * MM / 2, (height_mm - 0.5) * MM / 2)
        shape = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=STAND_RGBA,
                                    specularColor=(0, 0, 0), physicsClientId=client)
        return p.createMultiBody(0, -1, shape, physicsClientId=client)

    def plate_height_mm(self, hole_z_mm: float | None = None) -> float:
        """The target plate's height above the table (z = 0): the hole's height plus the offset."""
        return (self.spec.target_offset_mm[2] + (self._hole_z if hole_z_mm is None else hole_z_mm))

    def place(self, tcp_mm: np.ndarray, hole_mm: np.ndarray, yaw_rad: float) -> MarkerPoses:
        """Put the tool's quad at the tool and the target's beside the hole (facing up, the
        marker's top towards the robot's +y, turned with the cube); return their poses."""
        self._yaw = yaw_rad
        tool = tool_marker_mm(self.spec, tcp_mm)
        target = target_marker_mm(self.spec, hole_mm, yaw_rad)
        p.resetBasePositionAndOrientation(self.tool_body, tool * MM, (0, 0, 0, 1),
                                          physicsClientId=self.client)
        turn = p.getQuaternionFromEuler((0.0, 0.0, yaw_rad))
        p.resetBasePositionAndOrientation(self.target_body, target * MM, turn,
                                          physicsClientId=self.client)
        if self.stand_body is not None:
            below = np.array([target[0], target[1], (target[2] - 0.5) / 2])
            p.resetBasePositionAndOrientation(self.stand_body, below * MM, turn,
                                              physicsClientId=self.client)
        return self.poses(tcp_mm, hole_mm)

    def poses(self, tcp_mm: np.ndarray, hole_mm: np.ndarray) -> MarkerPoses:
        tool = tool_marker_mm(self.spec, tcp_mm)
        target = target_marker_mm(self.spec, hole_mm, self._yaw)
        c, s = np.cos(self._yaw), np.sin(self._yaw)
        turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return MarkerPoses(tool, target,
                           marker_corners_local_mm(self.spec.tool_size_mm) + tool,
                           marker_corners_local_mm(self.spec.target_size_mm) @ turn.T + target)
