"""The pure part of the live view: a cell's Zenoh samples in, Foxglove messages out.

`LiveModel.take(key, payload)` folds one sample into the view's state (the latest truth, the
robot's odometry, each unit's word, the contract table, a mirror of the manager's servo) and
returns the messages to send, built only for topics that somebody watches: an unwatched camera
is not even decoded. No sockets, no sessions; the shell (`agents.live.server`) sends.

The servo mirror is `replay --check`'s idea: the manager publishes every step's inputs
(`FusionStep`), and the servo is deterministic, so a fresh servo fed the same steps holds the
manager's filter bit for bit: its covariance, each view's NIS, the estimated goal. A view that
joins a task late (a step of a task it has no mirror for, or a step missed) names the task in
`wanted`, once; the shell asks the manager for the task so far and hands it to `caught_up`,
which builds the mirror from it and the steps heard meanwhile, as if it had heard them all.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from foxglove.messages import CompressedImage, Log, LogLevel

from agents.live import scene
from agents.live.interest import (
    ANNOTATIONS,
    CONTRACTS,
    EVENTS,
    FILTER,
    IMAGE,
    SCENE,
    TF,
    camera_topic,
)
from agents.live.picture import features_bytes, image_bytes
from netfusion.fusion import correction, test_move_matrix
from netfusion.servo import FusionServo, Observation, ServoConfig
from protocol import (
    CameraFault,
    Event,
    EventKind,
    FaultAck,
    FeatureFrame,
    FusionStep,
    Inform,
    Keys,
    Message,
    MoveResult,
    Propose,
    ProtocolError,
    QueryLog,
    ResetResult,
    SensorFault,
    TaskControlAck,
    TaskResult,
    TaskStart,
    Telemetry,
    Truth,
    decode,
    decode_image_frame,
)

MAX_MIRRORS = 4
"""Tasks whose filter the view mirrors at once (several managers may run side by side)."""
MAX_AWAITED = 16
"""Tasks whose history the view awaits at once; the oldest is forgotten first."""
MAX_HELD_STEPS = 4096
"""Steps of an awaited task held until its history comes; past it the catch-up is given up."""
WARNING_KINDS = frozenset({
    EventKind.FAILURE, EventKind.TIMEOUT, EventKind.INNOVATION, EventKind.CANCEL, EventKind.LEAVE,
    EventKind.FAULT, EventKind.NO_CONTRACTORS, EventKind.LATE})
STATUS_OF: dict[EventKind, str] = {
    EventKind.JOIN: "joined", EventKind.AWARD: "contracted", EventKind.SPARE: "spare",
    EventKind.REFUSE: "refused", EventKind.REJECT: "rejected", EventKind.CANCEL: "cancelled",
    EventKind.FAILURE: "failing", EventKind.TIMEOUT: "failing", EventKind.INNOVATION: "cancelled",
    EventKind.LEAVE: "gone"}
"""What an event says of its unit's standing in the contract table."""


@dataclass(frozen=True)
class Emit:
    """One message for one topic: a Foxglove message, or a dict for a JSON channel."""

    topic: str
    message: Any
    log_time_ns: int | None = None


def _payload_message(payload: object, cls: Any) -> Any:
    """A message logged inside a QueryLog (as its JSON value), or None if it is not one."""
    try:
        return decode(json.dumps(payload).encode(), cls)
    except (ProtocolError, TypeError, ValueError):
        return None


@dataclass
class UnitRow:
    """One unit's line in the contract table."""

    status: str = "joined"
    reason: str = ""
    code: str | None = None
    iteration: int = 0
    quality: float | None = None
    """The unit's own word on how well it sees: its last measurement's, else its last bid's."""
    noise_px: float | None = None


