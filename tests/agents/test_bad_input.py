"""Bad input on every key a running cell listens to or answers: nothing crashes or stalls, every
message is rejected with a logged reason, and the task ends as it would have.

A whole kinematic default cell (router, recorder, sim, three sensor units, manager) runs while a
hostile client session sends random bytes, truncated JSON, wrong types, a wrong schema version,
NaN and infinities (JSON literals and 1e400) and oversized payloads to every subscribed key and
queryable, and a bogus unit answers the manager's calls for proposals with the same. Text
past its bound comes too: a megabyte in every text field (refused, or cut with a marker where
the field is prose), refusals with reasons of 10,000 characters to a megabyte, and 70,000
distinct keys under the recorded root.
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
from mcap.reader import make_reader

from agents.cell.launcher import Cell, free_tcp_port
from agents.cell.runner import CellOutcome, Watcher, run_cell
from agents.io.zenoh_session import open_session, wait_connected
from protocol import (
    AcceptProposal,
    CallForProposals,
    CameraFault,
    Cancel,
    EventKind,
    FeatureFrame,
    ImageFrame,
    InsertCommand,
    Keys,
    MeasureRequest,
    Message,
    MoveCommand,
    Propose,
    Refuse,
    RefuseCode,
    RejectProposal,
    SensorFault,
    Stamper,
    Telemetry,
    Truth,
    UnitDescription,
    decode_as,
    encode,
    encode_image_frame,
)
from protocol.base import MAX_REASON_CHARS
from sim.scenario import Scenario, load_scenario, parse_scenario

pytestmark = pytest.mark.cell  # every test here starts processes of a cell

HOSTILE = Stamper("hostile")
OVERSIZED_BYTES = 50 * 1024 * 1024
FINAL_DISTANCE_MM = 5.0  # the default cell ends ~1 mm from its goal; a poisoned one does not
_NUMBER = "\x00number"
MEGABYTE = 1_000_000  # characters: under the codec's 1 MiB, so the field's own bound decides
HUGE_REASONS = {"unit-bogus-10k": 10_000, "unit-bogus-1m": MEGABYTE,
                "unit-bogus-600k-a": 600_000, "unit-bogus-600k-b": 600_000}
"""Refusals a bogus bidder sends each round: two 600 kB reasons once made a 1.2 MB Telemetry."""
FLOOD_KEYS = 70_000  # distinct keys: past MCAP's 65,535 channels


def scenario() -> Scenario:
    """The default cell with its moves paced at 400 ms, so that a task outlasts the floods
    (about 6 s more than unpaced; the floods begin within a second of the first round)."""
    base = load_scenario(None)
    contracts = {**base.contracts.model_dump(), "min_move_interval_ms": 400.0}
    return parse_scenario({**base.model_dump(mode="json"), "contracts": contracts}, "paced default")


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


def text_fields(msg: Message) -> list[str]:
    """Top-level fields of `msg` that hold text (ids, reasons), the tag `kind` aside."""
    return [name for name, value in msg.model_dump().items()
            if isinstance(value, str) and name != "kind" and not hasattr(value, "value")]


def megabyte_variants(msg: Message) -> dict[str, bytes]:
    """`msg` with a megabyte of text in one text field each (and in a fault parameter's name)."""
    variants = {f"megabyte {f}": changed(msg, **{f: "x" * MEGABYTE}) for f in text_fields(msg)}
    if "params" in type(msg).model_fields:
        variants["megabyte parameter name"] = changed(msg, params={"p" * MEGABYTE: 1.0})
    return variants


def prose_requests(unit: str) -> list[bytes]:
    """Contract requests whose only fault is a long reason: cut with a marker, then answered."""
    m = HOSTILE.make
    out = []
    for n in (10_000, MEGABYTE):
        out.append(changed(m(RejectProposal, conversation_id="c1", unit_id=unit, reason="r",
                             keep_as_spare=False), reason="r" * n))
        out.append(changed(m(Cancel, contract_id="k1", unit_id=unit, reason="c"), reason="c" * n))
    return out


QUERYABLES = ("sensor_cfp", "sensor_contract", "sensor_measure", "robot_move", "robot_insert")


class Flood:
    """Sends every bad payload to every key; keeps what each queryable answered."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.session, self.keys = session, keys
        self.sent: dict[str, int] = {}  # payloads that must be refused
        self.answers: dict[str, list[str]] = {}
        self.accepted: dict[str, list[str]] = {}  # answers to payloads that must be taken

    def is_queryable(self, key: str) -> bool:
        found = self.keys.match(key)
        return found is not None and found[0] in QUERYABLES

    def send(self, key: str, payload: bytes, *, refused: bool = True) -> None:
        if refused:
            self.sent[key] = self.sent.get(key, 0) + 1
        if not self.is_queryable(key):
            # BLOCK: Zenoh would otherwise drop a 50 MB put under congestion before any agent saw it
            self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
            return
        replies = self.session.get(key, payload=payload, timeout=10.0)
        (self.answers if refused else self.accepted).setdefault(key, []).extend(
            (r.err if r.err is not None else r.ok).payload.to_string() for r in replies
        )


def frame_variants(cam: str) -> list[bytes]:
    """Image frames (the binary codec) that must be refused: junk, truncated, lying headers."""
    header = HOSTILE.make(ImageFrame, camera_id=cam, frame_seq=0, capture_ns=1, width=64,
                          height=48, encoding="png")
    sound = encode_image_frame(header, b"\x89PNG\r\n\x1a\n but no image")
    return [b"\x00\x01garbage", sound[: len(sound) // 2], sound, b""]


def huge_refusals(cfp: bytes) -> list[bytes]:
    """Refusals of the round `cfp` opens, from the HUGE_REASONS units: in time and in the
    round's conversation, so the manager copies their reasons into its events. Sent as the unit
    whose key answers them (a reply from another sender on a unit's key is refused)."""
    conversation = decode_as(cfp, CallForProposals).conversation_id
    return [changed(Stamper("unit-bogus").make(Refuse, conversation_id=conversation, unit_id=unit,
                                 code=RefuseCode.TRACKING, reason="r"),
                    reason=f"{unit} " + "r" * (n - len(unit) - 1))
            for unit, n in HUGE_REASONS.items()]


def bogus_bidder(keys: Keys, replies: list[bytes], huge: bool = False) -> Callable[[zenoh.Query], None]:
    """A unit that answers every call for proposals with all of `replies` (and, with `huge`,
    the huge refusals)."""
    key = keys.sensor_cfp("unit-bogus")

    def answer(query: zenoh.Query) -> None:
        for payload in replies:
            query.reply(key, payload)
        if huge and query.payload is not None:
            for payload in huge_refusals(query.payload.to_bytes()):
                query.reply(key, payload)

    return answer


def wait_for(condition: Callable[[], bool], timeout_s: float,
             again: Callable[[], object] | None = None) -> bool:
    """Whether `condition` held within `timeout_s`; `again` renews what it looks at."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
        if again is not None:
            again()
    return True


def describe_units(session: zenoh.Session, keys: Keys, cams: list[str]) -> dict[str, list[UnitDescription]]:
    """What each camera's unit says of itself (a list: one reply is expected)."""
    return {cam: [decode_as(r.ok.payload.to_bytes(), UnitDescription)
                  for r in session.get(keys.sensor_describe(f"unit-{cam}"), timeout=3.0)
                  if r.ok is not None]
            for cam in cams}


def unit_counts(described: dict[str, list[UnitDescription]]) -> dict[str, list[int]]:
    return {cam: [u.rejected_messages for u in d] for cam, d in described.items()}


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
    first = sc.cameras[0].id
    # a megabyte in every text field of every message a process takes (one camera's unit
    # stands for all): every one is an id, so every one is refused
    for key, (msg, _) in {**cell_wide_messages(k), **valid_messages(k, first, f"unit-{first}")}.items():
        for payload in megabyte_variants(msg).values():
            flood.send(key, payload)
    for payload in prose_requests(f"unit-{first}"):
        flood.send(k.sensor_contract(f"unit-{first}"), payload, refused=False)
    big = oversized()
    for key in (k.cam_features(first), k.cam_fault(first), k.robot_move(),
                k.sensor_cfp(f"unit-{first}"), k.sim_truth(), k.cam_frame(first)):
        flood.send(key, big)
    return owners


def flood_keys(session: zenoh.Session, keys: Keys, count: int) -> int:
    """`count` distinct keys under the recorded root, half in the key layout (feature frames
    of cameras nobody has, which only the recorder hears), half outside it; how many were put."""
    frame = encode(HOSTILE.make(FeatureFrame, camera_id="flood", frame_seq=0, capture_ns=1,
                                width=64, height=48, tool_px=None, target_px=None))
    for i in range(count):
        key = keys.cam_features(f"flood{i}") if i % 2 else f"{keys.root}/flood/k{i}"
        session.put(key, frame, congestion_control=zenoh.CongestionControl.BLOCK)
    return count


def hostile_run(tmp_path: Path, replies: list[bytes], *, flood: bool, huge: bool = False,
                keys_flood: int = 0) -> tuple[
        CellOutcome, list[Telemetry], dict[str, object], dict[str, str]]:
    """A default cell with a bogus bidder answering `replies`, flooded once every agent is up."""
    sc = scenario()
    run = tmp_path / "run"
    seen: dict[str, object] = {}

    def during(cell: Cell, watcher: Watcher) -> None:
        k = cell.net.keys
        with open_session(cell.net) as s:
            assert wait_connected(s, 10.0)
            bogus = s.declare_queryable(k.sensor_cfp("unit-bogus"), bogus_bidder(k, replies, huge))
            # Announced as a unit, so the manager calls it even when its first round came
            # before this queryable: the bogus bids are then certain to be heard.
            token = s.liveliness().declare_token(k.alive("sensor", "unit-bogus"))
            units = {k.alive("sim", "sim"), *(k.alive("sensor", f"unit-{c.id}") for c in sc.cameras)}
            assert wait_for(lambda: units <= watcher.alive, 30.0), watcher.alive
            # The bogus bids are heard (and refused) before any flood, which could delay them
            # past the round's deadline, where a late reply is never seen at all.
            assert wait_for(lambda: max((t.rejected_messages for t in tel), default=0) >= len(replies),
                            30.0), "the manager never refused the bogus bids"
            if flood:
                hostile = Flood(s, k)
                seen["done_before"] = watcher.done.is_set()
                started = time.monotonic()
                seen["owners"] = flood_cell(sc, hostile)
                seen["flood_s"] = time.monotonic() - started
                seen["sent"], seen["answers"] = hostile.sent, hostile.answers
                seen["accepted"] = hostile.accepted
            if keys_flood:
                seen["done_before"] = watcher.done.is_set()
                started = time.monotonic()
                seen["keys"] = flood_keys(s, k, keys_flood)
                seen["flood_s"] = time.monotonic() - started
            with watcher.lock:
                truth_before = watcher.truth
            # nothing stalled: every unit still describes itself, the sim still publishes
            described = describe_units(s, k, [c.id for c in sc.cameras])
            if flood:
                # the units' counts of what they refused, once the last of the flood is in
                refused = {cam.id: [sum(n for key, n in hostile.sent.items()
                                        if seen["owners"].get(key) == f"sensor-{cam.id}")]
                           for cam in sc.cameras}
                wait_for(lambda: unit_counts(described) == refused, 10.0,
                         lambda: described.update(describe_units(s, k, list(refused))))
                seen["unit_refused"] = refused
            seen["described"] = {cam: len(d) for cam, d in described.items()}
            seen["unit_rejected"] = unit_counts(described)
            assert wait_for(lambda: watcher.truth is not truth_before, 3.0)
            seen["alive"] = {n: cell.process(n).poll() is None for n in cell.names if n != "manager"}
            seen["done_after"] = watcher.done.is_set()
            manager = cell.process("manager")
            wait_for(lambda: watcher.done.is_set() or manager.poll() is not None,
                     sc.contracts.task_deadline_s)
            token.undeclare()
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
                    logs: dict[str, str], replies: list[bytes], recorder_code: int = 0) -> None:
    assert out.success, out.reason
    assert out.final_distance_mm is not None and out.final_distance_mm < FINAL_DISTANCE_MM
    assert all(seen["alive"].values()), seen["alive"]
    # A recorder that had to refuse messages says so with exit 1 (its summary names why).
    assert all(code == 0 for name, code in out.exit_codes.items() if name != "recorder"), out.exit_codes
    assert out.exit_codes.get("recorder") == recorder_code, out.exit_codes
    assert seen["described"] == {n: 1 for n in seen["described"]}, seen["described"]
    assert len(rejections(logs["manager"], "/sensor/unit-bogus/cfp")) >= len(replies)
    assert max(t.rejected_messages for t in tel) >= len(replies), [t.rejected_messages for t in tel]
    assert "Traceback" not in "".join(logs.values())


def assert_recording_valid(out: CellOutcome, least_topics: int = 0) -> int:
    """The recording is indexed (a summary with chunk indexes) and every message in it reads
    back with the MCAP library's own reader, not ours; how many channels it has."""
    assert out.recording is not None
    with open(out.recording, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.chunk_indexes, "no chunk index"
        read = sum(1 for _ in reader.iter_messages(log_time_order=False))
    assert read == summary.statistics.message_count > 0
    assert len(summary.channels) >= least_topics, len(summary.channels)
    return len(summary.channels)


def assert_huge_refusals_cut(tel: list[Telemetry], logs: dict[str, str]) -> None:
    """Every huge refusal reached the manager's events cut to its bound, with the marker; some
    Telemetry carried several of them (what once made it too big to send)."""
    events = [e for t in tel for e in t.events if e.unit_id in HUGE_REASONS]
    # Each is heard: its refusal, or (the four replies of one call travel one after another, a
    # megabyte among them) a reply past the round's deadline, told as such.
    assert {e.unit_id for e in events} == set(HUGE_REASONS), {e.unit_id for e in events}
    refusals = [e for e in events if e.kind is EventKind.REFUSE]
    assert {e.kind for e in events} <= {EventKind.REFUSE, EventKind.LATE}, events
    assert refusals, events
    for e in refusals:
        assert e.detail.startswith(e.unit_id) and len(e.detail) <= MAX_REASON_CHARS, e.detail[:80]
        assert re.search(r"…\[truncated \d+ chars\]$", e.detail), e.detail[-40:]
    assert max(sum(e.unit_id in HUGE_REASONS for e in t.events) for t in tel) >= 2
    assert "could not publish" not in logs["manager"]


def test_bad_input_everywhere_is_rejected_logged_and_the_task_succeeds(tmp_path: Path) -> None:
    replies = bogus_bids(exclude=NON_FINITE)
    out, tel, seen, logs = hostile_run(tmp_path, replies, flood=True, huge=True)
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
    # and each unit counted what it refused, as it says when asked to describe itself
    assert seen["unit_rejected"] == seen["unit_refused"]
    # a contract request with a long reason is no bad input: cut, taken and answered
    for key, answers in seen["accepted"].items():
        assert len(answers) == len(prose_requests("u")), (key, answers)
        assert all(json.loads(a)["kind"] == "agree" for a in answers), (key, answers)
    assert_huge_refusals_cut(tel, logs)
    assert_recording_valid(out)


def test_70000_distinct_keys_keep_every_process_alive_and_the_recording_valid(
        tmp_path: Path) -> None:
    """Past MCAP's 65,535 channels: the recorder bounds its channels (refusing the rest,
    clearly), nobody dies, and the file stays indexed and readable."""
    replies = bogus_bids(("random bytes", "wrong types"))
    out, tel, seen, logs = hostile_run(tmp_path, replies, flood=False, keys_flood=FLOOD_KEYS)
    assert seen["keys"] == FLOOD_KEYS
    assert_survived(out, tel, seen, logs, replies, recorder_code=1)
    assert "past the limit of" in logs["recorder"], logs["recorder"][-500:]
    assert_recording_valid(out, least_topics=100)


def test_non_finite_numbers_in_a_bid_do_not_kill_the_manager(tmp_path: Path) -> None:
    replies = bogus_bids(NON_FINITE)
    out, tel, seen, logs = hostile_run(tmp_path, replies, flood=False)
    assert_survived(out, tel, seen, logs, replies)
