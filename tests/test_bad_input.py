"""Bad input on every key a running cell listens to or answers: nothing crashes or stalls, every
message is rejected with a logged reason, and the task ends as it would have.

A whole kinematic default cell (router, recorder, sim, three sensor units, manager) runs while a
hostile client session sends random bytes, truncated JSON, wrong types, a wrong schema version,
NaN and infinities (JSON literals and 1e400) and oversized payloads to every subscribed key and
queryable, and a bogus unit answers the manager's calls for proposals with the same.
"""

from __future__ import annotations

import json
import re
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh

from agents.cell_runner import CellOutcome, Watcher, run_cell
from agents.launcher import Cell, free_tcp_port
from agents.zenoh_session import open_session, wait_connected
from netfusion.scenario import Scenario, load_scenario
from protocol import (
    AcceptProposal,
    CallForProposals,
    CameraFault,
    FeatureFrame,
    ImageFrame,
    InsertCommand,
    Keys,
    MeasureRequest,
    Message,
    MoveCommand,
    Propose,
    SensorFault,
    Stamper,
    Telemetry,
    Truth,
    encode,
    encode_image_frame,
)

pytestmark = pytest.mark.cell  # every test here starts processes of a cell

HOSTILE = Stamper("hostile")
OVERSIZED_BYTES = 50 * 1024 * 1024
FINAL_DISTANCE_MM = 5.0  # the default cell ends ~1 mm from its goal; a poisoned one does not
_NUMBER = "\x00number"


def scenario() -> Scenario:
    return load_scenario(None)


def with_literal(msg: Message, path: tuple[str | int, ...], literal: str) -> bytes:
    """The encoded message with one field replaced by raw JSON text (NaN, Infinity, 1e400)."""
    obj = json.loads(encode(msg))
    node = obj
    for part in path[:-1]:
        node = node[part]
    node[path[-1]] = _NUMBER
    return json.dumps(obj).replace(json.dumps(_NUMBER), literal).encode()


def changed(msg: Message, **fields: object) -> bytes:
    return json.dumps({**json.loads(encode(msg)), **fields}).encode()


