"""The robot obeys one manager at a time, and a command names the agent that sent it."""

from __future__ import annotations

from agents.robot_guard import RobotGuard
from protocol import MoveCommand, Stamper


def move(sender: str, manager_id: str) -> MoveCommand:
    return Stamper(sender).make(MoveCommand, command_id="c1", manager_id=manager_id,
                                displacement_mm=(1.0, 0.0, 0.0), test_move=False)


def test_a_command_must_name_its_sender_as_its_manager() -> None:
    guard = RobotGuard()
    assert "comes from intruder" in guard.refusal(move("intruder", "manager"))
    assert guard.active is None


def test_another_manager_is_refused_while_the_active_one_is_alive() -> None:
    guard = RobotGuard()
    guard.presence("m1", True)
    assert guard.refusal(move("m1", "m1")) == ""
    assert "manager m1 commands the robot" in guard.refusal(move("m2", "m2"))
    guard.presence("m1", False)  # its token went: another may take over
    assert guard.refusal(move("m2", "m2")) == "" and guard.active == "m2"
