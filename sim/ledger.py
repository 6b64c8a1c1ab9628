"""Commands executed once: the answers of executed commands kept by command id for a while,
so that a retry (its first reply lost on the way) is answered with what was done instead of
being executed again. Moves are relative: a move run twice moves the robot twice.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Generic, TypeVar

T = TypeVar("T")


class AnswerLedger(Generic[T]):
    """Executed commands' answers by command id, each kept at least `keep_s` seconds (times are
    the caller's monotonic clock). Not thread-safe: its caller serialises commands."""

    def __init__(self, keep_s: float) -> None:
        if not keep_s > 0:
            raise ValueError(f"AnswerLedger: keep_s must be positive, got {keep_s!r}")
        self.keep_s = keep_s
        self._answers: dict[str, tuple[float, T]] = {}

    def __len__(self) -> int:
        return len(self._answers)

    def get(self, command_id: str) -> T | None:
        """The kept answer of a command already executed (None: not executed, or forgotten)."""
        kept = self._answers.get(command_id)
        return None if kept is None else kept[1]

    def keep(self, command_id: str, answer: T, now_s: float) -> None:
        """Keep the answer of a command just executed."""
        self._answers.pop(command_id, None)  # insertion order stays age order
        self._answers[command_id] = (now_s, answer)

    def forget(self, now_s: float) -> None:
        """Drop answers older than keep_s (insertion order is age)."""
        while self._answers:
            first = next(iter(self._answers))
            if now_s - self._answers[first][0] < self.keep_s:
                break
            del self._answers[first]

    def once(self, command_id: str, now_s: float, execute: Callable[[], T],
             executed: Callable[[T], bool] = lambda _: True) -> tuple[T, bool]:
        """The command's answer and whether it ran now: a kept answer is given again without
        running; else `execute()` runs and its answer is kept when `executed(answer)` (a
        refused command did nothing: running it again is safe, and may succeed)."""
        self.forget(now_s)
        kept = self.get(command_id)
        if kept is not None:
            return kept, False
        answer = execute()
        if executed(answer):
            self.keep(command_id, answer, now_s)
        return answer, True


class CommandTrail(Generic[T]):
    """The commands one world executed, newest last, at most `most` of them: what a manager
    that takes a task over asks for, to learn what ran after the last servo step it heard of
    (a move executed but never followed by a step must be neither lost nor made again)."""

    def __init__(self, most: int) -> None:
        if most < 1:
            raise ValueError(f"CommandTrail: most must be positive, got {most!r}")
        self.most = most
        self._trail: list[tuple[str, T | None]] = []
        self._complete = True  # nothing of this world forgotten yet

    def fresh_world(self, command_id: str = "") -> None:
        """A new world: nothing ran in it but the command that made it ('' for the first)."""
        self._trail = [] if not command_id else [(command_id, None)]
        self._complete = True

    def add(self, command_id: str, move: T | None) -> None:
        """A command executed: a move's record, or None for a command that is no move."""
        self._trail.append((command_id, move))
        if len(self._trail) > self.most:
            del self._trail[0]
            self._complete = False

    def since(self, command_id: str) -> tuple[bool, list[T | None]]:
        """(known, what ran after `command_id`, oldest first); '' means since the world began.
        Not known when that command is not remembered: what ran since cannot be told."""
        ids = [c for c, _ in self._trail]
        if command_id and command_id in ids:
            at = len(ids) - 1 - ids[::-1].index(command_id)
            return True, [m for _, m in self._trail[at + 1:]]
        if command_id or not self._complete:
            return False, []
        return True, [m for _, m in self._trail]