def bad_variants(msg: Message, number: tuple[str | int, ...]) -> dict[str, bytes]:
    """Named malformed payloads derived from a valid `msg`; `number` is a numeric field's path."""
    valid = encode(msg)
    rng = np.random.default_rng(len(valid))
    other = HOSTILE.make(Truth, tcp_mm=(0.0, 0.0, 0.0), target_mm=(0.0, 0.0, 0.0),
                         goal_mm=(0.0, 0.0, 0.0), peg_inserted=False)
    variants = {
        "random bytes": rng.bytes(300),
        "empty": b"",
        "truncated JSON": valid[: len(valid) // 2],
        "not an object": b"[1, 2, 3]",
        "unknown kind": changed(msg, kind="nonsense"),
        "wrong types": changed(msg, seq="seven", stamp_ns=[1]),
        "schema version 2": changed(msg, v=2),
        "NaN": with_literal(msg, number, "NaN"),
        "Infinity": with_literal(msg, number, "-Infinity"),
        "1e400": with_literal(msg, number, "1e400"),
    }
    if msg.kind != "truth":
        variants["another kind"] = encode(other)
    return variants


def oversized() -> bytes:
    """A JSON object far over every limit (the codec's 1 MiB)."""
    return b'{"kind": "feature_frame", "pad": "' + b"x" * OVERSIZED_BYTES + b'"}'


def valid_messages(keys: Keys, cam: str, unit: str) -> dict[str, tuple[Message, tuple]]:
    """For each key one process listens to or answers: a valid message, and a numeric path."""
    m = HOSTILE.make
    frame = m(FeatureFrame, camera_id=cam, frame_seq=0, capture_ns=1, width=640, height=480,
              tool_px=(1.0, 2.0), target_px=(3.0, 4.0))
    return {
        keys.cam_features(cam): (frame, ("tool_px", 0)),
        keys.cam_fault(cam): (m(CameraFault, camera_id=cam, fault="noisy",
                                params={"sigma_px": 1.0}), ("params", "sigma_px")),
        keys.sensor_fault(unit): (m(SensorFault, unit_id=unit, fault="noisy",
                                    params={"sigma_px": 1.0}), ("params", "sigma_px")),
        keys.sensor_cfp(unit): (m(CallForProposals, conversation_id="c1", manager_id="hostile",
                                  task_id="t1", reply_by_ns=1, max_contractors=1),
                                ("reply_by_ns",)),
        keys.sensor_contract(unit): (m(AcceptProposal, conversation_id="c1", contract_id="k1",
                                       unit_id=unit, manager_id="hostile"), ("seq",)),
        keys.sensor_measure(unit): (m(MeasureRequest, contract_id="k1", unit_id=unit,
                                      newer_than_ns=1, timeout_ms=10), ("newer_than_ns",)),
    }


def cell_wide_messages(keys: Keys) -> dict[str, tuple[Message, tuple]]:
    m = HOSTILE.make
    truth = m(Truth, tcp_mm=(0.0, 0.0, 0.0), target_mm=(0.0, 0.0, 0.0), goal_mm=(0.0, 0.0, 0.0),
              peg_inserted=False)
    return {
        keys.robot_move(): (m(MoveCommand, command_id="m1", manager_id="hostile",
                              displacement_mm=(1.0, 0.0, 0.0), test_move=False),
                            ("displacement_mm", 0)),
        keys.robot_insert(): (m(InsertCommand, command_id="i1", manager_id="hostile",
                                depth_mm=10.0, max_force_n=5.0), ("depth_mm",)),
        # the watcher's subscriptions: a valid message here would end or falsify the run
        keys.manager_telemetry("manager"): (truth, ("tcp_mm", 0)),
        keys.manager_result("manager"): (truth, ("tcp_mm", 0)),
        keys.sim_truth(): (truth, ("tcp_mm", 0)),
    }


QUERYABLES = ("sensor_cfp", "sensor_contract", "sensor_measure", "robot_move", "robot_insert")


class Flood:
    """Sends every bad payload to every key; keeps what each queryable answered."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.session, self.keys = session, keys
        self.sent: dict[str, int] = {}
        self.answers: dict[str, list[str]] = {}

    def is_queryable(self, key: str) -> bool:
        found = self.keys.match(key)
        return found is not None and found[0] in QUERYABLES

    def send(self, key: str, payload: bytes) -> None:
        self.sent[key] = self.sent.get(key, 0) + 1
        if not self.is_queryable(key):
            # BLOCK: Zenoh would otherwise drop a 50 MB put under congestion before any agent saw it
            self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
            return
        replies = self.session.get(key, payload=payload, timeout=10.0)
        self.answers.setdefault(key, []).extend(
            (r.err if r.err is not None else r.ok).payload.to_string() for r in replies
        )


def frame_variants(cam: str) -> list[bytes]:
    """Image frames (the binary codec) that must be refused: junk, truncated, lying headers."""
    header = HOSTILE.make(ImageFrame, camera_id=cam, frame_seq=0, capture_ns=1, width=64,
                          height=48, encoding="png")
    sound = encode_image_frame(header, b"\x89PNG\r\n\x1a\n but no image")
    return [b"\x00\x01garbage", sound[: len(sound) // 2], sound, b""]


def bogus_bidder(keys: Keys, replies: list[bytes]) -> Callable[[zenoh.Query], None]:
    """A unit that answers every call for proposals with all of `replies`."""
    key = keys.sensor_cfp("unit-bogus")

    def answer(query: zenoh.Query) -> None:
        for payload in replies:
            query.reply(key, payload)

    return answer


def wait_for(condition: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def rejections(log: str, key: str) -> list[str]:
    """Reasons logged for messages refused on keys ending in `key`."""
    return re.findall(rf"rejected message on \S*{re.escape(key)}: (.+)", log)


NON_FINITE = ("NaN", "Infinity", "1e400")


def bogus_bids(names: tuple[str, ...] | None = None, *, exclude: tuple[str, ...] = ()) -> list[bytes]:
    """Malformed proposals (those named, or all but `exclude`) for the manager's cfp."""
    bid = HOSTILE.make(Propose, conversation_id="c1", unit_id="unit-bogus", camera_id="cam-bogus",
                       quality=0.9, noise_px=1.0, sees_tool=True, sees_target=True)
    variants = bad_variants(bid, ("quality",))
    return [v for n, v in variants.items() if (names is None or n in names) and n not in exclude]


def flood_cell(sc: Scenario, flood: Flood) -> dict[str, object]:
    """Every bad payload to every key of the cell; which process owns which key."""
    k = flood.keys
    owners: dict[str, str] = {k.robot_move(): "sim", k.robot_insert(): "sim"}
    targets: dict[str, tuple[Message, tuple]] = cell_wide_messages(k)
    for cam in sc.cameras:
        per_unit = valid_messages(k, cam.id, f"unit-{cam.id}")
        targets.update(per_unit)
        owners.update({key: f"sensor-{cam.id}" for key in per_unit})
        owners[k.cam_fault(cam.id)] = "sim"
        for payload in frame_variants(cam.id):
            flood.send(k.cam_frame(cam.id), payload)
    for key, (msg, number) in targets.items():
        for payload in bad_variants(msg, number).values():
            flood.send(key, payload)
    big = oversized()
    first = sc.cameras[0].id
    for key in (k.cam_features(first), k.cam_fault(first), k.robot_move(),
                k.sensor_cfp(f"unit-{first}"), k.sim_truth(), k.cam_frame(first)):
        flood.send(key, big)
    return owners


def hostile_run(tmp_path: Path, replies: list[bytes], *, flood: bool) -> tuple[
        CellOutcome, list[Telemetry], dict[str, object], dict[str, str]]:
    """A default cell with a bogus bidder answering `replies`, flooded once every agent is up."""
    sc = scenario()
    run = tmp_path / "run"
    seen: dict[str, object] = {}

    def during(cell: Cell, watcher: Watcher) -> None:
        k = cell.net.keys
        with open_session(cell.net) as s:
            assert wait_connected(s, 10.0)
            bogus = s.declare_queryable(k.sensor_cfp("unit-bogus"), bogus_bidder(k, replies))
            units = {k.alive("sim", "sim"), *(k.alive("sensor", f"unit-{c.id}") for c in sc.cameras)}
            assert wait_for(lambda: units <= watcher.alive, 30.0), watcher.alive
            if flood:
                hostile = Flood(s, k)
                seen["done_before"] = watcher.done.is_set()
                started = time.monotonic()
                seen["owners"] = flood_cell(sc, hostile)
                seen["flood_s"] = time.monotonic() - started
                seen["sent"], seen["answers"] = hostile.sent, hostile.answers
            with watcher.lock:
                truth_before = watcher.truth
            # nothing stalled: every unit still describes itself, the sim still publishes
            seen["described"] = {
                cam.id: len([r for r in s.get(k.sensor_describe(f"unit-{cam.id}"), timeout=3.0)
                             if r.ok is not None])
                for cam in sc.cameras
            }
            assert wait_for(lambda: watcher.truth is not truth_before, 3.0)
            seen["alive"] = {n: cell.process(n).poll() is None for n in cell.names if n != "manager"}
            seen["done_after"] = watcher.done.is_set()
            manager = cell.process("manager")
            wait_for(lambda: watcher.done.is_set() or manager.poll() is not None,
                     sc.contracts.task_deadline_s)
            bogus.undeclare()

    tel: list[Telemetry] = []
    out = run_cell(sc, run, port=free_tcp_port(), root=f"nf-{uuid.uuid4().hex[:8]}",
                   on_telemetry=tel.append, during=during, timeout_s=1.0)  # `during` waited
    logs = {p.stem: p.read_text(encoding="utf-8", errors="replace")
            for p in (run / "logs").iterdir()}
    print(f"flood {seen.get('flood_s', 0):.2f} s (task over before: {seen.get('done_before')}, "
          f"after: {seen.get('done_after')}); task {out.wall_time_s:.2f} s, {out.iterations} "
          f"iterations, {out.final_distance_mm or -1:.2f} mm; manager rejected "
          f"{max((t.rejected_messages for t in tel), default=0)}")
    return out, tel, seen, logs


def assert_survived(out: CellOutcome, tel: list[Telemetry], seen: dict[str, object],
                    logs: dict[str, str], replies: list[bytes]) -> None:
    assert out.success, out.reason
    assert out.final_distance_mm is not None and out.final_distance_mm < FINAL_DISTANCE_MM
    assert all(seen["alive"].values()), seen["alive"]
    assert all(code == 0 for code in out.exit_codes.values()), out.exit_codes
    assert seen["described"] == {n: 1 for n in seen["described"]}, seen["described"]
    assert len(rejections(logs["manager"], "/sensor/unit-bogus/cfp")) >= len(replies)
    assert max(t.rejected_messages for t in tel) >= len(replies), [t.rejected_messages for t in tel]
    assert "Traceback" not in "".join(logs.values())


def test_bad_input_everywhere_is_rejected_logged_and_the_task_succeeds(tmp_path: Path) -> None:
    replies = bogus_bids(exclude=NON_FINITE)
    out, tel, seen, logs = hostile_run(tmp_path, replies, flood=True)
    assert seen["done_before"] is False, "the task ended before the flood began"
    assert_survived(out, tel, seen, logs, replies)
    # every queryable answered every bad query with an error naming the reason
    for key, answers in seen["answers"].items():
        assert len(answers) == seen["sent"][key], (key, answers)
        assert all(a.startswith("rejected: ") and len(a) > 12 for a in answers), (key, answers)
    # and every process logged each message it refused, with the key and the reason
    for key, owner in seen["owners"].items():
        reasons = rejections(logs[owner], key)
        assert len(reasons) == seen["sent"][key], (owner, key, reasons)
        assert all(reasons), (owner, key)


def test_non_finite_numbers_in_a_bid_do_not_kill_the_manager(tmp_path: Path) -> None:
    replies = bogus_bids(NON_FINITE)
    out, tel, seen, logs = hostile_run(tmp_path, replies, flood=False)
    assert_survived(out, tel, seen, logs, replies)
