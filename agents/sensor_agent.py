"""The sensor-unit process: one camera's tracker, its Contract Net side and its measurements.

Frames arrive as feature frames (kinematic sim) or images from the unit's frame source (the
rendered sim's over Zenoh, or a camera, stream or file through OpenCV: `agents.sources`), tracked
here on a worker thread; a source that stalls, does not open or ends is the unit's fault, said in
its bids and measurement replies. The unit answers calls for proposals, awards and measurement
requests for its contract.
"""

from __future__ import annotations

import base64
import threading
import time
from dataclasses import replace

import cv2
import numpy as np
import zenoh
from pydantic import ValidationError

from agents.contract_net.common import Refusal
from agents.contract_net.responder import Ability, ContractSide
from agents.io.bounded import DropOldest, worth_logging
from agents.io.runtime import AgentIO, Request
from agents.io.zenoh_session import NetworkConfig, open_session
from agents.sources.choose import make_source
from agents.sources.frame import Frame, FrameSource
from agents.sources.health import STALL_S
from agents.sources.sight import sight
from agents.vision.frames import (
    FROZEN_INPUT,
    NO_FRAME,
    TOOL_LOST,
    TOOL_UNKNOWN,
    FrameBuffer,
    Measurement,
    Seen,
    Unmeasured,
    frozen,
    measure,
    stated_noise_px,
)
from agents.vision.target_select import Found, Named, Patch, cut_patch, find_from_patch
from agents.vision.tracking import ImageInputError, PositionNoise, Track
from agents.vision.view_tracker import view_tracker
from netfusion.estimators import NetfusionFilterConfig
from netfusion.view_model import ViewModel, ViewPrior, ViewStep
from protocol import (
    AcceptProposal,
    CallForProposals,
    Cancel,
    FaultAck,
    FaultCode,
    FaultError,
    FaultLevel,
    FeatureFrame,
    Inform,
    MeasureRequest,
    RejectProposal,
    SensorFault,
    TargetFound,
    TargetNaming,
    TargetSearch,
    TargetTemplate,
    UnitDescription,
    ViewShare,
)
from protocol.base import ProtocolError, Vec2
from protocol.contract_net import Failure, FailureCode
from protocol.faults import effective
from sim.feature_faults import FeatureFault, apply_fault
from sim.scenario import CameraSpec, MarkerSpec, TrackingSpec

MIN_NOISE_SAMPLES = 10  # frames before the unit reports its noise (the fusion's R follows it)
RECENT = 10  # frames that judge whether the unit sees tool and target now
MAX_JOBS = 32  # queued measurement requests; a manager asks one per contract at a time
TARGET_FRAME_WAIT_S = 2.0  # for a first frame to cut a template from or search in
JUDGE_S = 0.25  # a silent source is judged again this often, so bids follow its health


