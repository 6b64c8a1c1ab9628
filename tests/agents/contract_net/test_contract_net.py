"""Contract Net state machines: manager's book against real sensor-unit sides, in memory."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.contract_net import (
    BOTH,
    MISFIT_REASON,
    Ability,
    ContractBook,
    ContractSide,
    ContractStatus,
    Needs,
    Ranking,
    Step,
    TenderTerms,
    derive_id,
)
from protocol import (
    AcceptProposal,
    Agree,
    CallForProposals,
    Cancel,
    EventKind,
    Failure,
    FailureCode,
    MeasureRequest,
    Propose,
    ProtocolError,
    Refuse,
    RefuseCode,
    RejectProposal,
    decode,
    encode,
)

MS = 1_000_000
ABLE = Ability(sees_tool=True, sees_target=True, tracking_ok=True, quality=0.8, noise_px=1.0)


def unit(i: int, quality: float = 0.5, noise: float | None = 1.0, target: bool = True):
    ability = Ability(True, target, True, quality, noise)
    return ContractSide(f"u{i}", f"cam{i}").with_ability(ability)


def four_units() -> list[ContractSide]:
    """u3 cannot see the target; u2 is best, then u1, then u0 (equal quality, more noise)."""
    return [unit(0, 0.6, 2.0), unit(1, 0.6, 1.0), unit(2, 0.9, 3.0), unit(3, 0.95, 0.5, False)]


def book(max_contractors: int = 3, **kw) -> ContractBook:
    return ContractBook(TenderTerms("mgr", "task", max_contractors=max_contractors, **kw))


@dataclass
class Net:
    """A manager's book and its units, passing messages directly (the agents' job on Zenoh)."""

    book: ContractBook
    units: dict[str, ContractSide]
    now: int = 0
    log: list[Step] = field(default_factory=list)

    def apply(self, step: Step) -> Step:
        self.book = step.book
        self.log.append(step)
        return step

    def tender(self, deadline_ms: float = 50.0, needs: Needs = BOTH) -> Step:
        cfp = self.apply(self.book.open_round(self.now, deadline_ms, needs)).messages[0]
        assert isinstance(cfp, CallForProposals)
        for uid, side in sorted(self.units.items()):
            self.units[uid], reply = side.on_cfp(cfp, self.now + MS)
            self.apply(self.book.on_reply(reply, self.now + 2 * MS))
        return self.deliver(self.apply(self.book.close_round(self.now + 3 * MS)))

    def deliver(self, step: Step, answer: bool = True) -> Step:
        """Send the step's requests to their units and feed accept answers back."""
        for msg in step.messages:
            if isinstance(msg, AcceptProposal | RejectProposal | Cancel):
                side, agree = self.units[msg.unit_id].on_request(msg, self.now + 4 * MS)
                self.units[msg.unit_id] = side
                if isinstance(msg, AcceptProposal) and answer:
                    self.apply(self.book.on_agree(agree, self.now + 5 * MS))
        return step


def awarded_round(b: ContractBook, sides: Sequence[ContractSide]) -> Step:
    """One round at t=0 with replies at 1..2 ns, closed at 3 ns, nothing delivered back."""
    opened = b.open_round(0, 10)
    b = opened.book
    for side in sides:
        b = b.on_reply(side.on_cfp(opened.messages[0], 1)[1], 2).book
    return b.close_round(3)


def kinds(step: Step) -> list[EventKind]:
    return [e.kind for e in step.events]


def sent(step: Step, cls: type) -> list:
    return [m for m in step.messages if isinstance(m, cls)]


# --- happy paths -------------------------------------------------------------------------


def test_three_contracted_when_one_of_four_cannot_see_the_target() -> None:
    net = Net(book(3), {s.unit_id: s for s in four_units()})
    step = net.tender()
    assert step.result is not None and step.result.served
    assert step.result.awarded == ("u2", "u1", "u0")
    assert step.result.turned_down == (("u3", "does not see the target"),)
    assert net.book.contractors == ("u0", "u1", "u2")
    assert not net.book.needs_tender()
    refusals = [s for s in net.log if EventKind.REFUSE in kinds(s)]
    assert [(s.events[0].unit_id, s.events[0].code) for s in refusals] == [("u3", RefuseCode.NO_TARGET)]
    assert {u: s.contract is not None for u, s in net.units.items()} == {
        "u0": True, "u1": True, "u2": True, "u3": False,
    }  # fmt: skip
    # Refusers get no reject (FIPA: the conversation ended with their refuse).
    assert all(m.unit_id != "u3" for m in step.messages)


