"""Contract Net performatives (FIPA SC00029H): cfp, propose/refuse, accept/reject, cancel.

A Refuse and a Failure carry a required `code`: they pass only between live agents (a recording
keeps them as JSON inside QueryLogs and never decodes them back), so no old form needs reading.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Literal, Self

from pydantic import model_validator

from protocol.base import Ident, Message, NonNegFloat, NonNegInt, PosInt, Reason, Unit


class RefuseCode(StrEnum):
    """Why a unit declines a cfp: the code decides, the `reason` explains."""

    BUSY = "busy"
    """Contracted to another manager: asking again cannot help until that contract ends."""
    TRACKING = "tracking"
    """Its tracking is not healthy (no frame yet, or frozen input)."""
    NO_TOOL = "no_tool"
    """It does not see the tool the task needs."""
    NO_TARGET = "no_target"
    """It does not see the target the task needs."""
    NO_TOOL_OR_TARGET = "no_tool_or_target"
    """It sees neither of the two the task needs."""
    SOURCE_UNAVAILABLE = "source_unavailable"
    """Its frame source does not open (a wrong URL, a camera not there) or broke off."""
    SOURCE_STALLED = "source_stalled"
    """Its frame source is open but has delivered no frame for too long (a stream that stopped)."""
    SOURCE_ENDED = "source_ended"
    """Its frame source ended (a video file played to its end)."""
    TERM = "term"
    """A newer term of the task was tendered (a standby manager took it over): the caller no
    longer drives the task."""


class FailureCode(StrEnum):
    """Why a contractor sends no measurement: the code decides, the `reason` explains."""

    NO_FRAME = "no_frame"
    """No frame newer than the request arrived in time."""
    TOOL_UNKNOWN = "tool_unknown"
    """The tool was not found yet; it is found from its motion, so the manager moves the robot."""
    NO_TOOL = "no_tool"
    """The tool is not seen (lost by the tracker, or hidden)."""
    NO_TARGET = "no_target"
    """The target is not seen."""
    NO_TOOL_OR_TARGET = "no_tool_or_target"
    """Neither is seen."""
    TRACKING = "tracking"
    """The unit's tracking is not healthy."""
    FROZEN = "frozen"
    """The input froze (identical frames): the unit has given its contract up."""
    WRONG_UNIT = "wrong_unit"
    """The request was addressed to another unit."""
    NOT_HELD = "not_held"
    """The unit holds no such contract."""
    SOURCE_UNAVAILABLE = "source_unavailable"
    """The unit's frame source does not open or broke off (see RefuseCode)."""
    SOURCE_STALLED = "source_stalled"
    """The unit's frame source delivers no frames any more."""
    SOURCE_ENDED = "source_ended"
    """The unit's frame source ended."""
    TARGET_NOT_FOUND = "target_not_found"
    """A target named in another view was not found along its epipolar line in this one."""


class CallForProposals(Message):
    """A manager's tender for measurement work; replies are due by `reply_by_ns`."""

    kind: Literal["cfp"] = "cfp"
    conversation_id: Ident
    manager_id: Ident
    task_id: Ident
    reply_by_ns: NonNegInt
    needs_tool: bool = True
    needs_target: bool = True
    max_contractors: PosInt
    term: NonNegInt = 0
    """The task's term of the manager (see protocol.robot.MoveCommand.term): a unit refuses an
    older one than it saw for the task (RefuseCode.TERM), and a newer one voids its contract of
    an older term for the task."""


class Propose(Message):
    """A sensor unit's bid: what its camera sees and how well."""

    kind: Literal["propose"] = "propose"
    conversation_id: Ident
    unit_id: Ident
    camera_id: Ident
    quality: Unit
    noise_px: NonNegFloat | None
    sees_tool: bool
    sees_target: bool


class Refuse(Message):
    """A sensor unit declines a cfp: `code` says why to programs, `reason` to people."""

    kind: Literal["refuse"] = "refuse"
    conversation_id: Ident
    unit_id: Ident
    code: RefuseCode
    reason: Reason


class AcceptProposal(Message):
    """The manager awards a contract to a bidder; the unit acknowledges with `Agree`."""

    kind: Literal["accept_proposal"] = "accept_proposal"
    conversation_id: Ident
    contract_id: Ident
    unit_id: Ident
    manager_id: Ident
    term: NonNegInt = 0
    """The term of the tender it awards (see CallForProposals.term)."""


class RejectProposal(Message):
    """The manager turns a bid down; a spare may be awarded later without a new tender."""

    kind: Literal["reject_proposal"] = "reject_proposal"
    conversation_id: Ident
    unit_id: Ident
    reason: Reason
    keep_as_spare: bool


class Cancel(Message):
    """The initiator ends a running contract."""

    kind: Literal["cancel"] = "cancel"
    contract_id: Ident
    unit_id: Ident
    reason: Reason


class Agree(Message):
    """A unit's acknowledgement of accept, reject or cancel; `accepted=False` means it declined."""

    kind: Literal["agree"] = "agree"
    contract_id: Ident | None = None
    conversation_id: Ident | None = None
    unit_id: Ident
    accepted: bool
    reason: Reason = ""

    @model_validator(mode="after")
    def _refers_to_something(self) -> Self:
        if self.contract_id is None and self.conversation_id is None:
            raise ValueError("an agree needs a contract_id or a conversation_id")
        return self


class Failure(Message):
    """A contractor cannot do (or stopped doing) the contracted work: `code` says why to
    programs, `reason` to people."""

    kind: Literal["failure"] = "failure"
    contract_id: Ident
    unit_id: Ident
    code: FailureCode
    reason: Reason
    capture_ns: NonNegInt | None = None
    """A measurement's failure: the capture stamp of the newest frame the unit judged (None:
    it judged none). Asked again, the same frames give the same answer: a retry asks for
    frames newer than this one."""


ProposalReply = Propose | Refuse
"""What the cfp queryable answers."""

ContractRequest = AcceptProposal | RejectProposal | Cancel
"""What the contract queryable accepts; each is answered with an `Agree`."""
