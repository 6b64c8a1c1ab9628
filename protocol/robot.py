"""Robot commands and results, and the simulator's ground truth."""

from __future__ import annotations

from typing import Literal

from protocol.base import Ident, Message, NonNegInt, PosFloat, Vec3


class MoveCommand(Message):
    """A Cartesian displacement of the TCP in the robot frame."""

    kind: Literal["move_command"] = "move_command"
    command_id: Ident
    manager_id: Ident
    displacement_mm: Vec3
    test_move: bool


class MoveResult(Message):
    """What the robot executed, and where its odometry puts the TCP once settled."""

    kind: Literal["move_result"] = "move_result"
    command_id: Ident
    accepted: bool
    reason: str
    executed_mm: Vec3
    tcp_mm: Vec3
    settled_ns: NonNegInt
    world_id: str = ""
    """Drawn when the sim starts: a new one means a robot whose position the servo does not know."""


class InsertCommand(Message):
    """The final force-guarded move straight down into the hole."""

    kind: Literal["insert_command"] = "insert_command"
    command_id: Ident
    manager_id: Ident
    depth_mm: PosFloat
    max_force_n: PosFloat


class InsertResult(Message):
    """Outcome of the insertion: how deep the peg went and whether it is in."""

    kind: Literal["insert_result"] = "insert_result"
    command_id: Ident
    inserted: bool
    reason: str
    depth_mm: float
    tcp_mm: Vec3


class Truth(Message):
    """Ground truth from the simulator, for evaluation and recording only, never for control."""

    kind: Literal["truth"] = "truth"
    tcp_mm: Vec3
    target_mm: Vec3
    goal_mm: Vec3
    peg_inserted: bool
