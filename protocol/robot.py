"""Robot commands and results, and the simulator's ground truth."""

from __future__ import annotations

from enum import StrEnum
from typing import Literal

from pydantic import Field

from protocol.base import (
    Ident,
    Label,
    Message,
    NonNegFloat,
    NonNegInt,
    PosFloat,
    PosInt,
    Reason,
    Record,
    Vec3,
)

MAX_TAKEN_OVER_MOVES = 32
"""Executed moves the sim keeps per world for a manager that takes a task over (`TakeOver`):
between two servo steps a manager makes one move, and at most a few that show the tool."""


class MoveRefusal(StrEnum):
    """Why a robot did not execute a move: the code decides, the reason explains."""

    RATE = "rate"
    """Too soon after the last executed move: the same command may be sent again after
    `retry_after_s`."""
    LIMITS = "limits"
    """The step or its end point breaks the safety envelope: sending it again cannot help."""
    STOPPED = "stopped"
    """The robot was stopped: it takes no motion until it is reset."""
    LINK = "link"
    """The adapter lost its connection to the robot: the command may or may not have run, so
    the robot's position is unknown until it is reset."""
    TERM = "term"
    """A newer term of the command's task has been claimed (a standby manager took the task
    over): the sender no longer drives it, and sending again cannot help."""


class InsertCode(StrEnum):
    """How a guarded insertion ended: the code decides, the reason explains."""

    INSERTED = "inserted"
    """The peg is in the hole (on its floor, or as deep as asked)."""
    BLOCKED = "blocked"
    """The contact force passed the guard before the peg entered: it struck the top."""
    MISSED = "missed"
    """The peg went as deep as asked without entering the hole (beside the target)."""
    NOT_REACHED = "not_reached"
    """The arm could not follow the descent (a joint limit) before the peg entered."""
    REFUSED = "refused"
    """Bad depth or force, or a descent leaving the workspace: nothing moved."""


class ResetRefusal(StrEnum):
    """Why a robot did not reset: the code decides, the reason explains. A refused reset
    changed nothing: the robot is still in its world, under its world id."""

    LIMITS = "limits"
    """The start, or the goal the target puts the tool at, lies outside the workspace box."""
    UNREACHABLE = "unreachable"
    """The arm cannot be put at the start (out of its reach or past a joint limit)."""
    TERM = "term"
    """A newer term of the command's task has been claimed (see MoveRefusal.TERM)."""


class MoveCommand(Message):
    """A Cartesian displacement of the TCP in the robot frame."""

    kind: Literal["move_command"] = "move_command"
    command_id: Ident
    manager_id: Ident
    displacement_mm: Vec3
    test_move: bool
    step: NonNegInt | None = None
    """The fusion step (FusionStep.step) whose decision this move executes; None for a move
    outside the servo's decisions (one that shows the tool to the units)."""
    task_id: Label = ""
    """The task the command serves ('' in older messages: the term is then that of task '')."""
    term: NonNegInt = 0
    """The task's term of the sending manager: 0 for the manager that began the task, one more
    for each standby that took it over. The robot refuses a term older than the newest it saw
    for the task (MoveRefusal.TERM), so a task is never driven by two managers."""


class MoveResult(Message):
    """What the robot executed, and where its odometry puts the TCP once settled."""

    kind: Literal["move_result"] = "move_result"
    command_id: Ident
    accepted: bool
    reason: Reason
    executed_mm: Vec3
    tcp_mm: Vec3
    settled_ns: NonNegInt
    world_id: Label = ""
    """Drawn when the sim starts: a new one means a robot whose position the servo does not know."""
    refusal: MoveRefusal | None = None
    """None when accepted; else what kind of refusal it is."""
    retry_after_s: NonNegFloat = 0.0
    """For a RATE refusal: how long to wait before the command may run."""


class InsertCommand(Message):
    """The final force-guarded move straight down into the hole."""

    kind: Literal["insert_command"] = "insert_command"
    command_id: Ident
    manager_id: Ident
    depth_mm: PosFloat
    max_force_n: PosFloat
    task_id: Label = ""
    """The task the command serves ('' in older messages: the term is then that of task '')."""
    term: NonNegInt = 0
    """The task's term of the sending manager: 0 for the manager that began the task, one more
    for each standby that took it over. The robot refuses a term older than the newest it saw
    for the task (MoveRefusal.TERM), so a task is never driven by two managers."""


