"""Bounds on what other processes can make an agent hold: the drop-oldest queue, the manager's
event windows, and an agent's publishing of a message it cannot encode."""

from __future__ import annotations

import json
import threading
import time

import pytest
import zenoh

from agents.contract_net.initiator import ContractBook, TenderTerms
from agents.io.bounded import DropOldest, worth_logging
from agents.io.runtime import AgentIO
from agents.io.zenoh_session import NetworkConfig
from protocol import (
    MAX_JSON_BYTES,
    Refuse,
    RefuseCode,
    Stamper,
    TaskStart,
    Telemetry,
    decode,
    encode,
)
from protocol.base import MAX_REASON_CHARS
from protocol.telemetry import MAX_TELEMETRY_EVENTS


def test_a_full_queue_drops_its_oldest_entry_counts_it_and_hands_it_back() -> None:
    q: DropOldest[int] = DropOldest(3)
    assert [q.put(i) for i in range(3)] == [None, None, None] and q.dropped == 0
    assert q.put(3) == 0 and q.put(4) == 1
    assert q.dropped == 2 and len(q) == 3
    assert q.snapshot() == [2, 3, 4] and len(q) == 3  # a snapshot leaves the entries
    assert q.get(timeout=0) == 2
    assert q.drain() == [3, 4] and len(q) == 0
    assert q.extend(range(5)) == [0, 1] and q.dropped == 4


def test_get_waits_for_an_entry_or_its_timeout() -> None:
    q: DropOldest[str] = DropOldest(2)
    started = time.monotonic()
    assert q.get(timeout=0.05) is None
    assert time.monotonic() - started >= 0.05
    got: list[str | None] = []
    taker = threading.Thread(target=lambda: got.append(q.get(timeout=30.0)))
    taker.start()
    q.put("job")
    taker.join(timeout=30.0)
    assert got == ["job"]


def test_a_closed_queue_hands_out_what_it_holds_then_none_and_refuses_puts() -> None:
    q: DropOldest[str] = DropOldest(4)
    q.put("a")
    q.close()
    assert q.put("b") == "b" and q.dropped == 1
    assert q.get() == "a" and q.get() is None  # no wait once closed and empty
    waiting: DropOldest[str] = DropOldest(1)
    got: list[str | None] = ["unset"]

    def take() -> None:
        got[0] = waiting.get()

    taker = threading.Thread(target=take)
    taker.start()
    waiting.close()  # wakes a taker that waits without a timeout
    taker.join(timeout=30.0)
    assert not taker.is_alive() and got == [None]


@pytest.mark.parametrize("capacity", [0, -1, 1.5, True])
def test_capacity_must_be_a_positive_int(capacity: object) -> None:
    with pytest.raises(ValueError, match="capacity"):
        DropOldest(capacity)  # type: ignore[arg-type]


def test_drops_are_logged_at_powers_of_two() -> None:
    assert [n for n in range(1, 70) if worth_logging(n)] == [1, 2, 4, 8, 16, 32, 64]
    assert not worth_logging(0)


def test_two_huge_refusals_make_a_telemetry_that_still_encodes() -> None:
    """The issue's case: two 600 kB reasons copied into events made a 1.2 MB Telemetry."""
    book = ContractBook(TenderTerms(manager_id="mgr", task_id="t1"))
    step = book.open_round(now_ns=0, deadline_ms=1000.0)
    book = step.book
    assert book.round is not None
    events = list(step.events)
    peer = Stamper("peer")
    for unit in ("u1", "u2"):
        sent = encode(peer.make(Refuse, conversation_id=book.round.conversation_id, unit_id=unit,
                                code=RefuseCode.TRACKING, reason="short"))
        hostile = json.dumps({**json.loads(sent), "reason": "r" * 600_000}).encode()
        step = book.on_reply(decode(hostile, Refuse), now_ns=1)  # type: ignore[arg-type]
        book = step.book
        events += step.events
    assert [len(e.detail) <= MAX_REASON_CHARS for e in events[-2:]] == [True, True]
    tel = Stamper("mgr").make(
        Telemetry, manager_id="mgr", task_id="t1", iteration=0, phase="servo",
        xi=(0.0, 0.0, 0.0), xi_var=(0.0, 0.0, 0.0), distance_mm=None, distance_sigma_mm=None,
        contractors=(), command_mm=None, rejected_messages=0, late_replies=0,
        events=tuple(events),
    )
    assert len(encode(tel)) < 10_000


def test_the_event_window_keeps_the_newest_and_counts_the_rest() -> None:
    window: DropOldest[int] = DropOldest(MAX_TELEMETRY_EVENTS)
    window.extend(range(1000))
    assert window.drain() == list(range(1000 - MAX_TELEMETRY_EVENTS, 1000))
    assert window.dropped == 1000 - MAX_TELEMETRY_EVENTS


def test_publishing_an_unencodable_message_is_logged_counted_and_survived(
    net: NetworkConfig, router: str, session: zenoh.Session, caplog: pytest.LogCaptureFixture
) -> None:
    """An agent's publish never raises for its own message: it logs the first failure of a
    kind, counts every one, and the next message goes out as usual."""
    got: list[bytes] = []
    arrived = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        got.append(sample.payload.to_bytes())
        arrived.set()

    key = net.keys.manager_task("agent-1")
    subscriber = session.declare_subscriber(key, on_sample)
    io = AgentIO(session, net.keys, "manager", "agent-1")
    try:
        huge = {"manager_id": "agent-1", "task_id": "t1", "servo": {"pad": "x" * MAX_JSON_BYTES}}
        with caplog.at_level("DEBUG"):
            assert io.publish(key, TaskStart, **huge) is None
            assert io.publish(key, TaskStart, **huge) is None
        assert io.unsent == 2
        warned = [r for r in caplog.records if "could not publish TaskStart" in r.getMessage()]
        assert [r.levelname for r in warned] == ["WARNING", "DEBUG"]
        sent = io.publish(key, TaskStart, manager_id="agent-1", task_id="t1", servo={"gain": 1.0})
        assert sent is not None
        assert arrived.wait(10.0)
        assert [decode(b) for b in got] == [sent]
    finally:
        io.close()
        subscriber.undeclare()


def test_latest_by_key_keeps_the_latest_word_per_key_and_bounds_new_keys() -> None:
    from agents.io.bounded import LatestByKey

    latest: LatestByKey[str, bool] = LatestByKey(3)
    for _ in range(1000):  # a flood about one key costs one entry
        latest.put("unit-a", True)
        latest.put("unit-a", False)
    latest.put("unit-b", True)
    assert latest.drain() == [("unit-a", False), ("unit-b", True)] and latest.dropped == 0
    for name in ("u1", "u2", "u3", "u4"):
        latest.put(name, True)
    assert latest.drain() == [("u2", True), ("u3", True), ("u4", True)] and latest.dropped == 1
    assert latest.drain() == []
