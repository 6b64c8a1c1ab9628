"""The rendered world behind the sim agent: the PyBullet cell of a scenario, guarded by the same
safety envelope as the kinematic world, its cameras rendered after each settled move, with
image-level faults, encoded as the scenario says.
"""

from __future__ import annotations

import time
from dataclasses import replace

import cv2
import numpy as np
import pybullet as p

from protocol.faults import FaultLevel
from sim.contract import (
    EncodedFrame,
    GroundTruth,
    InsertAnswer,
    MoveAnswer,
    RobotState,
    Vec3,
    new_world_id,
    t3,
)
from sim.envelope import SafetyEnvelope, rate_refused, stopped_insert, stopped_refused
from sim.image_faults import FaultInjector, ImageFault
from sim.markers import MarkerPoses, WorldMarkers
from sim.render import CameraConfig, Renderer, projected_box
from sim.scenario import CameraSpec, Scenario
from sim.world import PybulletWorld, WorldConfig

DEFAULT_FOV_DEG = 32.0
OCCLUSION_PARTS = {"occlude_tool": "tool", "occlude_target": "target"}


def world_config(scenario: Scenario, seed: int | None = None) -> WorldConfig:
    """The PyBullet world of a scenario: target cube under `target.position_mm` (x, y), the
    robot's start and its safety envelope, jittered from the seed when asked."""
    r, render = scenario.robot, scenario.render
    jitter = render.randomise
    return WorldConfig(
        target_xy_mm=scenario.target.position_mm[:2],
        target_yaw_deg=render.target_yaw_deg,
        target_jitter_mm=render.target_jitter_mm if jitter else 0.0,
        start_tcp_mm=r.start_mm,
        start_jitter_mm=render.start_jitter_mm if jitter else 0.0,
        seed=scenario.seed if seed is None else seed,
        envelope=SafetyEnvelope(r.max_step_mm, r.workspace_min_mm, r.workspace_max_mm,
                                r.max_rate_hz),
        renderer=render.renderer,
        arm=r.arm,
    )


def camera_config(spec: CameraSpec) -> CameraConfig:
    return CameraConfig(
        name=spec.id,
        position_mm=spec.eye_mm,
        look_at_mm=spec.look_at_mm,
        up=spec.up,
        width=spec.width,
        height=spec.height,
        fov_deg=spec.fov_deg or DEFAULT_FOV_DEG,
        k1=spec.k1,
        k2=spec.k2,
        blur_sigma_px=spec.blur_px,
        noise_sigma=spec.pixel_noise,
    )


