"""Contract Net performatives (FIPA SC00029H): cfp, propose/refuse, accept/reject, cancel."""

from __future__ import annotations

from typing import Literal, Self

from pydantic import model_validator

from protocol.base import Ident, Message, NonNegFloat, NonNegInt, PosInt, Reason, Unit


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
    """A sensor unit declines a cfp, saying why."""

    kind: Literal["refuse"] = "refuse"
    conversation_id: Ident
    unit_id: Ident
    reason: Reason


class AcceptProposal(Message):
    """The manager awards a contract to a bidder; the unit acknowledges with `Agree`."""

    kind: Literal["accept_proposal"] = "accept_proposal"
    conversation_id: Ident
    contract_id: Ident
    unit_id: Ident
    manager_id: Ident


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
    """A contractor cannot do (or stopped doing) the contracted work."""

    kind: Literal["failure"] = "failure"
    contract_id: Ident
    unit_id: Ident
    reason: Reason


ProposalReply = Propose | Refuse
"""What the cfp queryable answers."""

ContractRequest = AcceptProposal | RejectProposal | Cancel
"""What the contract queryable accepts; each is answered with an `Agree`."""
