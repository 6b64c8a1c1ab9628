"""Asking a manager for its current task so far (the shell of `recordings.follow.Gathering`):
a live view or a standby that joined the task late re-runs it from what this returns."""

from __future__ import annotations

from agents.io.runtime import AgentIO
from protocol import FusionStep, HistoryRequest, TaskHistory, TaskStart
from recordings.follow import MAX_HISTORY_PAGES, FollowError, Gathering

HISTORY_WAIT_S = 0.5
"""How long one page may take (a manager answers from memory, in milliseconds)."""


def ask_history(io: AgentIO, manager_id: str, *, wait_s: float = HISTORY_WAIT_S
                ) -> tuple[TaskStart, list[FusionStep]] | str:
    """Manager `manager_id`'s current task: its TaskStart and every step so far, page by page;
    or why not (no answer, no task, a history that cannot be completed)."""
    gathering = Gathering(manager_id)
    from_step: int | None = 0
    for _ in range(MAX_HISTORY_PAGES):
        got = io.ask(io.keys.manager_history(manager_id), io.make(HistoryRequest, from_step=from_step),
                     TaskHistory, timeout_s=wait_s, topic="history")
        if not got:
            return f"manager {manager_id} did not answer its history within {wait_s:g} s"
        try:
            from_step = gathering.add(got[0][1])
        except FollowError as e:
            return e.reason
        if from_step is None and gathering.start is not None:  # (add took a page with a start)
            return gathering.start, gathering.steps
    return f"the history of manager {manager_id} took more than {MAX_HISTORY_PAGES} pages"
