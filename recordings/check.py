"""`netfusion replay --check`: re-run the manager's fusion offline from a recording.

Every FusionStep the manager published holds the servo's inputs (the observations it fused and
the executed move) and its decision. A fresh servo built from the recorded TaskStart is fed the
same inputs; the check passes only where every decision and estimate is reproduced bit for bit,
and every fused observation is one that a sensor unit really sent (an Inform in the recorded
measurement queries).

A recording of decentralised fusion holds the units' shares of each update too: the servo is
fed them, and a second servo fuses the same observations centrally; the two must take the same
decisions, with estimates that agree to `CENTRAL_TOLERANCE`.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from netfusion.servo import Done, FusionServo
from protocol import FusionStep, ProtocolError, TaskStart
from protocol.codec import decode
from recordings import RecordingError, read_records
from recordings.follow import FollowError, decision, follow, servo_for

CENTRAL_TOLERANCE = 1e-9
"""Largest difference of xi (test-move coefficients) between decentralised and central fusion
of the same recording: the units' shares are the servo's own figures up to rounding."""


@dataclass
class CheckReport:
    tasks: int = 0
    steps: int = 0
    mismatches: list[str] = field(default_factory=list)
    informs: set[tuple[str, tuple[float, float]]] = field(default_factory=set)
    decentralised_steps: int = 0
    """Steps fused from the units' shares (and checked against central fusion too)."""
    supplied_shares: int = 0
    """Shares the units computed that those steps summed."""
    central_xi_diff: float = 0.0
    """Largest difference of xi between the recorded decentralised steps and central fusion."""

    @property
    def ok(self) -> bool:
        return self.tasks > 0 and self.steps > 0 and not self.mismatches


def check_recording(path: Path) -> CheckReport:
    """Replay every task's fusion steps through a fresh servo and compare."""
    report = CheckReport()
    servos: dict[tuple[str, str], FusionServo] = {}
    centrals: dict[tuple[str, str], FusionServo] = {}  # each task's twin, fusing centrally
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
                    servos[task], centrals[task] = servos[resumed], centrals[resumed]
                else:
                    report.mismatches.append(f"task {task} resumes {resumed}, which has no TaskStart")
                continue
            report.tasks += 1
            try:
                servos[task], centrals[task] = servo_for(msg), servo_for(msg)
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
        command, mismatch = follow(servo, msg)
        if mismatch:
            report.mismatches.append(mismatch)
        _against_central(centrals[task], msg, command, servo, report)
        report.steps += 1
    return report


def _against_central(central: FusionServo, step: FusionStep, command, servo: FusionServo,
                     report: CheckReport) -> None:
    """Fuse `step` centrally too; where it was fused from the units' shares, compare."""
    twin, _ = follow(central, step, central=True)
    if not step.shares:
        return
    report.decentralised_steps += 1
    report.supplied_shares += len(step.supplied)
    a, b = servo.estimate, central.estimate
    if (a is None) != (b is None):
        report.mismatches.append(f"step {step.step}: central fusion has no estimate where the units' has")
        return
    diff = 0.0 if a is None else float(np.max(np.abs(a.xi - b.xi)))
    report.central_xi_diff = max(report.central_xi_diff, diff)
    # The same kind of decision (and end): the moves and stated errors follow xi's rounding.
    same = _kind(command) == _kind(twin)
    if diff > CENTRAL_TOLERANCE or not same:
        report.mismatches.append(
            f"step {step.step}: decentralised {decision(command)} and central {decision(twin)} "
            f"fusion differ (xi by {diff:.3g})"
        )


def _kind(command) -> tuple[str, str]:
    return ("done", command.code.value) if isinstance(command, Done) else (command.kind, "")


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
    if report.decentralised_steps:
        print(f"  decentralised: {report.decentralised_steps} steps from {report.supplied_shares} "
              f"units' shares; central fusion agrees to {report.central_xi_diff:.2g} in xi")
    return 0 if report.ok else 1
