"""The PyBullet world: Puma arm on a table, a target cube with a real hole, guarded Cartesian moves.

Public API in millimetres in the robot frame (the arm's base frame, which is also PyBullet's world
frame here, z up, table top at z = 0). PyBullet itself works in metres.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Literal

import numpy as np
import pybullet as p

from protocol.robot import InsertCode
from sim.arm import ArmModel, ArmName, arm_model
from sim.contract import InsertAnswer, MoveAnswer, t3
from sim.envelope import SafetyEnvelope, limits_refused
from sim.panda import PandaSpec
from sim.puma import PumaSpec
from sim.render import Backend, attach_renderer
from sim.search import SpiralSearch, spiral_offsets

TARGET_RGBA = (0.1, 0.25, 0.9, 1.0)
"""Target cube: saturated blue."""
RIM_RGBA = (0.95, 0.85, 0.1, 1.0)
"""A frame of yellow around the hole opening, so the hole centre is the centroid of yellow."""
TABLE_RGBA = (0.35, 0.3, 0.25, 1.0)

HOME_Q = PumaSpec().home_q
"""The Puma's home posture (every arm has its own: `ArmModel.home_q`)."""
PEG_DOWN = p.getQuaternionFromEuler((np.pi, 0.0, 0.0))
MM = 1e-3
CONTACT_TOLERANCE_MM = 0.05
class StepStop(StrEnum):
    """What stopped one waypoint of a move (NONE: it was reached)."""

    NONE = ""
    LIMIT = "limit"
    CONTACT = "contact"


STEP_STOPS = {StepStop.NONE: "", StepStop.LIMIT: "stopped: joint limit",
              StepStop.CONTACT: "stopped: blocked by contact"}
"""The move's stated reason for each stop."""
WAYPOINT_STEPS = 6
"""Physics steps between the guarded descent's waypoints (0.05 mm apart at 2 mm/s)."""
DEFAULT_ENVELOPE = SafetyEnvelope(max_step_mm=300.0, workspace_min_mm=(200.0, -450.0, 5.0),
                                  workspace_max_mm=(850.0, 450.0, 650.0))
"""The default envelope: the table's reach in front of the arm, just above its top."""


def _vec3(values: tuple[float, float, float] | np.ndarray, what: str) -> np.ndarray:
    v = np.asarray(values, dtype=float)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{what} must be 3 finite numbers, got {values!r}")
    return v


@dataclass(frozen=True)
class CubeSpec:
    """The target cube with a square hole whose inscribed radius is hole_radius_mm."""

    size_mm: float = 60.0
    hole_radius_mm: float = 8.0
    hole_depth_mm: float = 30.0
    rim_width_mm: float = 4.0
    rim_height_mm: float = 2.0

    def __post_init__(self) -> None:
        if not 0 < self.hole_radius_mm + self.rim_width_mm < self.size_mm / 2:
            raise ValueError("CubeSpec: hole plus rim must fit inside the cube")
        if not 0 < self.rim_height_mm < self.hole_depth_mm < self.size_mm:
            raise ValueError("CubeSpec: need 0 < rim height < hole depth < cube size")


