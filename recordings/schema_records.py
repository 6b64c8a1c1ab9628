"""MCAP schema records: JSON schemas of protocol messages, protobuf descriptors of foxglove."""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cache

from google.protobuf.message import Message as ProtobufMessage
from mcap.well_known import SchemaEncoding
from mcap_protobuf.schema import build_file_descriptor_set

from protocol.base import ProtocolError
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


@cache
def json_schema_for_kind(kind: str) -> SchemaSpec:
    """The protocol's JSON schema for `kind`; a permissive object schema for unknown kinds.

    An unknown kind (a newer peer, a foreign publisher) is still recorded and browsable; its
    schema is named after the kind so that it does not pose as a protocol message.
    """
    try:
        name, data = schema_for(kind)
    except ProtocolError:
        permissive = json.dumps({"title": kind, "type": "object"}).encode()
        return SchemaSpec(f"unknown.{kind}", SchemaEncoding.JSONSchema, permissive)
    return SchemaSpec(name, SchemaEncoding.JSONSchema, data)
