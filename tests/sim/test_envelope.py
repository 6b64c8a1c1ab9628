"""The robot's safety envelope holds in the running sim process, whoever sends the command.

A router and a real sim process; a rogue client session (no manager anywhere) sends
MoveCommands straight to the robot's queryable. Every refused command leaves the robot where it
was and says why in MoveResult.reason. The PyBullet joint limits are covered at world level in
test_sim_pybullet. SafetyEnvelope itself is checked first, without processes.
"""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from agents.cell.launcher import Cell
from agents.cell.runner import write_scenario
from agents.io.zenoh_session import open_session, wait_connected
from protocol import MoveCommand, MoveRefusal, MoveResult, Stamper, Truth, decode, encode
from sim.envelope import SafetyEnvelope
from sim.pybullet_backend import world_config
from sim.scenario import Scenario, load_scenario, parse_scenario
from tests.conftest import wait_until

MAX_STEP_MM = 40.0
LOW = (100.0, 200.0, -50.0)
HIGH = (200.0, 300.0, 50.0)
START = (150.0, 250.0, 0.0)
RATE_HZ = 2.0  # slow enough that a rendered move still counts as "too fast" after it


ENVELOPE = SafetyEnvelope(MAX_STEP_MM, LOW, HIGH, RATE_HZ)
NEAR_TOP = (150.0, 250.0, 20.0)  # 30 mm below the box's top face


@pytest.mark.parametrize("fields, why", [
    ({"max_step_mm": 0.0}, "max_step_mm must be a positive finite number"),
    ({"max_step_mm": float("inf")}, "max_step_mm must be a positive finite number"),
    ({"max_rate_hz": -1.0}, "max_rate_hz must be a positive finite number"),
    ({"max_rate_hz": "fast"}, "max_rate_hz must be a positive finite number"),
    ({"workspace_min_mm": (0.0, float("nan"), 0.0)}, "workspace_min_mm must be 3 finite numbers"),
    ({"workspace_max_mm": (1.0, 2.0)}, "workspace_max_mm must be 3 finite numbers"),
    ({"workspace_max_mm": (200.0, 200.0, 50.0)}, "workspace_min_mm must be below workspace_max_mm"),
])
def test_bad_envelope_is_refused_at_construction(fields: dict, why: str) -> None:
    values = {"max_step_mm": MAX_STEP_MM, "workspace_min_mm": LOW, "workspace_max_mm": HIGH,
              "max_rate_hz": RATE_HZ, **fields}
    with pytest.raises(ValueError, match=why):
        SafetyEnvelope(**values)


@pytest.mark.parametrize("displacement, why", [
    ((MAX_STEP_MM + 1.0, 0.0, 0.0), "step of 41.0 mm exceeds the limit of 40.0 mm"),
    ((0.0, 0.0, 39.0), "goal [150.0, 250.0, 59.0] mm is outside the workspace box"),
    ((0.0, float("inf"), 0.0), "displacement must be a finite 3-vector"),
    ([[1.0, 2.0, 3.0]], "displacement must be a finite 3-vector"),
    ("left", "displacement is not numeric"),
    ((None, 0.0, 0.0), "must be a finite 3-vector"),  # None converts to NaN
])
def test_step_refusal_says_why(displacement: object, why: str) -> None:
    reason = ENVELOPE.step_refusal(np.asarray(NEAR_TOP), displacement)
    assert reason.startswith("refused: ") and why in reason, reason
    assert ENVELOPE.refusal(NEAR_TOP, displacement, since_last_s=np.inf) == reason


def test_envelope_accepts_a_sound_step_and_limits_the_rate() -> None:
    assert ENVELOPE.step_refusal(NEAR_TOP, (0.0, 0.0, 30.0)) == ""  # onto the box's face
    assert ENVELOPE.contains(HIGH) and not ENVELOPE.contains(np.add(HIGH, (0.0, 0.0, 0.01)))
    assert ENVELOPE.rate_refusal(since_last_s=1.0 / RATE_HZ) == ""
    too_soon = ENVELOPE.rate_refusal(since_last_s=0.9 / RATE_HZ)
    assert too_soon == f"refused: commands faster than {RATE_HZ:g} per second"
    # Too soon and too long at once: the rate is named, as the PyBullet backend (which leaves
    # the step to its world) names it.
    assert ENVELOPE.refusal(START, (100.0, 0.0, 0.0), since_last_s=0.0) == too_soon