def test_two_contracted_and_a_spare_when_max_is_two() -> None:
    net = Net(book(2), {s.unit_id: s for s in four_units()})
    step = net.tender()
    assert step.result is not None
    assert (step.result.awarded, step.result.spares) == (("u2", "u1"), ("u0",))
    (spare,) = sent(step, RejectProposal)
    assert (spare.unit_id, spare.keep_as_spare) == ("u0", True)
    assert [s.unit_id for s in net.book.spares] == ["u0"]
    assert EventKind.SPARE in kinds(step)
    assert net.units["u0"].contract is None


def test_unfit_bidder_is_rejected_without_a_spare_place() -> None:
    b = book(2).open_round(0, 10).book
    blind = Propose(
        sender="u9", seq=0, stamp_ns=1, conversation_id="mgr.r1", unit_id="u9",
        camera_id="c9", quality=1.0, noise_px=0.0, sees_tool=True, sees_target=False,
    )  # fmt: skip
    step = b.on_reply(blind, 2).book.close_round(3)
    (reject,) = sent(step, RejectProposal)
    assert (reject.keep_as_spare, reject.reason) == (False, "does not see the target")
    assert step.result is not None and not step.result.served
    assert step.result.reason == "none of 1 can serve: u9: does not see the target"


def test_messages_survive_the_wire_codec() -> None:
    net = Net(book(2), {s.unit_id: s for s in four_units()})
    for step in [net.tender(), *net.log]:
        for msg in step.messages:
            assert decode(encode(msg)) == msg
    seqs = [m.seq for s in net.log for m in s.messages]
    assert seqs == list(range(len(seqs)))  # the book's own gap-free header sequence


# --- late, malformed, lapsed ---------------------------------------------------------------


def test_late_other_round_and_malformed_replies_are_counted_and_ignored() -> None:
    sides = four_units()
    b = book().open_round(0, 10).book
    cfp = CallForProposals(
        sender="mgr", seq=0, stamp_ns=0, conversation_id="mgr.r1", manager_id="mgr",
        task_id="task", reply_by_ns=10 * MS, max_contractors=3,
    )  # fmt: skip
    _, on_time = sides[0].on_cfp(cfp, 1)
    _, late = sides[1].on_cfp(cfp, 1)
    other = cfp.model_copy(update={"conversation_id": "mgr.r0"})
    _, stale = sides[2].on_cfp(other, 1)
    b = b.on_reply(on_time, 5 * MS).book
    step = b.on_reply(late, 11 * MS)
    assert kinds(step) == [EventKind.LATE] and "after the deadline" in step.events[0].detail
    b = step.book.on_reply(stale, 5 * MS).book
    b = b.on_reply(ProtocolError("not json"), 5 * MS).book
    b = b.on_reply(on_time, 6 * MS).book  # the same unit twice
    assert (b.late_replies, b.malformed_replies) == (2, 2)
    assert b.round is not None and list(b.round.bids) == ["u0"]
    closed = b.close_round(12 * MS).book
    assert closed.on_reply(on_time, 13 * MS).book.late_replies == 3


def test_award_without_agree_lapses_and_unit_returns_to_the_pool() -> None:
    step = awarded_round(book(1, agree_ms=20.0), [unit(0)])
    (accept,) = sent(step, AcceptProposal)
    pending = step.book
    assert pending.contracts["u0"].status is ContractStatus.AWARDED
    assert not pending.needs_tender() and pending.expire(3 + 20 * MS).messages == ()
    lapsed = pending.expire(4 + 20 * MS)
    (cancel,) = sent(lapsed, Cancel)
    assert cancel.contract_id == accept.contract_id
    assert EventKind.TIMEOUT in kinds(lapsed)
    assert lapsed.book.contracts == {} and lapsed.retender
    _, agree = unit(0).on_request(accept, 5)
    assert lapsed.book.on_agree(agree, 30 * MS).book.late_replies == 1
    # An agree that arrives after its deadline but before expire() is late too.
    too_late = pending.on_agree(agree, 4 + 20 * MS)
    assert too_late.book.contracts == {} and too_late.book.late_replies == 1
    assert sent(too_late, Cancel)[0].contract_id == accept.contract_id


