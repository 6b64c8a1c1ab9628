"""The recorder agent: every sample under the cell's root, and every join and leave, into MCAP.

Zenoh's callbacks only enqueue (one slow callback would stall all receiving in the process);
a writer thread feeds the `Recorder`.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from agents.zenoh_session import NetworkConfig, open_session
from protocol import Event, EventKind, Keys, ProtocolError
from recordings import Recorder, RecordingError
from recordings.replay import LIVELINESS_TOPIC

# Joins and leaves go to `<root>/log/<recorder id>/liveliness` as JSON `Event` records.

log = logging.getLogger("netfusion.recorder")


@dataclass(frozen=True)
class Received:
    """One payload as it arrived, stamped on arrival."""

    key: str
    payload: bytes
    log_time_ns: int
    publish_time_ns: int | None = None


@dataclass
class RecordingSummary:
    """What a recording run wrote and lost."""

    path: Path
    per_topic: dict[str, int] = field(default_factory=dict)
    dropped: int = 0
    failed: int = 0

    @property
    def messages(self) -> int:
        return sum(self.per_topic.values())

    def lines(self) -> list[str]:
        """A human summary: one line per topic, then the totals."""
        width = max((len(t) for t in self.per_topic), default=0)
        rows = [f"  {t:<{width}}  {n}" for t, n in sorted(self.per_topic.items())]
        total = f"{self.messages} messages on {len(self.per_topic)} topics to {self.path}"
        lost = f"; {self.dropped} dropped (queue full), {self.failed} not writable"
        return [total + (lost if self.dropped or self.failed else ""), *rows]


def liveliness_record(keys: Keys, key: str, joined: bool, log_time_ns: int, topic: str) -> Received:
    """A join or leave of a liveliness token, as a JSON `Event` (pure)."""
    try:
        role, unit = keys.parse_alive(key)
        detail = f"{role} {key}"
    except ProtocolError:
        unit, detail = None, key
    event = Event(
        kind=EventKind.JOIN if joined else EventKind.LEAVE, unit_id=unit, detail=detail, iteration=0
    )
    return Received(topic, event.model_dump_json().encode(), log_time_ns)


def _publish_time_ns(sample: zenoh.Sample) -> int | None:
    stamp = sample.timestamp
    if stamp is None:
        return None
    # A datetime carries microseconds: enough for a publish time beside a nanosecond log time.
    return int(stamp.get_time().timestamp() * 1_000_000) * 1000


class RecorderAgent:
    """Subscribes to `<root>/**` and `<root>/alive/**` and writes what arrives to a Recorder."""

    def __init__(
        self,
        recorder: Recorder,
        keys: Keys,
        *,
        agent_id: str = "recorder",
        queue_size: int = 20_000,
    ) -> None:
        self.recorder = recorder
        self.keys = keys
        self.id = agent_id
        self.liveliness_topic = keys.log(agent_id, LIVELINESS_TOPIC)
        self._queue: queue.Queue[Received | None] = queue.Queue(queue_size)
        self._declared: list[Any] = []
        self._writer = threading.Thread(target=self._write_all, name="recorder-writer", daemon=True)
        self._lock = threading.Lock()
        self.dropped = 0
        self.failed = 0

    def attach(self, session: zenoh.Session) -> None:
        """Start writing, subscribe, then announce ourselves (so a watcher knows we listen)."""
        self._writer.start()
        self._declared.append(session.declare_subscriber(self.keys.everything(), self._on_sample))
        self._declared.append(
            session.liveliness().declare_subscriber(
                self.keys.alive_all(), self._on_liveliness, history=True
            )
        )
        self._declared.append(
            session.liveliness().declare_token(self.keys.alive("recorder", self.id))
        )

    def detach(self) -> None:
        """Stop receiving, write what is queued, and end the writer thread."""
        for entity in reversed(self._declared):
            entity.undeclare()
        self._declared.clear()
        if self._writer.is_alive():
            self._queue.put(None)
            self._writer.join()

    def summary(self) -> RecordingSummary:
        per_topic: Counter[str] = Counter()
        for channel, count in self.recorder.message_counts.items():
            per_topic[channel.topic] += count
        return RecordingSummary(self.recorder.path, dict(per_topic), self.dropped, self.failed)

    def _enqueue(self, item: Received) -> None:
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            with self._lock:
                self.dropped += 1

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return  # a delete carries no payload to record
        now = time.time_ns()
        self._enqueue(
            Received(str(sample.key_expr), sample.payload.to_bytes(), now, _publish_time_ns(sample))
        )

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        joined = sample.kind == zenoh.SampleKind.PUT
        item = liveliness_record(
            self.keys, str(sample.key_expr), joined, time.time_ns(), self.liveliness_topic
        )
        self._enqueue(item)

    def _write_all(self) -> None:
        while (item := self._queue.get()) is not None:
            try:
                self.recorder.record(
                    item.key,
                    item.payload,
                    log_time_ns=item.log_time_ns,
                    publish_time_ns=item.publish_time_ns,
                )
            except (ValueError, TypeError, RecordingError) as exc:
                self.failed += 1
                log.warning("could not record a message on %s: %s", item.key, exc)


def record_network(
    net: NetworkConfig,
    out: str | Path,
    stop: threading.Event,
    *,
    overwrite: bool = False,
    flush_interval_s: float = 1.0,
    agent_id: str = "recorder",
) -> RecordingSummary:
    """Record the cell until `stop` is set; the file is closed (indexed) before returning."""
    with Recorder(out, overwrite=overwrite, flush_interval_s=flush_interval_s) as recorder:
        agent = RecorderAgent(recorder, net.keys, agent_id=agent_id)
        try:
            with open_session(net) as session:
                agent.attach(session)
                print(f"netfusion record: recording {net.keys.everything()} to {out}", flush=True)
                stop.wait()
        finally:
            agent.detach()
        return agent.summary()
