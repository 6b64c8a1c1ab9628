"""The recorder agent: every sample under the cell's root, and every join and leave, into MCAP.

Zenoh's callbacks only enqueue (one slow callback would stall all receiving in the process);
a writer thread feeds the `Recorder`. A message that needs a channel past the bound is refused
and counted; a failure to write the file ends the recording: the agent withdraws its token and
`record_network` returns a summary that says why.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from agents.io.zenoh_session import NetworkConfig, open_session
from protocol import Event, EventKind, Keys, ProtocolError
from recordings import Recorder, RecordingError
from recordings.errors import ChannelLimitError, WriteFailedError
from recordings.replay import LIVELINESS_TOPIC
from recordings.writer import DEFAULT_MAX_CHANNELS

# Joins and leaves go to `<root>/log/<recorder id>/liveliness` as JSON `Event` records.

log = logging.getLogger("netfusion.recorder")

_LOGGED_BAD_INPUTS = 10
"""Unwritable messages logged one by one; the rest are only counted (a flood must not flood the
log)."""


@dataclass(frozen=True)
class Received:
    """One payload as it arrived, stamped on arrival."""

    key: str
    payload: bytes
    log_time_ns: int
    publish_time_ns: int | None = None


@dataclass
class RecordingSummary:
    """What a recording run wrote and lost; `failure` is why writing stopped (None: it did not).

    Lost messages, by cause: `dropped` (the queue was full), `refused` (a new channel past the
    channel bound), `failed` (not writable: bad input), `lost` (arrived after a write failure).
    """

    path: Path
    per_topic: dict[str, int] = field(default_factory=dict)
    dropped: int = 0
    failed: int = 0
    refused: int = 0
    lost: int = 0
    failure: str | None = None
    max_channels: int = DEFAULT_MAX_CHANNELS

    @property
    def messages(self) -> int:
        return sum(self.per_topic.values())

    @property
    def not_written(self) -> int:
        """Every message received and not written, whatever the cause."""
        return self.dropped + self.failed + self.refused + self.lost

    def causes(self) -> str:
        """The non-zero causes of loss, e.g. "3 queue full, 12 past the channel limit"."""
        parts = [
            (self.dropped, "queue full"),
            (self.refused, f"past the limit of {self.max_channels} channels"),
            (self.failed, "not writable"),
            (self.lost, "after the write failure"),
        ]
        return ", ".join(f"{n} {why}" for n, why in parts if n)

    def verdict(self) -> str:
        """One line: written, dropped and why; after a write failure, how to recover the file."""
        line = f"{self.messages} messages written to {self.path}, {self.not_written} dropped"
        if self.not_written:
            line += f" ({self.causes()})"
        if self.failure is not None:
            line = (
                f"recording stopped, writing failed: {self.failure}; {line}; "
                f"recover what reached the file with: netfusion record --recover {self.path} "
                "--out NEW.mcap"
            )
        return line

    def lines(self) -> list[str]:
        """A human summary: the totals, then one line per topic."""
        width = max((len(t) for t in self.per_topic), default=0)
        rows = [f"  {t:<{width}}  {n}" for t, n in sorted(self.per_topic.items())]
        total = f"{self.messages} messages on {len(self.per_topic)} topics to {self.path}"
        lost = f"; {self.not_written} dropped ({self.causes()})" if self.not_written else ""
        return [total + lost, *rows]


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
        on_write_failure: Callable[[str], None] | None = None,
    ) -> None:
        self.recorder = recorder
        self.keys = keys
        self.id = agent_id
        self.liveliness_topic = keys.log(agent_id, LIVELINESS_TOPIC)
        self._queue: queue.Queue[Received | None] = queue.Queue(queue_size)
        self._declared: list[Any] = []
        self._writer = threading.Thread(target=self._write_all, name="recorder-writer", daemon=True)
        self._lock = threading.Lock()
        self._on_write_failure = on_write_failure
        self.dropped = 0
        self.failed = 0
        self.refused = 0
        self.lost = 0
        self.failure: str | None = None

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
        """Withdraw the token, stop receiving, write what is queued, end the writer thread."""
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except zenoh.ZError as exc:  # a closed session took it already
                log.debug("undeclare failed: %s", exc)
        self._declared.clear()
        if self._writer.is_alive():
            self._queue.put(None)
            self._writer.join()

    def summary(self) -> RecordingSummary:
        per_topic: Counter[str] = Counter()
        for channel, count in self.recorder.message_counts.items():
            per_topic[channel.topic] += count
        return RecordingSummary(
            self.recorder.path,
            dict(per_topic),
            dropped=self.dropped,
            failed=self.failed,
            refused=self.refused,
            lost=self.lost,
            failure=self.failure or self.recorder.failure,
            max_channels=self.recorder.max_channels,
        )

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
            if self.failure is not None:
                self.lost += 1
                continue
            try:
                self.recorder.record(
                    item.key,
                    item.payload,
                    log_time_ns=item.log_time_ns,
                    publish_time_ns=item.publish_time_ns,
                )
            except ChannelLimitError as exc:
                self.refused += 1
                if self.refused == 1:
                    log.warning("%s; messages that need a new channel are dropped from now on", exc)
            except WriteFailedError as exc:
                self.lost += 1
                self.write_failed(self.recorder.failure or str(exc))
            except (ValueError, TypeError, RecordingError) as exc:
                self.failed += 1
                if self.failed <= _LOGGED_BAD_INPUTS:
                    log.warning("could not record a message on %.80s: %s", item.key, exc)
            # A writer that dies silently leaves a recorder that looks alive: end it instead.
            except Exception as exc:
                self.lost += 1
                self.write_failed(f"{type(exc).__name__}: {exc}")

    def write_failed(self, reason: str) -> None:
        """Writing failed for good: log it once, and tell `on_write_failure` (once)."""
        with self._lock:
            if self.failure is not None:
                return
            self.failure = reason
        log.error("recording stopped, writing failed: %s", reason)
        if self._on_write_failure is not None:
            self._on_write_failure(reason)


def record_network(
    net: NetworkConfig,
    out: str | Path,
    stop: threading.Event,
    *,
    overwrite: bool = False,
    flush_interval_s: float = 1.0,
    agent_id: str = "recorder",
    max_channels: int = DEFAULT_MAX_CHANNELS,
) -> RecordingSummary:
    """Record the cell until `stop` is set or writing fails; the file is closed before returning
    (indexed, unless writing failed: then it holds what reached it, for `recover`).

    A write failure sets `stop` too, so the token is withdrawn at once; the summary's `failure`
    says why.
    """
    agent: RecorderAgent | None = None

    def failed(reason: str) -> None:
        # The flush timer can meet the failure while no message is being written.
        if agent is not None:
            agent.write_failed(reason)
        stop.set()

    recorder = Recorder(
        out,
        overwrite=overwrite,
        flush_interval_s=flush_interval_s,
        max_channels=max_channels,
        on_failure=failed,
    )
    recorder.open()
    agent = RecorderAgent(
        recorder, net.keys, agent_id=agent_id, on_write_failure=lambda _reason: stop.set()
    )
    attached = False
    try:
        with open_session(net) as session:
            try:
                agent.attach(session)
                attached = True
                print(f"netfusion record: recording {net.keys.everything()} to {out}", flush=True)
                stop.wait()
            finally:
                agent.detach()
    finally:
        with contextlib.suppress(WriteFailedError):
            recorder.close()  # a failure is in the summary: recorder.failure
        if not attached:  # no router, or none that would have us: leave no empty recording behind
            with contextlib.suppress(OSError):
                Path(out).unlink()
    return agent.summary()
