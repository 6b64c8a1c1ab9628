"""`netfusion replay --check`: re-run the manager's fusion offline from a recording.

Every FusionStep the manager published holds the servo's inputs (the observations it fused and
the executed move) and its decision. A fresh servo built from the recorded TaskStart is fed the
same inputs; the check passes only where every decision and estimate is reproduced bit for bit,
and every fused observation is one that a sensor unit really sent (an Inform in the recorded
measurement queries).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

from pydantic import ValidationError

from netfusion.servo import SERVO_VERSION, Done, FusionServo, Move, Observation, ServoConfig
from protocol import FusionStep, ProtocolError, TaskStart
from protocol.codec import decode
from recordings import RecordingError, read_records


@dataclass
class CheckReport:
    tasks: int = 0
    steps: int = 0
    mismatches: list[str] = field(default_factory=list)
    informs: set[tuple[str, tuple[float, float]]] = field(default_factory=set)

    @property
    def ok(self) -> bool:
        return self.tasks > 0 and self.steps > 0 and not self.mismatches


def _decision(command: Move | Done) -> tuple[object, ...]:
    if isinstance(command, Done):
        return ("done", None, command.reason, *command.stated())
    return command.kind, command.displacement_mm, ""


def _recorded(msg: FusionStep) -> tuple[object, ...]:
    if msg.decision == "done":
        return ("done", None, msg.reason, msg.done_code, msg.done_sigma_mm, msg.done_verified,
                msg.done_unverified)
    return msg.decision, msg.command_mm, msg.reason


def check_recording(path: Path) -> CheckReport:
    """Replay every task's fusion steps through a fresh servo and compare."""
    report = CheckReport()
    servos: dict[tuple[str, str], FusionServo] = {}
    incompatible: set[tuple[str, str]] = set()
    for rec in read_records(path):
        if rec.message_encoding != "json":
            continue
        try:
            msg = decode(rec.payload, (TaskStart, FusionStep))
        except ProtocolError:
            _collect_informs(rec, report)
            continue
        task = (msg.manager_id, msg.task_id)
        if isinstance(msg, TaskStart):
            report.tasks += 1
            if msg.servo_version != SERVO_VERSION:
                incompatible.add(task)
                report.mismatches.append(
                    f"task {task} was recorded by an older version of the fusion (servo version "
                    f"{msg.servo_version}; this is version {SERVO_VERSION}): not re-run"
                )
                continue
            try:
                servos[task] = FusionServo(ServoConfig.model_validate(msg.servo))
            except ValidationError as e:
                incompatible.add(task)
                report.mismatches.append(
                    f"task {task} was recorded with a servo configuration this version cannot "
                    f"run ({e.error_count()} field(s), first: {e.errors()[0]['loc']}): not re-run"
                )
            continue
        if task in incompatible:
            continue
        servo = servos.get(task)
        if servo is None:
            report.mismatches.append(f"step {msg.step} of {task} comes before its TaskStart")
            continue
        obs = {o.camera_id: Observation(o.tool_px, o.target_px, o.noise_px) for o in msg.observations}
        for o in msg.observations:
            if (o.camera_id, o.tool_px) not in report.informs:
                report.mismatches.append(
                    f"step {msg.step}: {o.camera_id}'s observation is not in any recorded Inform"
                )
        got = _decision(servo.step(obs, executed_mm=msg.executed_mm))
        want = _recorded(msg)
        est = servo.estimate
        xi = None if est is None else tuple(map(float, est.xi))
        if got != want or xi != msg.xi or servo.pinhole_offset != msg.pinhole_offset:
            report.mismatches.append(
                f"step {msg.step} of {task}: recorded {want} xi {msg.xi} pinhole "
                f"{msg.pinhole_offset}, re-run {got} xi {xi} pinhole {servo.pinhole_offset}"
            )
        report.steps += 1
    return report


def _collect_informs(rec, report: CheckReport) -> None:
    """Remember the tool positions units sent in measurement replies (from the QueryLogs)."""
    if not rec.topic.endswith("/measure"):
        return
    for reply in rec.json().get("replies", []):
        payload = reply.get("payload")
        if isinstance(payload, dict) and payload.get("kind") == "inform":
            report.informs.add((payload["camera_id"], tuple(payload["tool_px"])))


def run_check(path: Path) -> int:
    try:
        report = check_recording(Path(path))
    except RecordingError as e:
        print(f"netfusion replay --check: {e}", file=sys.stderr)
        return 2
    for line in report.mismatches[:20]:
        print(f"  mismatch: {line}")
    verdict = "reproduced bit for bit" if report.ok else "NOT reproduced"
    print(f"{path}: {report.tasks} task(s), {report.steps} fusion steps {verdict}")
    return 0 if report.ok else 1
