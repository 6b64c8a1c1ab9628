"""Faults in a running cell: a SIGKILLed contractor, a late unit, injected camera and sensor
faults, malformed payloads. Real processes and a real router; 3 contractors + 1 spare."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest

from agents.cell.launcher import Cell
from agents.cell.runner import Watcher
from agents.cli.inject import confirmed, fault_message
from agents.io.zenoh_session import open_session, wait_connected
from protocol import Stamper, TaskCode
from tests.agents.cell.test_cell import (
    assert_recording_sound,
    cell,
    records,
    scenario_file,
    telemetry,
    wait_iteration,
)
from tests.conftest import wait_until

pytestmark = pytest.mark.cell  # every test here starts processes of a cell

FOUR = "four_cameras.yaml"
FEWER_THAN_TWO = TaskCode.TOO_FEW_VIEWS  # the clear end of a cell with too few usable views
CAMERA_FAULTS: dict[str, list[str]] = {
    "same": [],
    "constant": [],
    "noisy": ["sigma_px=25"],
    "dead": [],
    "frozen": [],
    "intermittent": ["drop_probability=0.5"],
    "offset": ["du_px=40", "dv_px=-30"],
    "drift": ["du_px_per_frame=2"],
    "occlude_tool": [],
    "occlude_target": [],
    "black": [],
    "dropped": [],
    "clear": [],
}
# Faults the cell must visibly react to (failed measurements, the contract cancelled); the
# others (noise, offsets, drift, a flickering or cleared camera) the servo may absorb.
MUST_REACT = {"dead", "black", "same"}
SENSOR_FAULTS: dict[str, list[str]] = {
    "dead": [],
    "frozen": [],
    "noisy": ["sigma_px=25"],
    "offset": ["du_px=40", "dv_px=-30"],
}


def first_contractor(watcher: Watcher) -> str:
    with watcher.lock:
        return str(watcher.contractors[-1]["ids"][0])


def reaction(path: Path, unit: str, fault: dict) -> list[str]:
    """What the recording shows after the fault: events about the unit, its failed or missing
    measurements, the servo's re-tests."""
    after = fault["stamp_ns"]
    seen = [
        f"{e['kind']}: {e['detail']}" for t in telemetry(path) if t["stamp_ns"] >= after
        for e in t["events"] if e["unit_id"] == unit
    ]
    for log in records(path, "/measure"):
        if log["stamp_ns"] >= after and log["key"].endswith(f"/{unit}/measure"):
            kinds = [r["payload"].get("kind") for r in log["replies"] if isinstance(r["payload"], dict)]
            if "inform" not in kinds:
                seen.append(f"measure: {kinds or 'no reply'}")
    return seen


def injected(path: Path, key_suffix: str) -> list[dict]:
    """The faults `netfusion inject` asked on a key ending so, from its recorded queries (the
    request, stamped by inject), each answered "applied" by exactly one target."""
    # An ask nobody answered yet (the target still starting) is asked again: only answered
    # exchanges count.
    asked = [log for log in records(path, "/log/inject/fault")
             if log["key"].endswith(key_suffix) and log["replies"]]
    for log in asked:
        codes = [r["payload"].get("code") for r in log["replies"] if isinstance(r["payload"], dict)]
        assert codes == ["applied"], log
    return [log["request"] for log in asked]


def assert_fault_mid_task(path: Path, fault: dict) -> None:
    result = records(path, "/result")
    assert result and result[0]["stamp_ns"] > fault["stamp_ns"], "the fault came after the task"