@dataclass
class ContractTable:
    """Who is contracted, who is a spare, who refused and why, folded from the manager's events
    (the Telemetry's contractor list is the word on who is contracted now)."""

    units: dict[str, UnitRow] = field(default_factory=dict)
    contracted: tuple[str, ...] = ()
    iteration: int = 0
    task_id: str = ""

    def event(self, e: Event) -> None:
        if e.unit_id is None or e.kind not in STATUS_OF:
            return
        row = self.units.setdefault(e.unit_id, UnitRow())
        row.status, row.reason, row.iteration = STATUS_OF[e.kind], e.detail, e.iteration
        row.code = None if e.code is None else str(e.code)

    def seen(self, unit: str, quality: float, noise_px: float | None) -> None:
        """A unit's quality and noise, from its bid or its measurement."""
        row = self.units.setdefault(unit, UnitRow())
        row.quality, row.noise_px = quality, noise_px

    def telemetry(self, t: Telemetry) -> None:
        for e in t.events:
            self.event(e)
        self.contracted, self.iteration, self.task_id = t.contractors, t.iteration, t.task_id
        for unit in t.contractors:
            self.units.setdefault(unit, UnitRow()).status = "contracted"
        for unit, row in self.units.items():
            if row.status == "contracted" and unit not in t.contractors:
                row.status = "idle"

    def as_json(self) -> dict[str, object]:
        def of(status: str) -> list[str]:
            return sorted(u for u, r in self.units.items() if r.status == status)

        return {
            "task_id": self.task_id,
            "iteration": self.iteration,
            "contracted": list(self.contracted),
            "spares": of("spare"),
            "refused": [{"unit": u, "code": r.code, "reason": r.reason}
                        for u, r in sorted(self.units.items()) if r.status == "refused"],
            "units": [{"unit": u, **r.__dict__} for u, r in sorted(self.units.items())],
        }


