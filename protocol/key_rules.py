"""What each key admits: its message kinds, the one role that speaks on it, its size and rate.

One table, read by both sides of a secure cell: the router's access control is generated from it
(agents/cell/security.py), and every receiver checks what arrives against it (agents/io/runtime.py),
so a Truth put on `manager/**`, or a unit answering on another unit's key, is refused on the open
profile too. Pure: no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

from protocol.base import ProtocolError
from protocol.keys import LAYOUT, Keys
from protocol.registry import BY_KIND

SMALL = 64 * 1024
"""Bytes of a message with no free prose in it (feature frames, ground truth)."""
BIG = 1 << 20
"""Bytes of a message that may carry prose (a reason, an event's detail) or a history: the JSON
codec's own limit, for a long reason is cut to its bound with a marker, not refused."""
FRAME = 8 << 20
"""Bytes of one encoded camera frame (a raw 1280x960 BGR frame is 3.7 MB)."""
HISTORY_PAGE = BIG // 4
"""Bytes of the fusion steps one TaskHistory page carries at most, so that the page, and the
QueryLog that copies it for the recorder, stay within BIG. A step of four views is about 0.93 kB
(tests/recordings/test_history.py measures it): a 200-step task is 187 kB, one page; a page
holds some 280 such steps. A task's history is as long as the task, its pages are not."""
PACE = 1000.0
"""Messages per second on one concrete key. The fastest honest pace is one move, measurement
and frame per iteration at about 5 ms (bench/bench_cell.py): 200/s; the limits leave 5x room."""

Role = str
Speaker = Literal["sender", "replier"]


@dataclass(frozen=True)
class KeyRule:
    """What one layout entry admits."""

    kinds: tuple[str, ...]
    """Message kinds put, or sent as a query's payload, on the key (none: an empty query)."""
    senders: tuple[Role, ...]
    """The role that puts or asks (the log key alone has two: every asker logs its queries)."""
    queried: bool = False
    """Asked with a query (else put)."""
    replies: tuple[str, ...] = ()
    replier: Role | None = None
    readers: tuple[Role, ...] = ()
    """Roles that subscribe to what is put (the recorder hears every key besides)."""
    own: Speaker | None = None
    """Whose id fills the key's `id` slot: that side's messages must carry it as their sender,
    and, in a secure cell, only the identity of that agent may speak there."""
    max_bytes: int = BIG
    max_per_s: float = PACE

    def admits(self, kind: str, *, reply: bool) -> bool:
        return kind in (self.replies if reply else self.kinds)


def _k(*classes: str) -> tuple[str, ...]:
    for kind in classes:  # a typo here would refuse every message of the kind: fail at import
        if kind not in BY_KIND:
            raise KeyError(f"no message kind {kind!r}")
    return classes


_FOLLOWED = ("watch", "manager")
"""Who hears a manager's task, steps and result: watchers, and a standby manager that keeps its
own servo in step with them to take the task over."""

RULES: dict[str, KeyRule] = {
    "cam_frame": KeyRule(_k("image_frame"), ("sim",), readers=("sensor",), max_bytes=FRAME),
    "cam_features": KeyRule(_k("feature_frame"), ("sim",), readers=("sensor",), max_bytes=SMALL),
    # A fault is asked (the target answers applied or refused); one put is heard on the open
    # profile only (the router lets nobody put it).
    "cam_fault": KeyRule(_k("camera_fault"), ("inject",), queried=True, replies=_k("fault_ack"),
                         replier="sim", readers=("sim",), max_per_s=50.0),
    "sensor_fault": KeyRule(_k("sensor_fault"), ("inject",), queried=True, replies=_k("fault_ack"),
                            replier="sensor", readers=("sensor",), own="replier", max_per_s=50.0),
    "sensor_describe": KeyRule((), ("manager",), queried=True, replies=_k("unit_description"),
                               replier="sensor", own="replier"),
    "sensor_cfp": KeyRule(_k("cfp"), ("manager",), queried=True, replies=_k("propose", "refuse"),
                          replier="sensor", own="replier"),
    "sensor_contract": KeyRule(_k("accept_proposal", "reject_proposal", "cancel"), ("manager",),
                               queried=True, replies=_k("agree", "failure"), replier="sensor",
                               own="replier"),
    "sensor_measure": KeyRule(_k("measure_request"), ("manager",), queried=True,
                              replies=_k("inform", "failure"), replier="sensor", own="replier"),
    # A target named in one view: its template asked of that view's unit, and searched for by
    # the others (the search carries the template: a few tens of kB).
    "sensor_target": KeyRule(_k("target_naming", "target_search"), ("manager",), queried=True,
                             replies=_k("target_template", "target_found", "failure"),
                             replier="sensor", own="replier", max_per_s=50.0),
    "robot_move": KeyRule(_k("move_command"), ("manager",), queried=True,
                          replies=_k("move_result"), replier="sim"),
    "robot_insert": KeyRule(_k("insert_command"), ("manager",), queried=True,
                            replies=_k("insert_result"), replier="sim"),
    "robot_reset": KeyRule(_k("reset_command"), ("manager",), queried=True,
                           replies=_k("reset_result"), replier="sim"),
    # A standby's claim of a task's next term (rare: once per takeover).
    "robot_take_over": KeyRule(_k("take_over"), ("manager",), queried=True,
                               replies=_k("take_over_result"), replier="sim", max_per_s=50.0),
    "sim_truth": KeyRule(_k("truth"), ("sim",), readers=("watch",), max_bytes=SMALL),
    "manager_telemetry": KeyRule(_k("telemetry"), ("manager",), readers=("watch",), own="sender"),
    "manager_result": KeyRule(_k("task_result"), ("manager",), readers=_FOLLOWED, own="sender"),
    "manager_task": KeyRule(_k("task_start"), ("manager",), readers=_FOLLOWED, own="sender"),
    "manager_fusion": KeyRule(_k("fusion_step"), ("manager",), readers=_FOLLOWED, own="sender"),
    # Pause and resume, asked by inject (the live view's identity acts as inject too), answered
    # by the manager named.
    "manager_control": KeyRule(_k("task_control"), ("inject",), queried=True,
                               replies=_k("task_control_ack"), replier="manager", own="replier",
                               max_per_s=50.0),
    # What a manager's current task published so far, asked by whoever joins it late: the live
    # view and a standby manager, both watching the task (they act as watch here).
    "manager_history": KeyRule(_k("history_request"), ("watch",), queried=True,
                               replies=_k("task_history"), replier="manager", own="replier",
                               max_per_s=50.0),
    "log": KeyRule(_k("query_log"), ("manager", "inject"), readers=("watch",),
                   own="sender", max_per_s=5 * PACE),
}
"""Every message key of the layout (`alive` carries liveliness tokens, not messages)."""

if set(RULES) != set(LAYOUT) - {"alive"}:  # one fact, one place: the layout names the keys
    raise RuntimeError(f"key rules and layout differ: {set(RULES) ^ (set(LAYOUT) - {'alive'})}")


def key_expr(keys: Keys, name: str, **ids: str) -> str:
    """Layout entry `name` with the given slots filled and every other slot a '*' wildcard."""
    chunks = [ids.get(c[1:-1], "*") if c.startswith("{") else c for c in LAYOUT[name].split("/")]
    return "/".join([keys.root, *chunks])


@lru_cache(maxsize=4096)
def rule_of(keys: Keys, key: str) -> tuple[str, KeyRule, tuple[tuple[str, str], ...]] | None:
    """(layout name, its rule, its slot ids) of a concrete key; None if the key is not ours."""
    found = keys.match(key)
    if found is None or found[0] not in RULES:
        return None
    name, ids = found
    return name, RULES[name], tuple(sorted(ids.items()))


@lru_cache(maxsize=1024)
def keys_of(key: str) -> Keys | None:
    """The key layout (its root) a concrete key belongs to, for a watcher of any root."""
    chunks = key.split("/")
    for n in range(1, len(chunks)):
        try:
            keys = Keys("/".join(chunks[:n]))
        except ProtocolError:
            return None
        if keys.match(key) is not None:
            return keys
    return None


def refusal(keys: Keys, key: str, kind: str, sender: str, *, reply: bool = False) -> str:
    """Why a message of `kind` from `sender` must not be taken on `key` ('' if it may)."""
    found = rule_of(keys, key)
    if found is None:
        return f"{key} is no key of the cell's layout"
    name, rule, ids = found
    if not rule.admits(kind, reply=reply):
        admitted = ", ".join(rule.replies if reply else rule.kinds) or "no payload"
        what = "a reply" if reply else "a message"
        return f"{what} of kind {kind} on {name} (it admits {admitted})"
    speaker: Speaker = "replier" if reply else "sender"
    slot = dict(ids).get("id")
    if rule.own == speaker and slot is not None and sender != slot:
        return f"{kind} from {sender} on {slot}'s key {name}"
    return ""


def size_refusal(keys: Keys, key: str, size: int) -> str:
    """Why a payload of `size` bytes must not be taken on `key` ('' if it may)."""
    found = rule_of(keys, key)
    if found is None:
        return ""  # judged by `refusal`, which names the key
    name, rule, _ = found
    return f"{size} bytes on {name} (limit {rule.max_bytes})" if size > rule.max_bytes else ""


class RateGate:
    """A token bucket per concrete key (one second's burst at the key's rate): whether a message
    arriving at `now_s` is within its key's rate. Pure state machine, fed the clock."""

    def __init__(self, keys: Keys, max_keys: int = 4096) -> None:
        self.keys, self.max_keys = keys, max_keys
        self._buckets: dict[str, tuple[float, float]] = {}  # key -> (tokens, last time)

    def admit(self, key: str, now_s: float) -> str:
        """'' if taken; else why not (the key's rate is spent)."""
        found = rule_of(self.keys, key)
        if found is None:
            return ""
        name, rule, _ = found
        rate = rule.max_per_s
        tokens, last = self._buckets.get(key, (rate, now_s))
        tokens = min(rate, tokens + (now_s - last) * rate)
        if len(self._buckets) >= self.max_keys and key not in self._buckets:
            self._buckets.clear()  # a flood of distinct keys costs the history, not memory
        if tokens < 1.0:
            self._buckets[key] = (tokens, now_s)
            return f"more than {rate:g} messages/s on {name}"
        self._buckets[key] = (tokens - 1.0, now_s)
        return ""