class InsertResult(Message):
    """Outcome of the insertion: how deep the peg went and whether it is in."""

    kind: Literal["insert_result"] = "insert_result"
    command_id: Ident
    inserted: bool
    reason: Reason
    depth_mm: float
    tcp_mm: Vec3
    code: InsertCode | None = None
    """How it ended; None only in messages recorded before insertions had codes."""
    peak_force_n: NonNegFloat | None = None
    """The largest contact force measured during the insertion (None: the world measures none)."""


class ResetCommand(Message):
    """Make the world fresh, under a new world id: the tool at `start_mm`, the target at
    `target_mm` (a target standing on a table keeps its height: only x and y are taken), the
    sim's noise drawn from `seed`, no peg inserted, no faults but the scenario's scripted ones.
    None keeps the scenario's own start, target or seed. The cameras stay."""

    kind: Literal["reset_command"] = "reset_command"
    command_id: Ident
    manager_id: Ident
    seed: NonNegInt | None = None
    start_mm: Vec3 | None = None
    target_mm: Vec3 | None = None
    task_id: Label = ""
    """The task the command serves ('' in older messages: the term is then that of task '')."""
    term: NonNegInt = 0
    """The task's term of the sending manager: 0 for the manager that began the task, one more
    for each standby that took it over. The robot refuses a term older than the newest it saw
    for the task (MoveRefusal.TERM), so a task is never driven by two managers."""


class ResetResult(Message):
    """The fresh world's id and where its tool and target are (the robot's odometry and set-up,
    not ground truth); a refusal says why nothing changed."""

    kind: Literal["reset_result"] = "reset_result"
    command_id: Ident
    accepted: bool
    reason: Reason
    world_id: Label
    """The world the robot is in after this command: new when accepted."""
    tcp_mm: Vec3
    settled_ns: NonNegInt
    """When the fresh world stood still: frames captured after it show the fresh world."""
    refusal: ResetRefusal | None = None


class TakeOver(Message):
    """A standby manager claims the next term of a task whose manager is gone, and asks which
    moves the robot executed since `since_command_id` (the command the last published servo
    step followed; '' for the world's start): the robot refuses older terms from then on, so
    the answer is final and no move of the old manager runs after it."""

    kind: Literal["take_over"] = "take_over"
    command_id: Ident
    manager_id: Ident
    task_id: Ident
    term: PosInt
    since_command_id: Label = ""


class ExecutedMove(Record):
    """One move the robot executed, as its MoveResult said."""

    command_id: Ident
    executed_mm: Vec3
    settled_ns: NonNegInt
    test_move: bool
    step: NonNegInt | None = None
    """The fusion step whose decision it executed (None: a move that showed the tool)."""


class TakeOverResult(Message):
    """The claim's answer: accepted (the robot now obeys only `term` or newer for the task), and
    the moves executed after `since_command_id`, oldest first (`found` False: that command is
    not in the robot's memory of this world, so what ran since is unknown)."""

    kind: Literal["take_over_result"] = "take_over_result"
    command_id: Ident
    accepted: bool
    reason: Reason
    refusal: MoveRefusal | None = None
    world_id: Label
    term: NonNegInt
    """The newest term the robot knows for the task (the claim's, when accepted)."""
    found: bool
    moves: tuple[ExecutedMove, ...] = Field(default=(), max_length=MAX_TAKEN_OVER_MOVES)
    settled_ns: NonNegInt
    """When the robot last stood still: frames after it show where it is now."""


class Truth(Message):
    """Ground truth from the simulator, for evaluation and recording only, never for control.

    `command_id` names the last command the robot executed (empty before the first): the truth
    that belongs to a servo step is the one of the step's world and executed command, whatever
    truth was heard last.
    """

    kind: Literal["truth"] = "truth"
    tcp_mm: Vec3
    target_mm: Vec3
    goal_mm: Vec3
    peg_inserted: bool
    command_id: Label = ""
    world_id: Label = ""
