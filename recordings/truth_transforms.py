"""Ground-truth poses as frame transforms: a simulator's Truth message becomes the poses of the
tool, the target and the goal in the robot's base frame, so a recording shows them in Foxglove."""

from __future__ import annotations

import json
import math

BASE_FRAME = "robot_base"
POSES = (("tool", "tcp_mm"), ("target", "target_mm"), ("goal", "goal_mm"))
IDENTITY = (0.0, 0.0, 0.0, 1.0)


def truth_transforms(payload: bytes) -> list[tuple[str, tuple[float, float, float]]]:
    """(child frame, translation in metres) for each pose a Truth payload carries; [] if none."""
    try:
        msg = json.loads(payload)
    except (ValueError, UnicodeDecodeError):
        return []
    out = []
    for child, field in POSES:
        v = msg.get(field) if isinstance(msg, dict) else None
        if (isinstance(v, list) and len(v) == 3
                and all(isinstance(x, int | float) and math.isfinite(x) for x in v)):
            out.append((child, (v[0] / 1000.0, v[1] / 1000.0, v[2] / 1000.0)))
    return out
