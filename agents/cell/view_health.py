"""Which views were healthy, by ground truth: their tracked points against the true projections.

An experiment counts the views the manager cancelled; whether a cancelled view was healthy is a
question for ground truth, never for the method. Each FusionStep holds every view's tracked tool
and target; the Truth of the same step (by world and command, `TruthLedger`) places the tool
point and the target, and the scenario's camera projects them as the world does (the renderer's
model, with its distortion, for the rendered world; the pinhole model for the kinematic one).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agents.cell.truth_ledger import TruthLedger
from protocol import FusionStep, ProtocolError, Truth
from protocol.codec import decode
from recordings import read_records
from sim.rigs import tool_point_offset_mm
from sim.scenario import CameraSpec, Scenario

HEALTHY_PX = 3.0
"""A view is healthy while its tracked points lie within this of their true images (px). The
trackers' own error on rendered views is at most about 1.3 px (blur, occlusion, oblique rims);
the camera faults the fault matrix injects move them by 10 px and more."""
HEALTHY_SIGMAS = 5.0
"""In the kinematic world each tracked point has the camera's drawn noise (`noise_px`, 1-sigma
per axis): healthy within this many of it, or HEALTHY_PX where that is more (a 2D Gaussian
leaves 5 sigma with chance 4e-6 per point)."""

Projector = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class ViewHealth:
    """One view's tracking over a task, against ground truth (px)."""

    camera_id: str
    steps: int
    max_tool_error_px: float
    max_target_error_px: float
    limit_px: float = HEALTHY_PX

    @property
    def healthy(self) -> bool:
        return max(self.max_tool_error_px, self.max_target_error_px) <= self.limit_px


def healthy_limit_px(scenario: Scenario, spec: CameraSpec) -> float:
    """How far a healthy view's tracked points may lie from their true images in this world."""
    if scenario.backend == "pybullet":
        return HEALTHY_PX
    return max(HEALTHY_PX, HEALTHY_SIGMAS * spec.noise_px)


def projector(scenario: Scenario, spec: CameraSpec) -> Projector:
    """The world's own projection of robot-frame points (N x 3 mm) into this camera (N x 2 px)."""
    if scenario.backend == "pybullet":
        from sim.pybullet_backend import camera_config
        from sim.render import project_mm

        config = camera_config(spec)
        return lambda points: project_mm(config, points)
    from sim.kinematic import camera_model

    model = camera_model(spec)
    return lambda points: np.atleast_2d(model.project(np.atleast_2d(points)))


def assess(scenario: Scenario, steps: Iterable[tuple[FusionStep, Truth]]) -> dict[str, ViewHealth]:
    """Each observed view's largest tool and target errors over the steps that have a truth."""
    cams = {c.id: projector(scenario, c) for c in scenario.cameras}
    tool_offset = tool_point_offset_mm(scenario)
    worst: dict[str, list[float]] = {}
    for step, truth in steps:
        tool = np.asarray(truth.tcp_mm) + tool_offset
        target = np.asarray(truth.target_mm)
        for o in step.observations:
            project = cams.get(o.camera_id)
            if project is None:
                continue
            true_tool, true_target = project(np.stack([tool, target]))
            tool_err = float(np.linalg.norm(np.subtract(o.tool_px, true_tool)))
            target_err = float(np.linalg.norm(np.subtract(o.target_px, true_target)))
            w = worst.setdefault(o.camera_id, [0, 0.0, 0.0])
            w[0], w[1], w[2] = w[0] + 1, max(w[1], tool_err), max(w[2], target_err)
    limits = {c.id: healthy_limit_px(scenario, c) for c in scenario.cameras}
    return {cam: ViewHealth(cam, int(n), t, g, limits[cam]) for cam, (n, t, g) in worst.items()}


def named_target_errors(scenario: Scenario, steps: Sequence[tuple[FusionStep, Truth]],
                        named: str) -> dict[str, float | None]:
    """A target named in view `named` only: each other view's target point at the task's first
    fusion step (the pixel its unit found along the epipolar line) against the target's true
    projection (px); None for a view that brought no target to the fusion (not found, or not
    contracted). Empty without a step that has a truth."""
    if not steps:
        return {}
    step, truth = steps[0]
    seen = {o.camera_id: o.target_px for o in step.observations}
    out: dict[str, float | None] = {}
    for spec in scenario.cameras:
        if spec.id == named:
            continue
        if spec.id not in seen:
            out[spec.id] = None
            continue
        true_px = projector(scenario, spec)(np.asarray(truth.target_mm, dtype=float)[None])[0]
        out[spec.id] = float(np.linalg.norm(np.subtract(seen[spec.id], true_px)))
    return out


def steps_by_task(recording: str | Path) -> dict[str, list[tuple[FusionStep, Truth]]]:
    """A recording's fusion steps by task id, each with the truth of its own step (those without
    one are left out): one read, however many tasks a shared cell's recording holds."""
    truths, steps = TruthLedger(), []
    for rec in read_records(recording):
        if rec.message_encoding != "json" or not rec.topic.endswith(("/truth", "/fusion")):
            continue
        try:
            msg = decode(rec.payload, (FusionStep, Truth))
        except ProtocolError:
            continue
        if isinstance(msg, Truth):
            truths.add(msg)
        else:
            steps.append(msg)
    out: dict[str, list[tuple[FusionStep, Truth]]] = {}
    for s in steps:
        if (t := truths.of_step(s)) is not None:
            out.setdefault(s.task_id, []).append((s, t))
    return out


def recorded_steps(recording: str | Path, task_id: str | None = None) -> list[tuple[FusionStep, Truth]]:
    """The steps of `steps_by_task`, of one task where given, else of all in recorded order."""
    by_task = steps_by_task(recording)
    if task_id is not None:
        return by_task.get(task_id, [])
    return sorted((p for ps in by_task.values() for p in ps), key=lambda p: p[0].stamp_ns)
