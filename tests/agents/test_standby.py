"""A standby's decisions, pure: a servo rebuilt from a manager's fusion steps continues as the
original would, what ran after the last step heard is neither lost nor made twice, and the units
and the robot hold to the newest term of a task."""

from __future__ import annotations

import numpy as np
import pytest

from agents.contract_net.common import BOTH
from agents.contract_net.evaluator import KnownFirst
from agents.contract_net.responder import Ability, ContractSide
from agents.standby import Follower, resume
from netfusion import Done, FusionServo, Move
from netfusion.servo import SERVO_VERSION, ServoConfig
from protocol import (
    AcceptProposal,
    CallForProposals,
    ExecutedMove,
    FusionStep,
    MeasureRequest,
    Propose,
    Refuse,
    RefuseCode,
    Stamper,
    TakeOverResult,
    TaskResult,
    TaskStart,
)
from recordings.follow import decision, recorded, step_record
from sim.ledger import CommandTrail
from tests.core_world import observe, paper_pinholes

TARGET = np.array([-50.0, 340.0, 163.0])
START = TARGET + np.array([120.0, -90.0, 60.0])
CAMS = paper_pinholes()


def noisy(seed: int):
    rng = np.random.default_rng(seed)
    return lambda: rng.normal(0.0, 0.3, 2)


def task(stamp: Stamper, manager: str = "manager") -> TaskStart:
    return stamp.make(TaskStart, manager_id=manager, task_id="t1",
                      servo=ServoConfig().model_dump(mode="json"), servo_version=SERVO_VERSION)


def published(
    stamp: Stamper, servo: FusionServo, steps: int, seed: int
) -> tuple[list[FusionStep], np.ndarray]:
    """A manager's first `steps` fusion steps (its servo driven in a little world), each with the
    robot's position after its move."""
    tool, noise, out = START.copy(), noisy(seed), []
    for k in range(steps):
        obs = observe(CAMS, tool, TARGET, noise)
        command = servo.step(obs)
        out.append(stamp.make(FusionStep, manager_id="manager", task_id="t1", step=k,
                              command_id=f"c{k - 1}" if k else "", **step_record(servo, command, obs, None)))
        if isinstance(command, Done):
            break
        tool = tool + np.asarray(command.displacement_mm)
    return out, tool


def test_a_servo_rebuilt_from_the_steps_continues_as_the_original_bit_for_bit() -> None:
    stamp = Stamper("manager")
    original = FusionServo(ServoConfig())
    steps, tool = published(stamp, original, 6, seed=1)  # three test moves, three corrections
    follower = Follower("manager")
    follower.take(task(stamp))
    for s in steps:
        follower.take(s)
    followed = follower.in_progress()
    assert followed is not None and followed.error == ""
    assert followed.test_moves == 3 and followed.steps == 6
    assert decision(followed.command) == recorded(steps[-1])  # the same move pending
    rebuilt, noise_a, noise_b = followed.servo, noisy(9), noisy(9)
    tool_a, tool_b = tool.copy(), tool.copy()
    for _ in range(40):  # on to the end: the same decisions, the same estimates
        a = original.step(observe(CAMS, tool_a, TARGET, noise_a))
        b = rebuilt.step(observe(CAMS, tool_b, TARGET, noise_b))
        assert decision(a) == decision(b)
        assert np.array_equal(original.estimate.xi, rebuilt.estimate.xi)
        if isinstance(a, Done):
            break
        assert a.kind == "correction"  # no test move made again
        tool_a, tool_b = tool_a + a.displacement_mm, tool_b + b.displacement_mm
    assert isinstance(a, Done) and a.converged


def test_a_step_unheard_or_not_reproduced_stops_the_following() -> None:
    stamp = Stamper("manager")
    steps, _ = published(stamp, FusionServo(ServoConfig()), 4, seed=2)
    gap = Follower("manager")
    gap.take(task(stamp))
    for s in (steps[0], steps[2]):
        gap.take(s)
    assert gap.task.servo is None and "step 1" in gap.task.error
    forged = Follower("manager")
    forged.take(task(stamp))
    forged.take(steps[0].model_copy(update={"xi": (1.0, 2.0, 3.0)}))
    assert forged.task.servo is None and "did not follow" in forged.task.error
    ended = Follower("manager")
    ended.take(task(stamp))
    ended.take(stamp.make(TaskResult, manager_id="manager", task_id="t1", success=True, reason="",
                          iterations=0, contractors=(), events=()))
    assert ended.in_progress() is None
    other = Follower("manager")
    other.take(task(Stamper("intruder"), manager="intruder"))  # another manager's task
    assert other.in_progress() is None


def moved(step: int | None, mm: tuple[float, float, float], name: str = "") -> ExecutedMove:
    return ExecutedMove(command_id=name or f"m{step}", executed_mm=mm, settled_ns=7, test_move=True,
                        step=step)


def claim(*moves: ExecutedMove, found: bool = True) -> TakeOverResult:
    return Stamper("sim").make(TakeOverResult, command_id="k", accepted=True, reason="", world_id="w",
                               term=1, found=found, moves=moves, settled_ns=11)


@pytest.fixture
def followed():
    stamp = Stamper("manager")
    steps, _ = published(stamp, FusionServo(ServoConfig()), 2, seed=3)
    follower = Follower("manager")
    follower.take(task(stamp))
    for s in steps:
        follower.take(s)
    return follower.in_progress()  # its last step (1) decided the second test move


