"""A Foxglove WebSocket client (subprotocol foxglove.sdk.v1) for tests and benchmarks: it
subscribes, keeps what arrives per topic, calls services, and can stop reading (a stuck
viewer). Written against the protocol's published message layout, on `websockets`."""

from __future__ import annotations

import itertools
import json
import struct
import threading
from collections import defaultdict
from typing import Any

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA, SERVICE_RESPONSE = 0x01, 0x03
SERVICE_REQUEST = 0x02


class FoxgloveClient:
    """`with FoxgloveClient(url) as c:`; `c.received[topic]` holds (log_time_ns, payload)."""

    def __init__(self, url: str, *, keep: bool = True) -> None:
        self.url, self.keep = url, keep
        self.channels: dict[str, dict[str, Any]] = {}
        self.services: dict[str, dict[str, Any]] = {}
        self.received: dict[str, list[tuple[int, bytes]]] = defaultdict(list)
        self.counts: dict[str, int] = defaultdict(int)
        self.failures: list[dict[str, Any]] = []
        self._subs: dict[int, str] = {}  # the active subscriptions
        self._topic_of: dict[int, str] = {}  # every subscription ever: late messages still count
        self._ids = itertools.count(1)
        self._responses: dict[int, bytes] = {}
        self._changed = threading.Condition()
        self.reading = threading.Event()
        self.reading.set()
        self._closed = False

    def __enter__(self) -> FoxgloveClient:
        self._connection = connect(self.url, subprotocols=[SUBPROTOCOL], max_size=None, open_timeout=10,
                                   ping_interval=None)  # a viewer that stops reading sends no pings
        self.ws = self._connection.__enter__()
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._closed = True
        self.reading.set()
        self._connection.__exit__(None, None, None)
        self.reader.join(5)

    def _read(self) -> None:
        while not self._closed:
            self.reading.wait()
            try:
                frame = self.ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except ConnectionClosed:
                return
            with self._changed:
                if isinstance(frame, str):
                    self._control(json.loads(frame))
                elif frame[0] == MESSAGE_DATA:
                    sub, log_time = struct.unpack_from("<IQ", frame, 1)
                    topic = self._topic_of.get(sub)
                    if topic is not None:
                        self.counts[topic] += 1
                        if self.keep:
                            self.received[topic].append((log_time, bytes(frame[13:])))
                elif frame[0] == SERVICE_RESPONSE:
                    _, call, n = struct.unpack_from("<III", frame, 1)
                    self._responses[call] = bytes(frame[13 + n:])
                self._changed.notify_all()

    def _control(self, msg: dict[str, Any]) -> None:
        match msg.get("op"):
            case "advertise":
                self.channels.update({c["topic"]: c for c in msg["channels"]})
            case "unadvertise":
                gone = set(msg["channelIds"])
                self.channels = {t: c for t, c in self.channels.items() if c["id"] not in gone}
            case "advertiseServices":
                self.services.update({s["name"]: s for s in msg["services"]})
            case "serviceCallFailure":
                self.failures.append(msg)

    def wait_for(self, condition, timeout_s: float) -> bool:
        """Wait until `condition()` (called under the client's lock) holds."""
        with self._changed:
            return self._changed.wait_for(condition, timeout_s)

    def subscribe(self, topics: list[str], timeout_s: float = 10.0) -> None:
        """Subscribe to each topic once the server advertises it."""
        if not self.wait_for(lambda: all(t in self.channels for t in topics), timeout_s):
            raise TimeoutError(f"not advertised: {sorted(set(topics) - set(self.channels))}")
        subs = []
        with self._changed:
            for t in topics:
                sub = next(self._ids)
                self._subs[sub] = self._topic_of[sub] = t
                subs.append({"id": sub, "channelId": self.channels[t]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def unsubscribe_all(self) -> None:
        with self._changed:
            ids = list(self._subs)
            self._subs.clear()
        self.ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": ids}))

    def call(self, service: str, request: dict[str, Any], timeout_s: float = 15.0) -> dict[str, Any]:
        """Call a service with a JSON request; its JSON response (TimeoutError, or
        RuntimeError with the server's message when the call failed)."""
        if not self.wait_for(lambda: service in self.services, timeout_s):
            raise TimeoutError(f"service {service} not advertised")
        call = next(self._ids)
        enc = b"json"
        head = struct.pack("<BIII", SERVICE_REQUEST, self.services[service]["id"], call, len(enc))
        self.ws.send(head + enc + json.dumps(request).encode())
        failed = lambda: [f for f in self.failures if f.get("callId") == call]  # noqa: E731
        if not self.wait_for(lambda: call in self._responses or failed(), timeout_s):
            raise TimeoutError(f"no answer from {service} in {timeout_s} s")
        if call not in self._responses:
            raise RuntimeError(failed()[0].get("message", "call failed"))
        return json.loads(self._responses[call])