def test_declined_award_is_dropped() -> None:
    step = awarded_round(book(2), four_units()[:2])
    blinded = four_units()[1].with_ability(Ability())
    accept = next(m for m in sent(step, AcceptProposal) if m.unit_id == "u1")
    _, agree = blinded.on_request(accept, 4)
    assert (agree.accepted, agree.reason) == (False, "tracking is not healthy")
    after = step.book.on_agree(agree, 5)
    assert "u1" not in after.book.contracts and after.retender
    assert sent(after, Cancel) == [] and EventKind.REFUSE in kinds(after)


# --- contracts ending ------------------------------------------------------------------------


def test_unit_lost_cancels_then_spare_is_awarded_directly() -> None:
    net = Net(book(2), {s.unit_id: s for s in four_units()})
    net.tender()
    lost = net.apply(net.book.on_unit_lost("u2", 10 * MS))
    (cancel,) = sent(lost, Cancel)
    assert (cancel.unit_id, cancel.reason) == ("u2", "unit lost")
    assert kinds(lost) == [EventKind.LEAVE, EventKind.CANCEL] and lost.retender
    step = net.deliver(net.apply(net.book.award_spares(11 * MS)))
    (accept,) = sent(step, AcceptProposal)
    assert (accept.unit_id, accept.conversation_id) == ("u0", "mgr.r1")
    assert net.book.contractors == ("u0", "u1") and net.book.spares == ()
    assert not net.book.needs_tender()
    # A lost unit's in-flight reply is late; once it rejoins it bids again.
    net.book = net.book.on_unit_lost("u1", 12 * MS).book
    assert net.book.award_spares(13 * MS).messages == ()  # no spares left: a full round
    net.book = net.book.on_unit_joined("u2", 14 * MS).book
    net.units["u2"] = ContractSide("u2", "cam2").with_ability(ABLE)  # restarted process
    net.now = 20 * MS
    step = net.tender()
    assert step.result is not None and step.result.awarded == ("u2",)
    assert net.book.contractors == ("u0", "u2")


def test_an_audition_contracts_the_spares_and_a_release_makes_a_spare_again() -> None:
    # Two places, four units: u2 and u1 win, u0 is kept as a spare (u3 cannot see the target).
    net = Net(book(2), {s.unit_id: s for s in four_units()})
    net.tender()
    step = net.deliver(net.apply(net.book.audition(10 * MS)))
    (accept,) = sent(step, AcceptProposal)
    assert (accept.unit_id, accept.conversation_id) == ("u0", "mgr.r1")
    assert net.book.contractors == ("u0", "u1", "u2") and not net.book.needs_tender()
    assert net.units["u0"].contract is not None
    # The audition over, the manager keeps u0 and u2: u1 is released, told so by a Cancel, and
    # becomes the spare that fills the next open place without a new round.
    released = net.deliver(net.apply(net.book.release("u1", "audition over", 20 * MS)))
    (cancel,) = sent(released, Cancel)
    assert (cancel.unit_id, cancel.reason) == ("u1", "audition over")
    assert kinds(released) == [EventKind.SPARE] and net.units["u1"].contract is None
    assert net.book.contractors == ("u0", "u2") and not net.book.needs_tender()
    assert {b.unit_id for b in net.book.spares} == {"u0", "u1"}
    assert net.book.award_spares(21 * MS).messages == ()  # no open place
    net.apply(net.book.on_unit_lost("u2", 30 * MS))
    step = net.deliver(net.apply(net.book.award_spares(31 * MS)))
    (accept,) = sent(step, AcceptProposal)
    assert accept.unit_id == "u1" and net.book.contractors == ("u0", "u1")
    assert net.book.release("u9", "not held", 32 * MS).messages == ()


