"""Which manager the robot obeys: a pure decision the sim agent asks before every command.

A command names its manager (`manager_id`), which must be the agent that stamped it; while the
manager that commanded the robot last holds its liveliness token, no other manager may command
it. On the open profile a process can still claim any name: the secure profile's access control
lets only the manager's identity ask the robot at all.

Every command also carries its task's term (0 for the manager that began the task, one more per
standby that took it over). The guard keeps the newest term it saw per task: an older one is
refused (code TERM), whoever sends it, and a newer one is obeyed even while the manager of the
older term still looks alive (its token may not have gone yet here): a task is never driven by
two managers.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Protocol

MAX_TASKS = 1024
"""Tasks whose newest term is remembered; the oldest is forgotten first (a cell runs its tasks
one after another, so a forgotten one is long over)."""


class Command(Protocol):
    kind: str
    sender: str
    command_id: str
    manager_id: str
    task_id: str
    term: int


@dataclass(frozen=True)
class Refusal:
    """Why a command must not run: `stale_term` is the decision, `reason` the prose."""

    reason: str
    stale_term: bool = False

    def __bool__(self) -> bool:
        return True


@dataclass
class RobotGuard:
    """The active manager, the managers whose tokens are alive, and each task's newest term."""

    active: str | None = None
    alive: set[str] = field(default_factory=set)
    terms: OrderedDict[str, int] = field(default_factory=OrderedDict)

    def term_of(self, task_id: str) -> int:
        """The newest term seen for `task_id` (0 if none)."""
        return self.terms.get(task_id, 0)

    def refusal(self, cmd: Command) -> Refusal | None:
        """Why `cmd` must not run (None if it may; then its manager is the active one and its
        term the task's newest)."""
        if cmd.manager_id != cmd.sender:
            return Refusal(f"refused: {cmd.kind} {cmd.command_id} names manager {cmd.manager_id} "
                           f"but comes from {cmd.sender}")
        newest = self.term_of(cmd.task_id)
        if cmd.term < newest:
            return Refusal(f"refused: {cmd.kind} {cmd.command_id} of task {cmd.task_id!r} is of "
                           f"term {cmd.term}, and term {newest} has taken the task over",
                           stale_term=True)
        newer = cmd.term > newest
        if not newer and self.active not in (None, cmd.manager_id) and self.active in self.alive:
            return Refusal(f"refused: manager {self.active} commands the robot, not "
                           f"{cmd.manager_id}")
        self.active = cmd.manager_id
        if newer or cmd.task_id in self.terms:
            self.terms[cmd.task_id] = cmd.term
            self.terms.move_to_end(cmd.task_id)
            while len(self.terms) > MAX_TASKS:
                self.terms.popitem(last=False)
        return None

    def presence(self, manager_id: str, joined: bool) -> None:
        """A manager's token came or went."""
        (self.alive.add if joined else self.alive.discard)(manager_id)