class SensorAgent:
    """Moves messages between Zenoh and one camera's frames, tracker and contract state."""

    def __init__(self, io: AgentIO, spec: CameraSpec, tracking: TrackingSpec | None = None,
                 source: str | None = None, stall_s: float | None = None,
                 markers: MarkerSpec | None = None, named_target: bool = False) -> None:
        """`tracking` None: the unit gets feature frames; else it tracks in images from `source`
        (a URL, device, file or 'zenoh'; None: the camera spec's, by default the sim's frames), by
        the `markers` where `tracking` says so. `named_target`: the target is named in one view
        only; this unit does not track it, it takes the pixel the manager names to it or the one
        it finds along the epipolar line when asked (`on_target`)."""
        self.io, self.spec, self.tracking, self.markers = io, spec, tracking, markers
        self.source_text = source if source is not None else spec.source
        self.stall_s = STALL_S if stall_s is None else stall_s
        self.source: FrameSource | None = None
        self.source_fault: str | None = None  # the last source refusal logged
        self.stopping = threading.Event()
        self.side = ContractSide(unit_id=io.id, camera_id=spec.id)
        self.frames = FrameBuffer()
        self.noise = PositionNoise()
        self.fault = FeatureFault()
        self.rng = np.random.default_rng()
        self.lock = threading.Lock()
        self.jobs: DropOldest[tuple[Request, MeasureRequest]] = DropOldest(MAX_JOBS)
        self.worker = threading.Thread(target=self._work, name="measure", daemon=True)
        self.tracker = None if tracking is None else view_tracker(
            tracking, markers, track_target=not named_target)
        self.bad_frames = 0
        self.world_id: str | None = None  # of the last frame: a new one means a reset scene
        self.resets = 0
        self.imager = threading.Thread(target=self._track_images, name="track", daemon=True)
        self.named_target = named_target
        self.target_fixed: tuple[float, float] | None = None  # named, or found; None: not yet
        self.target_score = 1.0  # the template's match where found (1: named here)
        self.last_image: np.ndarray | None = None  # the newest frame's pixels, for templates
        # Decentralised fusion: (task, this view's own model).
        self.view_model: tuple[str, ViewModel] | None = None

    def start(self) -> None:
        k, uid = self.io.keys, self.io.id
        if self.tracker is None:
            self.io.subscribe(k.cam_features(self.spec.id), FeatureFrame, self.on_features)
        else:
            self.source = make_source(self.source_text, session=self.io.session,
                                      frame_key=k.cam_frame(self.spec.id), camera_id=self.spec.id,
                                      stall_s=self.stall_s, admit=self.io.admit)
            self.io.log.info("frames from %s", self.source.where)
            self.source.start()
            self.imager.start()
        self.io.declare(
            self.io.session.liveliness().declare_subscriber(k.alive_role("manager"), self.on_manager)
        )
        # A fault put on the key is applied and logged; one asked (`inject`) is answered.
        self.io.subscribe(k.sensor_fault(uid), SensorFault, self.on_fault)
        self.io.serve(k.sensor_fault(uid), SensorFault, lambda request, f: self.on_fault(f, request))
        self.io.serve(k.sensor_cfp(uid), CallForProposals, self.on_cfp)
        self.io.serve(k.sensor_contract(uid), (AcceptProposal, RejectProposal, Cancel), self.on_contract)
        self.io.serve(k.sensor_measure(uid), MeasureRequest, self.on_measure)
        self.io.serve(k.sensor_describe(uid), None, self.on_describe)
        if self.named_target:
            self.io.serve(k.sensor_target(uid), (TargetNaming, TargetSearch), self.on_target)
        self.worker.start()
        self.io.declare(self.io.session.liveliness().declare_token(k.alive("sensor", uid)))

    def stop(self) -> None:
        self.jobs.close()
        self.stopping.set()
        self.worker.join(timeout=2.0)
        if self.imager.is_alive():
            self.imager.join(timeout=2.0)
        if self.source is not None:
            self.source.close()

    def on_manager(self, sample: zenoh.Sample) -> None:
        """A manager's liveliness is gone: a contract with it is void."""
        if sample.kind != zenoh.SampleKind.DELETE:
            return
        try:
            _, manager_id = self.io.keys.parse_alive(str(sample.key_expr))
        except ProtocolError:
            return
        with self.lock:
            self.side = self.side.on_manager_lost(manager_id)
        self.io.log.info("manager %s is gone", manager_id)

    # --- frames -------------------------------------------------------------------------------
    def _world(self, world_id: str) -> None:
        """A frame of another world than the last: the scene was reset, and what the unit
        tracked (the tool it found, the target's place, the frames and their noise) is of the
        old one. Called before the frame is tracked, on the thread that tracks."""
        if world_id == self.world_id:
            return
        if self.world_id is not None:
            self.resets += 1
            self.frames.clear()  # in place: a measurement waiting on it gets the new world's
            self.noise = PositionNoise()
            if self.tracking is not None:
                self.tracker = view_tracker(self.tracking, self.markers,
                                            track_target=not self.named_target)
            with self.lock:  # a named target is of the old scene: the next task names it anew
                self.target_fixed, self.target_score, self.last_image = None, 1.0, None
            self.io.log.info("world %s: tracking starts afresh", world_id)
        self.world_id = world_id

    def on_features(self, f: FeatureFrame) -> None:
        if f.camera_id != self.spec.id:
            self.io.log.warning("frame of camera %s on %s's key", f.camera_id, self.spec.id)
            return
        self._world(f.world_id)
        self.frames.add(Seen(f.frame_seq, f.capture_ns, f.tool_px, f.target_px))
        if f.target_px is not None:
            self.noise.add(Track(f.target_px, 1.0, "ok", ""))
        self._judge()

    def _track_images(self) -> None:
        assert self.source is not None
        while not self.stopping.is_set():
            try:
                frame = self.source.next(JUDGE_S)
                if frame is None:
                    self._judge()  # no frame: the source's health may have changed
                else:
                    self._track(frame)
            except (ProtocolError, ImageInputError) as e:
                self.bad_frames += 1
                self.io.log.warning("rejected frame: %s", getattr(e, "reason", e))
            except Exception:
                self.io.log.exception("tracking failed")

    def _track(self, frame: Frame) -> None:
        assert self.tracker is not None and self.tracking is not None
        if frame.world_id is not None:  # a camera cannot tell a reset scene
            self._world(frame.world_id)
        if frame.image.shape[:2] != (self.spec.height, self.spec.width):
            raise ProtocolError(f"a {frame.image.shape[1]}x{frame.image.shape[0]} frame from "
                                f"{self.source_where}, the camera is {self.spec.width}x{self.spec.height}")
        seen, target = sight(self.tracker, frame)
        if self.named_target:
            # Not this tracker's to find: the named or found pixel is the target, a still one.
            with self.lock:
                self.last_image, fixed = frame.image, self.target_fixed
            seen = replace(seen, target_px=fixed, target_noise_px=None, target_bias_px=None)
            target = Track(fixed, 1.0, "ok", "") if fixed is not None else None
        self.frames.add(seen)
        if target is not None:
            self.noise.add(target)
        self._judge()

    def _judge(self) -> None:
        """What the camera can do now, from its recent frames: the basis of bids."""
        recent = self.frames.recent(RECENT)
        targets = sum(s.target_px is not None for s in recent)
        ok = bool(recent) and not frozen(recent)
        # A target named in one view is named or searched for later: until then the unit
        # serves by its tool alone (the survey's measurements).
        awaiting = self._awaiting_target()
        if self.tracker is not None and not self.tracker.tool_known:
            # Not found yet but findable from its motion: offer to serve, at half the quality.
            tools = len(recent) if ok else 0
            quality = 0.5 * (1.0 if awaiting else targets / max(len(recent), 1))
        else:
            tools = sum(s.tool_px is not None for s in recent)
            # Ranked by how much of the tool is seen where both are (a partly hidden ball's
            # point is noisier), not only by how often.
            quality = sum(s.tool_quality for s in recent if s.tool_px is not None
                          and (awaiting or s.target_px is not None)) / max(len(recent), 1)
        if self.named_target and not awaiting:
            quality *= self.target_score  # a found target is as good as its template's match
        source = None if self.source is None else self.source.refusal(time.monotonic())
        self._say_source(source)
        with self.lock:
            self.side = self.side.with_ability(
                Ability(
                    sees_tool=tools > len(recent) // 2,
                    sees_target=targets > len(recent) // 2,
                    tracking_ok=ok,
                    quality=quality,
                    noise_px=self._noise_px(),
                    source=source,
                )
            )

    def _with_target(self, frames: list[Seen]) -> list[Seen]:
        """Frames with a target named or found since they were tracked given it: it stands
        still, and the frames of the search itself must not count as lost targets."""
        with self.lock:
            fixed = self.target_fixed if self.named_target else None
        return frames if fixed is None else [replace(f, target_px=fixed) for f in frames]

    def _awaiting_target(self) -> bool:
        """A unit of a target named in one view that has not been given it yet."""
        with self.lock:
            return self.named_target and self.target_fixed is None

    @property
    def source_where(self) -> str:
        return "features" if self.source is None else self.source.where

    def _say_source(self, refusal: Refusal | None) -> None:
        """Log the source's health when it changes (the bids and replies carry it anyway)."""
        code = None if refusal is None else str(refusal.code)
        if code == self.source_fault:
            return
        if refusal is None:
            self.io.log.info("source %s serves again", self.source_where)
        else:
            self.io.log.warning("source fault %s: %s", refusal.code, refusal.reason)
        self.source_fault = code

    def _noise_px(self) -> float | None:
        """The target's observed noise, floored for images (sub-pixel trackers are not that good);
        None until enough frames were seen for the figure to mean something."""
        sigma = self.noise.noise_px if self.noise.count >= MIN_NOISE_SAMPLES else None
        if self.tracking is None or sigma is None:
            return sigma
        return max(sigma, self.tracking.min_noise_px)

    def on_fault(self, fault: SensorFault, request: Request | None = None) -> None:
        """Apply a fault to this unit's measurements, checked against the registry; a fault
        asked as a query is answered with a FaultAck (applied, or refused with its code)."""
        applied: dict[str, float] = {}
        try:
            if fault.unit_id != self.io.id:
                raise FaultError(FaultCode.WRONG_TARGET, f"unit {fault.unit_id} is not this unit")
            made = FeatureFault(fault.fault, dict(fault.params), FaultLevel.UNIT,
                                (self.spec.width, self.spec.height))
            with self.lock:
                self.fault = made
            code, reason, applied = FaultCode.APPLIED, "", effective(made.settings)
            self.io.log.info("measurement fault %s %s", fault.fault, applied)
        except FaultError as e:
            code, reason = e.code, e.reason
            self.io.log.warning("refused sensor fault %s: %s", fault.fault, reason)
        if request is not None:
            self.io.reply(request, FaultAck, target=self.io.id, fault=fault.fault, level=FaultLevel.UNIT,
                          code=code, params=applied, reason=reason)
            request.close()

    # --- Contract Net -----------------------------------------------------------------------
    def on_describe(self, request: Request, _: None) -> None:
        with self.lock:
            side = self.side
        a = side.ability
        self.io.reply(
            request,
            UnitDescription,
            unit_id=self.io.id,
            camera_id=self.spec.id,
            width=self.spec.width,
            height=self.spec.height,
            sees_tool=a.sees_tool,
            sees_target=a.sees_target,
            noise_px=a.noise_px,
            quality=a.quality,
            state=side.state,
            contract_id=side.contract.contract_id if side.contract else None,
            rejected_messages=self.io.rejected,
        )

    def on_cfp(self, request: Request, cfp: CallForProposals) -> None:
        with self.lock:
            self.side, reply = self.side.on_cfp(cfp, time.time_ns())
        request.answer(reply)

    def on_contract(self, request: Request, msg: AcceptProposal | RejectProposal | Cancel) -> None:
        with self.lock:
            self.side, agree = self.side.on_request(msg, time.time_ns())
        request.answer(agree)

    def on_measure(self, request: Request, msg: MeasureRequest) -> None:
        with self.lock:
            self.side, failure = self.side.screen_measure(msg, time.time_ns())
        if failure is not None:
            request.answer(failure)
            return
        # Waiting for a frame must not block Zenoh's thread. A flood of requests costs the
        # oldest one, finished at once so its asker need not wait out its timeout.
        dropped = self.jobs.put((request, msg))
        if dropped is not None:
            dropped[0].close()
            if worth_logging(self.jobs.dropped):
                self.io.log.warning("measurement queue full: %d oldest dropped", self.jobs.dropped)

    def _work(self) -> None:
        while (job := self.jobs.get()) is not None:
            request, msg = job
            try:
                self._answer(request, msg)
            except Exception:
                self.io.log.exception("measurement failed")
            finally:
                request.close()

    def _answer(self, query: Request, request: MeasureRequest) -> None:
        wait_s = 0.8 * request.timeout_ms / 1000.0
        frames = self._with_target(self.frames.wait_newer(request.newer_than_ns, request.frames, wait_s))
        # Before the target is named or found, the tool alone (the manager's survey learns the
        # views' pinhole fits from it).
        result: Measurement | Unmeasured = measure(frames, want=request.frames,
                                                   needs_target=not self._awaiting_target())
        if frames and self.tracker is not None and not self.tracker.tool_known:
            result = TOOL_UNKNOWN
        if isinstance(result, Measurement) and frozen(self.frames.recent(RECENT)):
            result = FROZEN_INPUT
        source = None if self.source is None else self.source.refusal(time.monotonic())
        if result is NO_FRAME and source is not None:  # no frame came: say why
            result = Unmeasured(source.as_failure, source.reason)
        elif result is NO_FRAME:  # none came: what the unit saw last is the answer
            with self.lock:
                short = self.side.sight_shortfall()
            if short is not None:
                result = Unmeasured(short.as_failure, short.reason)
        if isinstance(result, Unmeasured):
            if result.code is FailureCode.FROZEN:  # the unit gives its contract up
                with self.lock:
                    self.side, failure = self.side.report_failure(result.code, result.reason, time.time_ns())
                if failure is not None:
                    query.answer(failure)
                    return
            self._fail(query, request, result, max((f.capture_ns for f in frames), default=None))
            return
        with self.lock:
            faulty = apply_fault(self.fault, _arr(result.tool_px), _arr(result.target_px), self.rng)
        if faulty is None:
            return  # a dead unit does not answer: the manager sees no reply
        tool, target = faulty
        if tool is None:
            self._fail(query, request, TOOL_LOST, result.capture_ns)
            return
        # A still object's tracker bias repeats in every frame: only the frame noise averages.
        floor = 0.0 if self.tracking is None else self.tracking.min_noise_px
        sigma = stated_noise_px(result, self._noise_px(), floor)
        tool_px = (float(tool[0]), float(tool[1]))
        target_px = None if target is None else (float(target[0]), float(target[1]))
        share = None
        if request.share is not None and target_px is not None:
            share = self._share(request, tool_px, target_px, sigma)
        self.io.reply(
            query,
            Inform,
            contract_id=request.contract_id,
            unit_id=self.io.id,
            camera_id=self.spec.id,
            frame_seq=result.frame_seq,
            capture_ns=result.capture_ns,
            tool_px=tool_px,
            target_px=target_px,
            noise_px=sigma,
            quality=self.side.ability.quality,
            frames_used=result.frames_used,
            share=share,
        )

    def _share(self, request: MeasureRequest, tool_px: Vec2, target_px: Vec2,
               noise_px: float | None) -> ViewShare | None:
        """Decentralised fusion: step this unit's own view model as the manager's servo steps
        its view, and answer with its share of the update at the prior sent (None: the
        estimator has no per-view shares). Only the measuring thread calls it."""
        ask = request.share
        known = self.view_model
        if known is None or known[0] != ask.task_id or ask.step < known[1].index:
            # A new task (or the same one begun again: its steps count from 0 again): a model
            # that knows nothing, in step with the servo's view only while that one knows
            # nothing either. A new contract in the same task (a standby's, or one awarded
            # again) continues the model: the steps it missed are made as unseen.
            self.view_model = None
            if ask.last_fused != -1 or ask.estimator is None:
                return None
            try:
                config = NetfusionFilterConfig.model_validate(ask.estimator)
            except ValidationError:
                return None
            known = (ask.task_id, ViewModel.empty(config))
        told = ViewStep(
            index=ask.step, last_fused=ask.last_fused, epoch=ask.epoch,
            moved_xi=None if ask.moved_xi is None else np.asarray(ask.moved_xi, dtype=float),
            test_move=ask.test_move, faulty=ask.faulty,
        )
        tool, target = np.asarray(tool_px, dtype=float), np.asarray(target_px, dtype=float)
        model = known[1].observe(told, tool, target, noise_px)
        self.view_model = (known[0], model)
        prior = ViewPrior(
            xi=np.asarray(ask.prior_xi, dtype=float), P=np.reshape(ask.prior_cov, (3, 3)),
            goal_offset_xi=np.asarray(ask.goal_offset_xi, dtype=float),
            offset_px=np.full(2, np.nan) if ask.offset_px is None else np.asarray(ask.offset_px, dtype=float),
            model_px2=ask.model_px2,
        )
        got = model.contribution(prior, tool, target)
        return ViewShare(info=tuple(map(float, np.ravel(got.info))), vector=tuple(map(float, got.vector)),
                         nis=got.nis)


    # --- a target named in one view -------------------------------------------------------
    def on_target(self, request: Request, msg: TargetNaming | TargetSearch) -> None:
        """The target named here (answered with its template), or to be found here (answered
        with where, or a Failure TARGET_NOT_FOUND); off Zenoh's thread, as a measurement."""
        threading.Thread(target=self._on_target, args=(request, msg), name="target",
                         daemon=True).start()

    def _on_target(self, request: Request, msg: TargetNaming | TargetSearch) -> None:
        try:
            # A task just reset its world: the unit's first frame of it may be on its way.
            self.frames.wait_newer(0, 1, TARGET_FRAME_WAIT_S)
            with self.lock:
                held = self.side.contract
                image = self.last_image
            if msg.unit_id != self.io.id or held is None or held.contract_id != msg.contract_id:
                self._refuse_target(request, msg, FailureCode.NOT_HELD,
                                    f"contract {msg.contract_id} is not held by {self.io.id}")
            elif image is None:
                self._refuse_target(request, msg, FailureCode.NO_FRAME, "no frame seen yet")
            elif isinstance(msg, TargetNaming):
                self._name(request, msg, image)
            else:
                self._search(request, msg, image)
        except Exception:
            self.io.log.exception("target request failed")
        finally:
            request.close()

    def _name(self, request: Request, msg: TargetNaming, image: np.ndarray) -> None:
        named = Named(self.spec.id, msg.pixel, msg.box)
        try:
            patch = cut_patch(image, named, msg.margin_px)
        except ValueError as e:
            self._refuse_target(request, msg, FailureCode.TARGET_NOT_FOUND, str(e))
            return
        ok, png = cv2.imencode(".png", np.clip(patch.image, 0, 255).astype(np.uint8))
        if not ok:
            raise RuntimeError("PNG encoding failed")
        with self.lock:
            self.target_fixed, self.target_score = (float(msg.pixel[0]), float(msg.pixel[1])), 1.0
        self.io.log.info("target named at (%.1f, %.1f)", *msg.pixel)
        h, w = patch.image.shape
        self.io.reply(request, TargetTemplate, unit_id=self.io.id, camera_id=self.spec.id,
                      pixel=msg.pixel, box=msg.box, origin=patch.origin, width=w, height=h,
                      png_b64=base64.b64encode(png.tobytes()).decode())

    def _search(self, request: Request, msg: TargetSearch, image: np.ndarray) -> None:
        t = msg.template
        grey = cv2.imdecode(np.frombuffer(t.png, np.uint8), cv2.IMREAD_GRAYSCALE)
        if grey is None or grey.shape != (t.height, t.width):
            self._refuse_target(request, msg, FailureCode.TARGET_NOT_FOUND,
                                "the template is no PNG of its stated size")
            return
        v = msg.volume
        found: Found = find_from_patch(
            Patch(grey.astype(np.float32), t.origin), Named(t.camera_id, t.pixel, t.box),
            np.reshape(msg.named_fit, (3, 4)), image, np.reshape(msg.own_fit, (3, 4)),
            (np.asarray(v.lo_mm), np.asarray(v.hi_mm)), v.normal)
        if not found.ok:
            self.io.log.warning("target named in %s not found: %s", t.camera_id, found.reason)
            self._refuse_target(request, msg, FailureCode.TARGET_NOT_FOUND, found.reason)
            return
        with self.lock:
            self.target_fixed, self.target_score = found.pixel, found.score
        self.io.log.info("target named in %s found at (%.2f, %.2f), score %.2f, %.2f px off "
                         "the epipolar line", t.camera_id, *found.pixel, found.score, found.line_px)
        self.io.reply(request, TargetFound, contract_id=msg.contract_id, unit_id=self.io.id,
                      camera_id=self.spec.id, pixel=found.pixel, score=float(np.clip(found.score, 0, 1)),
                      line_px=abs(found.line_px))

    def _refuse_target(self, request: Request, msg: TargetNaming | TargetSearch, code: FailureCode,
                       why: str) -> None:
        self.io.reply(request, Failure, contract_id=msg.contract_id, unit_id=self.io.id, code=code,
                      reason=why)

    def _fail(self, query: Request, request: MeasureRequest, why: Unmeasured,
              capture_ns: int | None = None) -> None:
        """Answer a measurement's failure; `capture_ns`: the newest frame judged, if one was."""
        self.io.reply(query, Failure, contract_id=request.contract_id, unit_id=self.io.id,
                      code=why.code, reason=why.reason, capture_ns=capture_ns)


def _arr(p: tuple[float, float] | None) -> np.ndarray | None:
    return None if p is None else np.asarray(p, dtype=float)


def run_sensor(
    spec: CameraSpec,
    net: NetworkConfig,
    stop: threading.Event,
    *,
    unit_id: str,
    tracking: TrackingSpec | None = None,
    source: str | None = None,
    stall_s: float | None = None,
    markers: MarkerSpec | None = None,
    named_target: bool = False,
) -> int:
    """Serve one camera until `stop` is set; with `tracking` the unit tracks in images from
    `source` (None: the camera spec's)."""
    with open_session(net) as session:
        io = AgentIO(session, net.keys, "sensor", unit_id)
        agent = SensorAgent(io, spec, tracking, source, stall_s, markers, named_target)
        agent.start()
        try:
            stop.wait()
        finally:
            agent.stop()
            io.close()
    return 0