@dataclass(frozen=True)
class WorldConfig:
    """Scene, start pose, randomisation, safety envelope and physics (mm, degrees, seconds)."""

    target_xy_mm: tuple[float, float] = (550.0, 100.0)
    target_yaw_deg: float = 0.0
    target_jitter_mm: float = 0.0
    target_yaw_jitter_deg: float = 0.0
    start_tcp_mm: tuple[float, float, float] = (470.0, -60.0, 240.0)
    start_jitter_mm: float = 0.0
    seed: int | None = None
    cube: CubeSpec = field(default_factory=CubeSpec)
    puma: PumaSpec = field(default_factory=PumaSpec)
    arm: ArmName = "puma"
    """Which arm the cell has: the Puma (`puma`) or the Franka Panda (`panda`)."""
    panda: PandaSpec = field(default_factory=PandaSpec)
    envelope: SafetyEnvelope = DEFAULT_ENVELOPE
    ik_step_mm: float = 5.0
    time_step_s: float = 1 / 240
    position_gain: float = 0.5
    settle_steps: int = 120
    insert_speed_mm_s: float | None = None
    """Speed of the guarded descent (None: the arm's own, `ArmModel.insert_speed_mm_s`): the
    force of the first contact's physics step grows with it (measured on the shipped cell's
    cube with the Puma: at most 23 N at 2 mm/s, 32 N at 3, 38 N at 4)."""
    insert_push_factor: float = 1.5
    """The motors of the descent can push down with at most this many times the guard: enough
    to pass the guard and stop, too little to ram."""
    insert_hold_torque_nm: float = 5.0
    """The least motor torque of every joint during the descent, to hold the peg's posture."""
    insert_stall_mm: float = 0.5
    """In contact, a tip this far behind or beside its descending setpoint is blocked."""
    insert_relax_steps: int = 60
    """Physics steps after the stop that the force is still measured while the arm eases off."""
    gravity: float = 9.81
    renderer: Literal["auto", "egl", "tiny"] = "auto"

    @property
    def kinematics(self) -> ArmModel:
        """The model of the cell's arm."""
        return self.panda if self.arm == "panda" else self.puma

    @property
    def descent_speed_mm_s(self) -> float:
        """The guarded descent's speed: the config's, else the arm's."""
        own = self.insert_speed_mm_s
        return self.kinematics.insert_speed_mm_s if own is None else own

    def __post_init__(self) -> None:
        arm_model(self.arm)  # a known arm
        _vec3(self.start_tcp_mm, "start_tcp_mm")
        _vec3((*self.target_xy_mm, 0.0), "target_xy_mm")
        positive = ("ik_step_mm", "time_step_s", "position_gain", "settle_steps",
                    "descent_speed_mm_s", "insert_push_factor", "insert_hold_torque_nm",
                    "insert_stall_mm", "insert_relax_steps")
        for name in positive:
            if not np.isfinite(getattr(self, name)) or getattr(self, name) <= 0:
                raise ValueError(f"WorldConfig: {name} must be positive")
        jitters = ("target_jitter_mm", "target_yaw_jitter_deg", "start_jitter_mm")
        for name in jitters:
            if not np.isfinite(getattr(self, name)) or getattr(self, name) < 0:
                raise ValueError(f"WorldConfig: {name} must be >= 0")


def _frame_boxes(inner: float, outer: float, z0: float, z1: float) -> list[tuple[np.ndarray, ...]]:
    """Four boxes (half extents, centre) forming a square frame between two half-widths."""
    hz, cz, w = (z1 - z0) / 2, (z0 + z1) / 2, (outer - inner) / 2
    mid = (inner + outer) / 2
    return [
        (np.array([outer, w, hz]), np.array([0.0, mid, cz])),
        (np.array([outer, w, hz]), np.array([0.0, -mid, cz])),
        (np.array([w, inner, hz]), np.array([mid, 0.0, cz])),
        (np.array([w, inner, hz]), np.array([-mid, 0.0, cz])),
    ]


def target_boxes(spec: CubeSpec) -> list[tuple[np.ndarray, np.ndarray, bool]]:
    """Boxes (half extents m, centre m in the cube frame, is_rim) making the cube with its hole."""
    s, r = spec.size_mm * MM / 2, spec.hole_radius_mm * MM
    top, rim_w, rim_h = 2 * s, spec.rim_width_mm * MM, spec.rim_height_mm * MM
    floor = top - spec.hole_depth_mm * MM
    bottom = [(np.array([s, s, floor / 2]), np.array([0.0, 0.0, floor / 2]))]
    walls = _frame_boxes(r, s, floor, top - rim_h) + _frame_boxes(r + rim_w, s, top - rim_h, top)
    rim = _frame_boxes(r, r + rim_w, top - rim_h, top)
    return [(h, c, False) for h, c in bottom + walls] + [(h, c, True) for h, c in rim]


