"""A servo kept in step with a manager's published fusion steps, by event sourcing.

Every FusionStep holds the servo's inputs (the observations it fused and the executed move) and
its decision. A servo built from the task's TaskStart and fed the same inputs in the same order
makes the same decisions, bit for bit (`FusionServo` is pure). `netfusion replay --check` checks
a recording that way, and a standby manager keeps its own servo in step with the active one's,
so that it continues the task where that one stopped, without new test moves.

Whoever joins a task late (a live view, a standby started mid-task or that lost a step) asks
the manager for the task so far: the manager keeps what it published (`History`) and answers it
in pages (`TaskHistory`), which the asker gathers (`Gathering`) and re-runs from the TaskStart
on, as if it had heard every step.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np
from pydantic import ValidationError

from netfusion.servo import SERVO_VERSION, Command, Done, FusionServo, Observation, ServoConfig, Vec3
from netfusion.view_model import Contribution, ViewPrior
from protocol import FusionStep, StepShare, TaskHistory, TaskStart, ViewObservation, ViewShare
from protocol.codec import encode
from protocol.key_rules import HISTORY_PAGE

MAX_HISTORY_STEPS = 8192
"""Steps of one task a manager keeps for late joiners (about 8 MB at 0.93 kB a step of four
views; the longest tasks measured take a few hundred); past it the history says it is
incomplete."""
MAX_HISTORY_PAGES = 256
"""Pages an asker gathers at most (a page holds at least one step, typically some 280)."""

Shares = Mapping[str, tuple[Contribution, ViewPrior]]
"""The units' shares of a step by camera, each with the prior it was computed at."""


class FollowError(ValueError):
    """A task's steps cannot be re-run: `reason` says why."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def servo_for(start: TaskStart) -> FusionServo:
    """A fresh servo as the task's manager built it (FollowError: this version cannot)."""
    task = (start.manager_id, start.task_id)
    if start.servo_version != SERVO_VERSION:
        raise FollowError(
            f"task {task} was recorded by an older version of the fusion (servo version "
            f"{start.servo_version}; this is version {SERVO_VERSION}): not re-run"
        )
    try:
        return FusionServo(ServoConfig.model_validate(start.servo))
    except ValidationError as e:
        raise FollowError(
            f"task {task} was recorded with a servo configuration this version cannot "
            f"run ({e.error_count()} field(s), first: {e.errors()[0]['loc']}): not re-run"
        ) from None


def step_record(servo: FusionServo, command: Command, observations: Mapping[str, Observation],
                executed_mm: Vec3 | None, shares: Shares | None = None) -> dict[str, object]:
    """The FusionStep fields of one servo step (its inputs, its decision, the estimate after
    it) that `follow` re-runs: what the manager publishes (with its header and ids)."""
    f = servo.estimate
    return dict(
        shares=tuple(
            StepShare(camera_id=c, info=tuple(map(float, np.ravel(s.info))),
                      vector=tuple(map(float, s.vector)), nis=float(s.nis))
            for c, (s, _) in (shares or {}).items()
        ),
        supplied=servo.supplied if shares is not None else (),
        observations=tuple(
            ViewObservation(camera_id=c, tool_px=o.tool_px, target_px=o.target_px, noise_px=o.noise_px)
            for c, o in observations.items()
        ),
        executed_mm=executed_mm,
        decision="done" if isinstance(command, Done) else command.kind,
        command_mm=None if isinstance(command, Done) else command.displacement_mm,
        reason=command.reason if isinstance(command, Done) else "",
        xi=None if f is None else tuple(map(float, f.xi)),
        pinhole_offset=servo.pinhole_offset,
        **done_record(command),
    )


def done_record(command: Command) -> dict[str, object]:
    """A FusionStep's record of how the servo ended: its code, stated error and verdict."""
    if not isinstance(command, Done):
        return {}
    code, sigma, verified, why = command.stated()
    return {"done_code": code, "done_sigma_mm": sigma, "done_verified": verified, "done_unverified": why}


def inputs(step: FusionStep) -> tuple[dict[str, Observation], Vec3 | None]:
    """What the servo was fed at `step`: the observations by camera, and the executed move."""
    obs = {o.camera_id: Observation(o.tool_px, o.target_px, o.noise_px) for o in step.observations}
    return obs, step.executed_mm


def shares_of(servo: FusionServo, step: FusionStep) -> Shares | None:
    """The units' shares `step` recorded, each at the prior `servo` (in step before it) gave
    its unit: the one the manager sent (None: a step of central fusion)."""
    if not step.shares:
        return None
    out = {}
    for s in step.shares:
        prior = servo.view_prior(s.camera_id, step.executed_mm)
        if prior is not None:
            out[s.camera_id] = (contribution_of(s), prior)
    return out


def contribution_of(share: ViewShare | StepShare) -> Contribution:
    """A unit's share as it travels (an Inform's, or a FusionStep's record of it) for the servo."""
    return Contribution(info=np.reshape(share.info, (3, 3)), vector=np.asarray(share.vector), nis=share.nis)