def test_pybullet_world_gets_the_scenarios_envelope() -> None:
    scenario = tight_scenario("pybullet")
    r = scenario.robot
    assert world_config(scenario).envelope == SafetyEnvelope(
        r.max_step_mm, r.workspace_min_mm, r.workspace_max_mm, r.max_rate_hz)


def tight_scenario(backend: str) -> Scenario:
    """A shipped scenario with a small envelope around its start, so every limit is near."""
    base = load_scenario("pybullet" if backend == "pybullet" else None).model_dump(mode="json")
    start = np.asarray(base["robot"]["start_mm"], dtype=float)
    offset = start - np.asarray(START)
    base["robot"] = {
        **base["robot"],
        "max_step_mm": MAX_STEP_MM,
        "workspace_min_mm": (np.asarray(LOW) + offset).tolist(),
        "workspace_max_mm": (np.asarray(HIGH) + offset).tolist(),
        "max_rate_hz": RATE_HZ,
    }
    # The goal inside the box too: the scenario check refuses a task that cannot end there.
    if backend == "pybullet":
        z = base["target"]["position_mm"][2]
        base["target"] = {"position_mm": [start[0], start[1], z]}
        base["render"] = {**base["render"], "hover_mm": start[2] - z}
        base["insert_peg"] = False
    else:
        base["target"] = {"position_mm": start.tolist()}
    return parse_scenario(base, f"tight {backend}")


