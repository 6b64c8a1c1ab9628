"""The live view's pure part: what it encodes for whom, and that Foxglove's own schemas decode
it to the protocol's numbers."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from agents.live import scene
from agents.live.bridge import LiveModel
from agents.live.interest import CONTRACTS, EVENTS, FILTER, SCENE, TF, Interest, camera_topic
from netfusion import Done, FusionServo, fusion
from netfusion.servo import ServoConfig
from protocol import (
    Event,
    EventKind,
    FeatureFrame,
    FusionStep,
    Inform,
    Keys,
    MoveResult,
    Propose,
    QueryLog,
    QueryReply,
    Stamper,
    TaskStart,
    Telemetry,
    Truth,
    ViewObservation,
    encode,
)
from tests.core_world import observe, paper_pinholes

KEYS = Keys("nf")
NOW = 1_700_000_000_123_456_789


def everything(topic: str) -> bool:
    return True


def nothing(topic: str) -> bool:
    return False


def decoded(cls, emit):
    msg = cls()
    msg.ParseFromString(emit.message.encode())
    return msg


def ns_of(ts) -> int:
    return ts.seconds * 1_000_000_000 + ts.nanos


def test_interest_counts_watchers_and_never_goes_below_zero() -> None:
    i = Interest()
    assert not i.watched(TF)
    assert i.subscribe(TF) == 1 and i.subscribe(TF) == 2
    assert i.unsubscribe(TF) == 1 and i.watched(TF)
    assert i.unsubscribe(TF) == 0 and i.unsubscribe(TF) == 0 and not i.watched(TF)
    assert i.stats()["watched"] == {}


def _feature_frame() -> FeatureFrame:
    return Stamper("sim").make(FeatureFrame, camera_id="cam0", frame_seq=7, capture_ns=NOW,
                               width=320, height=240, tool_px=(100.0, 50.0), target_px=(200.0, 150.0))


def test_an_unwatched_camera_is_not_decoded_a_watched_one_shows_what_the_unit_sees() -> None:
    model = LiveModel(KEYS)
    key = KEYS.cam_features("cam0")
    # Unwatched: not even decoded (garbage passes silently), but the camera is known.
    assert model.take(key, b"not a frame", nothing, NOW) == []
    assert model.cameras == ["cam0"]
    assert model.take(key, b"not a frame", everything, NOW) == []  # watched: refused, no crash
    [emit] = model.take(key, encode(_feature_frame()), everything, NOW)
    assert emit.topic == camera_topic("cam0", "image")
    img = decoded(CompressedImage, emit)
    assert ns_of(img.timestamp) == NOW and img.format == "jpeg" and img.frame_id == "cam0"
    pixels = cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_COLOR)
    assert pixels.shape == (240, 320, 3)
    b, g, r = pixels[50, 100].astype(int)  # the tool is drawn red where the frame puts it
    assert r > 150 and g < 100 and b < 100


def _inform(**over) -> Inform:
    fields = dict(contract_id="c1", unit_id="unit-cam0", camera_id="cam0", frame_seq=7, capture_ns=NOW,
                  tool_px=(101.25, 49.5), target_px=(198.0, 151.0), noise_px=0.4, quality=0.93,
                  frames_used=1)
    return Stamper("unit-cam0").make(Inform, **(fields | over))


def _query_log(key: str, request: dict, replies: list) -> bytes:
    return encode(Stamper("manager").make(
        QueryLog, key=key, request=request, elapsed_ms=1.0,
        replies=tuple(QueryReply(key=key, ok=True, payload=r.model_dump(mode="json")) for r in replies)))


def test_a_measurement_becomes_the_annotation_of_its_own_frame() -> None:
    model = LiveModel(KEYS, window_px=96)
    inform = _inform()
    payload = _query_log(KEYS.sensor_measure("unit-cam0"), {}, [inform])
    assert model.take(KEYS.log("manager", "measure"), payload, nothing, NOW) == []
    [emit] = model.take(KEYS.log("manager", "measure"), payload, everything, NOW)
    assert emit.topic == camera_topic("cam0", "annotations")
    notes = decoded(ImageAnnotations, emit)
    tool, target = notes.circles[0], notes.circles[1]
    assert ns_of(tool.timestamp) == inform.capture_ns  # Foxglove pairs image and notes by stamp
    assert (tool.position.x, tool.position.y) == inform.tool_px
    assert (target.position.x, target.position.y) == inform.target_px
    window = next(p for p in notes.points if len(p.points) == 4)
    corners = {(101.25 + dx, 49.5 + dy) for dx in (-48, 48) for dy in (-48, 48)}
    assert {(q.x, q.y) for q in window.points} == corners
    assert any("quality 0.93" in t.text and "frame 7" in t.text for t in notes.texts)


def test_the_contract_table_says_who_is_contracted_spare_or_refused_and_why() -> None:
    model = LiveModel(KEYS)
    events = (
        Event(kind=EventKind.AWARD, unit_id="u1", detail="c1 active", iteration=0),
        Event(kind=EventKind.SPARE, unit_id="u2", detail="kept as spare", iteration=0),
        Event(kind=EventKind.REFUSE, unit_id="u3", detail="does not see the target", iteration=0,
              code="no_target"),
    )
    t = Stamper("manager").make(
        Telemetry, manager_id="manager", task_id="t1", iteration=2, phase="servo", xi=(0, 0, 0),
        xi_var=(1, 1, 1), distance_mm=None, distance_sigma_mm=None, contractors=("u1",),
        command_mm=None, rejected_messages=0, late_replies=0, events=events)
    emits = model.take(KEYS.manager_telemetry("manager"), encode(t), everything, NOW)
    table = next(e.message for e in emits if e.topic == CONTRACTS)
    assert table["contracted"] == ["u1"] and table["spares"] == ["u2"]
    assert table["refused"] == [{"unit": "u3", "code": "no_target", "reason": "does not see the target"}]
    logs = [decoded(Log, e) for e in emits if e.topic == EVENTS]
    assert len(logs) == 3 and "refuse u3 [no_target]" in logs[2].message
    assert logs[2].level == Log.INFO
    assert model.take(KEYS.manager_telemetry("manager"), encode(t), nothing, NOW) == []


def test_the_contract_table_gives_each_units_quality_from_its_bid_then_its_measurements() -> None:
    model = LiveModel(KEYS)
    bid = Stamper("unit-cam0").make(Propose, conversation_id="r1", unit_id="unit-cam0", camera_id="cam0",
                                    quality=0.8, noise_px=0.6, sees_tool=True, sees_target=True)
    model.take(KEYS.log("manager", "cfp"), _query_log(KEYS.sensor_cfp("unit-cam0"), {}, [bid]), nothing, NOW)
    row = model.table.as_json()["units"][0]
    assert (row["unit"], row["quality"], row["noise_px"]) == ("unit-cam0", 0.8, 0.6)
    model.take(KEYS.log("manager", "measure"),
               _query_log(KEYS.sensor_measure("unit-cam0"), {}, [_inform(quality=0.55, noise_px=1.5)]),
               nothing, NOW)
    row = model.table.as_json()["units"][0]
    assert (row["quality"], row["noise_px"]) == (0.55, 1.5)


def test_the_mirror_holds_the_managers_filter_and_places_the_estimated_goal() -> None:
    """A servo driven over the paper's cameras publishes its steps as the manager does; the view's
    mirror, fed those steps alone, holds the same xi bit for bit, each view's NIS, and the goal
    at odometry plus D xi."""
    cams = paper_pinholes()
    config = ServoConfig(goal_offset_mm=(0.0, 0.0, 25.0))  # the peg above the hole
    servo = FusionServo(config)
    stamper = Stamper("manager")
    model = LiveModel(KEYS)
    start = stamper.make(TaskStart, manager_id="manager", task_id="t1", servo=config.model_dump(mode="json"))
    model.take(KEYS.manager_task("manager"), encode(start), everything, NOW)
    tool, target = np.array([40.0, -30.0, 60.0]), np.zeros(3)
    goal = target + np.asarray(config.goal_offset_mm)
    executed = None
    filters = []
    for step in range(40):
        obs = observe(cams, tool, target, None)
        command = servo.step(obs, executed_mm=executed)
        done = isinstance(command, Done)
        msg = stamper.make(
            FusionStep, manager_id="manager", task_id="t1", step=step,
            observations=tuple(ViewObservation(camera_id=c, tool_px=o.tool_px, target_px=o.target_px)
                               for c, o in obs.items()),
            executed_mm=executed, decision="done" if done else command.kind,
            command_mm=None if done else command.displacement_mm)
        emits = model.take(KEYS.manager_fusion("manager"), encode(msg), everything, NOW)
        filters += [e.message for e in emits if e.topic == FILTER]
        if done:
            break
        executed = command.displacement_mm
        tool = tool + np.asarray(executed)
        moved = stamper.make(MoveResult, command_id=f"m{step}", accepted=True, reason="",
                             executed_mm=executed, tcp_mm=tuple(tool), settled_ns=NOW)
        model.take(KEYS.log("manager", "move"), _query_log(KEYS.robot_move(), {}, [moved]), everything, NOW)
    assert filters and filters[-1]["xi"] == [float(v) for v in servo.estimate.xi]
    assert set(filters[-1]["nis"]) == set(cams) and filters[-1]["nis"] == servo.nis
    D = fusion.test_move_matrix(np.asarray(config.test_moves_mm).T)
    centre, cov = model.estimate()
    assert np.array_equal(centre, tool + fusion.correction(servo.estimate.xi, D, 1.0))
    assert np.allclose(cov, D @ servo.estimate.P @ D.T)
    assert np.linalg.norm(centre - goal) < 5.0  # the estimated goal is where the goal is
    # The goal's image in a view: the target's plus the servo's image of the offset (eq. 4),
    # within the parallel model's perspective error (about 4 %) of the true projection.
    inform = _inform(camera_id="xz", tool_px=tuple(cams["xz"].project(tool)),
                     target_px=tuple(cams["xz"].project(target)))
    [note] = model.take(KEYS.log("manager", "measure"),
                        _query_log(KEYS.sensor_measure("unit-cam0"), {}, [inform]), everything, NOW)
    drawn = decoded(ImageAnnotations, note).circles[2].position
    offset = servo.goal_offset_px()["xz"]
    assert (drawn.x, drawn.y) == (inform.target_px[0] + offset[0], inform.target_px[1] + offset[1])
    assert np.hypot(drawn.x - cams["xz"].project(goal)[0], drawn.y - cams["xz"].project(goal)[1]) < 1.0
    truth = Stamper("sim").make(Truth, tcp_mm=tuple(tool), target_mm=(0, 0, 0), goal_mm=tuple(goal),
                                peg_inserted=False)
    emits = model.take(KEYS.sim_truth(), encode(truth), everything, NOW)
    tf = decoded(FrameTransforms, next(e for e in emits if e.topic == TF))
    frames = {t.child_frame_id: (t.translation.x, t.translation.y, t.translation.z) for t in tf.transforms}
    assert set(frames) == {"tool", "target", "goal", "estimated_goal"}
    assert np.allclose(frames["tool"], tool / 1000)
    update = decoded(SceneUpdate, next(e for e in emits if e.topic == SCENE))
    assert {e.id for e in update.entities} == {"tool", "target", "goal", "estimated goal"}


def test_a_view_that_joins_late_asks_once_and_mirrors_as_if_it_had_heard_every_step() -> None:
    """A view that hears the task from step 4 on names the task once (not per step), holds the
    steps heard while its history is asked for, and from the history (steps 0-5) and those held
    builds the mirror that a view fed every step holds, bit for bit; one that misses a step
    stops mirroring and asks again."""
    from tests.agents.test_standby import published, task
    from tests.recordings.test_history import bits

    stamp = Stamper("manager")
    steps, _ = published(stamp, FusionServo(ServoConfig()), 12, seed=5)
    start, key = task(stamp), ("manager", "t1")

    def feed(model: LiveModel, *msgs) -> list:
        return [e for m in msgs for e in model.take(
            (KEYS.manager_task if isinstance(m, TaskStart) else KEYS.manager_fusion)("manager"),
            encode(m), everything, NOW)]

    heard_all, late = LiveModel(KEYS), LiveModel(KEYS)
    feed(heard_all, start, *steps)
    assert feed(late, *steps[4:7]) == [] and late.wanted == [key] and not late.mirrors
    late.wanted.clear()
    emits = late.caught_up(key, (start, steps[:6]), everything, NOW)
    assert [e.message["step"] for e in emits if e.topic == FILTER] == [6]
    filters = [e.message for e in feed(late, *steps[7:]) if e.topic == FILTER]
    assert late.wanted == [] and filters[-1] == heard_all.filter_json(heard_all.mirrors[key], steps[-1])
    assert bits(late.mirrors[key].servo) == bits(heard_all.mirrors[key].servo)
    gap = LiveModel(KEYS)
    feed(gap, start, *steps[:3], *steps[4:6])
    assert key not in gap.mirrors and gap.wanted == [key]  # asked again, once
    gap.caught_up(key, "manager gone", everything, NOW)
    feed(gap, *steps[6:])
    assert gap.wanted == [key] and key not in gap.mirrors  # given up: not asked per step


def _matrix(q) -> np.ndarray:
    x, y, z, w = q.x, q.y, q.z, q.w
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def test_the_ellipsoid_has_the_covariances_axes_and_orientation() -> None:
    from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion

    c, s = np.cos(0.3), np.sin(0.3)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    tilt = np.array([[1, 0, 0], [0, np.cos(1.1), -np.sin(1.1)], [0, np.sin(1.1), np.cos(1.1)]])
    rotation = tilt @ Rz
    cov = rotation @ np.diag([16.0, 4.0, 9.0]) @ rotation.T
    axes, R = scene.ellipsoid(cov)
    assert np.allclose(sorted(axes), 2 * scene.SIGMAS * np.array([2.0, 3.0, 4.0]))
    q = Quaternion()
    q.ParseFromString(scene.quaternion(R).encode())
    # The primitive's axes, scaled and turned by the quaternion, give back the covariance.
    M = _matrix(q)
    assert np.allclose(M @ np.diag((axes / (2 * scene.SIGMAS)) ** 2) @ M.T, cov)


@pytest.mark.parametrize("host", ["127.0.0.1", "::1", "localhost"])
def test_loopback_needs_no_profile(host: str) -> None:
    from agents.live.access import listening

    assert listening(host, 8765, None).url.startswith("ws://")


def test_beyond_loopback_needs_the_secure_profiles_certificate(tmp_path) -> None:
    from agents.live.access import CERT_FILE, KEY_FILE, listening
    from netfusion.errors import ConfigError

    with pytest.raises(ConfigError, match="beyond loopback"):
        listening("0.0.0.0", 8765, None)
    with pytest.raises(ConfigError, match=r"router\.pem"):
        listening("0.0.0.0", 8765, tmp_path)
    (tmp_path / CERT_FILE).write_text("cert")
    (tmp_path / KEY_FILE).write_text("key")
    assert listening("0.0.0.0", 8765, tmp_path).url == "wss://0.0.0.0:8765"