def test_an_audition_without_spares_awards_nothing() -> None:
    net = Net(book(3), {s.unit_id: s for s in four_units()})
    net.tender()
    assert net.book.spares == () and net.book.audition(10 * MS).messages == ()


def test_lost_spare_is_not_awarded_and_a_lost_units_reply_is_late() -> None:
    net = Net(book(1), {s.unit_id: s for s in four_units()})
    net.tender()
    assert [s.unit_id for s in net.book.spares] == ["u1", "u0"]
    net.book = net.book.on_unit_lost("u1", 10 * MS).book
    net.book = net.book.cancel("u2", "operator", 11 * MS).book
    (accept,) = sent(net.book.award_spares(12 * MS), AcceptProposal)
    assert accept.unit_id == "u0"
    opened = net.book.open_round(13 * MS, 10)
    _, bid = net.units["u1"].on_cfp(opened.messages[0], 13 * MS)
    step = opened.book.on_reply(bid, 14 * MS)
    assert step.book.late_replies == 1 and "liveliness is gone" in step.events[0].detail
    assert step.book.close_round(15 * MS).result.reason == "no proposals"


def test_repeated_measurement_failures_cancel_and_a_success_resets_the_count() -> None:
    net = Net(book(3, max_failures=3), {s.unit_id: s for s in four_units()})
    net.tender()
    b = net.book
    for _ in range(2):
        b = b.on_measure_failure("u1", "no reply", 1).book
    b = b.on_measure_ok("u1").book
    assert b.contracts["u1"].failures == 0
    steps = []
    for code in (None, FailureCode.NO_TOOL, FailureCode.NO_FRAME):
        steps.append(b.on_measure_failure("u1", "no reply", 2, code))
        b = steps[-1].book
    assert [sent(s, Cancel) for s in steps[:2]] == [[], []]
    (cancel,) = sent(steps[2], Cancel)
    assert cancel.reason == "3 failures in a row: no reply"
    # each event carries the code of the failure it counts; the cancel, the last one's
    assert [(e.kind, e.code) for s in steps for e in s.events] == [
        (EventKind.FAILURE, None), (EventKind.FAILURE, FailureCode.NO_TOOL),
        (EventKind.FAILURE, FailureCode.NO_FRAME), (EventKind.CANCEL, FailureCode.NO_FRAME),
    ]
    assert "u1" not in b.contracts and b.needs_tender()


def test_contractor_failure_ends_its_contract_without_cancel() -> None:
    net = Net(book(3), {s.unit_id: s for s in four_units()})
    net.tender()
    side, failure = net.units["u0"].report_failure(FailureCode.FROZEN, "frozen input", 7)
    assert isinstance(failure, Failure) and side.contract is None
    assert (failure.code, failure.reason) == (FailureCode.FROZEN, "frozen input")
    step = net.book.on_failure(failure, 8)
    assert "u0" not in step.book.contracts and sent(step, Cancel) == []
    assert [(e.kind, e.code) for e in step.events] == [(EventKind.FAILURE, FailureCode.FROZEN)]
    assert step.book.on_failure(failure, 9).book.late_replies == 1


def test_misfit_cancels_and_bars_the_unit_until_it_rejoins() -> None:
    net = Net(book(3), {s.unit_id: s for s in four_units()})
    net.tender()
    step = net.deliver(net.apply(net.book.on_misfit("u2", 10 * MS)))
    (cancel,) = sent(step, Cancel)
    assert cancel.reason == MISFIT_REASON
    assert kinds(step) == [EventKind.INNOVATION, EventKind.CANCEL]
    assert net.units["u2"].contract is None
    net.now = 20 * MS
    again = net.tender()
    assert again.result is not None and again.result.awarded == ()
    assert ("u2", MISFIT_REASON) in again.result.turned_down
    net.book = net.book.on_unit_joined("u2", 30 * MS).book
    net.now = 40 * MS
    assert net.tender().result.awarded == ("u2",)


def test_cancel_of_a_unit_without_contract_sends_nothing() -> None:
    step = book().cancel("u7", "operator", 0)
    assert step.messages == () and step.events == ()


