"""The wire protocol: models, JSON codec, image framing, key layout and recording schemas."""

from __future__ import annotations

import json
import math
import struct
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import protocol as p
from protocol.base import MAX_KEY_CHARS, MAX_LABEL_CHARS, MAX_REASON_CHARS, clip_text
from protocol.codec import LOGGED_JSON_BYTES, LOGGED_TEXT_LIMIT, RawReply
from protocol.faults import MAX_FAULT_PARAMS
from protocol.telemetry import MAX_RESULT_EVENTS, MAX_TELEMETRY_EVENTS

HEADER: dict[str, Any] = {"sender": "unit-1", "seq": 3, "stamp_ns": 1_700_000_000_000_000_000}

SAMPLES: dict[type[p.Message], dict[str, Any]] = {
    p.UnitDescription: dict(
        unit_id="unit-1", camera_id="cam1", width=640, height=480, sees_tool=True,
        sees_target=True, noise_px=1.5, quality=0.8, state="idle",
    ),
    p.CallForProposals: dict(
        conversation_id="conv-1", manager_id="mgr", task_id="task-1", reply_by_ns=10,
        needs_tool=True, needs_target=False, max_contractors=3,
    ),
    p.Propose: dict(
        conversation_id="conv-1", unit_id="unit-1", camera_id="cam1", quality=0.9,
        noise_px=None, sees_tool=True, sees_target=True,
    ),
    p.Refuse: dict(conversation_id="conv-1", unit_id="unit-2", code="no_target",
                   reason="target not visible"),
    p.AcceptProposal: dict(
        conversation_id="conv-1", contract_id="k1", unit_id="unit-1", manager_id="mgr"
    ),
    p.RejectProposal: dict(
        conversation_id="conv-1", unit_id="unit-3", reason="enough bids", keep_as_spare=True
    ),
    p.Cancel: dict(contract_id="k1", unit_id="unit-1", reason="innovation test failed"),
    p.Agree: dict(contract_id="k1", unit_id="unit-1", accepted=True),
    p.Failure: dict(contract_id="k1", unit_id="unit-1", code="no_frame", reason="camera dead"),
    p.MeasureRequest: dict(
        contract_id="k1", unit_id="unit-1", newer_than_ns=5, frames=4, timeout_ms=200
    ),
    p.Inform: dict(
        contract_id="k1", unit_id="unit-1", camera_id="cam1", frame_seq=42, capture_ns=7,
        tool_px=(100.25, 200.5), target_px=(110.0, 190.0), noise_px=0.7, quality=0.95,
        frames_used=4,
    ),
    p.FeatureFrame: dict(
        camera_id="cam1", frame_seq=1, capture_ns=2, width=640, height=480,
        tool_px=(1.0, 2.0), target_px=None,
    ),
    p.ImageFrame: dict(
        camera_id="cam1", frame_seq=1, capture_ns=2, width=4, height=2, encoding="bgr8"
    ),
    p.MoveCommand: dict(
        command_id="c1", manager_id="mgr", displacement_mm=(50.0, 0.0, 0.0), test_move=True
    ),
    p.MoveResult: dict(
        command_id="c1", accepted=True, reason="", executed_mm=(49.99, 0.0, 0.01),
        tcp_mm=(150.0, 250.0, 0.0), settled_ns=99,
    ),
    p.InsertCommand: dict(command_id="c2", manager_id="mgr", depth_mm=20.0, max_force_n=15.0),
    p.InsertResult: dict(
        command_id="c2", inserted=True, reason="", depth_mm=19.5, tcp_mm=(-50.0, 340.0, 143.0)
    ),
    p.ResetCommand: dict(command_id="c3", manager_id="manager", seed=7, start_mm=(1.0, 2.0, 3.0),
                         target_mm=(-50.0, 340.0, 163.0)),
    p.ResetResult: dict(command_id="c3", accepted=True, reason="", world_id="w2",
                        tcp_mm=(1.0, 2.0, 3.0), settled_ns=5),
    p.TakeOver: dict(command_id="c4", manager_id="manager-standby", task_id="task-1", term=1,
                     since_command_id="c1"),
    p.TakeOverResult: dict(
        command_id="c4", accepted=True, reason="", world_id="w2", term=1, found=True,
        moves=({"command_id": "c2", "executed_mm": (1.0, 0.0, 0.0), "settled_ns": 7,
                "test_move": True, "step": 3},), settled_ns=7,
    ),
    p.Truth: dict(
        tcp_mm=(1.0, 2.0, 3.0), target_mm=(-50.0, 340.0, 163.0), goal_mm=(-50.0, 340.0, 213.0),
        peg_inserted=False,
    ),
    p.CameraFault: dict(camera_id="cam2", fault="noisy", params={"sigma_px": 5.0}),
    p.SensorFault: dict(unit_id="unit-2", fault="frozen"),
    p.FaultAck: dict(target="cam2", fault="noisy", level="features", code="applied",
                     params={"sigma_px": 20.0}),
    p.Telemetry: dict(
        manager_id="mgr", task_id="task-1", iteration=7, phase="servo", xi=(0.5, -0.2, 1.0),
        xi_var=(0.01, 0.02, 0.03), distance_mm=12.5, distance_sigma_mm=1.2,
        contractors=("unit-1", "unit-2"), command_mm=(1.0, -2.0, 0.5), rejected_messages=1,
        late_replies=2, events=[{"kind": "award", "unit_id": "unit-1", "iteration": 0}],
    ),
    p.TaskResult: dict(
        manager_id="mgr", task_id="task-1", success=False, reason="no contractors",
        iterations=0, contractors=(),
        events=[{"kind": "no_contractors", "detail": "all refused", "iteration": 0}],
    ),
    p.TaskStart: dict(manager_id="mgr", task_id="task-1", servo={"gain": 1.0}),
    p.FusionStep: dict(
        manager_id="mgr", task_id="task-1", step=4,
        observations=[{"camera_id": "cam1", "tool_px": (1.0, 2.0), "target_px": (3.0, 4.0)}],
        executed_mm=(50.0, 0.0, 0.0), decision="correction", command_mm=(1.0, 2.0, 3.0),
        xi=(0.1, 0.2, 0.3),
    ),
    p.HistoryRequest: dict(from_step=170),
    p.TaskHistory: dict(
        manager_id="mgr", from_step=0, next_step=1,
        start={**HEADER, "kind": "task_start", "manager_id": "mgr", "task_id": "task-1", "servo": {}},
        steps=[{**HEADER, "kind": "fusion_step", "manager_id": "mgr", "task_id": "task-1", "step": 0,
                "observations": [], "executed_mm": None, "decision": "test", "command_mm": None}],
    ),
    p.TaskControl: dict(manager_id="mgr", action="pause"),
    p.TargetNaming: dict(contract_id="c-1", unit_id="unit-cam0", pixel=(120.0, 80.0),
                         box=(100, 60, 141, 101), margin_px=41),
    p.TargetTemplate: dict(unit_id="unit-cam0", camera_id="cam0", pixel=(120.0, 80.0),
                           box=(100, 60, 141, 101), origin=(59, 19), width=123, height=123,
                           png_b64="iVBORw0KGgo="),
    p.TargetSearch: dict(
        contract_id="c-1", unit_id="unit-cam1",
        template=dict(kind="target_template", sender="unit-cam0", seq=0, stamp_ns=1,
                      unit_id="unit-cam0", camera_id="cam0", pixel=(120.0, 80.0),
                      box=(100, 60, 141, 101), origin=(59, 19), width=123, height=123,
                      png_b64="iVBORw0KGgo="),
        named_fit=tuple(float(i) for i in range(12)), own_fit=tuple(float(i) for i in range(12)),
        volume={"lo_mm": (-1.0, -1.0, -1.0), "hi_mm": (1.0, 1.0, 1.0)},
    ),
    p.TargetFound: dict(contract_id="c-1", unit_id="unit-cam1", camera_id="cam1",
                        pixel=(300.5, 200.25), score=0.8, line_px=0.4),
    p.TaskControlAck: dict(manager_id="mgr", task_id="task-1", paused=True, iteration=3),
    p.QueryLog: dict(
        key="nf/sensor/*/cfp", request={"kind": "cfp", "seq": 1},
        replies=[{"key": "nf/sensor/unit-1/cfp", "ok": True, "payload": {"kind": "refuse"}}],
        elapsed_ms=1.25,
    ),
}


