"""Which manager the robot obeys: a pure decision the sim agent asks before every command.

A command names its manager (`manager_id`), which must be the agent that stamped it; while the
manager that commanded the robot last holds its liveliness token, no other manager may command
it. On the open profile a process can still claim any name: the secure profile's access control
lets only the manager's identity ask the robot at all.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol


class Command(Protocol):
    kind: str
    sender: str
    command_id: str
    manager_id: str


@dataclass
class RobotGuard:
    """The active manager, and the managers whose tokens are alive."""

    active: str | None = None
    alive: set[str] = field(default_factory=set)

    def refusal(self, cmd: Command) -> str:
        """Why `cmd` must not run ('' if it may; then its manager is the active one)."""
        if cmd.manager_id != cmd.sender:
            return (f"refused: {cmd.kind} {cmd.command_id} names manager {cmd.manager_id} "
                    f"but comes from {cmd.sender}")
        if self.active not in (None, cmd.manager_id) and self.active in self.alive:
            return (f"refused: manager {self.active} commands the robot, not "
                    f"{cmd.manager_id}")
        self.active = cmd.manager_id
        return ""

    def presence(self, manager_id: str, joined: bool) -> None:
        """A manager's token came or went."""
        (self.alive.add if joined else self.alive.discard)(manager_id)
