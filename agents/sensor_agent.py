"""The sensor-unit process: one camera's tracker, its Contract Net side and its measurements.

Frames arrive as feature frames (kinematic sim) or images (rendered sim, tracked here); the
unit answers calls for proposals, awards and measurement requests for its contract.
"""

from __future__ import annotations

import queue
import threading
import time

import numpy as np

from agents.cnp_responder import Ability, ContractSide
from agents.frames import FrameBuffer, Measurement, Seen, frozen, measure
from agents.runtime import AgentIO, Request
from agents.tracking import PositionNoise, Track
from agents.zenoh_session import NetworkConfig, open_session
from netfusion.scenario import CameraSpec
from protocol import (
    AcceptProposal,
    CallForProposals,
    Cancel,
    FeatureFrame,
    Inform,
    MeasureRequest,
    RejectProposal,
    SensorFault,
    UnitDescription,
)
from protocol.contract_net import Failure
from sim.feature_faults import FEATURE_FAULTS, FeatureFault, apply_fault

RECENT = 10  # frames that judge whether the unit sees tool and target now


class SensorAgent:
    """Moves messages between Zenoh and one camera's frames, tracker and contract state."""

    def __init__(self, io: AgentIO, spec: CameraSpec) -> None:
        self.io, self.spec = io, spec
        self.side = ContractSide(unit_id=io.id, camera_id=spec.id)
        self.frames = FrameBuffer()
        self.noise = PositionNoise()
        self.fault = FeatureFault()
        self.rng = np.random.default_rng()
        self.lock = threading.Lock()
        self.jobs: queue.Queue[tuple[Request, MeasureRequest] | None] = queue.Queue()
        self.worker = threading.Thread(target=self._work, name="measure", daemon=True)

    def start(self) -> None:
        k, uid = self.io.keys, self.io.id
        self.io.subscribe(k.cam_features(self.spec.id), FeatureFrame, self.on_features)
        self.io.subscribe(k.sensor_fault(uid), SensorFault, self.on_fault)
        self.io.serve(k.sensor_cfp(uid), CallForProposals, self.on_cfp)
        self.io.serve(k.sensor_contract(uid), (AcceptProposal, RejectProposal, Cancel), self.on_contract)
        self.io.serve(k.sensor_measure(uid), MeasureRequest, self.on_measure)
        self.io.serve(k.sensor_describe(uid), None, self.on_describe)
        self.worker.start()
        self.io.declare(self.io.session.liveliness().declare_token(k.alive("sensor", uid)))

    def stop(self) -> None:
        self.jobs.put(None)
        self.worker.join(timeout=2.0)

    # --- frames -------------------------------------------------------------------------------
    def on_features(self, f: FeatureFrame) -> None:
        if f.camera_id != self.spec.id:
            self.io.log.warning("frame of camera %s on %s's key", f.camera_id, self.spec.id)
            return
        self.frames.add(Seen(f.frame_seq, f.capture_ns, f.tool_px, f.target_px))
        if f.target_px is not None:
            self.noise.add(Track(f.target_px, 1.0, "ok", ""))
        self._judge()

    def _judge(self) -> None:
        """What the camera can do now, from its recent frames: the basis of bids."""
        recent = self.frames.recent(RECENT)
        tools = sum(s.tool_px is not None for s in recent)
        targets = sum(s.target_px is not None for s in recent)
        ok = bool(recent) and not frozen(recent)
        quality = min(tools, targets) / max(len(recent), 1)
        with self.lock:
            self.side = self.side.with_ability(
                Ability(
                    sees_tool=tools > len(recent) // 2,
                    sees_target=targets > len(recent) // 2,
                    tracking_ok=ok,
                    quality=quality,
                    noise_px=self.noise.noise_px,
                )
            )

    def on_fault(self, fault: SensorFault) -> None:
        kind = str(fault.fault)
        if kind not in FEATURE_FAULTS:
            self.io.log.warning("ignored sensor fault %s", kind)
            return
        with self.lock:
            self.fault = FeatureFault(kind=kind, params=dict(fault.params))
        self.io.log.info("measurement fault %s %s", kind, dict(fault.params))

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
        self.jobs.put((request, msg))  # waiting for a frame must not block Zenoh's thread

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
        frames = self.frames.wait_newer(request.newer_than_ns, request.frames, wait_s)
        result: Measurement | str = measure(frames, want=request.frames, needs_target=True)
        if isinstance(result, Measurement) and frozen(self.frames.recent(RECENT)):
            result = "frozen input: identical frames"
        if isinstance(result, str):
            if result.startswith("frozen"):
                with self.lock:
                    self.side, failure = self.side.report_failure(result, time.time_ns())
                if failure is not None:
                    query.answer(failure)
                    return
            self.io.reply(query, Failure, contract_id=request.contract_id, unit_id=self.io.id, reason=result)
            return
        with self.lock:
            faulty = apply_fault(self.fault, _arr(result.tool_px), _arr(result.target_px), self.rng)
        if faulty is None:
            return  # a dead unit does not answer: the manager sees no reply
        tool, target = faulty
        if tool is None:
            self.io.reply(
                query,
                Failure,
                contract_id=request.contract_id,
                unit_id=self.io.id,
                reason="lost track of the tool",
            )
            return
        sigma = self.noise.noise_px
        self.io.reply(
            query,
            Inform,
            contract_id=request.contract_id,
            unit_id=self.io.id,
            camera_id=self.spec.id,
            frame_seq=result.frame_seq,
            capture_ns=result.capture_ns,
            tool_px=(float(tool[0]), float(tool[1])),
            target_px=None if target is None else (float(target[0]), float(target[1])),
            noise_px=None if sigma is None else sigma / result.frames_used**0.5,
            quality=self.side.ability.quality,
            frames_used=result.frames_used,
        )


def _arr(p: tuple[float, float] | None) -> np.ndarray | None:
    return None if p is None else np.asarray(p, dtype=float)


def run_sensor(spec: CameraSpec, net: NetworkConfig, stop: threading.Event, *, unit_id: str) -> int:
    with open_session(net) as session:
        io = AgentIO(session, net.keys, "sensor", unit_id)
        agent = SensorAgent(io, spec)
        agent.start()
        try:
            stop.wait()
        finally:
            agent.stop()
            io.close()
    return 0