def test_the_last_move_is_made_only_if_it_never_ran(followed) -> None:
    pending = followed.command
    assert isinstance(pending, Move) and pending.kind == "test"
    never = resume(followed, claim())
    assert never.redo == pending and never.executed_mm is None and never.error == ""
    ran = resume(followed, claim(moved(1, (0.0, 49.0, 0.0))))
    assert ran.redo is None and ran.executed_mm == (0.0, 49.0, 0.0) and ran.restore_mm is None
    assert ran.settled_ns == 11


def test_moves_that_showed_the_tool_are_undone_when_cut_short(followed) -> None:
    up = moved(None, (0.0, 0.0, 20.0), "up")
    down = moved(None, (0.0, 0.0, -20.0), "down")
    both = resume(followed, claim(moved(1, (0.0, 49.0, 0.0)), up, down))
    # as the manager did: after showing the tool the servo takes no executed move
    assert both.redo is None and both.executed_mm is None and both.restore_mm is None
    cut = resume(followed, claim(moved(1, (0.0, 49.0, 0.0)), up))
    assert cut.restore_mm == (-0.0, -0.0, -20.0) and cut.redo is None


def test_what_cannot_be_told_is_refused(followed) -> None:
    assert "not heard" in resume(followed, claim(moved(1, (0.0, 1.0, 0.0)), moved(2, (1.0, 0.0, 0.0)))).error
    assert "unknown" in resume(followed, claim(found=False)).error


def test_a_task_followed_before_its_first_step_starts_afresh() -> None:
    stamp = Stamper("manager")
    follower = Follower("manager")
    follower.take(task(stamp))
    plan = resume(follower.in_progress(), claim(moved(None, (0.0, 0.0, 20.0))))
    assert plan.redo is None and plan.executed_mm is None and plan.error == ""
    # a fresh servo learns from where the robot is: what ran before does not matter
    assert resume(follower.in_progress(), claim(found=False)).error == ""


def test_the_trail_tells_what_ran_since_a_command() -> None:
    trail: CommandTrail[str] = CommandTrail(3)
    trail.fresh_world("reset")
    trail.add("a", "A")
    trail.add("b", "B")
    assert trail.since("reset") == (True, ["A", "B"]) and trail.since("b") == (True, [])
    assert trail.since("") == (True, [None, "A", "B"])
    trail.add("c", "C")  # the reset is forgotten
    assert trail.since("a") == (True, ["B", "C"])
    assert trail.since("reset") == (False, []) and trail.since("") == (False, [])


def cfp(stamp: Stamper, term: int, manager: str, conversation: str) -> CallForProposals:
    return stamp.make(CallForProposals, conversation_id=conversation, manager_id=manager, task_id="t1",
                      reply_by_ns=9, max_contractors=3, term=term)


def accept(stamp: Stamper, term: int, manager: str, conversation: str, contract: str) -> AcceptProposal:
    return stamp.make(AcceptProposal, conversation_id=conversation, contract_id=contract, unit_id="u1",
                      manager_id=manager, term=term)


def test_a_unit_holds_to_the_newest_term_of_a_task() -> None:
    old, new = Stamper("manager"), Stamper("manager-standby")
    able = Ability(sees_tool=True, sees_target=True, tracking_ok=True, quality=1.0)
    side = ContractSide("u1", "cam1").with_ability(able)
    side, _ = side.on_cfp(cfp(old, 0, "manager", "r1"), 1)
    side, agree = side.on_request(accept(old, 0, "manager", "r1", "c1"), 2)
    assert agree.accepted and side.contract.term == 0
    # the standby's newer term: the old contract is void (its manager's token may not be gone here)
    side, bid = side.on_cfp(cfp(new, 1, "manager-standby", "s1"), 3)
    assert not isinstance(bid, Refuse) and side.contract is None
    side, agree = side.on_request(accept(new, 1, "manager-standby", "s1", "k1"), 4)
    assert agree.accepted and side.contract.manager_id == "manager-standby"
    # the old term is refused with its code, its award declined, its measurement not held
    side, refused = side.on_cfp(cfp(old, 0, "manager", "r2"), 5)
    assert isinstance(refused, Refuse) and refused.code is RefuseCode.TERM
    _, declined = side.on_request(accept(old, 0, "manager", "r1", "c2"), 6)
    assert not declined.accepted and "term 1" in declined.reason
    request = old.make(MeasureRequest, contract_id="c1", unit_id="u1", newer_than_ns=0, frames=1,
                       timeout_ms=100)
    _, failure = side.screen_measure(request, 7)
    assert failure is not None and failure.code.value == "not_held"


def test_a_standby_calls_back_the_views_its_servo_knows_first() -> None:
    stamp = Stamper("u")
    bids = [stamp.make(Propose, conversation_id="s1", unit_id=f"u-{cam}", camera_id=cam, quality=q,
                       noise_px=None, sees_tool=True, sees_target=True)
            for cam, q in (("new", 1.0), ("a", 0.5), ("b", 0.9), ("blind", 1.0))]
    blind = bids[3].model_copy(update={"sees_tool": False})
    ranking = KnownFirst(frozenset({"a", "b", "blind"})).rank([*bids[:3], blind], BOTH)
    assert [b.camera_id for b in ranking.fit] == ["b", "a", "new"]  # known first, then quality
    assert [b.camera_id for b, _ in ranking.unfit] == ["blind"]  # what cannot serve stays unfit