def test_sigkilled_contractor_is_replaced_and_a_late_unit_is_contracted(tmp_path: Path) -> None:
    """Kill a contractor: the manager notices (LEAVE in the next telemetry), awards the spare.
    Then kill all contractors but one and start a fresh unit: the manager, short of a second
    camera, contracts the newcomer and the task goes on to succeed."""
    scenario = scenario_file(FOUR)
    seen: dict[str, float] = {}
    killed: dict[str, float] = {}
    lock = threading.Lock()

    def note(t) -> None:
        now = time.monotonic()
        with lock:
            for e in t.events:
                if e.kind in ("leave", "cancel") and e.unit_id in killed:
                    seen.setdefault(e.unit_id, now)

    def kill(cell_: Cell, unit: str) -> None:
        with lock:
            killed[unit] = time.monotonic()
        cell_.kill(f"sensor-{unit.removeprefix('unit-')}")

    def during(cell_: Cell, watcher: Watcher) -> None:
        previous = watcher.on_telemetry
        watcher.on_telemetry = lambda t: (previous and previous(t), note(t))
        assert wait_iteration(watcher, 3)
        first = first_contractor(watcher)
        kill(cell_, first)

        def replaced() -> list[str]:  # three contractors again, the spare among them
            with watcher.lock:
                ids = list(watcher.contractors[-1]["ids"])
            return ids if len(ids) == 3 and first not in ids else []

        wait_until(replaced, 30.0, "the spare to be awarded the killed contractor's place")
        contractors = replaced()
        for unit in contractors[1:]:
            kill(cell_, unit)
        camera = contractors[1].removeprefix("unit-")
        cell_.start("late-unit", ["sensor", camera, "--id", "unit-late", "--scenario",
                                  str(tmp_path / "run" / "scenario.yaml")])

    out = cell(scenario, tmp_path / "run", during=during)
    assert out.success, out.reason
    assert len(killed) == 3 and set(seen) == set(killed), (killed, seen)
    delays = {u: seen[u] - killed[u] for u in killed}
    print("kill-to-detection (s):", delays)
    assert max(delays.values()) < 0.5, delays
    sets = [set(c["ids"]) for c in out.contractors]
    first = next(iter(killed))
    assert any(first not in s and len(s) == 3 for s in sets), sets
    assert any("unit-late" in s for s in sets), sets
    tenders = [e for e in out.events if e["kind"] == "award" and e["unit_id"] == "unit-late"]
    assert tenders, out.events
    assert_recording_sound(Path(out.recording))


def fault_run(tmp_path: Path, level: str, fault: str, params: list[str]) -> tuple[object, str, int]:
    """A 4-camera cell; at the third iteration the first contractor is hit through inject's own
    confirmed exchange (what `netfusion inject` does, asked from this process so the fault lands
    at a known iteration, not after a process start; the verb itself is run by test_readme)."""
    scenario = scenario_file(FOUR)
    hit: dict[str, object] = {}

    def during(cell_: Cell, watcher: Watcher) -> None:
        with open_session(cell_.net) as s:
            assert wait_connected(s, 10.0)
            assert wait_iteration(watcher, 2)  # the task is under way, its test moves made
            unit = first_contractor(watcher)
            target = unit if level == "sensor" else unit.removeprefix("unit-")
            key, msg = fault_message(cell_.net.keys, Stamper("inject"), target, fault, params, level)
            hit["unit"], hit["ns"] = unit, time.time_ns()
            hit["rc"] = confirmed(s, cell_.net.keys, "inject", key, msg, wait_s=5.0)

    out = cell(scenario, tmp_path / "run", during=during)
    assert hit.get("rc") == 0, hit
    return out, str(hit["unit"]), int(hit["ns"])


def assert_ended_well(out, deadline_s: float) -> None:
    assert out.iterations is not None
    assert out.success or out.code == FEWER_THAN_TWO, (out.code, out.reason)
    assert out.wall_time_s < deadline_s + 30.0


@pytest.mark.parametrize("fault", sorted(CAMERA_FAULTS))
def test_camera_fault_injected_mid_task(tmp_path: Path, fault: str) -> None:
    out, unit, _ = fault_run(tmp_path, "camera", fault, CAMERA_FAULTS[fault])
    assert_ended_well(out, scenario_file(FOUR).contracts.task_deadline_s)
    rec = Path(out.recording)
    camera = unit.removeprefix("unit-")
    faults = injected(rec, f"/cam/{camera}/fault")
    assert [f["fault"] for f in faults] == [fault]
    assert_fault_mid_task(rec, faults[0])
    reacted = reaction(rec, unit, faults[0])
    print(fault, out.success, out.reason, out.iterations, reacted)
    assert reacted or fault not in MUST_REACT
    assert_recording_sound(rec)


