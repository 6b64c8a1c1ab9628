"""A sensor unit's side of the Contract Net: answer cfps, hold at most one contract.

`ContractSide` is frozen; each handler returns the new side and the reply to send. The
unit's agent updates the `Ability` from its tracker and moves messages in and out.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

from agents.contract_net.common import BOTH, Needs, Outbox, Refusal
from agents.contract_net.evaluator import shortfall
from protocol.contract_net import (
    AcceptProposal,
    Agree,
    CallForProposals,
    Cancel,
    Failure,
    FailureCode,
    Propose,
    Refuse,
    RefuseCode,
    RejectProposal,
)
from protocol.keys import check_id
from protocol.measurement import MeasureRequest
from protocol.presence import UnitState

MAX_REMEMBERED_OFFERS = 8
"""Needs of this many recent proposals are kept, so a late spare award is checked against them."""
MAX_REMEMBERED_TASKS = 64
"""Tasks whose newest term a unit keeps (the oldest is forgotten first: long over)."""


@dataclass(frozen=True)
class Ability:
    """What the unit's camera can do right now, as its tracker judges it."""

    sees_tool: bool = False
    sees_target: bool = False
    tracking_ok: bool = False
    quality: float = 0.0
    noise_px: float | None = None
    source: Refusal | None = None
    """Why the unit's frame source cannot serve (it stalled, would not open, ended); None if it can."""

    def __post_init__(self) -> None:
        if not (isinstance(self.quality, int | float) and 0.0 <= self.quality <= 1.0):
            raise ValueError(f"quality must be within [0, 1], got {self.quality!r}")
        noise = self.noise_px
        if noise is not None and not (isinstance(noise, int | float) and 0 <= noise < math.inf):
            raise ValueError(f"noise_px must be a finite number >= 0 or None, got {noise!r}")

    def cannot_serve(self, needs: Needs) -> Refusal | None:
        """Why this ability falls short of `needs`, or None if it is enough."""
        if self.source is not None:  # a source fault is named as such, not as poor tracking
            return self.source
        if not self.tracking_ok:
            return Refusal(RefuseCode.TRACKING, "tracking is not healthy")
        return shortfall(self.sees_tool, self.sees_target, needs)


SIGHT = (RefuseCode.NO_TOOL, RefuseCode.NO_TARGET, RefuseCode.NO_TOOL_OR_TARGET)
"""Shortfalls of what a unit saw in its frames (not of its tracking or its source)."""


@dataclass(frozen=True)
class Held:
    """The one contract a unit holds."""

    contract_id: str
    manager_id: str
    conversation_id: str
    task_id: str = ""
    term: int = 0