def decision(command: Command) -> tuple[object, ...]:
    """A servo's decision as a step records it."""
    if isinstance(command, Done):
        return ("done", None, command.reason, *command.stated())
    return command.kind, command.displacement_mm, ""


def recorded(step: FusionStep) -> tuple[object, ...]:
    """The decision a step recorded, comparable with `decision`."""
    if step.decision == "done":
        return ("done", None, step.reason, step.done_code, step.done_sigma_mm, step.done_verified,
                step.done_unverified)
    return step.decision, step.command_mm, step.reason


def follow(servo: FusionServo, step: FusionStep, *, central: bool = False) -> tuple[Command, str]:
    """Feed `servo` the inputs of `step`; its decision, and '' where it reproduced the step's
    decision and estimate bit for bit, else what differs. The units' shares a step of
    decentralised fusion recorded are fed too, unless `central` (fuse them centrally)."""
    obs, executed = inputs(step)
    shares = None if central else shares_of(servo, step)
    command = servo.step(obs, executed_mm=executed, contributions=shares)
    got, want = decision(command), recorded(step)
    est = servo.estimate
    xi = None if est is None else tuple(map(float, est.xi))
    supplied_differs = shares is not None and servo.supplied != step.supplied
    if got != want or xi != step.xi or servo.pinhole_offset != step.pinhole_offset or supplied_differs:
        task = (step.manager_id, step.task_id)
        return command, (f"step {step.step} of {task}: recorded {want} xi {step.xi} pinhole "
                         f"{step.pinhole_offset} shares from {step.supplied}, re-run {got} xi {xi} "
                         f"pinhole {servo.pinhole_offset} shares from {servo.supplied}")
    return command, ""



@dataclass
class _Task:
    start: TaskStart
    steps: list[FusionStep] = field(default_factory=list)
    next_step: int = 0


class History:
    """A manager's current task as it published it, for whoever joins late (pure).

    Fed from one thread (the manager's own samples) and read from another (queries): a new
    task swaps one attribute, and a step is appended to a list, so that a page is always of
    one task without a lock."""

    def __init__(self, max_steps: int = MAX_HISTORY_STEPS) -> None:
        self.max_steps = max_steps
        self._task: _Task | None = None

    def take(self, msg: TaskStart | FusionStep) -> None:
        """One message of the manager's, in the order it published them."""
        if isinstance(msg, TaskStart):
            self._task = _Task(msg)
            return
        t = self._task
        if t is None or msg.task_id != t.start.task_id:
            return
        t.next_step = msg.step + 1
        if len(t.steps) < self.max_steps and (not t.steps or msg.step == t.steps[-1].step + 1):
            t.steps.append(msg)

    def page(self, from_step: int, max_bytes: int = HISTORY_PAGE,
             size: Callable[[FusionStep], int] = lambda s: len(encode(s))) -> dict[str, object]:
        """The TaskHistory fields answering a request from `from_step`: the steps from it on,
        in order, as many as fit `max_bytes` (at least one, however big)."""
        t = self._task
        if t is None:
            return dict(start=None, from_step=from_step, steps=(), next_step=0)
        steps, next_step = list(t.steps), t.next_step  # (a copy: appended to meanwhile)
        first = steps[0].step if steps else next_step
        out: list[FusionStep] = []
        used = 0
        held = steps[from_step - first:] if from_step >= first else []  # (earlier: not held)
        for s in held:
            used += size(s)
            if out and used > max_bytes:
                break
            out.append(s)
        return dict(start=t.start, from_step=from_step, steps=tuple(out),
                    next_step=max(next_step, out[-1].step + 1 if out else 0))


@dataclass
class Gathering:
    """A task's history as its pages come in (pure): `add` each page, asked from the step it
    returns, until it returns None; then `start` and `steps` are the task so far, from step 0."""

    manager_id: str
    start: TaskStart | None = None
    steps: list[FusionStep] = field(default_factory=list)

    def add(self, page: TaskHistory) -> int | None:
        """Take the page asked from `len(self.steps)`; the step to ask from next, or None when
        the task so far is complete (FollowError: it cannot be completed)."""
        asked = len(self.steps)
        if page.manager_id != self.manager_id or page.start is None:
            raise FollowError(f"manager {self.manager_id} has no task begun")
        if page.start.resumes is not None:
            raise FollowError(f"task {page.start.task_id} was resumed from the steps of "
                              f"{page.start.resumes}, which {self.manager_id}'s history does not hold")
        if self.start is not None and page.start != self.start:
            raise FollowError(f"manager {self.manager_id} began another task while its history "
                              f"was asked for")
        if page.from_step != asked or any(s.step != asked + i or s.task_id != page.start.task_id
                                          for i, s in enumerate(page.steps)):
            raise FollowError(f"the history of task {page.start.task_id} asked from step {asked} "
                              f"does not go on from it")
        self.start = page.start
        self.steps += page.steps
        if len(self.steps) >= page.next_step:
            return None
        if not page.steps:
            raise FollowError(f"manager {self.manager_id} no longer holds step {asked} of task "
                              f"{page.start.task_id} (it made {page.next_step})")
        return len(self.steps)
