"""What every agent does with Zenoh: stamp and publish messages, decode what arrives (rejecting
bad input with a logged, counted reason), answer queries, ask queries and log them for the recorder.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any, TypeVar

import zenoh

from agents.io.clock import steady_ns
from protocol import Keys, Message, ProtocolError, QueryLog, Stamper
from protocol.codec import RawReply, decode, encode, encode_query_log
from protocol.key_rules import RateGate, refusal, size_refusal

M = TypeVar("M", bound=Message)


_MUST_ARRIVE = {"congestion_control": zenoh.CongestionControl.BLOCK, "priority": zenoh.Priority.DATA_HIGH}
"""Put options of a message whose loss nothing repairs: a full queue waits instead of dropping it."""

class Request:
    """A query being answered; replies go out on the queryable's own (concrete) key, so that
    replies of several units to one wildcard query stay distinct."""

    def __init__(self, query: zenoh.Query, key: str) -> None:
        self.query, self.key = query, key
        self._closed = False

    def answer(self, msg: Message) -> None:
        self.query.reply(self.key, encode(msg))

    def close(self) -> None:
        """Finish the query now, so the asker need not wait for what the answerer does next
        (a reply sent later from another thread needs this too); closing twice is harmless."""
        if not self._closed:
            self._closed = True
            self.query.drop()


class AgentIO:
    """One agent's Zenoh endpoints: its id, its key layout, its message counters."""

    def __init__(self, session: zenoh.Session, keys: Keys, role: str, agent_id: str) -> None:
        self.session, self.keys, self.role, self.id = session, keys, role, agent_id
        self.stamper = Stamper(agent_id)
        self.log = logging.getLogger(f"netfusion.{role}.{agent_id}")
        self.rejected = 0
        self.refused = 0  # of those, the ones off their key's rules (see `admit`, `decode_why`)
        self.gate = RateGate(keys)
        self.unsent = 0  # own messages that could not be built or encoded (see `publish`)
        self._lock = threading.Lock()
        self._declared: list[Any] = []
        self._unsent_kinds: set[str] = set()
        self._log_publishers: dict[str, Any] = {}

    # --- outgoing ---------------------------------------------------------------------------
    def make(self, cls: type[M], **fields: Any) -> M:
        with self._lock:
            return self.stamper.make(cls, **fields)

    def publish(self, key: str, cls: type[M], *, must_arrive: bool = False, **fields: Any) -> M | None:
        """Build, encode and put a message; None if it cannot be built or encoded. That is
        logged (the first time per kind), counted in `unsent`, and the agent goes on: what
        others sent it, copied into its own message, must not end it. `must_arrive`: a queue
        that is full makes the put wait (Zenoh's congestion control BLOCK) instead of dropping
        it, for a message sent once whose loss nothing repairs (a task's result)."""
        try:
            msg = self.make(cls, **fields)
            options = _MUST_ARRIVE if must_arrive else {}
            self.session.put(key, encode(msg), **options)
        except ProtocolError as e:
            with self._lock:
                self.unsent += 1
                first = cls.__name__ not in self._unsent_kinds
                self._unsent_kinds.add(cls.__name__)
            log = self.log.warning if first else self.log.debug
            log("could not publish %s on %s (%d unsent): %s", cls.__name__, key, self.unsent, e.reason)
            return None
        return msg

    def reply(self, request: Request, cls: type[M], **fields: Any) -> M:
        msg = self.make(cls, **fields)
        request.answer(msg)
        return msg

    # --- incoming ---------------------------------------------------------------------------
    def decode(
        self, payload: zenoh.ZBytes | bytes | None, expected: Any, where: str, *, reply: bool = False
    ) -> Any:
        """The message (of a type in `expected`), or None after logging and counting why not."""
        return self.decode_why(payload, expected, where, reply=reply)[0]

    def decode_why(
        self, payload: zenoh.ZBytes | bytes | None, expected: Any, where: str, *, reply: bool = False
    ) -> tuple[Any, str]:
        """(message, "") or, after logging and counting the rejection, (None, its reason).

        `where` is the concrete key the message came on: besides decoding, it must be within the
        key's rate and size, and of a kind (and, on a key named after its speaker, from a sender)
        that the key admits (protocol.key_rules); `reply` says it answers a query on that key."""
        raw = payload if isinstance(payload, bytes) else (payload.to_bytes() if payload else b"")
        if why := self.admit(where, len(raw)):
            return None, why
        try:
            msg = decode(raw, expected)
        except ProtocolError as e:
            with self._lock:
                self.rejected += 1
            self.log.warning("rejected message on %s: %s", where, e.reason)
            return None, e.reason
        if why := refusal(self.keys, where, msg.kind, msg.sender, reply=reply):
            self._refuse(where, why)
            return None, why
        return msg, ""

    def admit(self, where: str, size: int) -> str:
        """'' if a payload of `size` bytes on key `where` is within the key's rate and size;
        else, after logging and counting it, why not."""
        with self._lock:
            why = self.gate.admit(where, time.monotonic())
        if why:
            self._refuse(where, why)
            return why
        if why := size_refusal(self.keys, where, size):
            self._refuse(where, why)
        return why

    def _refuse(self, where: str, why: str) -> None:
        """Count and log a refusal as every rejection is logged: one line each, key and why."""
        with self._lock:
            self.rejected += 1  # a refused message is a rejected one, told apart in `refused`
            self.refused += 1
        self.log.warning("rejected message on %s: %s", where, why)

    def declare(self, entity: Any) -> Any:
        self._declared.append(entity)
        return entity

    def subscribe(self, key: str, cls: type[M], handle: Callable[[M], None]) -> None:
        def on_sample(sample: zenoh.Sample) -> None:
            msg = self.decode(sample.payload, cls, str(sample.key_expr))
            if msg is not None:
                _guarded(self.log, handle, msg)

        self.declare(self.session.declare_subscriber(key, on_sample))

    def serve(self, key: str, cls: Any, handle: Callable[[Request, Any], None]) -> None:
        """Answer queries on `key`; a request that does not decode gets an error reply.
        With `cls` None the handler gets no message (a query that carries no payload)."""

        def on_query(query: zenoh.Query) -> None:
            request = Request(query, key)
            if cls is None:
                if why := self.admit(key, 0):
                    query.reply_err(f"refused: {why}".encode())
                    return
                _guarded(self.log, handle, request, None)
                return
            # judged on the queryable's own key: the query's may be a wildcard (`sensor/*/cfp`)
            msg, why = self.decode_why(query.payload, cls, key)
            if msg is None:
                # the querier learns why, so a bad client can be fixed from its own side
                query.reply_err(f"rejected: {why}".encode())
                return
            _guarded(self.log, handle, request, msg)

        self.declare(self.session.declare_queryable(key, on_query))

    def ask(
        self, key: str, request: Message, replies: Any, *, timeout_s: float, topic: str
    ) -> list[tuple[str, Any]]:
        """Query `key`; (replying key, message) for every reply that decodes."""
        return self.ask_many([(key, request)], replies, timeout_s=timeout_s, topic=topic)[0]

    def ask_timed(
        self, key: str, request: Message, replies: Any, *, timeout_s: float, topic: str
    ) -> list[tuple[str, Any, int]]:
        """As `ask`, with each reply's arrival (steady ns): a reply that came in time is in
        time, however long the query went on waiting for the others."""
        return self._collect([(key, request)], replies, timeout_s=timeout_s, topic=topic)[0]

    def ask_many(
        self, requests: list[tuple[str, Message]], replies: Any, *, timeout_s: float, topic: str
    ) -> list[list[tuple[str, Any]]]:
        """Send every query at once, then collect each one's replies; each exchange is
        published as a QueryLog so the recorder sees it (subscribers never see queries)."""
        answers = self._collect(requests, replies, timeout_s=timeout_s, topic=topic)
        return [[(where, msg) for where, msg, _ in got] for got in answers]

    def _collect(
        self, requests: list[tuple[str, Message]], replies: Any, *, timeout_s: float, topic: str
    ) -> list[list[tuple[str, Any, int]]]:
        t0 = time.perf_counter()
        pending = []
        for key, request in requests:
            payload = encode(request)
            handler = self.session.get(
                key, payload=payload, timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE
            )
            pending.append((key, payload, handler))
        answers: list[list[tuple[str, Any, int]]] = []
        logs: list[bytes] = []
        for key, payload, handler in pending:
            got: list[tuple[str, Any, int]] = []
            log: list[RawReply] = []
            for reply in handler:
                arrived = steady_ns()
                sample = reply.ok if reply.ok is not None else reply.err
                raw = sample.payload.to_bytes()
                where = str(reply.ok.key_expr) if reply.ok is not None else key
                msg = self.decode(raw, replies, where, reply=True) if reply.ok is not None else None
                log.append(RawReply(where, reply.ok is not None, raw, msg is not None))
                if msg is not None:
                    got.append((where, msg, arrived))
            if (entry := self._query_log(key, payload, log, (time.perf_counter() - t0) * 1e3)) is not None:
                logs.append(entry)
            answers.append(got)
        # Put once every reply is in: a put while the session's threads take in the other
        # replies contends with them for the session (at 64 units about 100 us a put under a
        # profiler, against 7 us so; bench/README.md).
        if logs:
            try:
                publisher = self._log_publisher(topic)
                for entry in logs:
                    publisher.put(entry)
            except zenoh.ZError as e:  # the round's answers stand; only its record is lost
                self.log.warning("could not log %d queries on %s: %s", len(logs), topic, e)
        return answers

    def _query_log(self, key: str, payload: bytes, replies: list[RawReply], ms: float) -> bytes | None:
        """The QueryLog of one query, stamped now that it has ended; None (logged) if it cannot be."""
        try:
            head = self.make(QueryLog, key=key, request=None, replies=(), elapsed_ms=ms)
            return encode_query_log(head, payload, replies)
        except ProtocolError as e:
            self.log.warning("could not log query on %s: %s", key, e.reason)
            return None

    def _log_publisher(self, topic: str) -> Any:
        """The publisher of this agent's query logs on `topic`, declared on first use: a few
        topics, each logged on every round."""
        with self._lock:
            publisher = self._log_publishers.get(topic)
            if publisher is None:
                publisher = self.declare(self.session.declare_publisher(self.keys.log(self.id, topic)))
                self._log_publishers[topic] = publisher
            return publisher

    def close(self) -> None:
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:  # closing goes on whatever one entity says
                self.log.debug("undeclare failed", exc_info=True)
        self._declared.clear()
        self._log_publishers.clear()


def _guarded(log: logging.Logger, handle: Callable[..., None], *args: Any) -> None:
    """A handler's bug must not take down the agent: log it and go on."""
    try:
        handle(*args)
    except ProtocolError as e:
        log.warning("could not answer: %s", e.reason)
    except Exception:
        log.exception("handler failed")
