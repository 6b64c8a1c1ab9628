"""The manager's side of the Contract Net: a ledger of rounds and contracts, pure transitions.

Every transition is a method of the frozen `ContractBook` that returns a `Step`: the new
book, the messages to send (cfp to all units, accept/reject/cancel to one unit each) and the
events to log. Time comes in as `now_ns`; nothing here reads a clock or does I/O.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from enum import StrEnum

from agents.contract_net.common import BOTH, Needs, Outbox, derive_id, ms_to_ns, retender_wait_ms
from agents.contract_net.evaluator import QUALITY_FIRST, Evaluator, Ranking
from protocol.base import Message, ProtocolError
from protocol.contract_net import (
    AcceptProposal,
    Agree,
    CallForProposals,
    Cancel,
    Failure,
    FailureCode,
    Propose,
    Refuse,
    RejectProposal,
)
from protocol.keys import check_id
from protocol.telemetry import Event, EventKind

MISFIT_REASON = "failed the filter's innovation test"


@dataclass(frozen=True)
class TenderTerms:
    """Fixed terms of one manager's tenders."""

    manager_id: str
    task_id: str
    max_contractors: int = 3
    agree_ms: float = 500.0
    max_failures: int = 3
    rest_ms: float = 500.0
    """How long a unit whose contract failed waits before it may be awarded again, doubled for
    each failed contract in a row (up to MAX_BACKOFF times): a unit that keeps offering what it
    cannot do is not awarded, failed and cancelled in a tight loop."""
    term: int = 0
    """The task's term of this manager (a standby that took the task over: one more), carried
    by every cfp and award: units refuse older terms."""

    def __post_init__(self) -> None:
        check_id(self.manager_id, "manager_id")
        check_id(self.task_id, "task_id")
        for name in ("max_contractors", "max_failures"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        ms_to_ns(self.agree_ms, "agree_ms")
        ms_to_ns(self.rest_ms, "rest_ms")


class ContractStatus(StrEnum):
    """An award waits for the unit's agree; then the contract is active."""

    AWARDED = "awarded"
    ACTIVE = "active"


@dataclass(frozen=True)
class Contract:
    """One unit's contract as the manager holds it."""

    contract_id: str
    unit_id: str
    camera_id: str
    conversation_id: str
    status: ContractStatus
    agree_by_ns: int
    failures: int = 0
    bid: Propose | None = None
    """The bid it was awarded for: a unit released after an audition is a spare by it."""


@dataclass(frozen=True)
class Round:
    """An open call for proposals and the replies collected so far."""

    number: int
    conversation_id: str
    reply_by_ns: int
    needs: Needs
    bids: Mapping[str, Propose] = field(default_factory=dict)
    refusals: Mapping[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class RoundResult:
    """How a round ended; `served=False` with a reason when nobody can do the work."""

    conversation_id: str | None
    served: bool
    reason: str
    awarded: tuple[str, ...] = ()
    spares: tuple[str, ...] = ()
    turned_down: tuple[tuple[str, str], ...] = ()


@dataclass(frozen=True)
class Step:
    """The outcome of one transition."""

    book: ContractBook
    messages: tuple[Message, ...] = ()
    events: tuple[Event, ...] = ()
    result: RoundResult | None = None

    @property
    def retender(self) -> bool:
        """Whether the work must now be tendered (again)."""
        return self.book.needs_tender()


@dataclass(frozen=True)
class ContractBook:
    """Everything the manager knows about its tenders and contractors (immutable)."""

    terms: TenderTerms
    evaluator: Evaluator = QUALITY_FIRST
    iteration: int = 0
    rounds: int = 0
    round: Round | None = None
    contracts: Mapping[str, Contract] = field(default_factory=dict)
    spares: tuple[Propose, ...] = ()
    absent: frozenset[str] = frozenset()
    barred: frozenset[str] = frozenset()
    resting: Mapping[str, tuple[int, int]] = field(default_factory=dict)
    """Units whose contracts failed: (not awarded before this steady time, failed contracts in a
    row)."""
    awards: int = 0
    seq: int = 0
    late_replies: int = 0
    malformed_replies: int = 0

    # --- queries -------------------------------------------------------------------------

    def needs_tender(self) -> bool:
        """True when no round is open and fewer than the maximum contracts are held."""
        return self.round is None and len(self.contracts) < self.terms.max_contractors

    @property
    def contractors(self) -> tuple[str, ...]:
        """Units whose contract is active, sorted."""
        return tuple(
            sorted(u for u, c in self.contracts.items() if c.status is ContractStatus.ACTIVE)
        )

    @property
    def open_places(self) -> int:
        """How many more contracts may be awarded now."""
        return self.terms.max_contractors - len(self.contracts)

    def at_iteration(self, iteration: int) -> ContractBook:
        """The same book, stamping later events with the manager's `iteration`."""
        return replace(self, iteration=iteration)

    # --- tendering -----------------------------------------------------------------------

    def open_round(self, now_ns: int, deadline_ms: float, needed: Needs = BOTH) -> Step:
        """Start round n+1: a cfp with its own conversation id, replies due in `deadline_ms`.

        A round still open is abandoned; its replies then count as late.
        """
        reply_by = now_ns + ms_to_ns(deadline_ms, "deadline_ms")
        number = self.rounds + 1
        conversation = derive_id(self.terms.manager_id, f"r{number}")
        out = self._outbox(now_ns)
        out.send(
            CallForProposals,
            conversation_id=conversation,
            manager_id=self.terms.manager_id,
            task_id=self.terms.task_id,
            reply_by_ns=reply_by,
            needs_tool=needed.tool,
            needs_target=needed.target,
            max_contractors=self.terms.max_contractors,
            term=self.terms.term,
        )
        abandoned = f"; round {self.round.number} abandoned" if self.round else ""
        out.log(EventKind.TENDER, None, f"{conversation}: {needed.describe()}{abandoned}")
        rnd = Round(number, conversation, reply_by, needed)
        return self._step(out, rounds=number, round=rnd)

    def on_reply(self, reply: Propose | Refuse | ProtocolError, now_ns: int) -> Step:
        """Collect a proposal or refusal for the open round; count late and malformed ones."""
        out = self._outbox(now_ns)
        if not isinstance(reply, Propose | Refuse):
            why = reply.reason if isinstance(reply, ProtocolError) else type(reply).__name__
            out.log(EventKind.FAULT, None, f"malformed reply: {why}")
            return self._step(out, malformed_replies=self.malformed_replies + 1)
        late = self._lateness(reply, now_ns)
        if late:
            out.log(EventKind.LATE, reply.unit_id, late)
            return self._step(out, late_replies=self.late_replies + 1)
        rnd = self.round
        assert rnd is not None  # _lateness guarantees an open round
        if reply.unit_id in rnd.bids or reply.unit_id in rnd.refusals:
            out.log(EventKind.FAULT, reply.unit_id, f"second reply in {rnd.conversation_id}")
            return self._step(out, malformed_replies=self.malformed_replies + 1)
        if isinstance(reply, Refuse):
            out.log(EventKind.REFUSE, reply.unit_id, reply.reason, reply.code)
            rnd = replace(rnd, refusals={**rnd.refusals, reply.unit_id: reply.reason})
        else:
            rnd = replace(rnd, bids={**rnd.bids, reply.unit_id: reply})
        return self._step(out, round=rnd)

    def close_round(self, now_ns: int) -> Step:
        """Evaluate the open round: award the open places, keep fit losers as spares."""
        rnd = self.round
        if rnd is None:
            return Step(self, result=RoundResult(None, served=False, reason="no round is open"))
        out = self._outbox(now_ns)
        bids = [b for u, b in sorted(rnd.bids.items()) if u not in self.contracts]
        barred = [(b, MISFIT_REASON) for b in bids if b.unit_id in self.barred]
        barred += [(b, self._rest_reason(b.unit_id)) for b in bids
                   if b.unit_id not in self.barred and self._rests(b.unit_id, now_ns)]
        out_of_play = {b.unit_id for b, _ in barred}
        in_play = [b for b in bids if b.unit_id not in out_of_play]
        ranking = _sanitised(self.evaluator.rank(in_play, rnd.needs), in_play)
        places = max(self.open_places, 0)
        winners, spares = ranking.fit[:places], ranking.fit[places:]
        unfit = sorted((*ranking.unfit, *barred), key=lambda pair: pair[0].unit_id)
        book = self
        for bid in winners:
            book = book._award(bid, out, "won " + rnd.conversation_id)
        for bid in spares:
            _reject(out, bid, "kept as a spare", keep=True)
        for bid, why in unfit:
            _reject(out, bid, why, keep=False)
        turned_down = (*sorted(rnd.refusals.items()), *((b.unit_id, why) for b, why in unfit))
        result = _result(rnd, places, winners, spares, turned_down)
        if not result.served:
            out.log(EventKind.NO_CONTRACTORS, None, result.reason)
        return book._step(out, round=None, spares=tuple(spares), result=result)

    def award_spares(self, now_ns: int) -> Step:
        """Offer the open places to remembered spares, best first, without a new round."""
        out = self._outbox(now_ns)
        book = self
        remaining = list(self.spares)
        while remaining and book.open_places > 0:
            bid = remaining.pop(0)
            if bid.unit_id not in book.contracts and not book._rests(bid.unit_id, now_ns):
                book = book._award(bid, out, "spare from " + bid.conversation_id)
        return book._step(out, spares=tuple(remaining))

    def audition(self, now_ns: int) -> Step:
        """Award every remembered spare beyond the open places too, for a trial (the test moves):
        the manager then keeps the views that serve best and `release`s the others. The bids
        stay remembered, so a released unit is a spare again."""
        out = self._outbox(now_ns)
        book = self
        for bid in self.spares:
            if bid.unit_id not in book.contracts and not book._rests(bid.unit_id, now_ns):
                book = book._award(bid, out, "audition, spare from " + bid.conversation_id)
        return book._step(out)

    def release(self, unit_id: str, reason: str, now_ns: int) -> Step:
        """End an auditioned unit's contract for `reason` and keep it as a spare (its bid stays
        remembered); a unit without a contract is left alone."""
        held = self.contracts.get(unit_id)
        if held is None:
            return Step(self)
        out = self._outbox(now_ns)
        spares = self.spares
        if held.bid is not None and all(b.unit_id != unit_id for b in spares):
            spares = (*spares, held.bid)
        return replace(self, spares=spares)._end(held, out, EventKind.SPARE, reason)

    # --- the award's answer --------------------------------------------------------------

    def on_agree(self, agree: Agree, now_ns: int) -> Step:
        """Take the unit's answer to an AcceptProposal: confirm, or drop a declined award."""
        out = self._outbox(now_ns)
        held = self.contracts.get(agree.unit_id)
        if (
            held is None
            or held.status is not ContractStatus.AWARDED
            or held.contract_id != agree.contract_id
        ):
            why = f"agree for no pending award: {agree.contract_id}"
            out.log(EventKind.LATE, agree.unit_id, why)
            return self._step(out, late_replies=self.late_replies + 1)
        if now_ns > held.agree_by_ns:
            out.log(EventKind.LATE, agree.unit_id, f"agree after the deadline: {held.contract_id}")
            book = replace(self, late_replies=self.late_replies + 1)
            return book._end(held, out, EventKind.TIMEOUT, "no agree by the deadline", cancel=True)
        if not agree.accepted:
            return self._end(held, out, EventKind.REFUSE, f"declined: {agree.reason}", cancel=False)
        out.log(EventKind.AWARD, agree.unit_id, f"{held.contract_id} active")
        active = replace(held, status=ContractStatus.ACTIVE)
        return self._step(out, contracts={**self.contracts, agree.unit_id: active})

    def expire(self, now_ns: int) -> Step:
        """Lapse every award whose agree deadline has passed; the unit returns to the pool."""
        out = self._outbox(now_ns)
        book = self
        for held in sorted(self.contracts.values(), key=lambda c: c.unit_id):
            if held.status is ContractStatus.AWARDED and now_ns > held.agree_by_ns:
                book = book._end(held, out, EventKind.TIMEOUT, "no agree by the deadline").book
        return book._step(out)

    # --- contractors coming, going and failing ------------------------------------------

    def on_unit_joined(self, unit_id: str, now_ns: int) -> Step:
        """A unit appeared (or came back): it may bid from the next round on."""
        out = self._outbox(now_ns)
        out.log(EventKind.JOIN, unit_id)
        return self._step(out, absent=self.absent - {unit_id}, barred=self.barred - {unit_id})

    def on_unit_lost(self, unit_id: str, now_ns: int) -> Step:
        """A unit's liveliness is gone: drop its bid and spare place, cancel its contract."""
        out = self._outbox(now_ns)
        out.log(EventKind.LEAVE, unit_id)
        rnd = self.round
        if rnd is not None and unit_id in rnd.bids:
            rnd = replace(rnd, bids={u: b for u, b in rnd.bids.items() if u != unit_id})
        book = replace(
            self,
            round=rnd,
            absent=self.absent | {unit_id},
            spares=tuple(s for s in self.spares if s.unit_id != unit_id),
        )
        held = self.contracts.get(unit_id)
        if held is None:
            return book._step(out)
        return book._end(held, out, EventKind.CANCEL, "unit lost")

    def on_measure_ok(self, unit_id: str) -> Step:
        """A good measurement: the unit's run of failures starts again from zero."""
        held = self.contracts.get(unit_id)
        resting = {u: r for u, r in self.resting.items() if u != unit_id}
        if held is None or (held.failures == 0 and len(resting) == len(self.resting)):
            return Step(self)
        contracts = {**self.contracts, unit_id: replace(held, failures=0)}
        return Step(replace(self, contracts=contracts, resting=resting))

    def on_measure_failure(
        self, unit_id: str, reason: str, now_ns: int, code: FailureCode | None = None
    ) -> Step:
        """A measurement went unanswered or unusable; too many in a row cancel the contract.
        `code` is the unit's Failure code, None where the unit sent no Failure (silence, or a
        measurement without the target)."""
        out = self._outbox(now_ns)
        held = self.contracts.get(unit_id)
        if held is None or held.status is not ContractStatus.ACTIVE:
            out.log(EventKind.FAILURE, unit_id, f"no active contract: {reason}", code)
            return self._step(out)
        failures = held.failures + 1
        limit = self.terms.max_failures
        out.log(EventKind.FAILURE, unit_id, f"{failures}/{limit}: {reason}", code)
        if failures < limit:
            counted = replace(held, failures=failures)
            return self._step(out, contracts={**self.contracts, unit_id: counted})
        why = f"{limit} failures in a row: {reason}"
        failed = self.resting.get(unit_id, (0, 0))[1] + 1
        rest_ns = ms_to_ns(retender_wait_ms(self.terms.rest_ms, failed - 1), "rest")
        book = replace(self, resting={**self.resting, unit_id: (now_ns + rest_ns, failed)})
        return book._end(held, out, EventKind.CANCEL, why, code=code)

    def on_failure(self, failure: Failure, now_ns: int) -> Step:
        """The contractor says it cannot go on: its contract ends (it needs no cancel)."""
        out = self._outbox(now_ns)
        held = self.contracts.get(failure.unit_id)
        if held is None or held.contract_id != failure.contract_id:
            why = f"failure for no held contract: {failure.reason}"
            out.log(EventKind.LATE, failure.unit_id, why, failure.code)
            return self._step(out, late_replies=self.late_replies + 1)
        return self._end(held, out, EventKind.FAILURE, failure.reason, cancel=False,
                         code=failure.code)

    def on_misfit(self, unit_id: str, now_ns: int) -> Step:
        """The filter marked the unit's view faulty: cancel, and bar it until it rejoins."""
        out = self._outbox(now_ns)
        out.log(EventKind.INNOVATION, unit_id, MISFIT_REASON)
        book = replace(
            self,
            barred=self.barred | {unit_id},
            spares=tuple(s for s in self.spares if s.unit_id != unit_id),
        )
        held = self.contracts.get(unit_id)
        if held is None:
            return book._step(out)
        return book._end(held, out, EventKind.CANCEL, MISFIT_REASON)

    def cancel(self, unit_id: str, reason: str, now_ns: int) -> Step:
        """End a unit's contract for `reason`; a unit without one is left alone."""
        held = self.contracts.get(unit_id)
        if held is None:
            return Step(self)
        return self._end(held, self._outbox(now_ns), EventKind.CANCEL, reason)

    # --- internals -----------------------------------------------------------------------

    def _rests(self, unit_id: str, now_ns: int) -> bool:
        rest = self.resting.get(unit_id)
        return rest is not None and now_ns < rest[0]

    def _rest_reason(self, unit_id: str) -> str:
        return f"resting after {self.resting[unit_id][1]} failed contract(s) in a row"

    def _outbox(self, now_ns: int) -> Outbox:
        return Outbox(self.terms.manager_id, self.seq, now_ns, self.iteration)

    def _step(self, out: Outbox, result: RoundResult | None = None, **changes: object) -> Step:
        book = replace(self, seq=out.seq, **changes)
        return Step(book, tuple(out.messages), tuple(out.events), result)

    def _lateness(self, reply: Propose | Refuse, now_ns: int) -> str:
        rnd = self.round
        if rnd is None or reply.conversation_id != rnd.conversation_id:
            return f"reply for {reply.conversation_id}, which is not open"
        if now_ns > rnd.reply_by_ns:
            return f"reply {(now_ns - rnd.reply_by_ns) / 1e6:.3f} ms after the deadline"
        if reply.unit_id in self.absent:
            return "reply from a unit whose liveliness is gone"
        return ""

    def _award(self, bid: Propose, out: Outbox, why: str) -> ContractBook:
        number = self.awards + 1
        contract_id = derive_id(self.terms.manager_id, f"c{number}")
        out.send(
            AcceptProposal,
            conversation_id=bid.conversation_id,
            contract_id=contract_id,
            unit_id=bid.unit_id,
            manager_id=self.terms.manager_id,
            term=self.terms.term,
        )
        out.log(EventKind.AWARD, bid.unit_id, f"{contract_id} offered ({why})")
        held = Contract(
            contract_id=contract_id,
            unit_id=bid.unit_id,
            camera_id=bid.camera_id,
            conversation_id=bid.conversation_id,
            status=ContractStatus.AWARDED,
            agree_by_ns=out.now_ns + ms_to_ns(self.terms.agree_ms, "agree_ms"),
            bid=bid,
        )
        return replace(self, awards=number, contracts={**self.contracts, bid.unit_id: held})

    def _end(
        self,
        held: Contract,
        out: Outbox,
        kind: EventKind,
        reason: str,
        cancel: bool = True,
        code: FailureCode | None = None,
    ) -> Step:
        if cancel:
            out.send(Cancel, contract_id=held.contract_id, unit_id=held.unit_id, reason=reason)
        out.log(kind, held.unit_id, f"{held.contract_id} ended: {reason}", code)
        rest = {u: c for u, c in self.contracts.items() if u != held.unit_id}
        return self._step(out, contracts=rest)


def _reject(out: Outbox, bid: Propose, reason: str, keep: bool) -> None:
    out.send(
        RejectProposal,
        conversation_id=bid.conversation_id,
        unit_id=bid.unit_id,
        reason=reason,
        keep_as_spare=keep,
    )
    out.log(EventKind.SPARE if keep else EventKind.REJECT, bid.unit_id, reason)


def _sanitised(ranking: Ranking, bids: Sequence[Propose]) -> Ranking:
    """Hold a custom evaluator to the bids it was given: each once, none invented, none lost."""
    by_unit = {b.unit_id: b for b in bids}
    seen: set[str] = set()

    def first_time(units: Iterable[str]) -> list[str]:
        fresh = [u for u in units if u in by_unit and u not in seen]
        seen.update(fresh)
        return list(dict.fromkeys(fresh))

    fit = first_time(b.unit_id for b in ranking.fit)
    reasons = {b.unit_id: why for b, why in reversed(ranking.unfit)}
    unfit = first_time(b.unit_id for b, _ in ranking.unfit)
    skipped = [u for u in by_unit if u not in seen]
    return Ranking(
        fit=tuple(by_unit[u] for u in fit),
        unfit=(
            *((by_unit[u], reasons[u]) for u in unfit),
            *((by_unit[u], "not ranked by the evaluator") for u in skipped),
        ),
    )


def _result(
    rnd: Round,
    places: int,
    winners: Sequence[Propose],
    spares: Sequence[Propose],
    turned_down: Sequence[tuple[str, str]],
) -> RoundResult:
    awarded = tuple(b.unit_id for b in winners)
    kept = tuple(b.unit_id for b in spares)
    if awarded:
        served, reason = True, f"awarded {len(awarded)} of {places} open places"
    elif places == 0:
        served, reason = True, f"no open places; {len(kept)} kept as spares"
    elif not rnd.bids and not rnd.refusals:
        served, reason = False, "no proposals"
    else:
        served, reason = False, _nobody_reason(rnd, turned_down)
    return RoundResult(rnd.conversation_id, served, reason, awarded, kept, tuple(turned_down))


def _nobody_reason(rnd: Round, turned_down: Sequence[tuple[str, str]]) -> str:
    listed = "; ".join(f"{unit}: {why}" for unit, why in turned_down)
    if not rnd.bids:
        return f"all {len(rnd.refusals)} refused: {listed}"
    return f"none of {len(turned_down)} can serve: {listed}"
