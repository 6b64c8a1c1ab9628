"""The spiral search of a guarded insertion: where to try again when the peg lands beside the hole.

A peg servoed to within a few millimetres of the hole lands on its rim or the top around it. The
robot then does what industrial controllers do (a "spiral search"): lift a little, step sideways
along an Archimedean spiral about where the descent began, and descend again, guarded, until one
descent goes clearly deeper than the first contact. Pure geometry here; the worlds execute it.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

MAX_SEARCH_RADIUS_MM = 20.0
"""The search never wanders farther than this from where the servo put the peg."""


class SpiralSearch(BaseModel):
    """How a blocked insertion searches for the hole (radius 0: it does not)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    radius_mm: float = Field(
        6.0, ge=0.0, le=MAX_SEARCH_RADIUS_MM,
        description="how far from where the descent began the spiral reaches (0: no search); "
        "6 mm is three times the shipped hole's 2 mm clearance, a few times the error a servo "
        "states on rigs it has not seen",
    )
    pitch_mm: float = Field(
        2.5, gt=0.0, le=10.0,
        description="distance between the spiral's turns and between its points along them: a "
        "hole whose clearance (its inscribed radius less the peg's) is at least 0.8 pitch lies "
        "under some try wherever it is in the disc",
    )
    found_mm: float = Field(
        4.0, gt=0.0,
        description="a descent this much deeper than the first contact has found the hole: more "
        "than any rim or step around it, less than the hole's depth",
    )
    lift_mm: float = Field(1.0, gt=0.0, description="height above the first contact of each sideways step")


def spiral_offsets(radius_mm: float, pitch_mm: float) -> np.ndarray:
    """(N, 2) sideways offsets of the tries, nearest first, the centre (the first descent) left
    out: r = pitch * theta / (2 pi) from half a pitch out, a point every pitch of arc, and the
    turn past the radius brought in to it. Every point of the disc is then within 0.78 pitch of a
    try or the centre (measured over radii of 1-10 pitches; `tests/sim/test_search.py`)."""
    if radius_mm == 0:
        return np.zeros((0, 2))
    if radius_mm < 0 or pitch_mm <= 0 or not (math.isfinite(radius_mm) and math.isfinite(pitch_mm)):
        raise ValueError(f"a spiral needs radius >= 0 and pitch > 0, got {radius_mm}, {pitch_mm}")
    points: list[np.ndarray] = []
    theta = math.pi  # the first point half a pitch out: the centre is the first descent
    b = pitch_mm / (2.0 * math.pi)
    # One turn past the radius, brought in to it: the disc's edge is covered like its inside.
    while (r := b * theta) <= radius_mm + pitch_mm:
        point = min(r, radius_mm) * np.array([math.cos(theta), math.sin(theta)])
        if all(np.linalg.norm(point - q) >= 0.5 * pitch_mm for q in points[-8:]):
            points.append(point)
        theta += pitch_mm / r  # a pitch of arc at radius r
    return np.array(points, dtype=float).reshape(-1, 2)
