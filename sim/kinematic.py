"""A world with no rendering: the tool moves exactly as commanded (inside the safety envelope),
and each camera is a pinhole model reporting the tool's and target's image positions with noise.
"""

from __future__ import annotations

import numpy as np

from netfusion.cameras import PinholeCamera
from protocol.faults import FaultLevel
from protocol.robot import InsertCode
from sim.contract import Features, GroundTruth, InsertAnswer, MoveAnswer, RobotState, Vec3, new_world_id, t3
from sim.envelope import SafetyEnvelope, limits_refused, rate_refused, stopped_insert, stopped_refused
from sim.feature_faults import FeatureFault, apply_fault
from sim.scenario import CameraSpec, Scenario
from sim.search import spiral_offsets

CLEARANCE_MM = 2.0
"""How far off the hole's axis the kinematic peg still enters (the PyBullet peg's clearance)."""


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
    """The robot, the target and the cameras of a scenario, with runtime feature faults; a
    `sim.contract.World`."""

    fault_level = FaultLevel.FEATURES

    def __init__(self, scenario: Scenario, *, seed: int | None = None) -> None:
        self.scenario = scenario
        r = scenario.robot
        self.envelope = SafetyEnvelope(r.max_step_mm, r.workspace_min_mm, r.workspace_max_mm, r.max_rate_hz)
        self.specs = {c.id: c for c in scenario.cameras}
        self.cameras = {c.id: camera_model(c) for c in scenario.cameras}
        self.faults: dict[str, FeatureFault] = {c.id: FeatureFault() for c in scenario.cameras}
        self.reset(seed=seed)

    @property
    def camera_ids(self) -> tuple[str, ...]:
        return tuple(self.cameras)

    @property
    def goal_mm(self) -> np.ndarray:
        return self.target + np.asarray(self.scenario.servo.goal_offset_mm)

    def reset(self, *, seed: int | None = None, start_mm: Vec3 | None = None,
              target_mm: Vec3 | None = None) -> GroundTruth:
        """The tool at the start (the scenario's unless given), the target likewise, a new noise
        generator, a new world id."""
        self.rng = np.random.default_rng(self.scenario.seed if seed is None else seed)
        self.tcp = np.array(self.scenario.robot.start_mm if start_mm is None else start_mm, dtype=float)
        self.target = np.array(self.scenario.target.position_mm if target_mm is None else target_mm,
                               dtype=float)
        self.peg_inserted = False
        self.world_id = new_world_id()
        self._last_move_s = -np.inf
        self.stopped = ""  # why the robot was stopped ('' while it takes commands)
        return self.truth()

    def state(self) -> RobotState:
        """The point robot's odometry is exact: where it was commanded to."""
        return RobotState(self.world_id, t3(self.tcp), (), bool(self.stopped), self.stopped)

    def stop(self, reason: str = "stopped") -> RobotState:
        """Halt until the next reset (a kinematic move is instantaneous: none is under way)."""
        self.stopped = self.stopped or reason or "stopped"
        return self.state()

    def close(self) -> None:
        """Nothing to release."""

    def truth(self) -> GroundTruth:
        return GroundTruth(self.world_id, t3(self.tcp), t3(self.target), t3(self.goal_mm),
                           self.peg_inserted)

    def move(self, displacement_mm: object, *, now_s: float) -> MoveAnswer:
        if self.stopped:
            return stopped_refused(self.stopped, self.tcp)
        too_soon = rate_refused(self.envelope, self.tcp, now_s - self._last_move_s)
        if too_soon is not None:
            return too_soon
        reason = self.envelope.step_refusal(self.tcp, displacement_mm)
        if reason:
            return limits_refused(reason, self.tcp)
        d = np.asarray(displacement_mm, dtype=float)
        self.tcp = self.tcp + d
        self._last_move_s = now_s
        return MoveAnswer(True, "", t3(d), t3(self.tcp))

    def insert(self, *, depth_mm: float, max_force_n: float) -> InsertAnswer:
        """Kinematic stand-in for the guarded insertion: the peg enters where it is laterally
        within CLEARANCE_MM of the hole's axis, else it strikes the top; no force is measured
        and the tool stays where it is."""
        offset = float(np.linalg.norm(self.tcp[:2] - self.target[:2]))
        self.peg_inserted = False
        if self.stopped:
            return stopped_insert(self.stopped, self.tcp, offset)
        refusal = self.envelope.insert_refusal(self.tcp, depth_mm, max_force_n)
        if refusal:
            return InsertAnswer(InsertCode.REFUSED, refusal, 0.0, t3(self.tcp), offset)
        if offset <= CLEARANCE_MM:
            self.peg_inserted = True
            return InsertAnswer(InsertCode.INSERTED, f"peg inserted ({offset:.2f} mm off the hole axis)",
                                float(depth_mm), t3(self.tcp), offset)
        # The spiral search, as the rendered arm makes it: the first try over the opening wins.
        search = self.scenario.insert_search
        tries = spiral_offsets(search.radius_mm, search.pitch_mm)
        for k, (dx, dy) in enumerate(tries, start=1):
            at = self.tcp[:2] + np.array([dx, dy])
            lateral = float(np.linalg.norm(at - self.target[:2]))
            if lateral <= CLEARANCE_MM:
                self.tcp = np.array([at[0], at[1], self.tcp[2]])
                self.peg_inserted = True
                return InsertAnswer(
                    InsertCode.INSERTED,
                    f"peg inserted ({lateral:.2f} mm off the hole axis; found by the spiral search at "
                    f"try {k} of {len(tries)}, ({dx:+.1f}, {dy:+.1f}) mm from where the descent began)",
                    float(depth_mm), t3(self.tcp), lateral)
        searched = f"; the spiral search found no hole in {len(tries)} tries" if len(tries) else ""
        return InsertAnswer(InsertCode.BLOCKED,
                            f"peg hit the top: {offset:.2f} mm off the hole axis{searched}",
                            0.0, t3(self.tcp), offset)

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
        return Features(camera_id, spec.width, spec.height, t, g)


def _inside(x: np.ndarray | None, spec: CameraSpec) -> tuple[float, float] | None:
    """A point outside the image is not seen."""
    if x is None or not (0 <= x[0] < spec.width and 0 <= x[1] < spec.height):
        return None
    return (float(x[0]), float(x[1]))

