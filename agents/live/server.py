"""The live view's shell: a foxglove-sdk WebSocket server fed by the cell's Zenoh traffic.

Zenoh callbacks only queue what arrives (frames in latest-only slots per camera, everything
else in one bounded queue that drops its oldest): a slow viewer costs the viewer, never the
cell. One worker thread decodes and encodes, and only for watched channels; a task's history,
asked for when the view joins it late, is asked on a thread of its own and handed back to the
worker, which never waits on the network. Camera frames are
not even subscribed to while nobody watches that camera. The server's own per-client send
buffer (`message_backlog_size`) is bounded too: when a client stops reading, its oldest
messages are dropped and the server says so, which is counted.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import foxglove
import zenoh
from foxglove.channels import (
    CompressedImageChannel,
    FrameTransformsChannel,
    ImageAnnotationsChannel,
    LogChannel,
    SceneUpdateChannel,
)

from agents.io.bounded import DropOldest
from agents.io.runtime import AgentIO
from agents.live import services
from agents.live.access import Listening
from agents.live.bridge import MAX_AWAITED, Emit, LiveModel
from agents.live.interest import (
    ANNOTATIONS,
    BRIDGE,
    CONTRACTS,
    EVENTS,
    FILTER,
    IMAGE,
    SCENE,
    TF,
    Interest,
    camera_topic,
)
from netfusion.errors import ConfigError
from protocol import Keys, Stamper, TaskControlAck

QUEUE = 1024
"""Messages (not frames) waiting for the worker at most; the oldest go first."""
BACKLOG = 256
"""Messages the server buffers per client at most (the SDK's default is 1024)."""
STATS_PERIOD_S = 1.0
_OUTBOX_LOGGER = "foxglove.websocket.connected_client.send_lossy"

_log = logging.getLogger("netfusion.live")


class _OutboxCounter(logging.Handler):
    """Counts the server's reports of a client's full send buffer."""

    def __init__(self, interest: Interest) -> None:
        super().__init__(logging.INFO)
        self.interest = interest

    def emit(self, record: logging.LogRecord) -> None:
        if "full" in record.getMessage():
            self.interest.outbox_full += 1


class _Listener(foxglove.ServerListener):
    def __init__(self, on_change: Callable[[str, bool], None]) -> None:
        self.on_change = on_change

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self.on_change(channel.topic, True)

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        self.on_change(channel.topic, False)


class _Slots:
    """The newest frame per key, not yet encoded; a newer one replaces it (counted)."""

    def __init__(self, interest: Interest) -> None:
        self.interest = interest
        self._pending: dict[str, tuple[str, bytes]] = {}
        self._lock = threading.Lock()

    def put(self, topic: str, key: str, payload: bytes) -> None:
        with self._lock:
            if key in self._pending:
                self.interest.drop(topic)
            self._pending[key] = (topic, payload)

    def drain(self) -> list[tuple[str, bytes]]:
        with self._lock:
            items = [(key, payload) for key, (_, payload) in self._pending.items()]
            self._pending.clear()
            return items


class LiveServer:
    """`with LiveServer(...) as live:` serves until the block ends."""

    def __init__(self, session: zenoh.Session, keys: Keys, where: Listening, *, name: str = "netfusion",
                 viewer_id: str = "view", cameras: tuple[str, ...] = (), window_px: int | None = None,
                 backlog: int = BACKLOG) -> None:
        self.session, self.keys, self.where = session, keys, where
        self.viewer_id, self.name, self.backlog = viewer_id, name, backlog
        self.interest = Interest()
        self.model = LiveModel(keys, cameras=cameras, window_px=window_px)
        self.queue: DropOldest[tuple[str, bytes]] = DropOldest(QUEUE)
        self.slots = _Slots(self.interest)
        self.wake = threading.Event()
        self.stopping = threading.Event()
        self.channels: dict[str, Any] = {}
        self._frame_subs: dict[str, list[Any]] = {}
        self._subs: list[Any] = []
        self._lock = threading.Lock()
        self._stamper = Stamper(viewer_id)
        self._calls = threading.Lock()
        self._outbox = _OutboxCounter(self.interest)
        self.histories: DropOldest[tuple[tuple[str, str], Any]] = DropOldest(MAX_AWAITED)
        self._history_io = AgentIO(session, keys, "view", viewer_id)  # declares nothing
        self._asking = threading.Lock()

    # --- lifecycle ---------------------------------------------------------------------------
    def __enter__(self) -> LiveServer:
        out = logging.getLogger(_OUTBOX_LOGGER)
        out.addHandler(self._outbox)
        out.setLevel(logging.INFO)
        self.context = foxglove.Context()
        for topic, make in ((TF, FrameTransformsChannel), (SCENE, SceneUpdateChannel), (EVENTS, LogChannel)):
            self.channels[topic] = make(topic, context=self.context)
        for topic in (FILTER, CONTRACTS, BRIDGE):
            self.channels[topic] = foxglove.Channel(topic, schema={"type": "object"}, context=self.context)
        for cam in self.model.cameras:
            self._camera_channels(cam)
        tls = {} if self.where.cert is None else {
            "tls_cert": self.where.cert.read_bytes(), "tls_key": self.where.key.read_bytes()}
        try:
            self.server = foxglove.start_server(
                name=self.name, host=self.where.host, port=self.where.port, context=self.context,
                capabilities=[foxglove.Capability.Services], supported_encodings=["json"],
                server_listener=_Listener(self._on_interest), services=self._services(),
                message_backlog_size=self.backlog, **tls)
        except RuntimeError as e:  # the SDK's FoxgloveError: a port in use, a bad certificate
            raise ConfigError(f"cannot serve on {self.where.url}: {e}") from None
        k = self.keys
        for key in (f"{k.root}/manager/**", k.sim_truth(), k.log_all()):
            self._subs.append(self.session.declare_subscriber(key, self._on_sample))
        # Presence, declared last: whoever sees it knows the view is subscribed.
        self._subs.append(self.session.liveliness().declare_token(k.alive("view", self.viewer_id)))
        self.worker = threading.Thread(target=self._work, name="live-bridge", daemon=True)
        self.worker.start()
        return self

    @property
    def port(self) -> int:
        return int(self.server.port)

    def __exit__(self, *exc: object) -> None:
        self.stopping.set()
        self.wake.set()
        self.queue.close()
        if hasattr(self, "worker"):
            self.worker.join(5.0)
        for sub in self._subs + [s for subs in self._frame_subs.values() for s in subs]:
            try:
                sub.undeclare()
            except Exception:  # closing goes on whatever one subscriber says
                _log.debug("undeclare failed", exc_info=True)
        if hasattr(self, "server"):
            self.server.stop()
        logging.getLogger(_OUTBOX_LOGGER).removeHandler(self._outbox)

    # --- channels and interest ---------------------------------------------------------------
    def _camera_channels(self, cam: str) -> None:
        image, notes = camera_topic(cam, IMAGE), camera_topic(cam, ANNOTATIONS)
        if image not in self.channels:
            self.channels[image] = CompressedImageChannel(image, context=self.context)
            self.channels[notes] = ImageAnnotationsChannel(notes, context=self.context)

    def _on_interest(self, topic: str, subscribed: bool) -> None:
        n = self.interest.subscribe(topic) if subscribed else self.interest.unsubscribe(topic)
        cam = next((c for c in list(self.model.cameras) if camera_topic(c, IMAGE) == topic), None)
        if cam is None:
            return
        # Frames travel to the viewer only while somebody watches that camera.
        with self._lock:
            if n and cam not in self._frame_subs:
                self._frame_subs[cam] = [
                    self.session.declare_subscriber(key, self._on_frame(topic))
                    for key in (self.keys.cam_frame(cam), self.keys.cam_features(cam))]
            elif not n and cam in self._frame_subs:
                for sub in self._frame_subs.pop(cam):
                    sub.undeclare()

    # --- the Zenoh side: queue only ----------------------------------------------------------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        if self.queue.put((str(sample.key_expr), sample.payload.to_bytes())) is not None:
            self.interest.drop("queue")
        self.wake.set()

    def _on_frame(self, topic: str) -> Callable[[zenoh.Sample], None]:
        def on_frame(sample: zenoh.Sample) -> None:
            self.slots.put(topic, str(sample.key_expr), sample.payload.to_bytes())
            self.wake.set()

        return on_frame

    # --- the worker: decode, encode what is watched, send --------------------------------------
    def _work(self) -> None:
        next_stats = time.monotonic()
        while not self.stopping.is_set():
            self.wake.wait(STATS_PERIOD_S)
            self.wake.clear()
            for key, payload in self.slots.drain() + self.queue.drain():
                self._take(key, payload)
            for task, history in self.histories.drain():
                self._send(self.model.caught_up(task, history, self._watched, time.time_ns()))
            for task in self.model.wanted:
                threading.Thread(target=self._ask_history, args=(task,), name="live-history",
                                 daemon=True).start()
            self.model.wanted.clear()
            if time.monotonic() >= next_stats:
                next_stats = time.monotonic() + STATS_PERIOD_S
                self._send([Emit(BRIDGE, self.interest.stats())] if self.interest.watched(BRIDGE) else [])

    def _watched(self, topic: str) -> bool:
        seen = self.interest.watched(topic)
        if not seen:
            self.interest.count(topic, False)
        return seen

    def _ask_history(self, task: tuple[str, str]) -> None:
        """Ask a task's manager for the task so far (once per task the view joined late)."""
        from agents.history import ask_history

        try:
            with self._asking:  # one asker at a time: one stamper, gap-free sequence numbers
                history = ask_history(self._history_io, task[0])
        except Exception as e:  # a view that cannot catch up shows no filter for that task
            history = f"could not ask: {e}"
        if isinstance(history, str):
            _log.info("no filter for task %s of %s: %s", task[1], task[0], history)
        self.histories.put((task, history))
        self.wake.set()

    def _take(self, key: str, payload: bytes) -> None:
        known = len(self.model.cameras)
        try:
            emits = self.model.take(key, payload, self._watched, time.time_ns())
        except Exception:  # one sample the bridge cannot show must not end the view
            _log.exception("could not bridge a sample on %s", key)
            return
        for cam in self.model.cameras[known:]:
            self._camera_channels(cam)
        self._send(emits)

    def _send(self, emits: list[Emit]) -> None:
        for e in emits:
            channel = self.channels.get(e.topic)
            if channel is None:
                continue
            self.interest.count(e.topic, True)
            channel.log(e.message, **({} if e.log_time_ns is None else {"log_time": e.log_time_ns}))

    # --- services ------------------------------------------------------------------------------
    def _services(self) -> list[foxglove.Service]:
        from agents.cli.inject import ask_fault

        def ask(key: str, msg: Any, wait_s: float):
            return ask_fault(self.session, self.keys, self.viewer_id, key, msg, wait_s)

        def handler(clear: bool) -> Callable[[Any], bytes]:
            def handle(request: Any) -> bytes:
                with self._calls:  # one call at a time: one stamper, gap-free sequence numbers
                    return services.call(request.payload, clear=clear, keys=self.keys,
                                         stamper=self._stamper, ask=ask)

            return handle

        def ask_control(key: str, msg: Any, wait_s: float):
            from agents.io.runtime import AgentIO

            io = AgentIO(self.session, self.keys, "view", self.viewer_id)
            try:
                return io.ask(key, msg, TaskControlAck, timeout_s=wait_s, topic="control")
            finally:
                io.close()

        def controller(action: str) -> Callable[[Any], bytes]:
            def handle(request: Any) -> bytes:
                with self._calls:
                    return services.control(request.payload, action=action, keys=self.keys,
                                            stamper=self._stamper, ask=ask_control)

            return handle

        def schema(name: str, request: dict[str, Any]) -> foxglove.ServiceSchema:
            def message(title: str, body: dict[str, Any]) -> foxglove.MessageSchema:
                return foxglove.MessageSchema(encoding="json", schema=foxglove.Schema(
                    name=title, encoding="jsonschema", data=json.dumps(body).encode()))

            return foxglove.ServiceSchema(name=name, request=message(f"{name}Request", request),
                                          response=message(f"{name}Response", services.RESPONSE))

        return [
            foxglove.Service(name=services.INJECT, schema=schema("netfusion.Inject", services.INJECT_REQUEST),
                             handler=handler(False)),
            foxglove.Service(name=services.CLEAR, schema=schema("netfusion.Clear", services.CLEAR_REQUEST),
                             handler=handler(True)),
            *[foxglove.Service(name=name, handler=controller(action),
                               schema=schema(f"netfusion.{action.title()}", services.CONTROL_REQUEST))
              for name, action in ((services.PAUSE, "pause"), (services.RESUME, "resume"))],
        ]
