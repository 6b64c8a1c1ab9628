"""Every message agents exchange, the key layout, the codecs and the recording schemas."""

from protocol.base import (
    SCHEMA_VERSION,
    Ident,
    Message,
    ProtocolError,
    Record,
    Stamper,
    Vec2,
    Vec3,
    build,
)
from protocol.codec import MAX_JSON_BYTES, decode, decode_as, encode, payload_as_json
from protocol.contract_net import (
    AcceptProposal,
    Agree,
    CallForProposals,
    Cancel,
    ContractRequest,
    Failure,
    ProposalReply,
    Propose,
    Refuse,
    RejectProposal,
)
from protocol.faults import CameraFault, FaultKind, SensorFault
from protocol.fusion_log import FusionStep, TaskStart, ViewObservation
from protocol.image_codec import MAX_IMAGE_BYTES, decode_image_frame, encode_image_frame
from protocol.keys import LAYOUT, Keys, check_id
from protocol.measurement import (
    FeatureFrame,
    ImageEncoding,
    ImageFrame,
    Inform,
    MeasureReply,
    MeasureRequest,
)
from protocol.presence import UnitDescription, UnitState
from protocol.registry import BY_KIND, MESSAGE_TYPES, kind_of
from protocol.robot import InsertCommand, InsertResult, MoveCommand, MoveRefusal, MoveResult, Truth
from protocol.schemas import PUBLISHED, model_for_key, schema_for, schema_name
from protocol.telemetry import Event, EventKind, QueryLog, QueryReply, TaskResult, Telemetry

__all__ = [
    "BY_KIND",
    "LAYOUT",
    "MAX_IMAGE_BYTES",
    "MAX_JSON_BYTES",
    "MESSAGE_TYPES",
    "PUBLISHED",
    "SCHEMA_VERSION",
    "AcceptProposal",
    "Agree",
    "CallForProposals",
    "CameraFault",
    "Cancel",
    "ContractRequest",
    "Event",
    "EventKind",
    "Failure",
    "FaultKind",
    "FeatureFrame",
    "FusionStep",
    "Ident",
    "ImageEncoding",
    "ImageFrame",
    "Inform",
    "InsertCommand",
    "InsertResult",
    "Keys",
    "MeasureReply",
    "MeasureRequest",
    "Message",
    "MoveCommand",
    "MoveRefusal",
    "MoveResult",
    "ProposalReply",
    "Propose",
    "ProtocolError",
    "QueryLog",
    "QueryReply",
    "Record",
    "Refuse",
    "RejectProposal",
    "SensorFault",
    "Stamper",
    "TaskResult",
    "TaskStart",
    "Telemetry",
    "Truth",
    "UnitDescription",
    "UnitState",
    "Vec2",
    "Vec3",
    "ViewObservation",
    "build",
    "check_id",
    "decode",
    "decode_as",
    "decode_image_frame",
    "encode",
    "encode_image_frame",
    "kind_of",
    "model_for_key",
    "payload_as_json",
    "schema_for",
    "schema_name",
]