def sample(cls: type[p.Message], **overrides: Any) -> p.Message:
    return cls(**{**HEADER, **SAMPLES[cls], **overrides})


def raw(cls: type[p.Message], **overrides: Any) -> bytes:
    """A sample's JSON with fields replaced after encoding, as a hostile peer could send it."""
    obj = json.loads(p.encode(sample(cls)))
    obj.update(overrides)
    return json.dumps(obj).encode()


def test_every_registered_type_has_a_sample_and_a_unique_kind() -> None:
    assert set(SAMPLES) == set(p.MESSAGE_TYPES)
    assert len(p.BY_KIND) == len(p.MESSAGE_TYPES)


@pytest.mark.parametrize("cls", p.MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_round_trip(cls: type[p.Message]) -> None:
    msg = sample(cls)
    payload = p.encode(msg)
    assert isinstance(payload, bytes)
    again = p.decode(payload)
    assert type(again) is cls
    assert again == msg
    assert p.decode(payload, cls) == msg
    assert json.loads(payload)["kind"] == p.kind_of(cls)


def test_encoding_is_compact_json() -> None:
    payload = p.encode(sample(p.Inform))
    assert b": " not in payload and b", " not in payload
    assert payload.decode() == json.dumps(json.loads(payload), separators=(",", ":"))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_floats_are_rejected_when_built(bad: float) -> None:
    with pytest.raises(p.ProtocolError, match="finite"):
        p.build(p.Inform, **{**HEADER, **SAMPLES[p.Inform], "tool_px": (1.0, bad)})
    with pytest.raises(p.ProtocolError, match="finite"):
        p.build(p.CameraFault, **{**HEADER, **SAMPLES[p.CameraFault], "params": {"s": bad}})


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity"])
def test_non_finite_floats_are_rejected_when_decoded(literal: str) -> None:
    payload = p.encode(sample(p.Propose)).replace(b'"quality":0.9', f'"quality":{literal}'.encode())
    with pytest.raises(p.ProtocolError, match="quality: Input should be a finite number"):
        p.decode(payload)


def test_wrong_version_names_the_version_alone() -> None:
    with pytest.raises(p.ProtocolError) as err:
        p.decode(raw(p.Propose, v=2, quality="garbage"))
    assert err.value.reason == "propose message: schema version 2 is not supported (expected 1)"
    with pytest.raises(p.ProtocolError, match="schema version 0"):
        p.build(p.Truth, **{**HEADER, **SAMPLES[p.Truth], "v": 0})


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b'{"kind":"teleport","v":1}', "unknown message kind 'teleport'"),
        (b'{"v":1,"sender":"a"}', "not a message"),
        (b"[1,2,3]", "not a message"),
        (b'"propose"', "not a message"),
        (b"\xff\xfe\x00garbage", "not valid JSON"),
        (b"", "not valid JSON"),
        (b'{"kind":"propose","v":1,"sender":', "not valid JSON"),
    ],
)
def test_undecodable_payloads(payload: bytes, reason: str) -> None:
    with pytest.raises(p.ProtocolError, match=reason):
        p.decode(payload)


