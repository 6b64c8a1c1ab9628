"""The sim process: owns the world, publishes camera frames, executes robot moves, takes faults.

The world is the scenario's backend, held through the one contract `sim.contract.World`:
kinematic (feature frames) or PyBullet (rendered images, encoded, on `cam/<id>/frame`). Ground
truth goes on its own key (`sim/truth`), for evaluation and recording only.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from agents.io.bounded import DropOldest, worth_logging
from agents.io.clock import steady_ns
from agents.io.runtime import AgentIO, Request
from agents.io.zenoh_session import NetworkConfig, open_session
from agents.robot_guard import RobotGuard
from agents.sources.ip_cameras import ip_cameras
from protocol import (
    CameraFault,
    ExecutedMove,
    FaultAck,
    FaultCode,
    FaultError,
    FeatureFrame,
    InsertCode,
    InsertCommand,
    InsertResult,
    MoveCommand,
    MoveRefusal,
    MoveResult,
    ResetCommand,
    ResetRefusal,
    ResetResult,
    TakeOver,
    TakeOverResult,
    Truth,
)
from protocol.base import ProtocolError
from protocol.faults import effective, fault_params
from protocol.image_codec import encode_image_frame
from protocol.measurement import ImageFrame
from protocol.robot import MAX_TAKEN_OVER_MOVES
from sim.contract import EncodedFrame, Features, Observation, World
from sim.ledger import AnswerLedger, CommandTrail
from sim.scenario import Scenario, refusals
from sim.worlds import make_world

ANSWER_MIN_KEEP_S = 30.0
"""Executed moves' replies are kept at least this long (and twice the move deadline) for
retries of the same command: a manager retries only within its move deadline, so no retry
finds its move forgotten and runs it twice. The rate limit bounds how many that can be."""
MAX_JOBS = 64
"""Queued robot commands; one manager sends one at a time, so more is a flood."""
_SET_UP_FIELDS = ("robot.start_mm", "target.position_mm", "insert_depth_mm")
"""The scenario checks that judge a reset's set-up: the others are about cameras and servo."""


def reset_refusal(scenario: Scenario, cmd: ResetCommand) -> str:
    """Why the reset's start and target must not be set up ('' if they may): the checks a
    scenario with that start and target would fail when it is read (workspace box, the
    Puma's reach, room for the insertion), so a reset puts the robot only where a fresh cell
    could have started it (the message itself holds only finite numbers)."""
    robot, target = scenario.robot, scenario.target
    placed = scenario.model_copy(update={
        "robot": robot if cmd.start_mm is None else robot.model_copy(update={"start_mm": cmd.start_mm}),
        "target": target if cmd.target_mm is None else target.model_copy(
            update={"position_mm": cmd.target_mm}),
    })
    why = [f"{where}: {reason}" for where, reason in refusals(placed) if where in _SET_UP_FIELDS]
    return f"refused: {'; '.join(why)}" if why else ""


