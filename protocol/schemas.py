"""JSON Schemas of the messages (for MCAP channels) and which message a key carries."""

from __future__ import annotations

import json
from functools import cache

from protocol.base import Message, ProtocolError
from protocol.faults import CameraFault, SensorFault
from protocol.fusion_log import FusionStep, TaskStart
from protocol.keys import Keys
from protocol.measurement import FeatureFrame, ImageFrame
from protocol.presence import UnitDescription
from protocol.registry import BY_KIND
from protocol.robot import Truth
from protocol.telemetry import QueryLog, TaskResult, Telemetry

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
SCHEMA_NAMESPACE = "netfusion"

# Keys that carry published samples; queryables are seen by a recorder through `log` keys.
PUBLISHED: dict[str, type[Message]] = {
    "cam_frame": ImageFrame,
    "cam_features": FeatureFrame,
    "cam_fault": CameraFault,
    "sensor_fault": SensorFault,
    "sensor_describe": UnitDescription,
    "sim_truth": Truth,
    "manager_telemetry": Telemetry,
    "manager_result": TaskResult,
    "manager_task": TaskStart,
    "manager_fusion": FusionStep,
    "log": QueryLog,
}


def _model(kind_or_model: str | type[Message]) -> type[Message]:
    if isinstance(kind_or_model, str):
        if kind_or_model not in BY_KIND:
            raise ProtocolError(f"unknown message kind {kind_or_model!r}")
        return BY_KIND[kind_or_model]
    if kind_or_model not in BY_KIND.values():
        raise ProtocolError(f"{kind_or_model!r} is not a registered message type")
    return kind_or_model


def _name(cls: type[Message]) -> str:
    return f"{SCHEMA_NAMESPACE}.{cls.__name__}"


@cache
def _schema(cls: type[Message]) -> tuple[str, bytes]:
    schema = {"$schema": JSON_SCHEMA_DIALECT, **cls.model_json_schema(mode="serialization")}
    return _name(cls), json.dumps(schema, sort_keys=True).encode()


def schema_for(kind_or_model: str | type[Message]) -> tuple[str, bytes]:
    """(schema name, JSON Schema bytes) of a message kind or class, as pydantic generates it."""
    return _schema(_model(kind_or_model))


def schema_name(kind_or_model: str | type[Message]) -> str:
    """Just the schema name, e.g. 'netfusion.Propose'."""
    return _name(_model(kind_or_model))


def model_for_key(keys: Keys, key: str) -> type[Message] | None:
    """The message type published on a concrete key; None for queryables and foreign keys.

    On a `cam_frame` key the payload is the binary image framing, not JSON.
    """
    found = keys.match(key)
    return PUBLISHED.get(found[0]) if found else None