def test_unknown_kind_is_clipped_in_the_reason() -> None:
    with pytest.raises(p.ProtocolError) as err:
        p.decode(json.dumps({"kind": "k" * 5000}).encode())
    assert len(err.value.reason) < 80


def test_nested_field_paths_are_reported() -> None:
    bad_event = [{"kind": "award", "iteration": -1}]
    with pytest.raises(p.ProtocolError, match=r"events\.0\.iteration: Input should be greater"):
        p.decode(raw(p.Telemetry, events=bad_event))


def test_truncated_json_at_every_length_is_a_protocol_error() -> None:
    payload = p.encode(sample(p.Telemetry))
    for cut in range(len(payload)):
        with pytest.raises(p.ProtocolError):
            p.decode(payload[:cut])


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"seq": -1}, "seq"),
        ({"seq": "3"}, "seq"),
        ({"seq": 3.0}, "seq"),
        ({"sees_tool": 1}, "sees_tool"),
        ({"sees_tool": "true"}, "sees_tool"),
        ({"quality": 1.5}, "quality"),
        ({"quality": "0.5"}, "quality"),
        ({"unit_id": "a/b"}, "unit_id"),
        ({"unit_id": "*"}, "unit_id"),
        ({"sender": ""}, "sender"),
        ({"surprise": 1}, "surprise"),
    ],
)
def test_wrong_types_and_values_are_named(overrides: dict[str, Any], field: str) -> None:
    with pytest.raises(p.ProtocolError, match=rf"^invalid propose message: .*{field}"):
        p.decode(raw(p.Propose, **overrides))