class SimAgent:
    """Moves messages between Zenoh and the world."""

    def __init__(self, io: AgentIO, world: World) -> None:
        self.io, self.world = io, world
        self.lock = threading.Lock()
        # Every world call runs on the thread that serves the world: a GL context (EGL) renders
        # only on the thread it was made on, and a move must not block Zenoh's callbacks.
        self.jobs: DropOldest[tuple[Callable[[Request, Any], None], Request, Any]] = DropOldest(MAX_JOBS)
        self.frame_seq = dict.fromkeys(world.camera_ids, 0)
        self.corrections = 0
        # Executed commands' replies by command id, kept for the retries of the same command.
        self.answered: AnswerLedger[dict[str, Any]] = AnswerLedger(
            max(ANSWER_MIN_KEEP_S, 2 * world.scenario.contracts.move_timeout_ms / 1000))
        self.last_command = ""  # the last command the robot executed: ground truth names it
        # What this world executed, for a standby that takes a task over (TakeOver).
        self.trail: CommandTrail[ExecutedMove] = CommandTrail(MAX_TAKEN_OVER_MOVES)
        self.settled_ns = steady_ns()  # when the robot last stood still
        self.odometry_mm = world.truth().tool_mm  # where its last command left the TCP
        self.world_id = world.truth().world_id  # stamped on every frame: a new one is a reset
        self.on_picture: Callable[[EncodedFrame], None] | None = None
        """Also hands every rendered picture here (the views served as IP cameras)."""
        self.guard = RobotGuard()  # which manager the robot obeys
        self.guard_lock = threading.Lock()  # not `lock`: a render must not stall a callback
        self._script(0)

    def start(self) -> None:
        k = self.io.keys
        self.io.serve(k.robot_move(), MoveCommand, self._later(self.on_move))
        self.io.serve(k.robot_insert(), InsertCommand, self._later(self.on_insert))
        self.io.serve(k.robot_reset(), ResetCommand, self._later(self.on_reset))
        self.io.serve(k.robot_take_over(), TakeOver, self._later(self.on_take_over))
        # A fault put on the key is applied and logged; one asked (`inject`) is answered.
        self.io.subscribe(k.pattern("cam_fault"), CameraFault, self.on_fault)
        for cam in self.world.camera_ids:  # one queryable per camera: nobody answers for another
            self.io.serve(k.cam_fault(cam), CameraFault, lambda request, f: self.on_fault(f, request))
        self.io.declare(self.io.session.liveliness().declare_token(k.alive("sim", self.io.id)))
        self.io.declare(self.io.session.liveliness().declare_subscriber(
            k.alive_role("manager"), self._on_manager, history=True))

    def _on_manager(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(ProtocolError):
            _, manager = self.io.keys.parse_alive(str(sample.key_expr))
            with self.guard_lock:
                self.guard.presence(manager, sample.kind == zenoh.SampleKind.PUT)

    def _obeyed(self, query: Request, cmd: MoveCommand | InsertCommand | ResetCommand) -> bool:
        """Whether the robot takes `cmd` from its manager; a refusal is logged and answered (one
        of an older term with its command's result and code TERM: the sender stops)."""
        with self.guard_lock:
            why = self.guard.refusal(cmd)
        if why is None:
            return True
        self.io.log.warning("%s", why.reason)
        if not why.stale_term:
            query.query.reply_err(why.reason.encode())
            return False
        with self.lock:
            world_id, tcp_mm, settled_ns = self.world_id, self.odometry_mm, self.settled_ns
        if isinstance(cmd, MoveCommand):
            self.io.reply(query, MoveResult, command_id=cmd.command_id, accepted=False,
                          reason=why.reason, executed_mm=(0.0, 0.0, 0.0), tcp_mm=tcp_mm,
                          settled_ns=settled_ns, world_id=world_id, refusal=MoveRefusal.TERM)
        elif isinstance(cmd, ResetCommand):
            self.io.reply(query, ResetResult, command_id=cmd.command_id, accepted=False,
                          reason=why.reason, world_id=world_id, tcp_mm=tcp_mm,
                          settled_ns=settled_ns, refusal=ResetRefusal.TERM)
        else:
            self.io.reply(query, InsertResult, command_id=cmd.command_id, inserted=False,
                          reason=why.reason, depth_mm=0.0, tcp_mm=tcp_mm, code=InsertCode.REFUSED)
        return False

    def on_take_over(self, query: Request, claim: TakeOver) -> None:
        """A standby claims the task's next term: from now on older terms are refused, and it
        learns what the robot executed after the last servo step it heard of. Served on the
        world's thread, behind any move queued before it: the answer is final."""
        with self.guard_lock:
            why = self.guard.refusal(claim)
            term = self.guard.term_of(claim.task_id)
        with self.lock:
            found, ran = self.trail.since(claim.since_command_id)
            world_id, settled_ns = self.world_id, self.settled_ns
        if why is not None:
            self.io.log.warning("%s", why.reason)
        else:
            self.io.log.info("task %s taken over by %s in term %d", claim.task_id, claim.manager_id, term)
        # A command that is no move (a reset, an insertion) cannot be told as one: not found.
        moves = tuple(m for m in ran if m is not None)
        self.io.reply(query, TakeOverResult, command_id=claim.command_id, accepted=why is None,
                      reason="" if why is None else why.reason,
                      # a claim refused is a term taken: older, or the same by another standby
                      refusal=None if why is None else MoveRefusal.TERM, world_id=world_id, term=term,
                      found=found and len(moves) == len(ran), moves=moves, settled_ns=settled_ns)

    def _later(self, handle: Callable[[Request, Any], None]) -> Callable[[Request, Any], None]:
        return lambda request, msg: self._queue((handle, request, msg))

    def _queue(self, job: tuple[Callable[[Request, Any], None], Request, Any]) -> None:
        """A flood costs the oldest command, finished at once (its asker may ask again)."""
        dropped = self.jobs.put(job)
        if dropped is not None:
            dropped[1].close()
            if worth_logging(self.jobs.dropped):
                self.io.log.warning("command queue full: %d oldest dropped", self.jobs.dropped)

    def serve_for(self, period_s: float) -> bool:
        """Run the queued commands for up to `period_s`; False when none came in that time."""
        if (job := self.jobs.get(timeout=period_s)) is None:
            return False
        handle, request, msg = job
        try:
            handle(request, msg)
        except Exception:
            self.io.log.exception("command failed")
        finally:
            request.close()
        return True

    def on_move(self, query: Request, cmd: MoveCommand) -> None:
        if not self._obeyed(query, cmd):
            return
        now = time.monotonic()
        self.answered.forget(now)
        kept = self.answered.get(cmd.command_id)
        if kept is not None:
            # A retry whose first reply was lost (a router restart): moves are relative, so
            # executing it again would move the robot twice. Answer what was done.
            self.io.reply(query, MoveResult, **kept)
            return
        with self.lock:
            ex = self.world.move(cmd.displacement_mm, now_s=now)
            world_id = self.world.truth().world_id
            settled_ns = steady_ns()
            if ex.accepted:
                self.last_command, self.settled_ns = cmd.command_id, settled_ns
                self.odometry_mm = ex.tcp_mm
                self.trail.add(cmd.command_id, ExecutedMove(
                    command_id=cmd.command_id, executed_mm=ex.executed_mm, settled_ns=settled_ns,
                    test_move=cmd.test_move, step=cmd.step))
                if not cmd.test_move:
                    self.corrections += 1
                    self._script(self.corrections)
        if not ex.accepted:
            self.io.log.warning("move %s %s", cmd.command_id, ex.reason)
        answer = dict(command_id=cmd.command_id, accepted=ex.accepted, reason=ex.reason,
                      executed_mm=ex.executed_mm, tcp_mm=ex.tcp_mm, settled_ns=settled_ns,
                      world_id=world_id, refusal=ex.refusal, retry_after_s=ex.retry_after_s)
        if ex.accepted:  # a refused move did nothing: sending it again is safe
            self.answered.keep(cmd.command_id, answer, time.monotonic())
        self.io.reply(query, MoveResult, **answer)
        query.close()  # the manager's move ends here, not after the frames below
        # Truth before frames: the frames lead to the measurements and the servo's verdict, so
        # an evaluator that takes the truth current at the verdict gets this move's.
        self.publish_truth()
        self.publish_frames()

    def _script(self, corrections: int) -> None:
        """Apply the scenario's scripted faults due after this many corrections."""
        for f in self.world.scenario.faults:
            if f.at_iteration == corrections:
                self.world.set_fault(f.camera, f.fault, dict(f.params))
                self.io.log.info("scripted fault %s on %s at %d", f.fault, f.camera, corrections)

    def on_insert(self, query: Request, cmd: InsertCommand) -> None:
        if not self._obeyed(query, cmd):
            return
        with self.lock:
            out = self.world.insert(depth_mm=cmd.depth_mm, max_force_n=cmd.max_force_n)
            self.last_command, self.settled_ns = cmd.command_id, steady_ns()
            self.odometry_mm = out.tcp_mm
            self.trail.add(cmd.command_id, None)
        self.io.log.info("insert %s: %s", cmd.command_id, out.reason)
        self.io.reply(
            query,
            InsertResult,
            command_id=cmd.command_id,
            inserted=out.inserted,
            reason=out.reason,
            depth_mm=out.depth_mm,
            tcp_mm=out.tcp_mm,
            code=out.code,
            peak_force_n=out.peak_force_n,
        )
        query.close()
        self.publish_truth()
        self.publish_frames()

    def on_reset(self, query: Request, cmd: ResetCommand) -> None:
        """A fresh world at the command's set-up, under a new world id, its cameras' faults
        cleared and the scenario's scripted ones due from correction 0; answered with the new
        world id. A set-up a fresh cell would refuse changes nothing (LIMITS)."""
        if not self._obeyed(query, cmd):
            return
        kept = self.answered.get(cmd.command_id)
        if kept is not None:  # a retry whose reply was lost: a second reset would be a new world
            self.io.reply(query, ResetResult, **kept)
            return
        reason = reset_refusal(self.world.scenario, cmd)
        refusal = ResetRefusal.LIMITS if reason else None
        with self.lock:
            if refusal is None:
                try:
                    self.world.reset(seed=cmd.seed, start_mm=cmd.start_mm, target_mm=cmd.target_mm)
                except ValueError as e:  # the world is fresh, at its previous set-up
                    refusal, reason = ResetRefusal.UNREACHABLE, f"refused: {e}"
                self._fresh_world(cmd.command_id)
            truth = self.world.truth()
            settled_ns = self.settled_ns = steady_ns()
            self.odometry_mm = truth.tool_mm
        self.io.log.info("reset %s: %s", cmd.command_id, reason or f"world {truth.world_id}")
        answer = dict(command_id=cmd.command_id, accepted=refusal is None, reason=reason,
                      world_id=truth.world_id, tcp_mm=truth.tool_mm, settled_ns=settled_ns,
                      refusal=refusal)
        self.answered.keep(cmd.command_id, answer, time.monotonic())
        # Frames before the answer: the units hear of the fresh world (and judge anew what they
        # see) before the manager that asked can call on them.
        self.publish_truth()
        self.publish_frames()
        self.io.reply(query, ResetResult, **answer)
        query.close()

    def _fresh_world(self, command_id: str) -> None:
        """The agent's side of a fresh world (under the lock): its id on the frames, the reset
        as the last command, no faults but the scripted ones from correction 0."""
        self.world_id = self.world.truth().world_id
        self.last_command = command_id
        self.trail.fresh_world(command_id)
        self.corrections = 0
        for cam in self.world.camera_ids:
            self.world.set_fault(cam, "clear", {})
        self._script(0)

    def on_fault(self, fault: CameraFault, request: Request | None = None) -> None:
        """Apply a camera fault, checked against the registry at this world's level; a fault
        asked as a query is answered with a FaultAck (applied, or refused with its code)."""
        level = self.world.fault_level
        kind, params, cam = fault.fault, dict(fault.params), fault.camera_id
        applied: dict[str, float] = {}
        try:
            wrong_key = request is not None and request.key != self.io.keys.cam_fault(cam)
            if cam not in self.world.camera_ids or wrong_key:
                raise FaultError(FaultCode.WRONG_TARGET, f"camera {cam} is not this key's camera")
            settings = fault_params(kind, params, level)
            with self.lock:
                self.world.set_fault(cam, kind, params)
            code, reason, applied = FaultCode.APPLIED, "", effective(settings)
            self.io.log.info("camera %s: fault %s %s", cam, kind, applied)
        except FaultError as e:
            code, reason = e.code, e.reason
            self.io.log.warning("refused fault %s for camera %s: %s", kind, cam, reason)
        if request is not None:
            self.io.reply(request, FaultAck, target=cam, fault=kind, level=level, code=code,
                          params=applied, reason=reason)
            request.close()

    def publish_frames(self) -> None:
        """What every camera sees now (the world is still meanwhile), published as it came:
        image features, or an encoded picture."""
        for cam in self.world.camera_ids:
            with self.lock:
                seen = self.world.observe(cam)
                capture_ns = steady_ns()
                seq = self.frame_seq[cam]
                self.frame_seq[cam] += 1
                world_id = self.world_id
            self._publish(seen, seq, capture_ns, world_id)

    def _publish(self, seen: Observation | None, seq: int, capture_ns: int, world_id: str) -> None:
        match seen:
            case Features():
                self.io.publish(self.io.keys.cam_features(seen.camera_id), FeatureFrame,
                                camera_id=seen.camera_id, frame_seq=seq, capture_ns=capture_ns,
                                width=seen.width, height=seen.height, tool_px=seen.tool_px,
                                target_px=seen.target_px, world_id=world_id)
            case EncodedFrame(data=bytes() as data):
                header = self.io.make(ImageFrame, camera_id=seen.camera_id, frame_seq=seq,
                                      capture_ns=capture_ns, width=seen.width,
                                      height=seen.height, encoding=seen.encoding,
                                      world_id=world_id)
                self.io.session.put(self.io.keys.cam_frame(seen.camera_id),
                                    encode_image_frame(header, data))
                if self.on_picture is not None:
                    self.on_picture(seen)
            case _:  # the camera delivered no frame
                pass

    def publish_truth(self) -> None:
        with self.lock:
            t = self.world.truth()
            command = self.last_command
        self.io.publish(
            self.io.keys.sim_truth(),
            Truth,
            tcp_mm=t.tool_mm,
            target_mm=t.target_mm,
            goal_mm=t.goal_mm,
            peg_inserted=t.peg_inserted,
            command_id=command,
            world_id=t.world_id,
        )


def run_sim(
    scenario: Scenario,
    net: NetworkConfig,
    stop: threading.Event,
    *,
    agent_id: str = "sim",
    frame_rate_hz: float = 20.0,
    http_port: int | None = None,
) -> int:
    """Serve the world until `stop` is set; a rendered world publishes at its idle rate between
    moves (every move publishes fresh frames once it has settled). With `http_port` (0: any
    free one) its views are also served as HTTP MJPEG streams on loopback."""
    world = make_world(scenario)
    rate = scenario.render.idle_rate_hz if scenario.backend == "pybullet" else frame_rate_hz
    try:
        with open_session(net) as session, ip_cameras(world, http_port) as pictures:
            io = AgentIO(session, net.keys, "sim", agent_id)
            agent = SimAgent(io, world)
            agent.on_picture = pictures
            agent.start()
            try:
                next_frame = time.monotonic()
                while not stop.is_set():
                    if agent.serve_for(max(0.0, next_frame - time.monotonic())):
                        next_frame = time.monotonic() + 1.0 / rate  # the move published frames
                        continue
                    agent.publish_truth()
                    agent.publish_frames()
                    next_frame = time.monotonic() + 1.0 / rate
            finally:
                io.close()
    finally:
        world.close()
    return 0
