"""What the manager reports: filter state per iteration, task outcome, and query traffic."""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated, Literal

from pydantic import Field, JsonValue, ValidationInfo, field_validator

from protocol.base import (
    Ident,
    KeyText,
    Label,
    Message,
    NonNegFloat,
    NonNegInt,
    Reason,
    Record,
    Vec3,
)
from protocol.contract_net import FailureCode, RefuseCode

MAX_TELEMETRY_EVENTS = 64
"""Events one Telemetry carries at most: the newest; `events_dropped` counts the older ones."""
MAX_RESULT_EVENTS = 128
"""Events a TaskResult carries at most: the task's newest; `events_dropped` counts the rest.
With MAX_REASON_CHARS details either message stays far under the codec's size limit."""


class EventKind(StrEnum):
    """Things that happen to the contractor set during a task."""

    JOIN = "join"
    LEAVE = "leave"
    TENDER = "tender"
    AWARD = "award"
    REFUSE = "refuse"
    REJECT = "reject"
    SPARE = "spare"
    CANCEL = "cancel"
    FAILURE = "failure"
    TIMEOUT = "timeout"
    INNOVATION = "innovation"
    FAULT = "fault"
    LATE = "late"
    NO_CONTRACTORS = "no_contractors"
    PAUSE = "pause"
    """The task was paused (a TaskControl): the move under way finished, no new one until resumed."""
    RESUME = "resume"
    TAKEOVER = "takeover"
    """A standby manager took the task over: `elapsed_ms` from the liveliness loss of the one
    before to its first accepted award or move."""


class Event(Record):
    """One happening, with the unit it concerns (if any) and the manager's iteration."""

    kind: EventKind
    unit_id: Ident | None = None
    detail: Reason = ""
    iteration: NonNegInt
    code: RefuseCode | FailureCode | None = None
    """The code of the Refuse (a `refuse` event) or Failure (any other) the event reports; None
    where it reports neither, and in recordings made before codes existed."""
    elapsed_ms: NonNegFloat | None = None
    """How long it took, where the event measures that (a takeover); None elsewhere."""

    @field_validator("code", mode="before")
    @classmethod
    def _code_of_kind(cls, v: object, info: ValidationInfo) -> object:
        # The two enums share values ("tracking"): the kind says which one a value belongs to.
        if v is None or "kind" not in info.data:
            return v
        return (RefuseCode if info.data["kind"] is EventKind.REFUSE else FailureCode)(v)


class Telemetry(Message):
    """The manager's filter state after one iteration; `events` are those since the last one."""

    kind: Literal["telemetry"] = "telemetry"
    manager_id: Ident
    task_id: Ident
    iteration: NonNegInt
    phase: Label
    xi: Vec3
    xi_var: tuple[NonNegFloat, NonNegFloat, NonNegFloat]
    distance_mm: NonNegFloat | None
    distance_sigma_mm: NonNegFloat | None
    contractors: tuple[Ident, ...]
    command_mm: Vec3 | None
    rejected_messages: NonNegInt
    late_replies: NonNegInt
    events: Annotated[tuple[Event, ...], Field(max_length=MAX_TELEMETRY_EVENTS)] = ()
    events_dropped: NonNegInt = 0
    """Events since the last Telemetry that did not fit in `events` (the oldest)."""


class TaskCode(StrEnum):
    """How a task ended, for programs; the result's `reason` explains it to people."""

    CONVERGED = "converged"
    """The servo's criterion fired and was verified (and no insertion was asked for)."""
    UNVERIFIED = "unverified"
    """The criterion fired on the filter but could not be verified (and no insertion was asked
    for): see `unverified`."""
    INSERTED = "inserted"
    INSERT_FAILED = "insert_failed"
    """The criterion fired, and the insertion did not go in (see the reason)."""
    INSERT_UNANSWERED = "insert_unanswered"
    ITERATION_LIMIT = "iteration_limit"
    TOO_FEW_VIEWS = "too_few_views"
    """Fewer than two usable cameras: none staffed, or the servo had too few to fuse."""
    TOOL_NOT_FOUND = "tool_not_found"
    TARGET_NOT_FOUND = "target_not_found"
    """A target named in one view could not be given a template there, or was found in too few
    other views to fuse (the reason names each view's failure)."""
    ROBOT_FAILED = "robot_failed"
    """A move was refused or not answered within its deadline."""
    DEADLINE = "deadline"
    STOPPED = "stopped"
    SUPERSEDED = "superseded"
    """A newer term of the task was claimed (a standby took it over): this manager stopped."""


class TaskResult(Message):
    """How a task ended; failure is a result with a reason, not an exception.

    Where the servo's criterion fired, `sigma_mm` states the 1-sigma of the final position error
    (the filter's and the goal's own), and `verified` says whether the views left could check
    each other; `unverified` says why not.
    """

    kind: Literal["task_result"] = "task_result"
    manager_id: Ident
    task_id: Ident
    success: bool
    reason: Reason
    code: TaskCode | None = None
    """None only in recordings made before codes existed."""
    sigma_mm: NonNegFloat | None = None
    verified: bool = False
    unverified: Reason = ""
    iterations: NonNegInt
    contractors: tuple[Ident, ...]
    events: Annotated[tuple[Event, ...], Field(max_length=MAX_RESULT_EVENTS)]
    events_dropped: NonNegInt = 0
    """The task's events that did not fit in `events` (the oldest)."""


class TaskControl(Message):
    """Pause or resume a manager's task, asked on `manager/<id>/control`: a paused manager
    finishes the move under way, then makes no other until resumed (its deadline waits too)."""

    kind: Literal["task_control"] = "task_control"
    manager_id: Ident
    action: Literal["pause", "resume"]


class TaskControlAck(Message):
    """The manager's answer to a TaskControl: whether its task is paused now."""

    kind: Literal["task_control_ack"] = "task_control_ack"
    manager_id: Ident
    task_id: Ident
    paused: bool
    iteration: NonNegInt


class QueryReply(Record):
    """One reply to a query: the replying key, whether it was an ok reply, and its payload."""

    key: KeyText
    ok: bool
    payload: JsonValue


class QueryLog(Message):
    """A query and its replies, republished by the querier because subscribers never see queries."""

    kind: Literal["query_log"] = "query_log"
    key: KeyText
    request: JsonValue
    replies: tuple[QueryReply, ...]
    elapsed_ms: NonNegFloat