class Robot:
    """A rogue client of the sim: MoveCommands from any sender id, and the published truth."""

    def __init__(self, session: zenoh.Session, cell: Cell) -> None:
        self.session, self.keys = session, cell.net.keys
        self.truth: Truth | None = None
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(self.keys.sim_truth(), self._on_truth)

    def _on_truth(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.truth = decode(sample.payload.to_bytes(), Truth)

    def tcp(self) -> np.ndarray:
        with self.lock:
            assert self.truth is not None, "no truth from the sim"
            return np.asarray(self.truth.tcp_mm)

    def send(self, stamper: Stamper, *displacements: tuple[float, float, float]) -> list[MoveResult]:
        """Send all commands at once (so they reach the sim back to back); their results."""
        handlers = []
        for i, d in enumerate(displacements):
            cmd = stamper.make(
                MoveCommand, command_id=f"rogue-{uuid.uuid4().hex[:6]}-{i}",
                manager_id=stamper.sender, displacement_mm=d, test_move=False,
            )
            handlers.append((cmd, self.session.get(self.keys.robot_move(), payload=encode(cmd),
                                                   timeout=20.0)))
        results = []
        for cmd, handler in handlers:
            replies = [r.ok for r in handler if r.ok is not None]
            assert len(replies) == 1, f"{cmd.command_id}: {len(replies)} replies"
            result = decode(replies[0].payload.to_bytes(), MoveResult)
            assert result.command_id == cmd.command_id
            results.append(result)
        return results


@pytest.fixture(params=[("kinematic", "rogue-client"), ("kinematic", "manager"),
                        ("pybullet", "rogue-client")], ids=lambda p: "-".join(p))
def robot(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[Robot, Cell, str]]:
    """A sim of the backend, and the sender id the rogue uses (also the manager's own)."""
    backend, sender = request.param
    scenario_path = write_scenario(tight_scenario(backend), tmp_path)
    root = f"nf-{uuid.uuid4().hex[:8]}"
    with Cell({"sim": ["sim", "--scenario", str(scenario_path)]}, root=root,
              log_dir=tmp_path / "logs") as cell, open_session(cell.net) as session:
        assert wait_connected(session, 10.0)
        rogue = Robot(session, cell)
        deadline = time.monotonic() + 60.0
        while rogue.truth is None and time.monotonic() < deadline:
            assert cell.process("sim").poll() is None, cell.log_tail("sim", 20)
            time.sleep(0.05)
        try:
            yield rogue, cell, sender
        finally:
            rogue.sub.undeclare()


def assert_refused(result: MoveResult, why: str, tcp_before: np.ndarray) -> None:
    assert not result.accepted, result
    assert result.reason.startswith("refused: ") and why in result.reason, result.reason
    assert result.executed_mm == (0.0, 0.0, 0.0)
    np.testing.assert_allclose(result.tcp_mm, tcp_before, atol=1e-6)


@pytest.mark.cell
def test_every_command_outside_the_envelope_is_refused(robot: tuple[Robot, Cell, str]) -> None:
    """Too long a step, a goal outside the box on each axis and side, too fast a rate: all
    refused with their reason, the robot stays put; one sound move is executed."""
    rogue, cell, sender = robot
    stamper = Stamper(sender)
    tcp = rogue.tcp()
    too_long = MAX_STEP_MM + 0.5
    [long_step] = rogue.send(stamper, (too_long / np.sqrt(3),) * 3)
    assert_refused(long_step, "exceeds the limit", tcp)
    assert long_step.refusal is MoveRefusal.LIMITS
    for axis in range(3):
        for sign in (-1.0, 1.0):
            d = [0.0, 0.0, 0.0]
            d[axis] = sign * (MAX_STEP_MM - 1.0)  # within the step limit, beyond the box (50 mm)
            out = [0.0, 0.0, 0.0]
            out[axis] = sign * 30.0
            [first] = rogue.send(stamper, tuple(out))
            assert first.accepted, first.reason
            time.sleep(1.2 / RATE_HZ)
            here = np.asarray(first.tcp_mm)
            [beyond] = rogue.send(stamper, tuple(d))
            assert_refused(beyond, "outside the workspace box", here)
            assert beyond.refusal is MoveRefusal.LIMITS
            back = rogue.send(stamper, tuple(-x for x in out))
            assert back[0].accepted, back[0].reason
            time.sleep(1.2 / RATE_HZ)
    fast = rogue.send(stamper, (5.0, 0.0, 0.0), (-5.0, 0.0, 0.0))
    assert fast[0].accepted, fast[0].reason
    assert_refused(fast[1], f"faster than {RATE_HZ:g} per second", np.asarray(fast[0].tcp_mm))
    # The code tells the sender it may send the same command again, and when.
    assert fast[1].refusal is MoveRefusal.RATE and 0.0 < fast[1].retry_after_s <= 1.0 / RATE_HZ
    assert cell.process("sim").poll() is None
    # A truth published after the last reply (the sim's messages share one seq) shows where the
    # robot really is.
    wait_until(lambda: rogue.truth is not None and rogue.truth.seq > fast[1].seq, 10.0,
               "a truth published after the last command")
    np.testing.assert_allclose(rogue.tcp(), fast[0].tcp_mm, atol=0.5)
    log = (cell.log_path("sim") or Path()).read_text(encoding="utf-8")
    assert log.count("refused: ") >= 8, log[-2000:]


@pytest.mark.cell
def test_a_repeated_command_id_is_answered_without_moving_again(robot: tuple[Robot, Cell, str]) -> None:
    """A manager asks again when a reply is lost (a router restart); moves are relative, so the
    sim must answer a command id it has executed with what it did, not execute it twice."""
    rogue, _, sender = robot
    cmd = Stamper(sender).make(MoveCommand, command_id=f"again-{uuid.uuid4().hex[:6]}",
                               manager_id=sender, displacement_mm=(0.0, 0.0, 10.0), test_move=False)
    tcp = rogue.tcp()
    up = tcp + np.array([0.0, 0.0, 10.0])
    replies = []
    for _ in range(2):
        got = [r.ok for r in rogue.session.get(rogue.keys.robot_move(), payload=encode(cmd), timeout=20.0)
               if r.ok is not None]
        replies.append(decode(got[0].payload.to_bytes(), MoveResult))
    fields = ("command_id", "accepted", "executed_mm", "tcp_mm", "settled_ns")
    first, again = ([getattr(r, f) for f in fields] for r in replies)
    assert first == again
    assert replies[0].accepted
    np.testing.assert_allclose(replies[1].tcp_mm, up, atol=0.05)
    deadline = time.monotonic() + 5.0
    while np.linalg.norm(rogue.tcp() - replies[1].tcp_mm) > 0.05 and time.monotonic() < deadline:
        time.sleep(0.05)
    np.testing.assert_allclose(rogue.tcp(), up, atol=0.05)
