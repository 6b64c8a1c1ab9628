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

from netfusion.servo import FusionServo
from protocol import FusionStep, ProtocolError, TaskStart
from protocol.codec import decode
from recordings import RecordingError, read_records
from recordings.follow import FollowError, follow, servo_for


@dataclass
class CheckReport:
    tasks: int = 0
    steps: int = 0
    mismatches: list[str] = field(default_factory=list)
    informs: set[tuple[str, tuple[float, float]]] = field(default_factory=set)

    @property
    def ok(self) -> bool:
        return self.tasks > 0 and self.steps > 0 and not self.mismatches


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
            if msg.resumes is not None:
                # A standby that took the task over continues the servo of the manager it
                # resumes, rebuilt from that one's steps: so does the check.
                resumed = (msg.resumes, msg.task_id)
                if resumed in incompatible:
                    incompatible.add(task)
                elif resumed in servos:
                    servos[task] = servos[resumed]
                else:
                    report.mismatches.append(f"task {task} resumes {resumed}, which has no TaskStart")
                continue
            report.tasks += 1
            try:
                servos[task] = servo_for(msg)
            except FollowError as e:
                incompatible.add(task)
                report.mismatches.append(e.reason)
            continue
        if task in incompatible:
            continue
        servo = servos.get(task)
        if servo is None:
            report.mismatches.append(f"step {msg.step} of {task} comes before its TaskStart")
            continue
        for o in msg.observations:
            if (o.camera_id, o.tool_px) not in report.informs:
                report.mismatches.append(
                    f"step {msg.step}: {o.camera_id}'s observation is not in any recorded Inform"
                )
        _, mismatch = follow(servo, msg)
        if mismatch:
            report.mismatches.append(mismatch)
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
