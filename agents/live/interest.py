"""Who watches which channel, and what the bridge did for each: the subscription-driven rule.

Nothing is encoded for a channel nobody watches (foxglove_bridge's rule); the counters say what
was encoded, what was skipped unwatched, and what was dropped on the way.
"""

from __future__ import annotations

import threading
from collections import Counter

IMAGE, ANNOTATIONS = "image", "annotations"
TF, SCENE, FILTER, CONTRACTS, EVENTS, BRIDGE = (
    "/tf", "/scene", "/filter", "/contracts", "/events", "/bridge")
FIXED_TOPICS: tuple[str, ...] = (TF, SCENE, FILTER, CONTRACTS, EVENTS, BRIDGE)


def camera_topic(camera: str, what: str) -> str:
    """`/cam/<camera>/image` or `/cam/<camera>/annotations`."""
    return f"/cam/{camera}/{what}"


class Interest:
    """Subscriber counts per topic, fed by the server's subscribe and unsubscribe callbacks
    (several clients may watch one topic), and the bridge's counters; thread-safe."""

    def __init__(self) -> None:
        self._watchers: Counter[str] = Counter()
        self._lock = threading.Lock()
        self.encoded: Counter[str] = Counter()
        self.skipped: Counter[str] = Counter()
        self.dropped: Counter[str] = Counter()
        """Per topic: newer input replaced what had not been encoded yet (latest-only slots)."""
        self.outbox_full = 0
        """Times the server reported a client's send buffer full (it then drops that client's
        oldest messages, never waits)."""

    def subscribe(self, topic: str) -> int:
        """One more watcher of `topic`; how many watch it now."""
        with self._lock:
            self._watchers[topic] += 1
            return self._watchers[topic]

    def unsubscribe(self, topic: str) -> int:
        """One watcher fewer (never below zero); how many are left."""
        with self._lock:
            self._watchers[topic] = max(0, self._watchers[topic] - 1)
            left = self._watchers[topic]
            if not left:
                del self._watchers[topic]
            return left

    def watched(self, topic: str) -> bool:
        with self._lock:
            return self._watchers[topic] > 0

    def count(self, topic: str, encoded: bool) -> None:
        with self._lock:
            (self.encoded if encoded else self.skipped)[topic] += 1

    def drop(self, topic: str, n: int = 1) -> None:
        with self._lock:
            self.dropped[topic] += n

    def stats(self) -> dict[str, object]:
        """The counters as JSON (the `/bridge` channel)."""
        with self._lock:
            return {
                "watched": dict(self._watchers),
                "encoded": dict(self.encoded),
                "skipped_unwatched": dict(self.skipped),
                "dropped": dict(self.dropped),
                "dropped_total": sum(self.dropped.values()),
                "outbox_full": self.outbox_full,
            }
