"""A servo kept in step with a manager's published fusion steps, by event sourcing.

Every FusionStep holds the servo's inputs (the observations it fused and the executed move) and
its decision. A servo built from the task's TaskStart and fed the same inputs in the same order
makes the same decisions, bit for bit (`FusionServo` is pure). `netfusion replay --check` checks
a recording that way, and a standby manager keeps its own servo in step with the active one's,
so that it continues the task where that one stopped, without new test moves.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from pydantic import ValidationError

from netfusion.servo import SERVO_VERSION, Command, Done, FusionServo, Observation, ServoConfig, Vec3
from netfusion.view_model import Contribution, ViewPrior
from protocol import FusionStep, StepShare, TaskStart, ViewObservation, ViewShare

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

