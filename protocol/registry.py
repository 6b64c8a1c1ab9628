"""Every concrete message type, indexed by its `kind` tag."""

from __future__ import annotations

from protocol.base import Message
from protocol.contract_net import (
    AcceptProposal,
    Agree,
    CallForProposals,
    Cancel,
    Failure,
    Propose,
    Refuse,
    RejectProposal,
)
from protocol.faults import CameraFault, FaultAck, SensorFault
from protocol.fusion_log import FusionStep, HistoryRequest, TaskHistory, TaskStart
from protocol.measurement import FeatureFrame, ImageFrame, Inform, MeasureRequest
from protocol.presence import UnitDescription
from protocol.robot import (
    InsertCommand,
    InsertResult,
    MoveCommand,
    MoveResult,
    ResetCommand,
    ResetResult,
    TakeOver,
    TakeOverResult,
    Truth,
)
from protocol.target import TargetFound, TargetNaming, TargetSearch, TargetTemplate
from protocol.telemetry import QueryLog, TaskControl, TaskControlAck, TaskResult, Telemetry

MESSAGE_TYPES: tuple[type[Message], ...] = (
    UnitDescription,
    CallForProposals,
    Propose,
    Refuse,
    AcceptProposal,
    RejectProposal,
    Cancel,
    Agree,
    Failure,
    MeasureRequest,
    Inform,
    FeatureFrame,
    ImageFrame,
    MoveCommand,
    MoveResult,
    InsertCommand,
    InsertResult,
    ResetCommand,
    ResetResult,
    TakeOver,
    TakeOverResult,
    Truth,
    CameraFault,
    SensorFault,
    FaultAck,
    Telemetry,
    TaskResult,
    QueryLog,
    TaskStart,
    FusionStep,
    HistoryRequest,
    TaskHistory,
    TaskControl,
    TaskControlAck,
    TargetNaming,
    TargetTemplate,
    TargetSearch,
    TargetFound,
)


def kind_of(cls: type[Message]) -> str:
    """The literal tag a message class writes in its `kind` field."""
    tag = cls.model_fields["kind"].default
    if not isinstance(tag, str) or tag == "":
        raise TypeError(f"{cls.__name__} has no literal kind tag")
    return tag


BY_KIND: dict[str, type[Message]] = {kind_of(cls): cls for cls in MESSAGE_TYPES}