def test_missing_field_is_named() -> None:
    obj = json.loads(p.encode(sample(p.Inform)))
    del obj["tool_px"]
    with pytest.raises(p.ProtocolError, match="tool_px: Field required"):
        p.decode(json.dumps(obj).encode())


def test_wrong_vector_length_is_rejected() -> None:
    with pytest.raises(p.ProtocolError, match="displacement_mm"):
        p.decode(raw(p.MoveCommand, displacement_mm=[1.0, 2.0]))


def test_expected_type_is_enforced() -> None:
    payload = p.encode(sample(p.Propose))
    assert isinstance(p.decode(payload, (p.Propose, p.Refuse)), p.Propose)
    with pytest.raises(p.ProtocolError, match="expected Inform or Failure, got 'propose'"):
        p.decode(payload, (p.Inform, p.Failure))
    assert p.decode_as(payload, p.Propose).quality == 0.9


def test_oversized_payloads_are_refused_both_ways() -> None:
    with pytest.raises(p.ProtocolError, match="limit"):
        p.decode(b" " * (p.MAX_JSON_BYTES + 1))
    huge = sample(p.QueryLog, request="x" * p.MAX_JSON_BYTES)  # JSON values have no text limit
    with pytest.raises(p.ProtocolError, match="limit"):
        p.encode(huge)


def test_messages_are_frozen_and_closed() -> None:
    msg = sample(p.Propose)
    with pytest.raises(ValueError, match="frozen"):
        msg.quality = 0.1  # type: ignore[misc]
    with pytest.raises(p.ProtocolError, match="extra"):
        p.build(p.Propose, **{**HEADER, **SAMPLES[p.Propose], "extra_field": 1})


def test_agree_must_refer_to_a_contract_or_conversation() -> None:
    with pytest.raises(p.ProtocolError, match="contract_id or a conversation_id"):
        p.build(p.Agree, **HEADER, unit_id="u", accepted=False)


def test_inform_residual() -> None:
    inform = sample(p.Inform)
    assert inform.residual_px == pytest.approx((9.75, -10.5))
    assert sample(p.Inform, target_px=None).residual_px is None


def test_fault_kinds_and_params() -> None:
    assert {k.value for k in p.FaultKind} >= {"same", "constant", "noisy", "dead", "clear"}
    with pytest.raises(p.ProtocolError, match="fault: Input should be 'same'"):
        p.decode(raw(p.CameraFault, fault="unknown_fault"))
    with pytest.raises(p.ProtocolError, match="names must not be empty"):
        p.build(p.SensorFault, **HEADER, unit_id="u", fault="noisy", params={" ": 1.0})


def test_stamper_counts_only_messages_it_built() -> None:
    ticks = iter(range(100, 200))
    stamper = p.Stamper("unit-1", clock=lambda: next(ticks))
    busy = dict(code=p.RefuseCode.BUSY, reason="busy")
    first = stamper.make(p.Refuse, conversation_id="c", unit_id="unit-1", **busy)
    with pytest.raises(p.ProtocolError, match="conversation_id"):
        stamper.make(p.Refuse, conversation_id="bad id", unit_id="unit-1", **busy)
    second = stamper.make(p.Refuse, conversation_id="c", unit_id="unit-1", **busy)
    assert (first.seq, second.seq) == (0, 1)
    assert first.sender == "unit-1" and first.stamp_ns == 100
    assert second.stamp_ns > first.stamp_ns


def test_payload_as_json_for_query_logs() -> None:
    assert p.payload_as_json(p.encode(sample(p.Refuse)))["kind"] == "refuse"  # type: ignore[index]
    assert p.payload_as_json(b"plain text") == "plain text"
    assert p.payload_as_json(b"\xff\x00") == "<2 bytes of binary>"


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
# The machine is shared: timing is not what these properties are about.
KINDS = sorted(p.BY_KIND)
relaxed = settings(deadline=None, suppress_health_check=[HealthCheck.too_slow])


@relaxed
@given(x=finite, y=finite, seq=st.integers(min_value=0, max_value=2**63))
def test_inform_round_trips_any_finite_values(x: float, y: float, seq: int) -> None:
    msg = sample(p.Inform, tool_px=(x, y), target_px=(y, x), seq=seq)
    assert p.decode(p.encode(msg)) == msg


@relaxed
@given(st.binary(max_size=256))
def test_arbitrary_bytes_only_ever_raise_protocol_error(data: bytes) -> None:
    try:
        p.decode(data)
    except p.ProtocolError as err:
        assert err.reason and "\n" not in err.reason


