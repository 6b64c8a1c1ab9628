"""Ground truth by the robot command it follows: the truth of a servo step, never the last heard.

The sim stamps every Truth with its world id and the last command it executed; the manager
stamps every FusionStep with the same two. An evaluator that takes "the last Truth heard" when
the servo says done can read the truth of the move before on a congested link (seen: 8.3 mm
reported for a tool at its goal). `TruthLedger` keeps the newest truth per (world, command),
bounded, dropping the oldest command first.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field

from protocol import FusionStep, Truth

MAX_COMMANDS = 4096
"""Commands whose truth is kept: far more than a task's moves (its iteration limit is 200)."""


@dataclass
class TruthLedger:
    """The newest Truth per (world id, command id), at most `limit` commands."""

    limit: int = MAX_COMMANDS
    _by_command: OrderedDict[tuple[str, str], Truth] = field(default_factory=OrderedDict)
    dropped: int = 0

    def add(self, truth: Truth) -> None:
        key = (truth.world_id, truth.command_id)
        self._by_command[key] = truth
        self._by_command.move_to_end(key)
        while len(self._by_command) > self.limit:
            self._by_command.popitem(last=False)
            self.dropped += 1

    def of(self, world_id: str, command_id: str) -> Truth | None:
        """The truth after `command_id` in world `world_id`, None if none was heard."""
        return self._by_command.get((world_id, command_id))

    def of_step(self, step: FusionStep) -> Truth | None:
        """The truth that belongs to a servo step: of the command executed before its views."""
        return self.of(step.world_id, step.command_id)

    def any_inserted(self, world_id: str) -> bool:
        """Whether any truth heard from that world has the peg in the hole."""
        return any(t.peg_inserted for (w, _), t in self._by_command.items() if w == world_id)
