"""A world with no rendering: the tool moves exactly as commanded (inside the safety envelope),
and each camera is a pinhole model reporting the tool's and target's image positions with noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from netfusion.cameras import PinholeCamera
from netfusion.scenario import CameraSpec, Scenario
from protocol.robot import MoveRefusal
from sim.envelope import SafetyEnvelope
from sim.feature_faults import FeatureFault, apply_fault


@dataclass(frozen=True)
class Executed:
    """What a move did: the robot's odometry."""

    accepted: bool
    reason: str
    executed_mm: tuple[float, float, float]
    tcp_mm: tuple[float, float, float]
    refusal: MoveRefusal | None = None
    retry_after_s: float = 0.0


def rate_refused(envelope: SafetyEnvelope, tcp_mm: np.ndarray, since_last_s: float) -> Executed | None:
    """The refusal of a move that comes too soon after the last one, with how long to wait."""
    reason = envelope.rate_refusal(since_last_s=since_last_s)
    if not reason:
        return None
    wait = max(1.0 / envelope.max_rate_hz - since_last_s, 0.0)
    return Executed(False, reason, (0.0, 0.0, 0.0), _t3(tcp_mm), MoveRefusal.RATE, wait)


@dataclass(frozen=True)
class Features:
    camera_id: str
    tool_px: tuple[float, float] | None
    target_px: tuple[float, float] | None


def camera_model(spec: CameraSpec) -> PinholeCamera:
    return PinholeCamera.looking_at(
        np.array(spec.eye_mm),
        np.array(spec.look_at_mm),
        spec.up,
        focal_mm=spec.focal_mm,
        px_per_mm=spec.px_per_mm,
        principal_px=(spec.width / 2.0, spec.height / 2.0),
        k1=spec.k1,
        k2=spec.k2,
    )


class KinematicWorld:
    """The robot, the target and the cameras of a scenario, with runtime feature faults."""

    def __init__(self, scenario: Scenario, *, seed: int | None = None) -> None:
        self.scenario = scenario
        self.rng = np.random.default_rng(scenario.seed if seed is None else seed)
        r = scenario.robot
        self.envelope = SafetyEnvelope(r.max_step_mm, r.workspace_min_mm, r.workspace_max_mm, r.max_rate_hz)
        self.tcp = np.array(r.start_mm, dtype=float)
        self.target = np.array(scenario.target.position_mm, dtype=float)
        self.specs = {c.id: c for c in scenario.cameras}
        self.cameras = {c.id: camera_model(c) for c in scenario.cameras}
        self.faults: dict[str, FeatureFault] = {c.id: FeatureFault() for c in scenario.cameras}
        self._last_move_s = -np.inf

    @property
    def goal_mm(self) -> np.ndarray:
        return self.target + np.asarray(self.scenario.servo.goal_offset_mm)

    def move(self, displacement_mm: object, *, now_s: float) -> Executed:
        too_soon = rate_refused(self.envelope, self.tcp, now_s - self._last_move_s)
        if too_soon is not None:
            return too_soon
        reason = self.envelope.step_refusal(self.tcp, displacement_mm)
        if reason:
            return Executed(False, reason, (0.0, 0.0, 0.0), _t3(self.tcp), MoveRefusal.LIMITS)
        d = np.asarray(displacement_mm, dtype=float)
        self.tcp = self.tcp + d
        self._last_move_s = now_s
        return Executed(True, "", _t3(d), _t3(self.tcp))

    def insert(self, *, clearance_mm: float = 2.0) -> tuple[bool, str, float]:
        """Kinematic stand-in for the guarded insertion: the peg enters where it is laterally
        within the hole's clearance of the hole's axis; (inserted, reason, lateral offset mm)."""
        offset = float(np.linalg.norm(self.tcp[:2] - self.target[:2]))
        if offset <= clearance_mm:
            return True, f"peg inserted ({offset:.2f} mm off the hole axis)", offset
        return False, f"peg hit the top: {offset:.2f} mm off the hole axis", offset

    def set_fault(self, camera_id: str, kind: str, params: dict[str, float]) -> None:
        if camera_id not in self.faults:
            raise KeyError(f"no camera {camera_id!r}")
        spec = self.specs[camera_id]  # a distortion is about this camera's centre and size
        size = (spec.width, spec.height)
        self.faults[camera_id] = FeatureFault(kind=kind, params=dict(params), size_px=size)

    def observe(self, camera_id: str) -> Features | None:
        """One frame's features of a camera (None: the camera delivered no frame)."""
        spec, cam = self.specs[camera_id], self.cameras[camera_id]
        tool = cam.project(self.tcp) + spec.noise_px * self.rng.standard_normal(2)
        target = None
        if spec.sees_target:
            target = cam.project(self.target) + spec.noise_px * self.rng.standard_normal(2)
        out = apply_fault(self.faults[camera_id], tool, target, self.rng)
        if out is None:
            return None
        t, g = (_inside(x, spec) for x in out)
        return Features(camera_id, t, g)


def _inside(x: np.ndarray | None, spec: CameraSpec) -> tuple[float, float] | None:
    """A point outside the image is not seen."""
    if x is None or not (0 <= x[0] < spec.width and 0 <= x[1] < spec.height):
        return None
    return (float(x[0]), float(x[1]))


def _t3(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))
