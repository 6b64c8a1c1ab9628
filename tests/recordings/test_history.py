"""A task's history, pure: the manager keeps what it published and answers it in bounded pages;
an asker gathers them into the task so far, and a follower caught up from it holds the servo of
one that heard every step, bit for bit."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from agents.standby import Follower
from netfusion import FusionServo
from netfusion.servo import ServoConfig
from protocol import FusionStep, Stamper, TaskHistory, ViewObservation, encode
from protocol.key_rules import BIG, HISTORY_PAGE, RULES
from recordings.follow import FollowError, Gathering, History
from tests.agents.test_standby import published, task

STAMP = Stamper("manager")


def answer(history: History, from_step: int, **page) -> TaskHistory:
    return STAMP.make(TaskHistory, manager_id="manager", **history.page(from_step, **page))


def gather(history: History, **page) -> tuple[Gathering, int]:
    """The asker's side: pages asked one after the other until the task so far is complete."""
    g, asked, pages = Gathering("manager"), 0, 0
    while asked is not None:
        asked, pages = g.add(answer(history, asked, **page)), pages + 1
    return g, pages


def long_task(steps: int = 200, views: int = 4) -> list[FusionStep]:
    """A long task's steps, as big as a four-view manager's with a reason on each."""
    obs = tuple(ViewObservation(camera_id=f"cam{c}", tool_px=(612.345678, 401.987654),
                                target_px=(700.123456, 380.654321), noise_px=0.35) for c in range(views))
    return [STAMP.make(FusionStep, manager_id="manager", task_id="t1", step=k, observations=obs,
                       executed_mm=(1.23456789, -2.3456789, 0.456789), decision="correction",
                       command_mm=(1.1, -2.2, 0.4), reason="", xi=(0.123456789, 0.98765, -0.5),
                       pinhole_offset=tuple(o.camera_id for o in obs), command_id="m" * 40,
                       world_id="w" * 16) for k in range(steps)]


def test_a_long_task_comes_in_bounded_pages_and_gathers_whole() -> None:
    history, start = History(), task(STAMP)
    history.take(start)
    steps = long_task(600)
    for s in steps[:200]:
        history.take(s)
    step_bytes = len(encode(steps[0]))
    assert 800 < step_bytes < 1100  # four views: about 0.93 kB a step, 187 kB for 200 steps
    g, pages = gather(history)
    assert pages == 1 and g.steps == steps[:200] and g.start == start
    for s in steps[200:]:
        history.take(s)
    g, pages = gather(history)
    assert pages == 3 and g.steps == steps  # 600 steps: some 280 a page
    sizes = [len(encode(answer(history, k))) for k in range(0, 600, 50)]
    assert max(sizes) <= HISTORY_PAGE + 2 * step_bytes < RULES["manager_history"].max_bytes == BIG
    short = History()
    for msg in (start, *steps[:20]):
        short.take(msg)
    assert gather(short, max_bytes=1)[1] == 20  # a page holds one step, however small its bound


def test_a_history_it_cannot_complete_is_refused_with_its_reason() -> None:
    steps = long_task(8)
    kept = History(max_steps=5)  # the manager's bound: it says what it no longer holds
    kept.take(task(STAMP))
    for s in steps:
        kept.take(s)
    with pytest.raises(FollowError, match="no longer holds step 5"):
        gather(kept)
    none = History()
    assert none.page(0) == dict(start=None, from_step=0, steps=(), next_step=0)
    with pytest.raises(FollowError, match="no task begun"):
        gather(none)
    resumed = History()
    resumed.take(task(STAMP).model_copy(update={"resumes": "old"}))
    with pytest.raises(FollowError, match="resumed from the steps of old"):
        gather(resumed)
    moved_on = History()
    moved_on.take(task(STAMP))
    for s in steps:
        moved_on.take(s)
    g = Gathering("manager")
    assert g.add(answer(moved_on, 0, max_bytes=1)) == 1
    moved_on.take(task(STAMP).model_copy(update={"task_id": "t2"}))  # the next task began
    with pytest.raises(FollowError, match="another task"):
        g.add(answer(moved_on, 1))
    with pytest.raises(FollowError, match="does not go on"):
        Gathering("manager").add(answer(moved_on, 0).model_copy(update={"from_step": 3}))


def bits(x: Any) -> Any:
    """Everything an object holds, as comparable values: arrays as their bytes (bit for bit)."""
    if isinstance(x, np.ndarray):
        return ("array", x.dtype.str, x.shape, x.tobytes())
    if isinstance(x, float | np.floating):
        return ("float", np.float64(x).tobytes())
    if isinstance(x, dict):
        return ("dict", tuple((bits(k), bits(v)) for k, v in x.items()))
    if isinstance(x, set | frozenset):
        return ("set", tuple(sorted(map(repr, x))))
    if isinstance(x, list | tuple):
        return (type(x).__name__, tuple(bits(v) for v in x))
    if hasattr(x, "__dict__"):
        return (type(x).__name__, bits(vars(x)))
    return x


def state(follower: Follower) -> tuple[object, ...]:
    t = follower.in_progress()
    assert t is not None and t.servo is not None, t and t.error
    return bits(t.servo), t.last, t.command, t.test_moves, t.steps


def test_a_follower_caught_up_holds_the_servo_of_one_that_heard_every_step() -> None:
    steps, _ = published(STAMP, FusionServo(ServoConfig()), 12, seed=4)
    start = task(STAMP)
    heard_all = Follower("manager")
    for msg in (start, *steps):
        heard_all.take(msg)
    history = History()
    for msg in (start, *steps[:6]):
        history.take(msg)
    late = Follower("manager")  # started after step 3: heard no start, asks for the task so far
    for s in steps[3:5]:
        late.take(s)
    assert late.behind == 3 and late.in_progress() is None
    g, _ = gather(history)
    assert late.catch_up(g.start, g.steps) == ""
    assert state(late) != state(heard_all)  # (six steps in: the comparison tells them apart)
    for s in steps[4:]:  # heard live meanwhile, partly within the history: taken once
        late.take(s)
    assert state(late) == state(heard_all)
    gap = Follower("manager")  # lost step 2: asks, catches up, and follows on
    for s in (start, *steps[:2], steps[3]):
        gap.take(s)
    assert gap.behind == 3 and "step 2" in gap.task.error
    assert gap.catch_up(g.start, g.steps) == ""
    for s in steps[6:]:
        gap.take(s)
    assert state(gap) == state(heard_all)
    other = Follower("intruder")
    assert "not intruder" in other.catch_up(g.start, g.steps) and other.in_progress() is None
