"""MCAP schema records: JSON schemas of protocol messages, protobuf descriptors of foxglove."""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cache, lru_cache

from google.protobuf.message import Message as ProtobufMessage
from mcap.well_known import SchemaEncoding
from mcap_protobuf.schema import build_file_descriptor_set

from protocol.base import ProtocolError
from protocol.registry import BY_KIND
from protocol.schemas import schema_for

RAW_ENCODING = "application/octet-stream"
"""Message encoding of channels that keep payloads nobody could decode, byte for byte."""


@dataclass(frozen=True)
class SchemaSpec:
    """The three fields of an MCAP schema record."""

    name: str
    encoding: str
    data: bytes


@cache
def protobuf_schema(message_class: type[ProtobufMessage]) -> SchemaSpec:
    """A protobuf schema record: full type name and the FileDescriptorSet with dependencies."""
    descriptor_set = build_file_descriptor_set(message_class)
    return SchemaSpec(
        name=message_class.DESCRIPTOR.full_name,
        encoding=SchemaEncoding.Protobuf,
        data=descriptor_set.SerializeToString(),
    )


UNKNOWN_PREFIX = "unknown."
"""Schema names of kinds the protocol does not know start with this."""
MAX_KIND_NAME = 64
"""An unknown kind longer than this (or not a plain name) gets the shared schema below."""

UNKNOWN_KIND_SCHEMA = SchemaSpec(
    "unknown", SchemaEncoding.JSONSchema, json.dumps({"type": "object"}).encode()
)
"""The one schema of JSON objects whose kind the protocol does not know and that get none
of their own (a flood of made-up kinds must not make a schema each)."""


def is_known_kind(kind: str) -> bool:
    """True for a kind the protocol defines (pure)."""
    return kind in BY_KIND


def _nameable(kind: str) -> bool:
    return 0 < len(kind) <= MAX_KIND_NAME and all(c.isalnum() or c in "._-" for c in kind)


@lru_cache(maxsize=256)
def _protocol_schema(kind: str) -> SchemaSpec:
    name, data = schema_for(kind)
    return SchemaSpec(name, SchemaEncoding.JSONSchema, data)


def json_schema_for_kind(kind: str) -> SchemaSpec:
    """The protocol's JSON schema for `kind`; a permissive object schema for unknown kinds.

    An unknown kind (a newer peer, a foreign publisher) is still recorded and browsable. With a
    short plain name its schema is named after the kind, so that it does not pose as a protocol
    message; any other unknown kind shares `UNKNOWN_KIND_SCHEMA`.
    """
    if is_known_kind(kind):
        try:
            return _protocol_schema(kind)
        except ProtocolError:
            pass
    if _nameable(kind):
        permissive = json.dumps({"title": kind, "type": "object"}).encode()
        return SchemaSpec(UNKNOWN_PREFIX + kind, SchemaEncoding.JSONSchema, permissive)
    return UNKNOWN_KIND_SCHEMA