# --- nobody can serve ------------------------------------------------------------------------


def test_nobody_can_serve_is_a_result_with_reasons() -> None:
    empty = book().open_round(0, 10).book.close_round(1)
    assert empty.result is not None and not empty.result.served
    assert empty.result.reason == "no proposals"
    assert kinds(empty) == [EventKind.NO_CONTRACTORS] and empty.retender
    blind = [ContractSide(f"u{i}", f"c{i}") for i in range(4)]
    net = Net(book(), {s.unit_id: s for s in blind})
    step = net.tender()
    assert step.result is not None
    reason = "all 4 refused: " + "; ".join(f"u{i}: tracking is not healthy" for i in range(4))
    assert step.result.reason == reason
    codes = [e.code for s in net.log for e in s.events if e.kind is EventKind.REFUSE]
    assert codes == [RefuseCode.TRACKING] * 4
    closed = book().close_round(0)
    assert closed.result is not None and closed.result.reason == "no round is open"


# --- evaluator strategy ------------------------------------------------------------------


@dataclass(frozen=True)
class QuietestFirst:
    """Ranks by noise alone, and counts an unknown noise as unfit."""

    def rank(self, bids: Sequence[Propose], needs: Needs) -> Ranking:
        known = sorted((b for b in bids if b.noise_px is not None), key=lambda b: b.noise_px)
        return Ranking(tuple(known), tuple((b, "noise unknown") for b in bids if b not in known))


def test_evaluator_is_replaceable() -> None:
    units = [unit(0, 0.9, 3.0), unit(1, 0.1, 0.2), unit(2, 0.5, None)]
    net = Net(ContractBook(TenderTerms("mgr", "task", 1), evaluator=QuietestFirst()), {})
    net.units = {s.unit_id: s for s in units}
    step = net.tender()
    assert step.result is not None
    assert (step.result.awarded, step.result.spares) == (("u1",), ("u0",))
    assert step.result.turned_down == (("u2", "noise unknown"),)


@dataclass(frozen=True)
class Sloppy:
    """Invents a bid, repeats one, forgets another: the book must not trust it."""

    def rank(self, bids: Sequence[Propose], needs: Needs) -> Ranking:
        ghost = bids[0].model_copy(update={"unit_id": "ghost"})
        return Ranking((ghost, bids[1], bids[1]), ((bids[1], "also unfit?"),))


def test_sloppy_evaluator_output_is_sanitised() -> None:
    net = Net(ContractBook(TenderTerms("mgr", "task", 3), evaluator=Sloppy()), {})
    net.units = {s.unit_id: s for s in four_units()[:3]}
    step = net.tender()
    assert step.result is not None and step.result.awarded == ("u1",)
    assert sorted(step.result.turned_down) == [
        ("u0", "not ranked by the evaluator"), ("u2", "not ranked by the evaluator"),
    ]  # fmt: skip


# --- determinism, configuration, ids ---------------------------------------------------------


def scripted_run() -> list[Step]:
    net = Net(book(2), {s.unit_id: s for s in four_units()})
    net.tender()
    net.deliver(net.apply(net.book.on_unit_lost("u1", 9 * MS)))
    net.deliver(net.apply(net.book.award_spares(10 * MS)))
    net.apply(net.book.on_measure_failure("u2", "timeout", 11 * MS))
    return net.log


def test_same_inputs_give_the_same_outputs() -> None:
    first, second = scripted_run(), scripted_run()
    assert first == second
    assert [m.model_dump() for s in first for m in s.messages] == [
        m.model_dump() for s in second for m in s.messages
    ]


@pytest.mark.parametrize(
    "kw",
    [{"max_contractors": 0}, {"max_failures": True}, {"agree_ms": math.nan}, {"agree_ms": -1}],
)
def test_bad_terms_are_refused_clearly(kw: dict) -> None:
    with pytest.raises(ValueError, match=next(iter(kw))):
        TenderTerms("mgr", "task", **kw)


def test_bad_deadline_and_ability_are_refused_clearly() -> None:
    with pytest.raises(ValueError, match="deadline_ms"):
        book().open_round(0, math.inf)
    with pytest.raises(ValueError, match="quality"):
        Ability(quality=math.nan)
    with pytest.raises(ValueError, match="noise_px"):
        Ability(noise_px=-1.0)
    with pytest.raises(ProtocolError):
        TenderTerms("bad/id", "task")