@relaxed
@given(
    st.dictionaries(
        st.sampled_from(["kind", "v", "sender", "seq", "quality", "x"]),
        st.one_of(st.none(), st.integers(), st.text(max_size=8), finite, st.sampled_from(KINDS)),
    )
)
def test_arbitrary_objects_only_ever_raise_protocol_error(obj: dict[str, Any]) -> None:
    with pytest.raises(p.ProtocolError):
        p.decode(json.dumps(obj).encode())


# --- image framing -------------------------------------------------------------------------

PNG = b"\x89PNG\r\n\x1a\n" + bytes(range(40))
JPEG = b"\xff\xd8\xff\xe0" + bytes(range(40))


def image_header(**overrides: Any) -> p.ImageFrame:
    return sample(p.ImageFrame, **overrides)  # type: ignore[return-value]


@pytest.mark.parametrize(
    ("encoding", "data"), [("png", PNG), ("jpeg", JPEG), ("bgr8", bytes(range(24)))]
)
def test_image_frame_round_trip(encoding: str, data: bytes) -> None:
    header = image_header(encoding=encoding)
    payload = p.encode_image_frame(header, data)
    got_header, got_data = p.decode_image_frame(payload)
    assert got_header == header and got_data == data


def test_image_frame_truncated_anywhere_is_a_protocol_error() -> None:
    payload = p.encode_image_frame(image_header(encoding="bgr8"), bytes(24))
    for cut in range(len(payload)):
        with pytest.raises(p.ProtocolError):
            p.decode_image_frame(payload[:cut])


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"NF", "shorter than its prefix"),
        (b"GIF89a" + bytes(20), "bad magic"),
        (struct.pack(">4sI", b"NFI1", 1 << 20), "exceeds"),
        (struct.pack(">4sI", b"NFI1", 5) + b"{}", "truncated"),
        (struct.pack(">4sI", b"NFI1", 2) + b"{}" + PNG, "not a message"),
    ],
)
def test_garbage_image_payloads(payload: bytes, reason: str) -> None:
    with pytest.raises(p.ProtocolError, match=reason):
        p.decode_image_frame(payload)


def test_image_frame_header_must_be_an_image_frame() -> None:
    head = p.encode(sample(p.FeatureFrame))
    payload = struct.pack(">4sI", b"NFI1", len(head)) + head + PNG
    with pytest.raises(p.ProtocolError, match="expected ImageFrame, got 'feature_frame'"):
        p.decode_image_frame(payload)


def test_image_data_must_match_its_encoding() -> None:
    with pytest.raises(p.ProtocolError, match="png signature"):
        p.encode_image_frame(image_header(encoding="png"), JPEG)
    with pytest.raises(p.ProtocolError, match="needs 24 bytes, got 23"):
        p.encode_image_frame(image_header(encoding="bgr8"), bytes(23))
    with pytest.raises(p.ProtocolError, match="no pixel data"):
        p.encode_image_frame(image_header(encoding="jpeg"), b"")
    good = p.encode_image_frame(image_header(encoding="png"), PNG)
    with pytest.raises(p.ProtocolError, match="png signature"):
        p.decode_image_frame(good.replace(b"\x89PNG", b"\x89PNX"))


# --- keys ----------------------------------------------------------------------------------


def test_key_layout() -> None:
    k = p.Keys()
    assert k.everything() == "nf/**"
    assert k.alive("sensor", "unit-1") == "nf/alive/sensor/unit-1"
    assert k.alive_all() == "nf/alive/**"
    assert k.alive_role("sensor") == "nf/alive/sensor/*"
    assert k.cam_frame("cam1") == "nf/cam/cam1/frame"
    assert k.cam_features("cam1") == "nf/cam/cam1/features"
    assert k.cam_fault("cam1") == "nf/cam/cam1/fault"
    assert k.sensor_fault("u") == "nf/sensor/u/fault"
    assert k.sensor_describe("u") == "nf/sensor/u/describe"
    assert k.sensor_cfp("u") == "nf/sensor/u/cfp"
    assert k.sensor_cfp_all() == "nf/sensor/*/cfp"
    assert k.sensor_contract("u") == "nf/sensor/u/contract"
    assert k.sensor_measure("u") == "nf/sensor/u/measure"
    assert k.robot_move() == "nf/robot/move"
    assert k.robot_insert() == "nf/robot/insert"
    assert k.sim_truth() == "nf/sim/truth"
    assert k.manager_telemetry("m") == "nf/manager/m/telemetry"
    assert k.manager_result("m") == "nf/manager/m/result"
    assert k.log("m", "cfp") == "nf/log/m/cfp"
    assert k.log_all() == "nf/log/**"
    assert p.Keys("lab/cell-2").robot_move() == "lab/cell-2/robot/move"


