"""`replay --check` re-runs a task with the tuning numbers its TaskStart records, and only those."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from netfusion.servo import SERVO_VERSION, Command, Done, FusionServo, ServoConfig
from protocol import FusionStep, Inform, QueryLog, Stamper, TaskStart
from protocol.codec import encode
from recordings import Recorder
from recordings.check import check_recording
from recordings.follow import done_record
from tests.core.test_core_projective import HOLE, OFFSET, _views_from_above
from tests.core_world import observe

START = HOLE + np.array([-100.0, 80.0, 200.0])
ROOT = "nf-test/manager/m1"
TASK = {"goal_offset_mm": tuple(OFFSET.tolist())}  # above the hole, where a pinhole fit places it



def _with(kind: str, **views: float) -> dict:
    """The estimator of `kind` with these numbers of its views' configuration."""
    return {"estimator": {"kind": kind, "views": views}}


# (the task as the default states it, a change): each changes a number that used to be a
# constant of the code, and with it the decisions.
CHANGED = {
    # above one test move each way: the test moves alone no longer determine a projection
    "learnt eigenvalue": (_with("netfusion"), _with("netfusion", learnt_eigenvalue_moves2=1.5)),
    "learnt eigenvalue, paper's filter": (_with("paper"), _with("paper", learnt_eigenvalue_moves2=1.5)),
    # above the 0.25 px^2 the views measure
    "noise floor": (_with("netfusion"), _with("netfusion", noise_floor_px2=1.0)),
    "pinhole fit samples": (_with("netfusion"), {"fit_min_samples": 30}),
    "pinhole fit spread": (_with("netfusion"), {"fit_min_spread_mm": 20.0}),
    # decides only the verdict the servo records where it ends, not a move
    "views that verify": (_with("netfusion"), {"verify_min_views": 4}),
}


def _task(servo: FusionServo, rng: np.random.Generator) -> list[tuple[dict, Command]]:
    """The observations of each step of a noisy task and the servo's answer to them."""
    tool, cams, out = START.copy(), _views_from_above(), []
    while True:
        obs = observe(cams, tool, HOLE, lambda: rng.normal(0.0, 0.5, 2))
        command = servo.step(obs)
        out.append((obs, command))
        if isinstance(command, Done):
            return out
        tool = tool + np.asarray(command.displacement_mm)


def _decision(command: Command) -> tuple:
    if isinstance(command, Done):
        return command.reason, *command.stated()
    return command.kind, command.displacement_mm


def _record(path: Path, stated: ServoConfig, steps: list[tuple[dict, Command]], used: ServoConfig) -> None:
    """A recording as the manager writes one (TaskStart stating `stated`, each measurement's
    Informs, FusionSteps) of the steps a servo configured by `used` took."""
    stamp = Stamper("m1", clock=lambda: 1)
    replayed = FusionServo(used)  # to read the estimate after each step
    with Recorder(path) as rec:
        def put(key: str, msg) -> None:
            rec.record(f"{ROOT}/{key}", encode(msg), log_time_ns=msg.seq + 1)

        put("task", stamp.make(TaskStart, manager_id="m1", task_id="t1", servo=stated.model_dump(mode="json"),
                               servo_version=SERVO_VERSION))
        for k, (obs, command) in enumerate(steps):
            informs = [
                stamp.make(Inform, contract_id=f"c{k}", unit_id=f"u-{cam}", camera_id=cam, frame_seq=k,
                           capture_ns=1, tool_px=o.tool_px, target_px=o.target_px, noise_px=None,
                           quality=1.0, frames_used=1).model_dump(mode="json")
                for cam, o in obs.items()
            ]
            replies = [{"key": f"sensor/{i['unit_id']}", "ok": True, "payload": i} for i in informs]
            put("measure", stamp.make(QueryLog, key="sensor/*/measure", request={}, replies=replies,
                                      elapsed_ms=1.0))
            assert _decision(replayed.step(obs)) == _decision(command)
            done = isinstance(command, Done)
            est = replayed.estimate
            put("fusion", stamp.make(
                FusionStep, manager_id="m1", task_id="t1", step=k,
                observations=[{"camera_id": c, "tool_px": o.tool_px, "target_px": o.target_px}
                              for c, o in obs.items()],
                executed_mm=None, decision="done" if done else command.kind,
                command_mm=None if done else command.displacement_mm, reason=command.reason if done else "",
                xi=None if est is None else tuple(map(float, est.xi)), pinhole_offset=replayed.pinhole_offset,
                **done_record(command),
            ))


@pytest.mark.parametrize(("stated", "change"), CHANGED.values(), ids=CHANGED.keys())
def test_a_changed_tuning_number_is_re_run_with_and_a_wrong_one_fails(
    stated: dict, change: dict, tmp_path: Path
) -> None:
    default = ServoConfig.model_validate(TASK | stated)
    changed = ServoConfig.model_validate(TASK | stated | change)
    steps = _task(FusionServo(changed), np.random.default_rng(5))
    other = _task(FusionServo(default), np.random.default_rng(5))
    assert [_decision(c) for _, c in steps] != [_decision(c) for _, c in other], "no change to test"

    honest = tmp_path / "honest.mcap"
    _record(honest, changed, steps, changed)
    report = check_recording(honest)
    assert report.ok, report.mismatches[:3]
    assert report.steps == len(steps)

    # The same steps, under a TaskStart that states the default number instead of the one used.
    wrong = tmp_path / "wrong.mcap"
    _record(wrong, default, steps, changed)
    report = check_recording(wrong)
    assert not report.ok and report.mismatches
