"""The robot obeys one manager at a time, and a command names the agent that sent it."""

from __future__ import annotations

from agents.robot_guard import RobotGuard
from protocol import MoveCommand, Stamper


def move(sender: str, manager_id: str, term: int = 0, task_id: str = "task-1") -> MoveCommand:
    return Stamper(sender).make(MoveCommand, command_id="c1", manager_id=manager_id,
                                displacement_mm=(1.0, 0.0, 0.0), test_move=False, task_id=task_id,
                                term=term)


def test_a_command_must_name_its_sender_as_its_manager() -> None:
    guard = RobotGuard()
    why = guard.refusal(move("intruder", "manager"))
    assert why is not None and "comes from intruder" in why.reason and not why.stale_term
    assert guard.active is None


def test_another_manager_is_refused_while_the_active_one_is_alive() -> None:
    guard = RobotGuard()
    guard.presence("m1", True)
    assert guard.refusal(move("m1", "m1")) is None
    why = guard.refusal(move("m2", "m2"))
    assert why is not None and "manager m1 commands the robot" in why.reason
    guard.presence("m1", False)  # its token went: another may take over
    assert guard.refusal(move("m2", "m2")) is None and guard.active == "m2"


def test_a_newer_term_takes_the_task_over_and_the_older_is_refused_with_its_code() -> None:
    guard = RobotGuard()
    guard.presence("m1", True)
    guard.presence("m2", True)
    assert guard.refusal(move("m1", "m1")) is None
    # m1's token has not gone here yet: the newer term is obeyed all the same
    assert guard.refusal(move("m2", "m2", term=1)) is None and guard.active == "m2"
    why = guard.refusal(move("m1", "m1", term=0))
    assert why is not None and why.stale_term and "term 1" in why.reason
    assert guard.refusal(move("m2", "m2", term=1)) is None  # the new term goes on
    # another task's terms are its own; the same term from another manager is not a takeover
    assert guard.refusal(move("m1", "m1", task_id="task-2")) is not None  # m2 is active, alive
    why = guard.refusal(move("m3", "m3", term=1))
    assert why is not None and not why.stale_term
    assert guard.term_of("task-1") == 1 and guard.term_of("task-2") == 0