class PybulletBackend:
    """A scenario's PyBullet world for the sim agent, a `sim.contract.World`; not thread-safe
    (the agent runs every call on one thread)."""

    fault_level = FaultLevel.IMAGE

    def __init__(self, scenario: Scenario, *, seed: int | None = None) -> None:
        self.scenario = scenario
        self.world = PybulletWorld(world_config(scenario, seed))
        # The world's own envelope: the world checks step and box, this backend the rate.
        self.envelope = self.world.config.envelope
        self.specs = {c.id: c for c in scenario.cameras}
        self.cameras = {c.id: camera_config(c) for c in scenario.cameras}
        base = scenario.seed if seed is None else seed
        self.renderer = Renderer(self.world.client, list(self.cameras.values()),
                                 self.world.render_backend, seed=base)
        self.injectors = {c: FaultInjector(base + i) for i, c in enumerate(self.cameras)}
        self.markers = None if scenario.markers is None else WorldMarkers(
            self.world.client, scenario.markers, self.world.config.cube.size_mm)
        self._fresh()

    def marker_poses(self) -> MarkerPoses | None:
        """Put the markers where tool and target are now (None: the scenario has none)."""
        if self.markers is None:
            return None
        _, orn = p.getBasePositionAndOrientation(self.world.target, physicsClientId=self.world.client)
        yaw = p.getEulerFromQuaternion(orn)[2]
        return self.markers.place(self.tcp, self.target, yaw)

    def _fresh(self) -> None:
        self.world_id = new_world_id()
        self.peg_inserted = False
        self._last_move_s = -np.inf
        self.stopped = ""  # why the robot was stopped ('' while it takes commands)

    def state(self) -> RobotState:
        """The arm's odometry: its forward kinematics of the measured joint angles."""
        q = tuple(float(x) for x in self.world.joint_angles())
        return RobotState(self.world_id, self.world.tcp_fk_mm(), q, bool(self.stopped),
                          self.stopped)

    def stop(self, reason: str = "stopped") -> RobotState:
        """Halt until the next reset; the arm holds where it is (a move is atomic here: none
        is under way between calls)."""
        self.stopped = self.stopped or reason or "stopped"
        return self.state()

    def reset(self, *, seed: int | None = None, start_mm: Vec3 | None = None,
              target_mm: Vec3 | None = None) -> GroundTruth:
        """Target and arm placed anew from the config, with the given start and target (x, y)
        in it (jittered from seed when it randomises); where the arm cannot be put there, the
        previous set-up anew and ValueError."""
        before = self.world.config
        seed = before.seed if seed is None else seed
        update: dict[str, object] = {"seed": seed}
        if start_mm is not None:
            update["start_tcp_mm"] = t3(start_mm)
        if target_mm is not None:
            update["target_xy_mm"] = (float(target_mm[0]), float(target_mm[1]))
        self.world.config = replace(before, **update)
        try:
            self.world.reset(seed)
        except ValueError:
            self.world.config = before
            self.world.reset(before.seed)
            raise
        finally:
            self._fresh()
        return self.truth()

    def close(self) -> None:
        self.world.close()

    @property
    def camera_ids(self) -> tuple[str, ...]:
        return tuple(self.cameras)

    def truth(self) -> GroundTruth:
        return GroundTruth(self.world_id, t3(self.tcp), t3(self.target), t3(self.goal_mm),
                           self.peg_inserted)

    @property
    def tcp(self) -> np.ndarray:
        """Ground truth: the peg tip."""
        return np.asarray(self.world.tcp_mm())

    @property
    def target(self) -> np.ndarray:
        """Ground truth: the centre of the hole opening."""
        return np.asarray(self.world.hole_mm())

    @property
    def goal_mm(self) -> np.ndarray:
        """Where the peg tip should end before the insertion: above the hole by the hover height."""
        return self.target + np.array([0.0, 0.0, self.scenario.render.hover_mm])

    def move(self, displacement_mm: object, *, now_s: float) -> MoveAnswer:
        """Check the envelope's rate, then move (the world checks step and box)."""
        if self.stopped:
            return stopped_refused(self.stopped, self.world.tcp_fk_mm())
        started = time.perf_counter()
        too_soon = rate_refused(self.envelope, self.world.tcp_fk_mm(), now_s - self._last_move_s)
        if too_soon is not None:
            return too_soon
        out = self.world.move(displacement_mm)
        if out.accepted:
            # The rate is counted from the end of a move: a rendered move takes a while itself.
            self._last_move_s = now_s + (time.perf_counter() - started)
        return out

    def insert(self, *, depth_mm: float, max_force_n: float) -> InsertAnswer:
        """The force-guarded downward move of the world."""
        if self.stopped:
            lateral = float(np.linalg.norm(self.tcp[:2] - self.target[:2]))
            return stopped_insert(self.stopped, self.world.tcp_fk_mm(), lateral)
        out = self.world.insert(depth_mm, max_force_n, self.scenario.insert_search,
                                self.scenario.render.hover_mm)
        self.peg_inserted = out.inserted
        return out

    def set_fault(self, camera_id: str, kind: str, params: dict[str, float]) -> ImageFault:
        """Apply a fault to a camera's pictures; FaultError when the registry refuses it."""
        if camera_id not in self.injectors:
            raise KeyError(f"no camera {camera_id!r}")
        fault = ImageFault(kind, params)
        self.injectors[camera_id].set(fault)
        return fault

    def render(self, camera_id: str) -> np.ndarray | None:
        """The camera's BGR picture with its fault applied (None: the frame is dropped)."""
        injector = self.injectors[camera_id]
        self.marker_poses()
        rgb = self.renderer.render(camera_id)
        box = None
        part = OCCLUSION_PARTS.get(injector.fault.kind)
        if part is not None:
            outline = self.world.outline_mm(part)  # type: ignore[arg-type]
            box = projected_box(self.cameras[camera_id], outline)
        return injector.apply(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), box)

    def observe(self, camera_id: str) -> EncodedFrame:
        """Render and encode one camera's frame as the scenario says."""
        t0 = time.perf_counter()
        image = self.render(camera_id)
        render_s = time.perf_counter() - t0
        cam, spec = self.cameras[camera_id], self.scenario.render
        data = None
        if image is not None:
            data = encode_image(image, spec.encoding, spec.jpeg_quality)
        return EncodedFrame(camera_id, cam.width, cam.height, spec.encoding, data, render_s)


def encode_image(image: np.ndarray, encoding: str, jpeg_quality: int = 90) -> bytes:
    """PNG or JPEG bytes of a BGR image."""
    if encoding == "jpeg":
        # Full-resolution chroma: 4:2:0 smears small colour markers into their surroundings.
        params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality,
                  cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]
        ok, buf = cv2.imencode(".jpg", image, params)
    elif encoding == "png":
        ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    else:
        raise ValueError(f"encoding must be 'png' or 'jpeg', got {encoding!r}")
    if not ok:
        raise ValueError(f"OpenCV could not encode a {encoding} image")
    return buf.tobytes()