@pytest.mark.parametrize(
    "bad", ["a/b", "*", "a*", "**", "$x", "#1", "what?", "with space", "", "x" * 65, "tab\t", "é"]
)
def test_bad_ids_are_refused(bad: str) -> None:
    k = p.Keys()
    with pytest.raises(p.ProtocolError, match="bad"):
        k.sensor_cfp(bad)
    with pytest.raises(p.ProtocolError, match="bad"):
        k.alive(bad, "ok")


@pytest.mark.parametrize("root", ["", "/nf", "nf/", "nf//x", "n*f"])
def test_bad_roots_are_refused(root: str) -> None:
    with pytest.raises(p.ProtocolError, match="root chunk"):
        p.Keys(root)


def test_trailing_newline_is_not_an_id() -> None:
    with pytest.raises(p.ProtocolError):
        p.check_id("unit-1\n")


@pytest.mark.parametrize("name", sorted(p.LAYOUT))
def test_every_key_matches_back_to_its_name(name: str) -> None:
    k = p.Keys("cell")
    slots = [c[1:-1] for c in p.LAYOUT[name].split("/") if c.startswith("{")]
    ids = {slot: f"{slot}-7" for slot in slots}
    key = "/".join(["cell", *(ids[c[1:-1]] if c.startswith("{") else c
                             for c in p.LAYOUT[name].split("/"))])
    assert k.match(key) == (name, ids)
    assert k.pattern(name).count("*") == len(slots)


def test_match_ignores_foreign_keys() -> None:
    k = p.Keys()
    assert k.match("other/robot/move") is None
    assert k.match("nf/robot/dance") is None
    assert k.match("nf/sensor/*/cfp") is None
    assert k.parse_alive("nf/alive/manager/m1") == ("manager", "m1")
    with pytest.raises(p.ProtocolError, match="not a liveliness key"):
        k.parse_alive("nf/sim/truth")
    with pytest.raises(p.ProtocolError, match="no key named"):
        k.pattern("nonsense")


# --- schemas -------------------------------------------------------------------------------


