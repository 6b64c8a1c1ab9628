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