@pytest.mark.parametrize("fault", sorted(SENSOR_FAULTS))
def test_sensor_fault_injected_mid_task(tmp_path: Path, fault: str) -> None:
    out, unit, _ = fault_run(tmp_path, "sensor", fault, SENSOR_FAULTS[fault])
    assert_ended_well(out, scenario_file(FOUR).contracts.task_deadline_s)
    rec = Path(out.recording)
    faults = injected(rec, f"/sensor/{unit}/fault")
    assert [f["fault"] for f in faults] == [fault]
    assert_fault_mid_task(rec, faults[0])
    reacted = reaction(rec, unit, faults[0])
    print(fault, out.success, out.reason, out.iterations, reacted)
    assert reacted or fault not in MUST_REACT
    assert_recording_sound(rec)


BLIND_PAIR = {"unit-cam-yz", "unit-cam-mx"}
"""Two views of the four-camera scene that look at the target from opposite ends of one line:
every point of that line images onto the target in both, so together they cannot find it
(with them the servo wandered for 200 iterations, 213 mm off along x)."""


def _victims(contractors: list[str], units: set[str]) -> list[str]:
    """Two contractors to kill such that the one left and the spare can still see the target
    in 3D; which three of the four were contracted depends on the bids' timing."""
    spare = units - set(contractors)
    keep = next(c for c in contractors if {c} | spare != BLIND_PAIR)
    return [c for c in contractors if c != keep][:2]


def test_malformed_payloads_are_rejected_and_the_task_succeeds(tmp_path: Path) -> None:
    """Garbage sent to a unit's cfp queryable and to the robot's move queryable is answered with
    an error naming the reason and logged; a garbage bid to the manager's next round (forced by
    killing two contractors) is counted in telemetry; the task still succeeds."""
    scenario = scenario_file(FOUR)
    answers: dict[str, list[str]] = {}

    def during(cell_: Cell, watcher: Watcher) -> None:
        k = cell_.net.keys
        with open_session(cell_.net) as s:
            assert wait_connected(s, 10.0)
            fake = s.declare_queryable(
                k.sensor_cfp("unit-garbage"),
                lambda q: q.reply(k.sensor_cfp("unit-garbage"), b'{"kind": "propose", "v": 1}'),
            )
            assert wait_iteration(watcher, 2)
            unit = first_contractor(watcher)
            for name, key in (("cfp", k.sensor_cfp(unit)), ("move", k.robot_move())):
                for payload in (b"\xff not json", json.dumps({"kind": "move_command"}).encode()):
                    replies = s.get(key, payload=payload, timeout=2.0)
                    answers.setdefault(name, []).extend(
                        (r.err or r.ok).payload.to_string() for r in replies
                    )
            with watcher.lock:
                contractors = list(watcher.contractors[-1]["ids"])
            for victim in _victims(contractors, {f"unit-{c.id}" for c in scenario.cameras}):
                cell_.kill(f"sensor-{victim.removeprefix('unit-')}")
            assert wait_iteration(watcher, 8)
            fake.undeclare()

    out = cell(scenario, tmp_path / "run", during=during)
    assert out.success, out.reason
    assert {n: len(v) for n, v in answers.items()} == {"cfp": 2, "move": 2}, answers
    assert all(a.startswith("rejected: ") and len(a) > len("rejected: ") for v in answers.values()
               for a in v), answers
    logs = {p.stem: p.read_text(encoding="utf-8") for p in (tmp_path / "run" / "logs").iterdir()}
    assert "rejected message on" in logs["sim"]
    assert any("rejected message on" in text for n, text in logs.items() if n.startswith("sensor"))
    tel = telemetry(Path(out.recording))
    assert tel[-1]["rejected_messages"] >= 1, [t["rejected_messages"] for t in tel]
    assert_recording_sound(Path(out.recording))
