"""What the manager fed its fusion and what it decided, step by step, so a recording can be
re-run offline and checked bit for bit (`netfusion replay --check`)."""

from __future__ import annotations

from typing import Literal

from pydantic import JsonValue

from protocol.base import Ident, Label, Message, NonNegFloat, NonNegInt, Reason, Record, Vec2, Vec3


class ViewObservation(Record):
    """One camera's tracked positions as the servo received them."""

    camera_id: Ident
    tool_px: Vec2
    target_px: Vec2
    noise_px: NonNegFloat | None = None


class StepShare(Record):
    """A unit's share of a fusion step as the manager received it (decentralised fusion)."""

    camera_id: Ident
    info: tuple[float, float, float, float, float, float, float, float, float]
    vector: Vec3
    nis: NonNegFloat


class TaskStart(Message):
    """A task begins; `servo` is the fusion configuration (netfusion's ServoConfig as JSON)."""

    kind: Literal["task_start"] = "task_start"
    manager_id: Ident
    task_id: Ident
    servo: JsonValue
    servo_version: NonNegInt = 1
    """The fusion's algorithm version (netfusion.servo.SERVO_VERSION); 1 in older recordings."""
    term: NonNegInt = 0
    """The task's term of this manager (see MoveCommand.term): 0 for the one that began it."""
    resumes: Ident | None = None
    """The manager whose fusion steps this one continues (a standby that took the task over:
    its servo is that manager's, rebuilt from its steps); None: a fresh servo."""


class FusionStep(Message):
    """One call of the servo: its inputs (observations, executed move) and its decision."""

    kind: Literal["fusion_step"] = "fusion_step"
    manager_id: Ident
    task_id: Ident
    step: NonNegInt
    observations: tuple[ViewObservation, ...]
    executed_mm: Vec3 | None
    decision: Literal["test", "correction", "done"]
    command_mm: Vec3 | None
    reason: Reason = ""
    xi: Vec3 | None = None
    pinhole_offset: tuple[Ident, ...] = ()
    """Cameras whose goal offset this step projected with a pinhole fit (the rest: parallel)."""
    command_id: Label = ""
    """The robot command executed last before this step's observations ('' before any move)."""
    world_id: Label = ""
    """The sim (robot) that executed it: with `command_id`, the key of this step's ground truth."""
    done_code: Label = ""
    """Where the decision is done: how the servo ended (netfusion.servo.DoneCode), '' otherwise."""
    done_sigma_mm: NonNegFloat | None = None
    """Where done: the 1-sigma it stated for the final error (None: none stated)."""
    done_verified: bool = False
    done_unverified: Reason = ""
    """Where done and not verified: why not."""
    shares: tuple[StepShare, ...] = ()
    """Decentralised fusion: the units' shares the servo was given (empty: central fusion)."""
    supplied: tuple[Ident, ...] = ()
    """Cameras whose share the fused state summed as their unit computed it (the others' the
    servo computed itself: see netfusion.servo.FusionServo.view_prior)."""


class HistoryRequest(Message):
    """Asks a manager for its current task so far: its TaskStart and its fusion steps numbered
    `from_step` on, one page of them (a late viewer or standby catches up from it)."""

    kind: Literal["history_request"] = "history_request"
    from_step: NonNegInt = 0


class TaskHistory(Message):
    """One page of a manager's current task: its TaskStart and the steps it published from
    `from_step` on, as many as fit a page (protocol.key_rules.HISTORY_PAGE); the asker asks
    again from the step after the last one until it reaches `next_step`."""

    kind: Literal["task_history"] = "task_history"
    manager_id: Ident
    start: TaskStart | None
    """The task's TaskStart (None: no task begun)."""
    from_step: NonNegInt
    steps: tuple[FusionStep, ...]
    """Steps `from_step`, `from_step` + 1, ...: none where the manager holds no such step."""
    next_step: NonNegInt
    """The number the task's next step will carry: the steps so far end just before it."""
