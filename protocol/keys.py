"""The key-expression layout under a configurable root, so several cells can share a network."""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache

from protocol.base import ID_PATTERN, ProtocolError

_ID = re.compile(ID_PATTERN)

# One place for the layout: key builders, wildcard patterns and key matching all read it.
LAYOUT: dict[str, str] = {
    "alive": "alive/{role}/{id}",
    "cam_frame": "cam/{cam}/frame",
    "cam_features": "cam/{cam}/features",
    "cam_fault": "cam/{cam}/fault",
    "sensor_fault": "sensor/{id}/fault",
    "sensor_describe": "sensor/{id}/describe",
    "sensor_cfp": "sensor/{id}/cfp",
    "sensor_contract": "sensor/{id}/contract",
    "sensor_measure": "sensor/{id}/measure",
    "sensor_target": "sensor/{id}/target",
    "robot_move": "robot/move",
    "robot_insert": "robot/insert",
    "robot_reset": "robot/reset",
    "robot_take_over": "robot/take_over",
    "sim_truth": "sim/truth",
    "manager_telemetry": "manager/{id}/telemetry",
    "manager_result": "manager/{id}/result",
    "manager_task": "manager/{id}/task",
    "manager_fusion": "manager/{id}/fusion",
    "manager_control": "manager/{id}/control",
    "manager_history": "manager/{id}/history",
    "log": "log/{id}/{topic}",
}


def check_id(value: str, what: str = "id") -> str:
    """An id usable as one key chunk (letters, digits, '_', '.', '-'; at most 64)."""
    if not isinstance(value, str) or not _ID.fullmatch(value):
        raise ProtocolError(f"bad {what} {value!r}: use 1-64 letters, digits, '_', '.', '-'")
    return value


def _is_slot(chunk: str) -> bool:
    return chunk.startswith("{") and chunk.endswith("}")


@lru_cache(maxsize=4096)
def _filled(root: str, name: str, ids: tuple[tuple[str, str], ...]) -> str:
    """Layout entry `name` under `root` with its slots filled by `ids`, each id checked. Kept:
    a manager builds the same few keys for every unit on every round."""
    given = dict(ids)
    chunks = [check_id(given[c[1:-1]], c[1:-1]) if _is_slot(c) else c for c in LAYOUT[name].split("/")]
    return "/".join([root, *chunks])


@dataclass(frozen=True)
class Keys:
    """Key expressions of one cell; every id is checked so no key carries a stray wildcard."""

    root: str = "nf"

    def __post_init__(self) -> None:
        for chunk in self.root.split("/"):
            check_id(chunk, "root chunk")

    def _fill(self, name: str, **ids: str) -> str:
        for what, value in ids.items():
            if not isinstance(value, str):
                check_id(value, what)  # refused as any bad id is, not as an unhashable key
        return _filled(self.root, name, tuple(ids.items()))

    def pattern(self, name: str) -> str:
        """The layout entry `name` with every id slot replaced by the '*' wildcard."""
        if name not in LAYOUT:
            raise ProtocolError(f"no key named {name!r}")
        chunks = ["*" if _is_slot(c) else c for c in LAYOUT[name].split("/")]
        return "/".join([self.root, *chunks])

    def match(self, key: str) -> tuple[str, dict[str, str]] | None:
        """Which layout entry a concrete key is, with its ids; None if it is not ours."""
        prefix = self.root + "/"
        if not key.startswith(prefix):
            return None
        chunks = key[len(prefix) :].split("/")
        for name, template in LAYOUT.items():
            slots = template.split("/")
            if len(slots) != len(chunks):
                continue
            ids: dict[str, str] = {}
            for slot, chunk in zip(slots, chunks, strict=True):
                if _is_slot(slot) and _ID.fullmatch(chunk):
                    ids[slot[1:-1]] = chunk
                elif slot != chunk:
                    break
            else:
                return name, ids
        return None

    def everything(self) -> str:
        return f"{self.root}/**"

    def alive(self, role: str, id: str) -> str:
        return self._fill("alive", role=role, id=id)

    def alive_all(self) -> str:
        return f"{self.root}/alive/**"

    def alive_role(self, role: str) -> str:
        return f"{self.root}/alive/{check_id(role, 'role')}/*"

    def cam_frame(self, cam: str) -> str:
        return self._fill("cam_frame", cam=cam)

    def cam_features(self, cam: str) -> str:
        return self._fill("cam_features", cam=cam)

    def cam_fault(self, cam: str) -> str:
        return self._fill("cam_fault", cam=cam)

    def sensor_fault(self, id: str) -> str:
        return self._fill("sensor_fault", id=id)

    def sensor_describe(self, id: str) -> str:
        return self._fill("sensor_describe", id=id)

    def sensor_cfp(self, id: str) -> str:
        return self._fill("sensor_cfp", id=id)

    def sensor_cfp_all(self) -> str:
        return self.pattern("sensor_cfp")

    def sensor_contract(self, id: str) -> str:
        return self._fill("sensor_contract", id=id)

    def sensor_measure(self, id: str) -> str:
        return self._fill("sensor_measure", id=id)

    def sensor_target(self, id: str) -> str:
        return self._fill("sensor_target", id=id)

    def robot_move(self) -> str:
        return self._fill("robot_move")

    def robot_insert(self) -> str:
        return self._fill("robot_insert")

    def robot_reset(self) -> str:
        return self._fill("robot_reset")

    def robot_take_over(self) -> str:
        return self._fill("robot_take_over")

    def sim_truth(self) -> str:
        return self._fill("sim_truth")

    def manager_telemetry(self, id: str) -> str:
        return self._fill("manager_telemetry", id=id)

    def manager_result(self, id: str) -> str:
        return self._fill("manager_result", id=id)

    def manager_task(self, id: str) -> str:
        return self._fill("manager_task", id=id)

    def manager_fusion(self, id: str) -> str:
        return self._fill("manager_fusion", id=id)

    def manager_control(self, id: str) -> str:
        """Where manager `id` takes pause and resume (a queryable)."""
        return self._fill("manager_control", id=id)

    def manager_history(self, id: str) -> str:
        """Where manager `id` answers what its current task published so far (a queryable)."""
        return self._fill("manager_history", id=id)

    def log(self, id: str, topic: str) -> str:
        """Where querier `id` republishes its queries on `topic` (e.g. 'cfp', 'measure')."""
        return self._fill("log", id=id, topic=topic)

    def log_all(self) -> str:
        return f"{self.root}/log/**"

    def parse_alive(self, key: str) -> tuple[str, str]:
        """(role, id) of a liveliness token key."""
        found = self.match(key)
        if found is None or found[0] != "alive":
            raise ProtocolError(f"{key!r} is not a liveliness key under {self.root!r}")
        return found[1]["role"], found[1]["id"]


def default_unit_id(camera: str) -> str:
    """The id of the sensor unit that watches `camera`, unless it is given another."""
    return check_id(f"unit-{camera}", "unit id")
