"""THE contract between the sim agent and a world: what a robot adapter implements.

The sim agent holds one `World` and speaks to it only through this protocol, as a Gymnasium
agent speaks to an `Env`: one typed contract, one result dataclass per answer. The kinematic
world (`sim.kinematic.KinematicWorld`) and the rendered PyBullet cell
(`sim.pybullet_backend.PybulletBackend`) implement it; so will a real robot's adapter.

Units: millimetres in the robot frame (z up), seconds, newtons. A world is not thread-safe: its
caller serialises the calls (the sim agent runs them all on one thread).

- `move(displacement, now_s=...)`: a relative Cartesian move of the tool centre point. The world
  checks the safety envelope (step, workspace box, command rate) and never raises: a refused
  move did nothing and says why with a `MoveRefusal` code; an accepted one reports what it
  executed (odometry), possibly less than asked when contact or a joint limit stopped it.
- `insert(depth_mm=..., max_force_n=...)`: the guarded move straight down by up to depth_mm,
  stopped once the contact force exceeds max_force_n. The answer has an `InsertCode`, the peak
  contact force and the physics step that measured it (None where nothing measures force).
- `camera_ids`, `observe(camera)`: what one camera sees now, either its image features
  (`Features`) or an encoded picture (`EncodedFrame`); None when it delivered no frame.
  `fault_level` says at which level `set_fault` applies a camera fault.
- `truth()`: ground truth (tool, target, goal, peg inserted, world id), for evaluation and
  recording only, never for control.
- `reset(seed=..., start_mm=..., target_mm=...)`: a fresh world (the tool at start_mm, the
  target at target_mm, else the scenario's; no peg inserted) with a new world id; the same
  cameras, and their faults stay (they belong to the cameras). A target standing on a table
  keeps its height (the rendered world takes x and y). The caller checks the set-up against the
  scenario's envelope first; a start the arm still cannot be put at raises ValueError, and
  the world is then fresh at its previous set-up. Its answer is the fresh world's truth.
- `envelope`: the robot's limits (`sim.envelope.SafetyEnvelope`: longest step, workspace box
  of the TCP, command rate), checked by the world itself on every command.
- `state()`: the robot's own state (`RobotState`): its odometry TCP, joint angles, whether it
  is stopped or its link is lost, under its world id. What a controller knows, not ground truth.
- `stop(reason)`: halt now and stay halted: every later move is refused (STOPPED) and every
  insertion too (REFUSED), until `reset()`. Idempotent; answers the state.
- `close()`: release what the world holds; it is not used afterwards.

A robot adapter is a `World` whose moves reach a real arm; `sim.conformance` checks one. A
lost connection to the arm is no exception either: its commands are refused with the LINK
code (the command may have run: the position is unknown) and `state().linked` is False.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

from protocol.faults import FaultLevel
from protocol.robot import InsertCode, MoveRefusal
from sim.scenario import Scenario

if TYPE_CHECKING:  # sim.envelope builds its answers from this module
    from sim.envelope import SafetyEnvelope

Vec3 = tuple[float, float, float]


def t3(v: ArrayLike) -> Vec3:
    """Three plain floats from a 3-vector."""
    a = np.asarray(v, dtype=float)
    return (float(a[0]), float(a[1]), float(a[2]))


def new_world_id() -> str:
    """Drawn for every fresh world: a new one tells the servo it no longer knows the robot."""
    return uuid.uuid4().hex[:12]


@dataclass(frozen=True)
class MoveAnswer:
    """What a move did: executed displacement and TCP are the robot's odometry. A refused move
    executed (0, 0, 0) and has its refusal code; a RATE refusal says how long to wait."""

    accepted: bool
    reason: str
    executed_mm: Vec3
    tcp_mm: Vec3
    refusal: MoveRefusal | None = None
    retry_after_s: float = 0.0


@dataclass(frozen=True)
class InsertAnswer:
    """How the guarded insertion ended; depth is below the target's top (0 when not in)."""

    code: InsertCode
    reason: str
    depth_mm: float
    tcp_mm: Vec3
    lateral_offset_mm: float
    peak_force_n: float | None = None
    """The largest contact force measured at any physics step (None: no force is measured)."""
    peak_step: int | None = None
    """The physics step of the insertion (from 1) at which peak_force_n was measured."""

    @property
    def inserted(self) -> bool:
        return self.code is InsertCode.INSERTED


@dataclass(frozen=True)
class Features:
    """One camera frame's image features (None: that point is not seen)."""

    camera_id: str
    width: int
    height: int
    tool_px: tuple[float, float] | None
    target_px: tuple[float, float] | None


@dataclass(frozen=True)
class EncodedFrame:
    """One camera's encoded picture (None data: the camera delivered no frame)."""

    camera_id: str
    width: int
    height: int
    encoding: str
    data: bytes | None
    render_s: float


Observation = Features | EncodedFrame


@dataclass(frozen=True)
class GroundTruth:
    """Where things really are, in the robot frame; for evaluation only."""

    world_id: str
    tool_mm: Vec3
    target_mm: Vec3
    goal_mm: Vec3
    peg_inserted: bool


@dataclass(frozen=True)
class RobotState:
    """The robot's own account of itself (odometry, not ground truth)."""

    world_id: str
    tcp_mm: Vec3
    joints_rad: tuple[float, ...]
    """Measured joint angles; () for a robot without joints (the kinematic point)."""
    stopped: bool = False
    reason: str = ""
    """Why it is stopped or unlinked ('' when it takes commands)."""
    linked: bool = True
    """False once the adapter lost its connection to the robot."""


@runtime_checkable
class World(Protocol):
    """The one contract of a world; see the module docstring for each call's meaning."""

    scenario: Scenario
    fault_level: FaultLevel
    envelope: SafetyEnvelope

    @property
    def camera_ids(self) -> tuple[str, ...]: ...

    def move(self, displacement_mm: object, *, now_s: float) -> MoveAnswer: ...

    def insert(self, *, depth_mm: float, max_force_n: float) -> InsertAnswer: ...

    def observe(self, camera_id: str) -> Observation | None: ...

    def set_fault(self, camera_id: str, kind: str, params: dict[str, float]) -> None: ...

    def truth(self) -> GroundTruth: ...

    def reset(self, *, seed: int | None = None, start_mm: Vec3 | None = None,
              target_mm: Vec3 | None = None) -> GroundTruth: ...

    def state(self) -> RobotState: ...

    def stop(self, reason: str = "stopped") -> RobotState: ...

    def close(self) -> None: ...