def test_derived_ids_stay_valid_deterministic_and_distinct() -> None:
    long = "m" * 64
    a, b = derive_id(long, "r1"), derive_id(long, "r2")
    assert len(a) <= 64 and a == derive_id(long, "r1") and a != b
    assert derive_id("mgr", "r1") == "mgr.r1"


# --- responder -------------------------------------------------------------------------------


def accept_for(unit_id: str, manager: str = "mgr", contract: str = "mgr.c1") -> AcceptProposal:
    return AcceptProposal(
        sender=manager, seq=0, stamp_ns=0, conversation_id=f"{manager}.r1",
        contract_id=contract, unit_id=unit_id, manager_id=manager,
    )  # fmt: skip


def measure_for(unit_id: str, contract: str) -> MeasureRequest:
    return MeasureRequest(
        sender="mgr", seq=0, stamp_ns=0, contract_id=contract, unit_id=unit_id,
        newer_than_ns=0, timeout_ms=100,
    )  # fmt: skip


def test_responder_holds_one_contract_and_screens_measurements() -> None:
    side, agree = ContractSide("u0", "c0").with_ability(ABLE).on_request(accept_for("u0"), 1)
    assert agree.accepted and side.contract is not None and side.state.value == "contracted"
    assert side.screen_measure(measure_for("u0", "mgr.c1"), 2)[1] is None
    _, failure = side.screen_measure(measure_for("u0", "mgr.c9"), 2)
    assert failure is not None and failure.code is FailureCode.NOT_HELD
    _, other = side.on_request(accept_for("u0", "boss", "boss.c1"), 3)
    assert (other.accepted, other.reason) == (False, "already contracted to mgr")
    cfp = CallForProposals(
        sender="boss", seq=0, stamp_ns=0, conversation_id="boss.r1", manager_id="boss",
        task_id="t", reply_by_ns=9, max_contractors=1,
    )  # fmt: skip
    refuse = side.on_cfp(cfp, 3)[1]
    assert isinstance(refuse, Refuse) and refuse.code is RefuseCode.BUSY
    own = cfp.model_copy(update={"manager_id": "mgr", "conversation_id": "mgr.r2"})
    assert isinstance(side.on_cfp(own, 3)[1], Propose)  # its own manager may re-award
    # What a blind unit saw is of older frames than those asked for: the newer ones are judged,
    # and where none comes its last sight is the answer.
    blind = side.with_ability(Ability(True, False, True, 0.5, 1.0))
    assert blind.screen_measure(measure_for("u0", "mgr.c1"), 4)[1] is None
    short = blind.sight_shortfall()
    assert short is not None and short.as_failure is FailureCode.NO_TARGET
    assert side.sight_shortfall() is None
    unhealthy = side.with_ability(Ability(True, True, False, 0.5, 1.0))
    _, failure = unhealthy.screen_measure(measure_for("u0", "mgr.c1"), 4)
    assert failure is not None and failure.code is FailureCode.TRACKING
    cancel = Cancel(sender="mgr", seq=1, stamp_ns=5, contract_id="mgr.c1", unit_id="u0", reason="x")
    idle, ack = side.on_request(cancel, 5)
    assert idle.contract is None and ack.accepted and ack.contract_id == "mgr.c1"
    assert idle.on_request(cancel, 6)[1].reason == "not held"
    assert side.on_manager_lost("mgr").contract is None
    assert side.on_manager_lost("boss") == side


def test_responder_refuses_what_is_not_addressed_to_it() -> None:
    side = ContractSide("u0", "c0").with_ability(ABLE)
    _, agree = side.on_request(accept_for("u5"), 1)
    assert not agree.accepted and "addressed to u5" in agree.reason
    _, failure = side.screen_measure(measure_for("u0", "mgr.c1"), 1)
    assert failure is not None and failure.code is FailureCode.NOT_HELD
    _, failure = side.screen_measure(measure_for("u5", "mgr.c1"), 1)
    assert failure is not None and failure.code is FailureCode.WRONG_UNIT
    assert side.report_failure(FailureCode.NO_TOOL, "lost track", 2) == (side, None)


