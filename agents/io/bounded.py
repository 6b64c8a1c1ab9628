"""The one queue agents use for work that other processes feed: bounded, dropping the oldest.

A peer that sends faster than an agent works must cost the agent old work, never memory
without end; the newest entry is the one most worth doing (a retried query, a fresh request).
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Iterable
from typing import Generic, TypeVar

T = TypeVar("T")


class DropOldest(Generic[T]):
    """A thread-safe FIFO of at most `capacity` entries (never None); a put into a full one drops the oldest
    entry, counts it in `dropped` and hands it back, so the caller can end what it held.

    `close()` ends it: later puts are refused (handed back, counted), and `get` returns what
    is still queued, then None.
    """

    def __init__(self, capacity: int) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"capacity must be a positive int, got {capacity!r}")
        self.capacity = capacity
        self.dropped = 0
        self._items: deque[T] = deque()
        self._closed = False
        self._ready = threading.Condition()

    def put(self, item: T) -> T | None:
        """Queue `item`; the entry dropped to make room for it (or `item` once closed), else None."""
        with self._ready:
            if self._closed:
                self.dropped += 1
                return item
            out = None
            if len(self._items) >= self.capacity:
                out = self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self._ready.notify()
            return out

    def get(self, timeout: float | None = None) -> T | None:
        """The oldest entry, waiting up to `timeout` s (None: until one comes or it is closed);
        None when the wait ran out, or when it is closed and empty."""
        with self._ready:
            self._ready.wait_for(lambda: self._items or self._closed, timeout)
            return self._items.popleft() if self._items else None

    def snapshot(self) -> list[T]:
        """Every queued entry, oldest first, left in place."""
        with self._ready:
            return list(self._items)

    def drain(self) -> list[T]:
        """Every queued entry, oldest first, without waiting."""
        with self._ready:
            items = list(self._items)
            self._items.clear()
            return items

    def close(self) -> None:
        with self._ready:
            self._closed = True
            self._ready.notify_all()

    def __len__(self) -> int:
        with self._ready:
            return len(self._items)

    def extend(self, items: Iterable[T]) -> list[T]:
        """Put each of `items`; the entries dropped on the way."""
        return [d for d in map(self.put, items) if d is not None]


def worth_logging(count: int) -> bool:
    """Whether the `count`th drop (from 1) is logged: the 1st, 2nd, 4th, 8th... so that a flood
    leaves a few lines that show its size, not one per entry."""
    return count > 0 and count & (count - 1) == 0


K = TypeVar("K")
V = TypeVar("V")


class LatestByKey(Generic[K, V]):
    """The latest value per key, until drained: for state (who is alive), not work.

    A flood of updates about the same keys costs nothing, and a flood of new keys drops the
    oldest pending key (counted in `dropped`) past `capacity`, so a real unit's join is lost
    only to more distinct newcomers than `capacity` between two drains.
    """

    def __init__(self, capacity: int) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"capacity must be a positive int, got {capacity!r}")
        self.capacity = capacity
        self.dropped = 0
        self._latest: dict[K, V] = {}
        self._lock = threading.Lock()

    def put(self, key: K, value: V) -> bool:
        """Note `value` for `key`; True when an older pending key was dropped to make room."""
        with self._lock:
            self._latest.pop(key, None)  # re-inserted last: the order is of the latest updates
            self._latest[key] = value
            if len(self._latest) <= self.capacity:
                return False
            del self._latest[next(iter(self._latest))]
            self.dropped += 1
            return True

    def drain(self) -> list[tuple[K, V]]:
        """Every pending (key, latest value), in the order of their latest updates."""
        with self._lock:
            items = list(self._latest.items())
            self._latest.clear()
            return items