class PybulletWorld:
    """One DIRECT-mode PyBullet simulation of the cell; not thread-safe."""

    def __init__(self, config: WorldConfig | None = None) -> None:
        self.config = config or WorldConfig()
        self.kin = self.config.kinematics
        self.client = p.connect(p.DIRECT)
        try:
            self.render_backend: Backend = attach_renderer(self.client, self.config.renderer)
            self._build()
            self.reset(self.config.seed)
        except Exception:
            p.disconnect(self.client)
            raise

    def close(self) -> None:
        if p.isConnected(self.client):
            p.disconnect(self.client)

    def __enter__(self) -> PybulletWorld:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- construction -------------------------------------------------------------------------

    def _build(self) -> None:
        cfg, cid = self.config, self.client
        p.setGravity(0, 0, -cfg.gravity, physicsClientId=cid)
        p.setTimeStep(cfg.time_step_s, physicsClientId=cid)
        half = (0.7, 0.7, 0.05)
        table_col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
        table_vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=TABLE_RGBA,
                                        physicsClientId=cid)
        self.table = p.createMultiBody(0, table_col, table_vis, basePosition=(0.35, 0, -half[2]),
                                       physicsClientId=cid)
        self.arm = self._load_arm()
        self.tcp_link = next(i for i in range(p.getNumJoints(self.arm, physicsClientId=cid))
                             if p.getJointInfo(self.arm, i, physicsClientId=cid)[12].decode()
                             == self.kin.tcp_link)
        self.target = self._build_target()

    def _load_arm(self) -> int:
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, f"{self.kin.name}.urdf")
            with open(path, "w", encoding="utf-8") as f:
                f.write(self.kin.urdf_text())
            # Implicit cylinders: the default convex hull of a URDF cylinder is a coarse polygon.
            flags = p.URDF_USE_INERTIA_FROM_FILE | p.URDF_USE_IMPLICIT_CYLINDER
            arm = p.loadURDF(path, useFixedBase=True, flags=flags, physicsClientId=self.client)
        for link in self.kin.grounded_links:
            # The base stands on the table by construction.
            p.setCollisionFilterPair(arm, self.table, link, -1, 0, physicsClientId=self.client)
        return arm

    def _build_target(self) -> int:
        cid = self.client
        shapes = []
        for half, centre, is_rim in target_boxes(self.config.cube):
            col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
            vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half,
                                      rgbaColor=RIM_RGBA if is_rim else TARGET_RGBA,
                                      physicsClientId=cid)
            shapes.append((col, vis, centre))
        (base_col, base_vis, base_c), links = shapes[0], shapes[1:]
        n = len(links)
        # Static multibody of fixed links: one body for contact queries, one colour per box.
        return p.createMultiBody(
            baseMass=0, baseCollisionShapeIndex=base_col, baseVisualShapeIndex=base_vis,
            basePosition=base_c,
            linkMasses=[0] * n, linkCollisionShapeIndices=[s[0] for s in links],
            linkVisualShapeIndices=[s[1] for s in links],
            linkPositions=[s[2] - base_c for s in links], linkOrientations=[(0, 0, 0, 1)] * n,
            linkInertialFramePositions=[(0, 0, 0)] * n,
            linkInertialFrameOrientations=[(0, 0, 0, 1)] * n,
            linkParentIndices=[0] * n, linkJointTypes=[p.JOINT_FIXED] * n,
            linkJointAxis=[(0, 0, 1)] * n, physicsClientId=cid)

    # ---- state --------------------------------------------------------------------------------

    def reset(self, seed: int | None = None) -> None:
        """Place target and arm from the config, jittered by a generator seeded with seed."""
        cfg, cid = self.config, self.client
        rng = np.random.default_rng(seed)
        xy = np.asarray(cfg.target_xy_mm) + rng.uniform(-1, 1, 2) * cfg.target_jitter_mm
        yaw = np.radians(cfg.target_yaw_deg + rng.uniform(-1, 1) * cfg.target_yaw_jitter_deg)
        start = np.asarray(cfg.start_tcp_mm) + rng.uniform(-1, 1, 3) * cfg.start_jitter_mm
        self._target_xy_m, self._target_yaw = xy * MM, float(yaw)
        floor_half = target_boxes(cfg.cube)[0][1][2]
        orn = p.getQuaternionFromEuler((0, 0, yaw))
        p.resetBasePositionAndOrientation(self.target, (*self._target_xy_m, floor_half), orn,
                                          physicsClientId=cid)
        self._set_joints(np.asarray(self.kin.home_q))
        if not cfg.envelope.contains(start):
            raise ValueError(f"start TCP {start.round(1).tolist()} mm is outside the workspace")
        self._teleport_to(start * MM)

    def _set_joints(self, q: np.ndarray) -> None:
        for i in range(self.kin.n_joints):
            p.resetJointState(self.arm, i, q[i], 0.0, physicsClientId=self.client)
        self._command(q)

    def _teleport_to(self, goal_m: np.ndarray) -> None:
        """Set-up only: walk the IK in 5 mm steps from home to goal, resetting joint states."""
        here = self._tcp_m()
        n = max(1, int(np.ceil(np.linalg.norm(goal_m - here) / 0.005)))
        for k in range(1, n + 1):
            waypoint = here + (goal_m - here) * k / n
            for _ in range(20):
                q = self._ik(waypoint)
                self._set_joints(q)
                if np.linalg.norm(self._tcp_m() - waypoint) < 1e-7:
                    break
        q = self.joint_angles()
        if (np.linalg.norm(self._tcp_m() - goal_m) > 1e-5 or np.any(q < self.kin.lower_rad)
                or np.any(q > self.kin.upper_rad)):
            raise ValueError(f"start TCP {(goal_m / MM).round(1).tolist()} mm is not reachable")
        self._settle(q)

    def joint_angles(self) -> np.ndarray:
        return np.array([s[0] for s in p.getJointStates(self.arm, range(self.kin.n_joints),
                                                        physicsClientId=self.client)])

    def _tcp_m(self) -> np.ndarray:
        state = p.getLinkState(self.arm, self.tcp_link, computeForwardKinematics=True,
                               physicsClientId=self.client)
        return np.asarray(state[4])

    def tcp_mm(self) -> tuple[float, float, float]:
        """Ground truth TCP (peg tip) in the robot frame."""
        return t3(self._tcp_m() / MM)

    def tcp_fk_mm(self) -> tuple[float, float, float]:
        """TCP from the numpy DH model and the measured joint angles (what a controller knows)."""
        return t3(self.kin.forward_kinematics(self.joint_angles())[:3, 3] / MM)

    def hole_mm(self) -> tuple[float, float, float]:
        """Ground truth centre of the hole opening (on the cube's top surface)."""
        return (float(self._target_xy_m[0] / MM), float(self._target_xy_m[1] / MM),
                self.config.cube.size_mm)

    def outline_mm(self, part: Literal["tool", "target"]) -> np.ndarray:
        """Corner points (N x 3) of the tool (cube and peg tip) or of the target cube."""
        if part == "tool":
            spec = self.kin
            c, r, pl = spec.tool_diameter / 2, spec.peg_radius, spec.peg_length
            local = [(x, y, z) for x in (-c, c) for y in (-c, c) for z in (-pl, -pl - 2 * c)]
            local += [(x, y, 0.0) for x, y in ((r, 0), (-r, 0), (0, r), (0, -r))]
            state = p.getLinkState(self.arm, self.tcp_link, computeForwardKinematics=True,
                                   physicsClientId=self.client)
            rot = np.reshape(p.getMatrixFromQuaternion(state[5]), (3, 3))
            return (np.asarray(local) @ rot.T + np.asarray(state[4])) / MM
        if part == "target":
            h = self.config.cube.size_mm / 2
            c, s = np.cos(self._target_yaw), np.sin(self._target_yaw)
            corners = np.array([(x, y) for x in (-h, h) for y in (-h, h)]) @ [[c, s], [-s, c]]
            xy = corners + self._target_xy_m / MM
            return np.array([(*v, z) for v in xy for z in (0.0, 2 * h)])
        raise ValueError(f"outline_mm: part must be 'tool' or 'target', got {part!r}")

    # ---- motion -------------------------------------------------------------------------------

    def _ik(self, goal_m: np.ndarray) -> np.ndarray:
        q = p.calculateInverseKinematics(self.arm, self.tcp_link, goal_m, PEG_DOWN,
                                         maxNumIterations=100, residualThreshold=1e-6,
                                         physicsClientId=self.client)
        return np.asarray(q[:self.kin.n_joints])

    def _command(self, q: np.ndarray) -> None:
        cfg = self.config
        p.setJointMotorControlArray(self.arm, range(self.kin.n_joints), p.POSITION_CONTROL,
                                    targetPositions=q, forces=self.kin.max_torque_nm,
                                    positionGains=[cfg.position_gain] * self.kin.n_joints,
                                    physicsClientId=self.client)

    def _settle(self, q: np.ndarray, steps: int | None = None) -> bool:
        """Drive the joints to q with position control; True when they got there."""
        self._command(q)
        for _ in range(steps or self.config.settle_steps):
            p.stepSimulation(physicsClientId=self.client)
            if np.max(np.abs(self.joint_angles() - q)) < 2e-6:
                return True
        return False

    def _within_limits(self, q: np.ndarray) -> bool:
        spec = self.kin
        return bool(np.all(q >= spec.lower_rad) and np.all(q <= spec.upper_rad))

    def move(self, displacement_mm: object) -> MoveAnswer:
        """Move the TCP by a Cartesian displacement, peg kept pointing down; never raises.
        The envelope's step and box are checked here; its rate is the caller's, who knows time.
        A move stopped by contact or a joint limit is accepted with what it executed and why it
        stopped; the TCP answered is the controller's (forward kinematics of the joints)."""
        start = np.asarray(self.tcp_mm())
        refusal = self.config.envelope.step_refusal(start, displacement_mm)
        if refusal:
            return limits_refused(refusal, self.tcp_fk_mm())
        d = np.asarray(displacement_mm, dtype=float)
        goal_m = (start + d) * MM
        n = max(1, int(np.ceil(np.linalg.norm(d) / self.config.ik_step_mm)))
        reason = ""
        for k in range(1, n + 1):
            reason = self._step_towards(start * MM + d * MM * k / n)
            if reason:
                break
        else:
            # Refine at the goal: the per-step IK starts from a state that lags by micrometres.
            for _ in range(3):
                if np.linalg.norm(self._tcp_m() - goal_m) < 1e-6:
                    break
                reason = self._step_towards(goal_m)
        return MoveAnswer(True, reason, t3(self._tcp_m() / MM - start), self.tcp_fk_mm())

    def _step_towards(self, waypoint_m: np.ndarray) -> str:
        return STEP_STOPS[self._step_code(waypoint_m)]

    def _step_code(self, waypoint_m: np.ndarray) -> StepStop:
        """One waypoint of a move: reached, or stopped by a joint limit or by contact."""
        q = self._ik(waypoint_m)
        if not self._within_limits(q):
            return StepStop.LIMIT
        if not self._settle(q) and self._contact_force() > 0:
            return StepStop.CONTACT
        return StepStop.NONE

    def _contact_force(self) -> float:
        """Magnitude of the total force (normal and friction) that everything in contact with
        the arm exerts on it in the last physics step, in newtons."""
        total = np.zeros(3)
        for pt in p.getContactPoints(bodyA=self.arm, physicsClientId=self.client):
            total += (pt[9] * np.asarray(pt[7]) + pt[10] * np.asarray(pt[11])
                      + pt[12] * np.asarray(pt[13]))
        return float(np.linalg.norm(total))

    def _gravity_torques(self) -> list[float]:
        """Joint torques that hold the arm against gravity where it is (inverse dynamics)."""
        q = self.joint_angles().tolist()
        zero = [0.0] * self.kin.n_joints
        return list(p.calculateInverseDynamics(self.arm, q, zero, zero, physicsClientId=self.client))

    def _push_limits(self, q: np.ndarray, push_n: float) -> tuple[np.ndarray, np.ndarray]:
        """Motor torque limits (N m) with which the arm, gravity compensated, pushes down with at
        most about push_n: the joint rates u of a unit downward TCP velocity (J u = -e_z) do
        work tau . u = F_z at equilibrium, so limits m with sum m |u| <= push_n bound F_z; the
        share is the least-norm one (m ~ |u|), each joint keeping insert_hold_torque_nm.
        Also u itself (rad per metre of descent)."""
        zero = [0.0] * self.kin.n_joints
        lin, ang = p.calculateJacobian(self.arm, self.tcp_link, [0.0, 0.0, 0.0], q.tolist(), zero,
                                       zero, physicsClientId=self.client)
        u = np.linalg.lstsq(np.vstack([lin, ang]), [0, 0, -1, 0, 0, 0], rcond=None)[0]
        share = push_n * np.abs(u) / float(u @ u)
        limits = np.minimum(np.maximum(share, self.config.insert_hold_torque_nm),
                            self.kin.max_torque_nm)
        return limits, u

    def _compliant_target(self, q: np.ndarray, qdot: np.ndarray, limits: np.ndarray) -> None:
        """Drive the joints along q at rates qdot with force-limited motors (gravity is
        _compliant_step's): the rates keep the descent's speed steady between waypoints."""
        p.setJointMotorControlArray(self.arm, range(self.kin.n_joints), p.POSITION_CONTROL,
                                    targetPositions=q, targetVelocities=qdot, forces=limits,
                                    positionGains=[self.config.position_gain] * self.kin.n_joints,
                                    velocityGains=[1.0] * self.kin.n_joints,
                                    physicsClientId=self.client)

    def _compliant_step(self) -> float:
        """One physics step with gravity compensated (joint torques last one step); the contact
        force it measured."""
        p.setJointMotorControlArray(self.arm, range(self.kin.n_joints), p.TORQUE_CONTROL,
                                    forces=self._gravity_torques(), physicsClientId=self.client)
        p.stepSimulation(physicsClientId=self.client)
        return self._contact_force()

    def insert(self, max_depth_mm: float, max_force_n: float,
               search: SpiralSearch | None = None, surface_mm: float | None = None) -> InsertAnswer:
        """Force-guarded move straight down by up to max_depth_mm at descent_speed_mm_s: a
        compliant descent (gravity-compensated, force-limited motors) that stops at the first
        physics step whose contact force exceeds max_force_n, or once, in contact, the tip is
        held back from its setpoint. The force is measured at every physics step, the stop's
        relaxation included; the peak and its step are reported.

        With a `search`, where the first descent is blocked on the top around the hole (before
        `surface_mm`, the descent at which the peg meets the top, plus found_mm), the spiral
        search: lifted `lift_mm` above that contact, stepped sideways to each try
        (`sim.search.spiral_offsets`) and lowered, guarded alike, until a descent goes
        `found_mm` deeper than the first contact; from there the descent goes on to the full
        depth. Only the robot's own heights decide: the hole is where the peg sinks."""
        cfg = self.config
        start = np.asarray(self.tcp_mm())
        refusal = cfg.envelope.insert_refusal(start, max_depth_mm, max_force_n)
        if refusal:
            return self._insert_answer(refusal, None, 0.0, 0)
        push_n = cfg.insert_push_factor * max_force_n
        stop, peak, peak_step, steps = self._descend(start, max_depth_mm, max_force_n, push_n, 0)
        blocked = stop.startswith(("stopped: contact", "stopped: blocked"))
        contact = np.asarray(self.tcp_mm())
        on_top = surface_mm is not None and start[2] - contact[2] < surface_mm + (
            0.0 if search is None else search.found_mm)
        if blocked and on_top and search is not None and search.radius_mm > 0:
            tries = spiral_offsets(search.radius_mm, search.pitch_mm)
            skipped = 0
            for k, (dx, dy) in enumerate(tries, start=1):
                above = np.array([start[0] + dx, start[1] + dy, contact[2] + search.lift_mm])
                moved = self._step_aside(above, search.lift_mm)
                if moved is StepStop.LIMIT:
                    stop = f"{stop}; the spiral search stopped at try {k}: joint limit"
                    break
                if moved is StepStop.CONTACT:  # held on the way (caught on the hole's edge): next try
                    skipped += 1
                    continue
                # A quarter more than found_mm: a descent that ends a little short of its
                # setpoint (the settle's tolerance) still shows the sink.
                at = np.asarray(self.tcp_mm())
                stop, peak, peak_step, steps = self._descend(
                    at, at[2] - contact[2] + 1.25 * search.found_mm, max_force_n, push_n, steps,
                    peak, peak_step)
                here = np.asarray(self.tcp_mm())
                if contact[2] - here[2] >= search.found_mm:
                    left = here[2] - (start[2] - max_depth_mm)
                    stop, peak, peak_step, steps = self._descend(
                        here, left, max_force_n, push_n, steps, peak, peak_step
                    ) if left > 0 else ("reached max depth", peak, peak_step, steps)
                    stop = (f"{stop}; found by the spiral search at try {k} of {len(tries)}, "
                            f"({dx:+.1f}, {dy:+.1f}) mm from where the descent began")
                    break
            else:
                held = f" ({skipped} held by contact on the way)" if skipped else ""
                stop = (f"{stop}; the spiral search found no hole in {len(tries)} tries{held} "
                        f"to {search.radius_mm:g} mm")
            blocked = stop.startswith(("stopped: contact", "stopped: blocked"))
        self._command(self.joint_angles())
        return self._insert_answer(stop, blocked, peak, peak_step)

    def _step_aside(self, above: np.ndarray, lift_mm: float) -> StepStop:
        """Lift by lift_mm, then step to `above` (mm); where contact holds the step (a peg caught
        on the hole's edge), lift as far again and step once more. What stopped it, if anything."""
        code = StepStop.NONE
        for k in (1, 2):
            up = np.asarray(self.tcp_mm()) + np.array([0.0, 0.0, k * lift_mm])
            if (code := self._step_code(up * MM)) is StepStop.LIMIT:
                return code
            target = above + np.array([0.0, 0.0, (k - 1) * lift_mm])
            if (code := self._step_code(target * MM)) is not StepStop.CONTACT:
                return code
        return code

    def _descend(self, start: np.ndarray, depth_mm: float, max_force_n: float, push_n: float,
                 steps: int, peak: float = 0.0, peak_step: int = 0) -> tuple[str, float, int, int]:
        """One guarded descent from `start` by up to depth_mm, then the ease-off where it
        stopped: (why it stopped, peak force, its physics step, physics steps so far)."""
        cfg = self.config
        # A waypoint every WAYPOINT_STEPS physics steps: a new setpoint, an IK solution and
        # the motor limits of that posture; the force is measured at every physics step.
        step_mm = cfg.descent_speed_mm_s * cfg.time_step_s * WAYPOINT_STEPS
        n = max(1, int(np.ceil(depth_mm / step_mm)))
        stop = "reached max depth"
        limits, _ = self._push_limits(self.joint_angles(), push_n)
        goal_m = (start - (0.0, 0.0, depth_mm)) * MM
        force = 0.0
        # The setpoint descends for n waypoints, then waits there for the arm to arrive.
        for k in range(1, n + cfg.settle_steps // WAYPOINT_STEPS + 1):
            setpoint = start - (0.0, 0.0, min(k * step_mm, depth_mm))
            q = self._ik(setpoint * MM)
            if not self._within_limits(q):
                stop = "stopped: joint limit"
                break
            limits, rates = self._push_limits(q, push_n)
            descending = k * step_mm < depth_mm
            self._compliant_target(q, rates * cfg.descent_speed_mm_s * MM * descending, limits)
            for _ in range(WAYPOINT_STEPS):
                force = self._compliant_step()
                steps += 1
                if force > peak:
                    peak, peak_step = force, steps
                if force > max_force_n:
                    break
            if force > max_force_n:
                stop = f"stopped: contact force {force:.1f} N"
                break
            # A compliant arm held up by contact lags its setpoint (or is pushed aside) rather
            # than pressing harder: that, in contact, is blocked too.
            lag = np.abs(self._tcp_m() / MM - setpoint)
            if force > 0 and max(lag[2], np.hypot(lag[0], lag[1])) > cfg.insert_stall_mm:
                stop = f"stopped: blocked by contact ({force:.1f} N)"
                break
            if k >= n and np.linalg.norm(self._tcp_m() - goal_m) < 1e-5:
                break
        # Ease off where the peg is (still measuring), then hold it there with the full motors.
        self._compliant_target(self.joint_angles(), np.zeros(self.kin.n_joints), limits)
        for _ in range(cfg.insert_relax_steps):
            force = self._compliant_step()
            steps += 1
            if force > peak:
                peak, peak_step = force, steps
        self._command(self.joint_angles())
        return stop, peak, peak_step, steps

    def _insert_answer(self, stop: str, by_force: bool | None, peak: float,
                       peak_step: int) -> InsertAnswer:
        """Judge where the peg ended: in the hole when its whole section is within the opening
        and it is below the top (by_force None: the descent was refused)."""
        tip = np.asarray(self.tcp_mm())
        c, s = np.cos(self._target_yaw), np.sin(self._target_yaw)
        rel = tip[:2] - self._target_xy_m / MM
        local = np.array([c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1]])
        depth = float(self.config.cube.size_mm - tip[2])
        lateral = float(np.linalg.norm(rel))
        # The whole peg section must be within the opening; an edge resting on the rim can
        # dent the top by a fraction of a millimetre without being in the hole.
        clearance = self.config.cube.hole_radius_mm - self.kin.peg_radius / MM
        inside = bool(np.all(np.abs(local) <= clearance + CONTACT_TOLERANCE_MM))
        if by_force is None:
            code = InsertCode.REFUSED
        elif depth > 0 and inside:
            code = InsertCode.INSERTED
        elif by_force:
            code = InsertCode.BLOCKED
        elif stop.endswith("joint limit"):
            code = InsertCode.NOT_REACHED
        else:
            code = InsertCode.MISSED
        verdict = "peg inserted" if code is InsertCode.INSERTED else "peg not inserted"
        reason = stop if code is InsertCode.REFUSED else (
            f"{verdict} ({stop}; depth {depth:.1f} mm, {lateral:.2f} mm off the hole axis, "
            f"peak {peak:.1f} N at physics step {peak_step})")
        in_depth = max(depth, 0.0) if code is InsertCode.INSERTED else 0.0
        return InsertAnswer(code, reason, in_depth, self.tcp_fk_mm(), lateral,
                            None if by_force is None else peak, peak_step or None)