# --- random interleavings --------------------------------------------------------------------

MANAGERS = ("m1", "m2")
UNITS = tuple(f"u{i}" for i in range(5))

op = st.one_of(
    st.tuples(st.just("open"), st.sampled_from(MANAGERS)),
    st.tuples(st.just("reply"), st.integers(0, 20)),
    st.tuples(st.just("close"), st.sampled_from(MANAGERS)),
    st.tuples(st.just("agree"), st.integers(0, 20)),
    st.tuples(st.just("tick"), st.integers(1, 40)),
    st.tuples(st.just("lose"), st.sampled_from(UNITS)),
    st.tuples(st.just("join"), st.sampled_from(UNITS)),
    st.tuples(st.just("fail"), st.sampled_from(MANAGERS), st.sampled_from(UNITS)),
    st.tuples(st.just("misfit"), st.sampled_from(MANAGERS), st.sampled_from(UNITS)),
    st.tuples(st.just("spares"), st.sampled_from(MANAGERS)),
    st.tuples(st.just("blind"), st.sampled_from(UNITS), st.booleans()),
    st.tuples(st.just("report"), st.sampled_from(UNITS)),
    # Whole rounds and settled agrees are drawn more often so contracts do get made.
    *[st.tuples(st.just("round"), st.sampled_from(MANAGERS))] * 3,
    *[st.tuples(st.just("settle"))] * 3,
)


class World:
    """Two managers competing for five units; replies and agrees are held in flight."""

    def __init__(self) -> None:
        self.now = 0
        self.books = {
            m: ContractBook(TenderTerms(m, "task", max_contractors=2, agree_ms=10.0))
            for m in MANAGERS
        }
        self.sides = {u: unit(i, 0.2 * i, 1.0 + i) for i, u in enumerate(UNITS)}
        self.present = set(UNITS)
        self.replies: list[tuple[str, Propose | Refuse]] = []
        self.agrees: list[tuple[str, Agree]] = []

    def step(self, manager: str, step: Step) -> None:
        before = self.books[manager]
        held_ids = {c.contract_id for c in before.contracts.values()}
        for msg in step.messages:
            if isinstance(msg, Cancel):
                assert msg.contract_id in held_ids, "cancel of a contract the book did not hold"
            if isinstance(msg, AcceptProposal):
                assert msg.unit_id not in before.absent, "award to a unit known to be gone"
                assert msg.contract_id not in held_ids
        self.books[manager] = step.book
        assert len(step.book.contracts) <= step.book.terms.max_contractors
        assert step.book.late_replies >= before.late_replies
        for msg in step.messages:
            self.send(manager, msg)

    def send(self, manager: str, msg: object) -> None:
        if isinstance(msg, CallForProposals):
            for u in sorted(self.present):
                self.sides[u], reply = self.sides[u].on_cfp(msg, self.now)
                self.replies.append((manager, reply))
        elif isinstance(msg, AcceptProposal | RejectProposal | Cancel):
            if msg.unit_id not in self.present:
                return  # an unreachable unit hears nothing
            before = self.sides[msg.unit_id].contract
            self.sides[msg.unit_id], agree = self.sides[msg.unit_id].on_request(msg, self.now)
            if isinstance(msg, AcceptProposal):
                if agree.accepted:
                    assert before is None or before.manager_id == manager
                self.agrees.append((manager, agree))

    def run(self, action: tuple) -> None:
        name, *args = action
        if name == "open":
            self.step(args[0], self.books[args[0]].open_round(self.now, 5.0))
        elif name == "reply" and self.replies:
            manager, reply = self.replies.pop(args[0] % len(self.replies))
            self.step(manager, self.books[manager].on_reply(reply, self.now))
        elif name == "close":
            self.step(args[0], self.books[args[0]].close_round(self.now))
        elif name == "agree" and self.agrees:
            manager, agree = self.agrees.pop(args[0] % len(self.agrees))
            self.step(manager, self.books[manager].on_agree(agree, self.now))
        elif name == "tick":
            self.now += args[0] * MS
            for m in MANAGERS:
                self.step(m, self.books[m].expire(self.now))
        elif name in ("lose", "join"):
            (self.present.discard if name == "lose" else self.present.add)(args[0])
            for m in MANAGERS:
                book = self.books[m]
                change = book.on_unit_lost if name == "lose" else book.on_unit_joined
                self.step(m, change(args[0], self.now))
        elif name == "fail":
            self.step(args[0], self.books[args[0]].on_measure_failure(args[1], "x", self.now))
        elif name == "misfit":
            self.step(args[0], self.books[args[0]].on_misfit(args[1], self.now))
        elif name == "spares":
            self.step(args[0], self.books[args[0]].award_spares(self.now))
        elif name == "blind":
            ability = ABLE if args[1] else Ability(True, False, True, 0.3, 2.0)
            self.sides[args[0]] = self.sides[args[0]].with_ability(ability)
        elif name == "report":
            side, failure = self.sides[args[0]].report_failure(FailureCode.NO_TOOL, "lost track", self.now)
            held = self.sides[args[0]].contract
            self.sides[args[0]] = side
            if failure is not None and held is not None:
                book = self.books[held.manager_id]
                self.step(held.manager_id, book.on_failure(failure, self.now))
        elif name == "round":
            self.run(("open", args[0]))
            while self.replies:
                self.run(("reply", 0))
            self.run(("close", args[0]))
        elif name == "settle":
            while self.agrees:
                self.run(("agree", 0))
        self.check()

    def check(self) -> None:
        for u in UNITS:
            active = [
                m
                for m, b in self.books.items()
                if u in b.contracts and b.contracts[u].status is ContractStatus.ACTIVE
            ]
            assert len(active) <= 1, f"{u} holds contracts with {active}"
            held = self.sides[u].contract
            if active and u in self.present:
                assert held is not None and held.manager_id == active[0]