@dataclass(frozen=True)
class ContractSide:
    """A sensor unit's contract state (immutable)."""

    unit_id: str
    camera_id: str
    ability: Ability = Ability()
    contract: Held | None = None
    offers: Mapping[str, Needs] = field(default_factory=dict)
    seq: int = 0
    terms: Mapping[str, int] = field(default_factory=dict)
    """task -> the newest term a cfp of it carried: an older one is refused (RefuseCode.TERM)."""
    tenders: Mapping[str, tuple[str, int]] = field(default_factory=dict)
    """conversation -> (task, term) of the recent proposals, for the awards that follow them."""

    def __post_init__(self) -> None:
        check_id(self.unit_id, "unit_id")
        check_id(self.camera_id, "camera_id")

    @property
    def state(self) -> UnitState:
        """Contracted if holding a contract, failed if it cannot track, else idle."""
        if self.contract is not None:
            return UnitState.CONTRACTED
        return UnitState.IDLE if self.ability.tracking_ok else UnitState.FAILED

    def with_ability(self, ability: Ability) -> ContractSide:
        """The same side with the tracker's latest judgement."""
        return replace(self, ability=ability)

    def on_cfp(self, cfp: CallForProposals, now_ns: int) -> tuple[ContractSide, Propose | Refuse]:
        """Propose if able and not contracted to another manager, else refuse with the reason.
        A cfp of an older term than the task's newest is refused (TERM); one of a newer term
        voids a contract of an older term for the task (a standby took the task over)."""
        at_term = self._at_term(cfp.task_id, cfp.term)
        if at_term is not self:
            if at_term is not None:
                return at_term.on_cfp(cfp, now_ns)
            newest = self.terms[cfp.task_id]
            stale = Refusal(RefuseCode.TERM, f"task {cfp.task_id} is in term {newest}, not {cfp.term}")
        else:
            stale = None
        out = self._outbox(now_ns)
        needs = Needs(tool=cfp.needs_tool, target=cfp.needs_target)
        why = stale or self._busy(cfp.manager_id) or self.ability.cannot_serve(needs)
        if why is not None:
            reply = out.send(
                Refuse,
                conversation_id=cfp.conversation_id,
                unit_id=self.unit_id,
                code=why.code,
                reason=why.reason,
            )
            return replace(self, seq=out.seq), reply
        bid = out.send(
            Propose,
            conversation_id=cfp.conversation_id,
            unit_id=self.unit_id,
            camera_id=self.camera_id,
            quality=self.ability.quality,
            noise_px=self.ability.noise_px,
            sees_tool=self.ability.sees_tool,
            sees_target=self.ability.sees_target,
        )
        recent = list(self.offers.items())[-(MAX_REMEMBERED_OFFERS - 1) :]
        offers = {**dict(recent), cfp.conversation_id: needs}
        recent_tenders = list(self.tenders.items())[-(MAX_REMEMBERED_OFFERS - 1) :]
        tenders = {**dict(recent_tenders), cfp.conversation_id: (cfp.task_id, cfp.term)}
        return replace(self, seq=out.seq, offers=offers, tenders=tenders), bid

    def _at_term(self, task_id: str, term: int) -> ContractSide | None:
        """The side once `term` of `task_id` is heard: None if it is older than the task's
        newest; self if nothing changes; else the newer term kept, and a contract of an older
        term for the task void (its manager no longer drives the task)."""
        newest = self.terms.get(task_id, 0)
        if term < newest:
            return None
        if term == newest:
            return self
        kept = [(t, n) for t, n in self.terms.items() if t != task_id][-(MAX_REMEMBERED_TASKS - 1):]
        held = self.contract
        if held is not None and held.task_id == task_id and held.term < term:
            held = None
        return replace(self, terms={**dict(kept), task_id: term}, contract=held)

    def on_request(
        self, request: AcceptProposal | RejectProposal | Cancel, now_ns: int
    ) -> tuple[ContractSide, Agree]:
        """Answer an accept, reject or cancel with an Agree (accepted=False when declining)."""
        out = self._outbox(now_ns)
        if request.unit_id != self.unit_id:
            why = f"addressed to {request.unit_id}, not {self.unit_id}"
            return self._answer(out, request, accepted=False, reason=why)
        if isinstance(request, AcceptProposal):
            return self._on_accept(request, out)
        if isinstance(request, RejectProposal):
            return self._answer(out, request, accepted=True)
        held = self.contract
        if held is not None and held.contract_id == request.contract_id:
            return replace(self, contract=None)._answer(out, request, accepted=True)
        return self._answer(out, request, accepted=True, reason="not held")

    def screen_measure(
        self, request: MeasureRequest, now_ns: int
    ) -> tuple[ContractSide, Failure | None]:
        """None if the request may be measured for; else the Failure to answer with."""
        held = self.contract
        why: tuple[FailureCode, str] | None
        if request.unit_id != self.unit_id:
            why = FailureCode.WRONG_UNIT, f"addressed to {request.unit_id}, not {self.unit_id}"
        elif held is None:
            why = FailureCode.NOT_HELD, f"no contract is held, not {request.contract_id}"
        elif held.contract_id != request.contract_id:
            why = (FailureCode.NOT_HELD,
                   f"contract {request.contract_id} is not held (holding {held.contract_id})")
        else:
            short = self._shortfall(held)
            # A stalled source may deliver again within the request's deadline (a sim that
            # renders nothing during a long move): the request waits for a frame like any other.
            # What the unit saw is of frames older than those asked for: the newer ones are
            # judged (see `sight_shortfall`), else asking again at once met the same answer
            # again and again until a frame came.
            if short is not None and short.code in (RefuseCode.SOURCE_STALLED, *SIGHT):
                short = None
            why = None if short is None else (short.as_failure, short.reason)
        if why is None:
            return self, None
        out = self._outbox(now_ns)
        failure = out.send(
            Failure, contract_id=request.contract_id, unit_id=self.unit_id, code=why[0],
            reason=why[1],
        )
        return replace(self, seq=out.seq), failure

    def sight_shortfall(self) -> Refusal | None:
        """What the unit last saw falls short of its contract's needs (the tool or the target
        not seen), for a measurement no newer frame came for; None if it does not."""
        short = None if self.contract is None else self._shortfall(self.contract)
        return short if short is not None and short.code in SIGHT else None

    def _shortfall(self, held: Held) -> Refusal | None:
        """Why the ability falls short of what the held contract's offer needs."""
        return self.ability.cannot_serve(self.offers.get(held.conversation_id, BOTH))

    def report_failure(
        self, code: FailureCode, reason: str, now_ns: int
    ) -> tuple[ContractSide, Failure | None]:
        """Give up the contract over the unit's own failure; None if no contract is held."""
        held = self.contract
        if held is None:
            return self, None
        out = self._outbox(now_ns)
        failure = out.send(
            Failure, contract_id=held.contract_id, unit_id=self.unit_id, code=code, reason=reason
        )
        return replace(self, seq=out.seq, contract=None), failure

    def _on_accept(self, request: AcceptProposal, out: Outbox) -> tuple[ContractSide, Agree]:
        held = self.contract
        task, _ = self.tenders.get(request.conversation_id, ("", 0))
        newest = self.terms.get(task, 0)
        if request.term < newest:
            why: str | None = f"task {task} is in term {newest}, not {request.term}"
        elif held is not None and held.contract_id == request.contract_id:
            why = None  # a repeated accept is answered the same way
        elif held is not None and held.manager_id != request.manager_id:
            why = f"already contracted to {held.manager_id}"
        else:
            needs = self.offers.get(request.conversation_id, BOTH)
            short = self.ability.cannot_serve(needs)
            why = None if short is None else short.reason
        if why is not None:
            return self._answer(out, request, accepted=False, reason=why)
        # The same manager awarding anew means it has already dropped the older contract.
        held = Held(request.contract_id, request.manager_id, request.conversation_id, task,
                    request.term)
        return replace(self, contract=held)._answer(out, request, accepted=True)

    def _answer(
        self,
        out: Outbox,
        request: AcceptProposal | RejectProposal | Cancel,
        accepted: bool,
        reason: str = "",
    ) -> tuple[ContractSide, Agree]:
        agree = out.send(
            Agree, **_reference(request), unit_id=self.unit_id, accepted=accepted, reason=reason
        )
        return replace(self, seq=out.seq), agree

    def on_manager_lost(self, manager_id: str) -> ContractSide:
        """The manager's liveliness is gone: a contract with it is void."""
        held = self.contract
        if held is None or held.manager_id != manager_id:
            return self
        return replace(self, contract=None)

    def _busy(self, manager_id: str) -> Refusal | None:
        # The own manager may bid anew: if it still held the contract it would ignore the bid.
        held = self.contract
        if held is None or held.manager_id == manager_id:
            return None
        return Refusal(RefuseCode.BUSY, f"already contracted ({held.contract_id} for {held.manager_id})")

    def _outbox(self, now_ns: int) -> Outbox:
        return Outbox(self.unit_id, self.seq, now_ns)


def _reference(request: AcceptProposal | RejectProposal | Cancel) -> dict[str, str]:
    """The id an Agree must quote for `request`."""
    if isinstance(request, RejectProposal):
        return {"conversation_id": request.conversation_id}
    return {"contract_id": request.contract_id}
