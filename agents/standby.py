"""A standby manager's decisions, pure: follow the active manager's task, and resume it.

The standby hears the active manager's TaskStart, FusionSteps and TaskResult, and keeps its own
servo in step by feeding it the same inputs (`recordings.follow`, as `replay --check` does).
When the active manager's liveliness goes, the standby claims the task's next term from the
robot (`TakeOver`), which from then on refuses the older term, and learns which moves ran
after the last step it heard; `resume` turns that into what to do so that no move is lost nor
made twice, and no test move is made again.

A standby that starts mid-task, or that misses a step, asks the active manager for the task so
far (`agents.history`) and `catch_up`s from it: the same servo as if it had heard every step.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from netfusion.servo import Command, Done, FusionServo, Move, Vec3
from protocol import FusionStep, TakeOverResult, TaskResult, TaskStart
from recordings.follow import FollowError, follow, servo_for


@dataclass
class Followed:
    """One task of the active manager, as far as its messages told it."""

    start: TaskStart
    servo: FusionServo | None
    """In step with the active manager's (None: it could not be followed, see `error`)."""
    last: FusionStep | None = None
    """The last step heard."""
    command: Command | None = None
    """The servo's decision at `last` (the same as the active manager's)."""
    error: str = ""
    ended: bool = False
    """The task's result was heard: nothing to take over."""
    test_moves: int = 0
    """Test moves the servo decided so far (a resumed task makes none of them again)."""

    @property
    def steps(self) -> int:
        """The number the next step carries."""
        return 0 if self.last is None else self.last.step + 1


class Follower:
    """The tasks of the active manager `active_id`, the newest last (pure)."""

    def __init__(self, active_id: str) -> None:
        self.active_id = active_id
        self.task: Followed | None = None
        self.behind: int | None = None
        """A step heard that the servo cannot follow (a gap, or a task whose start was not
        heard): the active manager's history would catch it up. The shell clears it once asked."""
        self._unstarted = ""  # the last task whose steps came with no start heard (asked once)

    def take(self, msg: TaskStart | FusionStep | TaskResult) -> None:
        """One message of the active manager, in the order it published them."""
        if msg.manager_id != self.active_id:
            return
        if isinstance(msg, TaskStart):
            try:
                servo: FusionServo | None = servo_for(msg)
                error = ""
            except FollowError as e:
                servo, error = None, e.reason
            if msg.resumes is not None:
                # The active manager is itself a standby that took the task over: its servo was
                # rebuilt from steps this one may not have heard; follow it only if it had.
                t = self.task
                if t is not None and t.start.task_id == msg.task_id and not t.ended:
                    self.task = Followed(msg, t.servo, t.last, t.command, t.error,
                                         test_moves=t.test_moves)
                    return
                servo, error = None, f"task {msg.task_id} was resumed from steps not heard here"
            self.task = Followed(msg, servo, error=error)
            return
        t = self.task
        if t is None or msg.task_id != t.start.task_id:
            if isinstance(msg, FusionStep) and msg.task_id != self._unstarted:
                self._unstarted, self.behind = msg.task_id, msg.step
            return
        if isinstance(msg, TaskResult):
            t.ended = True
            return
        if t.servo is None:
            return
        if msg.step < t.steps:
            return  # heard already, in a history it caught up from
        if msg.step > t.steps:
            t.servo, t.error = None, f"step {t.steps} of task {msg.task_id} was not heard (next: {msg.step})"
            self.behind = msg.step
            return
        command, mismatch = follow(t.servo, msg)
        if mismatch:
            t.servo, t.error = None, f"the servo did not follow: {mismatch}"
            return
        t.last, t.command = msg, command
        t.test_moves += isinstance(command, Move) and command.kind == "test"

    def catch_up(self, start: TaskStart, steps: Sequence[FusionStep]) -> str:
        """Follow the task from its history (its start and every step so far, in order), unless
        it already follows that task as far; '' or why it cannot. The steps are taken as if
        they had been heard: the servo is the one that heard them all, bit for bit."""
        t = self.task
        if (t is not None and t.start == start and t.servo is not None
                and t.steps >= (steps[-1].step + 1 if steps else 0)):
            return ""
        fresh = Follower(self.active_id)
        for msg in (start, *steps):
            fresh.take(msg)
        if fresh.task is None:
            return f"the history is of manager {start.manager_id}, not {self.active_id}"
        if fresh.task.servo is None:
            return fresh.task.error
        self.task = fresh.task
        return ""

    def in_progress(self) -> Followed | None:
        """The task a standby would take over now (None: none begun, or it ended)."""
        t = self.task
        return None if t is None or t.ended else t


@dataclass(frozen=True)
class Resume:
    """How a standby continues the task it took over."""

    executed_mm: Vec3 | None = None
    """The executed displacement its servo's next step takes (as the active manager would
    have passed it)."""
    redo: Move | None = None
    """The move the last step decided, which never ran: it is made now."""
    restore_mm: Vec3 | None = None
    """A move that takes the tool back where the moves that showed it left it, when they were
    cut short."""
    settled_ns: int = 0
    """Measurements are of frames newer than this."""
    error: str = ""
    """Why the task cannot be resumed ('' if it can)."""


def resume(followed: Followed, claim: TakeOverResult) -> Resume:
    """What to do once the robot granted the claim: `claim.moves` ran after the command that
    the last heard step followed.

    The active manager made, after its last step, the move that step decided (step number
    recorded in the move), and possibly moves that show the tool (up, then back down), which
    the servo never learns of: the active manager then passed no executed move. A move of a
    later step means steps went unheard: the servo is not where the robot is.
    """
    last, command = followed.last, followed.command
    if last is None or command is None:
        return Resume(settled_ns=claim.settled_ns)  # a fresh servo: wherever the robot is
    if not claim.found:  # (also where an insertion or a reset ran since: no move to tell)
        return Resume(error="the robot does not remember the moves since the last step heard: "
                            "where it is now is unknown")
    if isinstance(command, Done):
        return Resume(settled_ns=claim.settled_ns)  # the task's end: its insertion, if any
    later = [m for m in claim.moves if m.step is not None and m.step > last.step]
    if later:
        return Resume(error=f"the robot executed step {later[0].step}, which was not heard")
    at = next((i for i, m in enumerate(claim.moves) if m.step == last.step), None)
    if at is None:
        return Resume(redo=command, settled_ns=claim.settled_ns)
    made, after = claim.moves[at], claim.moves[at + 1:]
    shown = np.sum([m.executed_mm for m in after], axis=0) if after else np.zeros(3)
    restore = None if np.allclose(shown, 0.0, atol=1e-9) else tuple(float(-x) for x in shown)
    return Resume(executed_mm=None if after else made.executed_mm, restore_mm=restore,
                  settled_ns=claim.settled_ns)