@pytest.mark.parametrize("cls", p.MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_schema_is_json_and_names_every_field(cls: type[p.Message]) -> None:
    name, data = p.schema_for(cls)
    assert name == f"netfusion.{cls.__name__}" == p.schema_name(p.kind_of(cls))
    schema = json.loads(data)
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert schema["type"] == "object" and schema["additionalProperties"] is False
    assert set(schema["properties"]) == set(cls.model_fields)
    assert set(schema["required"]) == set(cls.model_fields)  # serialised output has every field
    assert schema["properties"]["kind"]["const"] == p.kind_of(cls)
    assert p.schema_for(p.kind_of(cls)) == (name, data)


def test_schema_for_unknown_kind() -> None:
    with pytest.raises(p.ProtocolError, match="unknown message kind"):
        p.schema_for("teleport")
    with pytest.raises(p.ProtocolError, match="not a registered"):
        p.schema_for(p.Message)


def test_published_keys_are_in_the_layout() -> None:
    assert set(p.PUBLISHED) <= set(p.LAYOUT)


def test_model_for_key() -> None:
    k = p.Keys()
    assert p.model_for_key(k, "nf/cam/cam1/frame") is p.ImageFrame
    assert p.model_for_key(k, "nf/cam/cam1/features") is p.FeatureFrame
    assert p.model_for_key(k, "nf/cam/cam1/fault") is p.CameraFault
    assert p.model_for_key(k, "nf/sensor/u1/fault") is p.SensorFault
    assert p.model_for_key(k, "nf/sensor/u1/describe") is p.UnitDescription
    assert p.model_for_key(k, "nf/sim/truth") is p.Truth
    assert p.model_for_key(k, "nf/manager/m/telemetry") is p.Telemetry
    assert p.model_for_key(k, "nf/manager/m/result") is p.TaskResult
    assert p.model_for_key(k, "nf/log/m/cfp") is p.QueryLog
    assert p.model_for_key(k, "nf/sensor/u1/cfp") is None
    assert p.model_for_key(k, "elsewhere/sim/truth") is None


# --- bounds: every free-text field has a stated maximum -------------------------------------

BOUNDED_PATTERN = "{1,64}$"  # the id pattern's bound
UNBOUNDED_PENDING: set[tuple[str, str]] = set()
CLIPPED = {"reason", "detail", "key", "unverified", "done_unverified"}
"""Fields cut with a marker (prose, keys in logs); every other text field refuses long text."""
MEGABYTE_TEXT = "x" * 1_000_000


def _unbounded_strings(node: Any, where: str) -> list[str]:
    """Paths of string schemas in `node` with neither a maximum length nor a fixed set of values."""
    found: list[str] = []
    if isinstance(node, dict):
        if node.get("type") == "string" and not (
            "maxLength" in node or "enum" in node or "const" in node
            or str(node.get("pattern", "")).endswith(BOUNDED_PATTERN)
        ):
            found.append(where)
        if "additionalProperties" in node and isinstance(node["additionalProperties"], dict):
            names = node.get("propertyNames", {"type": "string"})  # dict keys are text too
            found += _unbounded_strings({"type": "string", **names}, f"{where}.<key>")
        for key, value in node.items():
            if key != "propertyNames":
                found += _unbounded_strings(value, f"{where}.{key}")
    elif isinstance(node, list):
        for i, value in enumerate(node):
            found += _unbounded_strings(value, f"{where}[{i}]")
    return found


@pytest.mark.parametrize("cls", p.MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_every_text_field_has_a_stated_maximum(cls: type[p.Message]) -> None:
    schema = cls.model_json_schema()
    pending = {f"{cls.__name__}.properties.{f}" for c, f in UNBOUNDED_PENDING if c == cls.__name__}
    found = set(_unbounded_strings(schema, cls.__name__))
    assert found == pending, sorted(found)


def _text_fields(cls: type[p.Message]) -> list[str]:
    """Top-level fields that hold text (an id, a reason, a label), optional or not."""
    names = []
    for name, prop in cls.model_json_schema()["properties"].items():
        options = prop.get("anyOf", [prop])
        if any(o.get("type") == "string" and "const" not in o and "enum" not in o for o in options):
            names.append(name)
    return names


TEXT_CASES = [(cls, f) for cls in p.MESSAGE_TYPES for f in _text_fields(cls)
              if (cls.__name__, f) not in UNBOUNDED_PENDING]


@pytest.mark.parametrize("cls,field", TEXT_CASES, ids=lambda x: getattr(x, "__name__", x))
def test_a_megabyte_in_any_text_field_is_refused_or_cut(cls: type[p.Message], field: str) -> None:
    payload = raw(cls, **{field: MEGABYTE_TEXT})
    assert len(payload) < p.MAX_JSON_BYTES  # the field's bound decides, not the payload's
    if field not in CLIPPED:
        with pytest.raises(p.ProtocolError, match=field):
            p.decode(payload)
        return
    text = getattr(p.decode(payload, cls), field)
    limit = MAX_KEY_CHARS if field == "key" else MAX_REASON_CHARS
    assert len(text) <= limit and text.startswith("xxx")
    assert text.endswith(f"…[truncated {len(MEGABYTE_TEXT) - text.index('…')} chars]")


def test_a_long_reason_is_cut_with_a_marker_and_a_short_one_kept() -> None:
    long = p.decode_as(raw(p.Refuse, reason="why " * 2500), p.Refuse)  # 10,000 characters
    assert long.reason.startswith("why why") and "…[truncated " in long.reason
    assert len(long.reason) <= MAX_REASON_CHARS
    exact = "y" * MAX_REASON_CHARS
    assert p.decode_as(raw(p.Failure, reason=exact), p.Failure).reason == exact
    # cut when built as well: a reason copied from a peer into an event stays bounded
    event = p.Event(kind="refuse", unit_id="u1", detail="z" * 600_000, iteration=3)
    assert len(event.detail) <= MAX_REASON_CHARS and event.detail.endswith("chars]")
    assert clip_text("abc", 3) == "abc" and len(clip_text("abcd" * 10, 12)) == 12


def test_long_labels_and_fault_parameters_are_refused() -> None:
    with pytest.raises(p.ProtocolError, match="phase"):
        p.decode(raw(p.Telemetry, phase="p" * (MAX_LABEL_CHARS + 1)))
    with pytest.raises(p.ProtocolError, match="params"):
        p.decode(raw(p.CameraFault, params={"n" * (MAX_LABEL_CHARS + 1): 1.0}))
    with pytest.raises(p.ProtocolError, match="params"):
        p.decode(raw(p.CameraFault, params={f"k{i}": 1.0 for i in range(MAX_FAULT_PARAMS + 1)}))


def _worst_event(i: int) -> dict[str, Any]:
    # Control characters take six bytes each in JSON: the largest a detail can encode to.
    return {"kind": "refuse", "unit_id": "u" * 64, "detail": "\x00" * MAX_REASON_CHARS,
            "iteration": i, "code": max(p.RefuseCode, key=len)}


def test_full_event_windows_encode_under_the_size_limit() -> None:
    tel = sample(p.Telemetry, events=[_worst_event(i) for i in range(MAX_TELEMETRY_EVENTS)],
                 events_dropped=5)
    result = sample(p.TaskResult, reason="\x00" * MAX_REASON_CHARS,
                    events=[_worst_event(i) for i in range(MAX_RESULT_EVENTS)])
    for msg in (tel, result):
        assert len(p.encode(msg)) < p.MAX_JSON_BYTES
        assert p.decode(p.encode(msg)) == msg


def test_more_events_than_the_window_are_refused() -> None:
    events = [{"kind": "award", "iteration": 0}] * (MAX_TELEMETRY_EVENTS + 1)
    with pytest.raises(p.ProtocolError, match="events"):
        p.decode(raw(p.Telemetry, events=events))
    with pytest.raises(p.ProtocolError, match="events"):
        p.decode(raw(p.TaskResult, events=[events[0]] * (MAX_RESULT_EVENTS + 1)))


def test_query_logs_keep_big_payloads_as_a_start_and_a_size() -> None:
    big = p.encode(sample(p.QueryLog, request="r" * LOGGED_JSON_BYTES))
    logged = p.payload_as_json(big)
    assert isinstance(logged, str) and logged.endswith(f"<{len(big)} bytes>")
    assert len(logged) < LOGGED_TEXT_LIMIT + 20


def _query_log_by_values(request: bytes, replies: list[RawReply]) -> p.QueryLog:
    """The QueryLog as built from each payload's value (`payload_as_json`), validated whole."""
    return sample(p.QueryLog, request=p.payload_as_json(request), replies=tuple(
        p.QueryReply(key=r.key, ok=r.ok, payload=p.payload_as_json(r.payload)) for r in replies))


def test_a_query_log_encoded_from_the_raw_replies_is_the_one_built_from_their_values() -> None:
    request = p.encode(sample(p.MeasureRequest))
    big = p.encode(sample(p.QueryLog, request="r" * LOGGED_JSON_BYTES))
    replies = [
        RawReply("nf/sensor/cam-1/measure", True, p.encode(sample(p.Refuse)), True),
        RawReply("nf/sensor/cam-2/measure", False, b"rejected: not JSON", False),
        RawReply("nf/sensor/cam-3/measure", True, b"\xff\x00", False),
        RawReply("nf/sensor/cam-4/measure", True, b'{"kind":"refuse","x":NaN}', True),  # never spliced
        RawReply("nf/sensor/cam-5/measure", True, big, True),  # too big to keep whole
        RawReply("k" * (MAX_KEY_CHARS + 5), True, b'{"a":[1,2.5e-7,"\\u00e9"]}', True),
    ]
    encoded = p.encode_query_log(sample(p.QueryLog, request=None, replies=()), request, replies)
    assert p.decode(encoded) == _query_log_by_values(request, replies)
    assert p.decode(p.encode_query_log(sample(p.QueryLog), request, [])).replies == ()


@relaxed
@given(st.lists(st.tuples(st.text(max_size=40), st.booleans(), st.binary(max_size=64)), max_size=4))
def test_any_replies_that_did_not_decode_are_logged_as_their_values(
        got: list[tuple[str, bool, bytes]]) -> None:
    replies = [RawReply(key, ok, payload, False) for key, ok, payload in got]
    request = p.encode(sample(p.MeasureRequest))
    encoded = p.encode_query_log(sample(p.QueryLog, request=None, replies=()), request, replies)
    assert p.decode(encoded) == _query_log_by_values(request, replies)
