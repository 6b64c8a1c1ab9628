"""A tiny world for driving the pure servo in tests: cameras, a tool that moves as commanded."""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np

from netfusion import Command, Done, FusionServo, Move, Observation
from netfusion.cameras import ParallelCamera, PinholeCamera

Camera = ParallelCamera | PinholeCamera


def paper_pinholes(distance_mm: float = 2000.0) -> dict[str, PinholeCamera]:
    """Cameras on the xz, yz and xy planes, as in the paper's simulation."""
    poses = {
        "xz": ((0.0, -distance_mm, 0.0), (0.0, 0.0, 1.0)),
        "yz": ((distance_mm, 0.0, 0.0), (0.0, 0.0, 1.0)),
        "xy": ((0.0, 0.0, distance_mm), (0.0, 1.0, 0.0)),
    }
    return {k: PinholeCamera.looking_at(np.array(eye), np.zeros(3), up) for k, (eye, up) in poses.items()}


def paper_parallels() -> dict[str, ParallelCamera]:
    return {k: c.affine(np.zeros(3)) for k, c in paper_pinholes().items()}


def observe(
    cams: Mapping[str, Camera], tool: np.ndarray, target: np.ndarray, noise: Callable[[], np.ndarray] | None
) -> dict[str, Observation]:
    out = {}
    for cid, cam in cams.items():
        t, g = cam.project(tool), cam.project(target)
        if noise is not None:
            t, g = t + noise(), g + noise()
        out[cid] = Observation(tool_px=(float(t[0]), float(t[1])), target_px=(float(g[0]), float(g[1])))
    return out


def drive(
    servo: FusionServo,
    cams: Mapping[str, Camera],
    start_mm: np.ndarray,
    target_mm: np.ndarray,
    *,
    noise: Callable[[], np.ndarray] | None = None,
    visible: Callable[[int], set[str]] | None = None,
    max_steps: int = 500,
) -> tuple[Command, np.ndarray, list[Move]]:
    """Step the servo until Done; `visible(step)` names the cameras that report at each step."""
    tool = np.asarray(start_mm, float).copy()
    moves: list[Move] = []
    for step in range(max_steps):
        seen = {k: c for k, c in cams.items() if visible is None or k in visible(step)}
        command = servo.step(observe(seen, tool, np.asarray(target_mm, float), noise))
        if isinstance(command, Done):
            return command, tool, moves
        moves.append(command)
        tool = tool + np.asarray(command.displacement_mm)
    raise AssertionError(f"servo did not finish in {max_steps} steps")