@settings(max_examples=300, deadline=None)
@given(st.lists(op, min_size=10, max_size=60))
def test_random_interleavings_keep_the_invariants(actions: list[tuple]) -> None:
    world = World()
    for action in actions:
        world.run(action)


@settings(max_examples=50, deadline=None)
@given(st.lists(op, min_size=10, max_size=40))
def test_random_interleavings_are_deterministic(actions: list[tuple]) -> None:
    worlds = [World(), World()]
    for world in worlds:
        for action in actions:
            world.run(action)
    assert worlds[0].books == worlds[1].books and worlds[0].sides == worlds[1].sides


def test_a_unit_whose_contract_failed_rests_before_it_is_awarded_again() -> None:
    """Cancelled after its failures, a unit that bids again is turned down until its rest is
    over, and each failed contract in a row doubles the rest: no award-fail-cancel loop."""
    terms = TenderTerms(manager_id="mgr", task_id="t", max_contractors=1, max_failures=1,
                        rest_ms=100.0)
    book, t = ContractBook(terms), 0

    def award(book: ContractBook, t: int) -> tuple[ContractBook, list[str]]:
        book = book.open_round(t, 10).book
        bid = Propose(
            sender="unit-a", seq=1, stamp_ns=t, conversation_id=book.round.conversation_id,
            unit_id="unit-a", camera_id="a", quality=1.0, noise_px=0.3, sees_tool=True,
            sees_target=True,
        )  # fmt: skip
        book = book.on_reply(bid, t).book.close_round(t).book
        return book, list(book.contracts)

    rests = []
    for _ in range(3):
        book, held = award(book, t)
        assert held == ["unit-a"]
        contract = book.contracts["unit-a"].contract_id
        agree = Agree(sender="unit-a", seq=2, stamp_ns=t, contract_id=contract, unit_id="unit-a",
                      accepted=True)
        book = book.on_agree(agree, t).book
        book = book.on_measure_failure("unit-a", "lost track of the tool", t, FailureCode.NO_TOOL).book
        assert "unit-a" not in book.contracts
        until = book.resting["unit-a"][0]
        rests.append((until - t) // MS)
        book, held = award(book, until - 1)  # still resting: turned down
        assert held == []
        t = until
    assert rests == [100, 200, 400]