class ServoMirror:
    """A fresh servo fed the manager's published steps: the manager's filter, bit for bit."""

    def __init__(self, start: TaskStart) -> None:
        config = ServoConfig.model_validate(start.servo)
        self.servo = FusionServo(config)
        self.D = test_move_matrix(np.asarray(config.test_moves_mm).T)
        self.last: FusionStep | None = None

    @property
    def steps(self) -> int:
        """The number the next step carries."""
        return 0 if self.last is None else self.last.step + 1

    def step(self, msg: FusionStep) -> None:
        if msg.step != self.steps:  # a step missed: this servo is no longer the manager's
            raise ValueError(f"step {self.steps} of task {msg.task_id} not heard (next: {msg.step})")
        obs = {o.camera_id: Observation(o.tool_px, o.target_px, o.noise_px) for o in msg.observations}
        self.servo.step(obs, executed_mm=msg.executed_mm)
        self.last = msg

    def remaining(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The estimated displacement to the goal, D xi (mm), and its covariance D P D^T."""
        est = self.servo.estimate
        if est is None:
            return None
        return correction(est.xi, self.D, 1.0), self.D @ est.P @ self.D.T


def _log(ns: int, level: LogLevel, name: str, text: str) -> Log:
    return Log(timestamp=scene.stamp(ns), level=level, name=name, message=text)


class LiveModel:
    """The live view's state and its translation; `take` is called with every sample."""

    def __init__(self, keys: Keys, *, cameras: tuple[str, ...] = (), window_px: int | None = None) -> None:
        self.keys = keys
        self.cameras: list[str] = list(cameras)
        self.window_px = window_px
        self.truth: Truth | None = None
        self.tcp_mm: tuple[float, float, float] | None = None  # the robot's odometry
        self.table = ContractTable()
        self.mirrors: dict[tuple[str, str], ServoMirror] = {}
        self.wanted: list[tuple[str, str]] = []
        """(manager, task) whose history the shell should ask for (it empties the list)."""
        self.awaited: dict[tuple[str, str], list[FusionStep]] = {}
        """Tasks whose history was asked for, with their steps heard meanwhile."""
        self.given_up: dict[tuple[str, str], None] = {}
        """Tasks whose history could not be had or followed: not asked for again."""
        self.telemetry: Telemetry | None = None
        self.informs: dict[str, Inform] = {}

    def _see_camera(self, camera: str) -> None:
        if camera not in self.cameras:
            self.cameras.append(camera)

    def take(self, key: str, payload: bytes, watched: Callable[[str], bool], now_ns: int) -> list[Emit]:
        """The messages this sample makes for watched topics (decoding errors: none)."""
        found = self.keys.match(key)
        if found is None:
            return []
        name, ids = found
        try:
            if name in ("cam_frame", "cam_features"):
                self._see_camera(ids["cam"])
                return self._frame(name, ids["cam"], payload, watched)
            msg = decode(payload)
        except ProtocolError:
            return []
        return self._message(name, ids, msg, watched, now_ns)

    def _frame(self, name: str, cam: str, payload: bytes, watched: Callable[[str], bool]) -> list[Emit]:
        topic = camera_topic(cam, IMAGE)
        if not watched(topic):
            return []
        if name == "cam_frame":
            header, pixels = decode_image_frame(payload)
            data, fmt = image_bytes(header, pixels)
        else:
            header = decode(payload, FeatureFrame)
            data, fmt = features_bytes(header)
        return [Emit(topic, CompressedImage(timestamp=scene.stamp(header.capture_ns), frame_id=cam,
                                            data=data, format=fmt))]

    def _message(self, name: str, ids: dict[str, str], msg: Message, watched: Callable[[str], bool],
                 now_ns: int) -> list[Emit]:
        out: list[Emit] = []
        match msg:
            case QueryLog() if ids.get("topic") == "measure":
                for reply in msg.replies:
                    inform = _payload_message(reply.payload, Inform) if reply.ok else None
                    if inform is not None:
                        self.table.seen(inform.unit_id, inform.quality, inform.noise_px)
                        out += self._inform(inform, watched)
            case QueryLog() if ids.get("topic") == "cfp":
                for reply in msg.replies:
                    bid = _payload_message(reply.payload, Propose) if reply.ok else None
                    if bid is not None:
                        self.table.seen(bid.unit_id, bid.quality, bid.noise_px)
            case QueryLog() if ids.get("topic") == "fault":
                if watched(EVENTS):
                    out.append(Emit(EVENTS, self._fault_log(msg, ids["id"], now_ns)))
            case QueryLog() if ids.get("topic") == "control":
                if watched(EVENTS):
                    out.append(Emit(EVENTS, self._control_log(msg, ids["id"], now_ns)))
            case QueryLog() if ids.get("topic") in ("move", "reset"):
                for reply in msg.replies:
                    got = _payload_message(reply.payload, (MoveResult, ResetResult)) if reply.ok else None
                    if got is not None and (not isinstance(got, MoveResult) or got.accepted):
                        self.tcp_mm = got.tcp_mm
            case Truth():
                self.truth = msg
                out += self._tf(now_ns, watched) + self._scene(now_ns, watched)
            case TaskStart():
                self._mirror((msg.manager_id, msg.task_id), ServoMirror(msg))
                if watched(EVENTS):
                    out.append(Emit(EVENTS, _log(now_ns, LogLevel.Info, msg.manager_id,
                                                 f"task {msg.task_id} started")))
            case FusionStep():
                out += self._fusion(msg, watched, now_ns)
            case Telemetry():
                self.telemetry = msg
                self.table.telemetry(msg)
                if watched(CONTRACTS):
                    out.append(Emit(CONTRACTS, self.table.as_json()))
                if watched(EVENTS):
                    out += [Emit(EVENTS, self._event_log(e, msg.manager_id, now_ns)) for e in msg.events]
            case TaskResult():
                if watched(EVENTS):
                    level = LogLevel.Info if msg.success else LogLevel.Error
                    out.append(Emit(EVENTS, _log(now_ns, level, msg.manager_id,
                                                 f"task {msg.task_id} ended: {msg.code}: {msg.reason}")))
        return out

    def _inform(self, inform: Inform, watched: Callable[[str], bool]) -> list[Emit]:
        self._see_camera(inform.camera_id)
        self.informs[inform.camera_id] = inform
        topic = camera_topic(inform.camera_id, ANNOTATIONS)
        if not watched(topic):
            return []
        goal = None
        if self.mirrors and inform.target_px is not None:
            offset = list(self.mirrors.values())[-1].servo.goal_offset_px().get(inform.camera_id)
            if offset is not None:
                goal = (inform.target_px[0] + offset[0], inform.target_px[1] + offset[1])
        # The search window is a tracker's: a kinematic world's units track nothing.
        return [Emit(topic, scene.annotations(inform, goal_px=goal, window_px=self.window_px))]

    def _mirror(self, task: tuple[str, str], mirror: ServoMirror) -> None:
        self.mirrors.pop(task, None)
        self.mirrors[task] = mirror
        while len(self.mirrors) > MAX_MIRRORS:  # a cell of many tasks: the newest only
            del self.mirrors[next(iter(self.mirrors))]

    def _fusion(self, msg: FusionStep, watched: Callable[[str], bool], now_ns: int) -> list[Emit]:
        task = (msg.manager_id, msg.task_id)
        mirror = self.mirrors.get(task)
        if mirror is None:  # joined mid-task (or missed a step): the task so far is asked for
            if task in self.given_up:
                return []
            if task in self.awaited:
                held = self.awaited[task]
                if len(held) < MAX_HELD_STEPS:
                    held.append(msg)
            else:
                self.awaited[task] = [msg]
                self.wanted.append(task)
                while len(self.awaited) > MAX_AWAITED:
                    del self.awaited[next(iter(self.awaited))]
            return []
        try:
            mirror.step(msg)
        except Exception:  # a step this servo cannot take: stop mirroring, ask for the history
            del self.mirrors[task]
            return self._fusion(msg, watched, now_ns)
        return self._filter(mirror, watched, now_ns)

    def _filter(self, mirror: ServoMirror, watched: Callable[[str], bool], now_ns: int) -> list[Emit]:
        out: list[Emit] = []
        if watched(FILTER) and mirror.last is not None:
            out.append(Emit(FILTER, self.filter_json(mirror, mirror.last)))
        return out + self._scene(now_ns, watched)

    def caught_up(self, task: tuple[str, str], history: tuple[TaskStart, list[FusionStep]] | str,
                  watched: Callable[[str], bool], now_ns: int) -> list[Emit]:
        """The history asked for `task` (its start and every step so far), or why there is
        none: the task's mirror is built from it and the steps heard meanwhile, as if every step
        had been heard. A task not mirrored stays so (asked once, until a step is missed)."""
        held = self.awaited.pop(task, None)
        mirror = None if held is None else self._rebuilt(task, history, held)
        if mirror is None:
            self.given_up[task] = None
            while len(self.given_up) > MAX_AWAITED:
                del self.given_up[next(iter(self.given_up))]
            return []
        self._mirror(task, mirror)
        return self._filter(mirror, watched, now_ns)

    def filter_json(self, mirror: ServoMirror, msg: FusionStep) -> dict[str, object]:
        """The filter after one step, as plottable JSON (paths such as `.nis.cam0`)."""
        servo, est = mirror.servo, mirror.servo.estimate
        remaining = mirror.remaining()
        t = self.telemetry
        return {
            "task_id": msg.task_id,
            "step": msg.step,
            "iteration": servo.iteration,
            "phase": servo.phase,
            "decision": msg.decision,
            "reason": msg.reason,
            "xi": None if est is None else [float(v) for v in est.xi],
            "xi_sigma": None if est is None else [float(v) for v in np.sqrt(np.diag(est.P))],
            "remaining_mm": None if remaining is None else [float(v) for v in remaining[0]],
            "distance_mm": servo.estimate_mm[0] if est is not None else None,
            "distance_sigma_mm": servo.estimate_mm[1] if est is not None else None,
            "command_mm": None if msg.command_mm is None else list(msg.command_mm),
            "residual_px": {o.camera_id: [o.target_px[0] - o.tool_px[0], o.target_px[1] - o.tool_px[1]]
                            for o in msg.observations},
            "residual_norm_px": {o.camera_id: float(np.hypot(o.target_px[0] - o.tool_px[0],
                                                             o.target_px[1] - o.tool_px[1]))
                                 for o in msg.observations},
            "nis": dict(servo.nis),
            "used": list(servo.used),
            "faulty": list(servo.faulty),
            "contractors": [] if t is None else list(t.contractors),
        }

    @staticmethod
    def _rebuilt(task: tuple[str, str], history: tuple[TaskStart, list[FusionStep]] | str,
                 held: list[FusionStep]) -> ServoMirror | None:
        """A mirror fed the history's steps, then those held past it (None: it cannot be)."""
        if isinstance(history, str) or len(held) >= MAX_HELD_STEPS:
            return None
        start, steps = history
        if (start.manager_id, start.task_id) != task:  # the manager is at another task now
            return None
        try:
            mirror = ServoMirror(start)
            for msg in (*steps, *held):
                if msg.step >= mirror.steps:  # (the held steps begin within the history)
                    mirror.step(msg)
        except Exception:  # a step missed between the history and those held, a bad config
            return None
        return mirror

    def estimate(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The estimated goal in the robot frame (odometry plus D xi) and its covariance (mm)."""
        if self.tcp_mm is None or not self.mirrors:
            return None
        remaining = list(self.mirrors.values())[-1].remaining()
        if remaining is None:
            return None
        return np.asarray(self.tcp_mm) + remaining[0], remaining[1]

    def _tf(self, now_ns: int, watched: Callable[[str], bool]) -> list[Emit]:
        if not watched(TF) or self.truth is None:
            return []
        points = {"tool": self.truth.tcp_mm, "target": self.truth.target_mm, "goal": self.truth.goal_mm}
        if (est := self.estimate()) is not None:
            points["estimated_goal"] = tuple(est[0])
        return [Emit(TF, scene.transforms(now_ns, points))]

    def _scene(self, now_ns: int, watched: Callable[[str], bool]) -> list[Emit]:
        if not watched(SCENE):
            return []
        return [Emit(SCENE, scene.scene(now_ns, self.truth, self.estimate()))]

    @staticmethod
    def _event_log(e: Event, manager: str, now_ns: int) -> Log:
        level = LogLevel.Warning if e.kind in WARNING_KINDS else LogLevel.Info
        unit = f" {e.unit_id}" if e.unit_id else ""
        code = f" [{e.code}]" if e.code else ""
        return _log(now_ns, level, manager, f"iteration {e.iteration}: {e.kind}{unit}{code}: {e.detail}")

    @staticmethod
    def _control_log(msg: QueryLog, asker: str, now_ns: int) -> Log:
        acks = [a for r in msg.replies if r.ok and (a := _payload_message(r.payload, TaskControlAck))]
        if not acks:
            return _log(now_ns, LogLevel.Warning, asker, f"task control: no manager answered on {msg.key}")
        a = acks[0]
        state = "paused" if a.paused else "running"
        return _log(now_ns, LogLevel.Info, asker, f"task {a.task_id} of {a.manager_id} {state} at iteration "
                    f"{a.iteration}")

    @staticmethod
    def _fault_log(msg: QueryLog, asker: str, now_ns: int) -> Log:
        asked = _payload_message(msg.request, (CameraFault, SensorFault))
        what = "a fault" if asked is None else f"{asked.fault} {dict(asked.params)}"
        acks = [a for r in msg.replies if r.ok and (a := _payload_message(r.payload, FaultAck))]
        if not acks:
            return _log(now_ns, LogLevel.Warning, asker, f"fault: nobody took {what} on {msg.key}")
        lines = [f"fault: applied {a.fault} {a.params} at {a.target} ({a.level} level)" if a.applied
                 else f"fault: refused {a.fault} at {a.target} ({a.level} level): {a.code}: {a.reason}"
                 for a in acks]
        level = LogLevel.Info if all(a.applied for a in acks) else LogLevel.Warning
        return _log(now_ns, level, asker, "; ".join(lines))
