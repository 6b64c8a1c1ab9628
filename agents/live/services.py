"""Calls the viewer offers: inject a fault, clear it, pause and resume the task. JSON in, JSON out.

A call runs the same confirmed exchange as `netfusion inject` (`fault_message`, then
`ask_fault`): the parameters are checked against the fault registry before anything is sent,
the target answers applied or refused, and the exchange is published as a QueryLog (the live
view's events and the recording show it).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

from agents.cli import EXIT_FAILED, EXIT_OK, EXIT_UNTAKEN
from agents.cli.inject import fault_message
from netfusion.errors import ConfigError
from protocol import FaultAck, Keys, ProtocolError, Stamper, TaskControl, TaskControlAck

INJECT, CLEAR = "/netfusion/inject", "/netfusion/clear"
PAUSE, RESUME = "/netfusion/pause", "/netfusion/resume"
DEFAULT_MANAGER = "manager"
DEFAULT_WAIT_S = 5.0
MAX_WAIT_S = 30.0

INJECT_REQUEST: dict[str, Any] = {
    "type": "object",
    "properties": {
        "target": {"type": "string", "description": "camera id, or unit id with level sensor"},
        "fault": {"type": "string", "description": "a fault of the registry (noisy, frozen, ...)"},
        "params": {"type": "object", "additionalProperties": {"type": "number"}},
        "level": {"type": "string", "enum": ["camera", "sensor"]},
        "wait_s": {"type": "number"},
    },
    "required": ["target", "fault"],
}
CLEAR_REQUEST: dict[str, Any] = {
    "type": "object",
    "properties": {k: INJECT_REQUEST["properties"][k] for k in ("target", "level", "wait_s")},
    "required": ["target"],
}
CONTROL_REQUEST: dict[str, Any] = {
    "type": "object",
    "properties": {"manager": {"type": "string", "description": f"manager id (default {DEFAULT_MANAGER})"},
                   "wait_s": INJECT_REQUEST["properties"]["wait_s"]},
}
RESPONSE: dict[str, Any] = {
    "type": "object",
    "properties": {
        "exit_code": {"type": "integer", "description": "as `netfusion inject` would end"},
        "answers": {"type": "array"},
        "error": {"type": "string"},
    },
}

Ask = Callable[[str, Any, float], list[tuple[str, FaultAck]]]
"""(key, fault message, wait in s) -> the answers: the confirmed exchange."""


class ServiceError(ValueError):
    """A request that cannot be sent (the message says why); the caller sees it as an error."""


def parse(payload: bytes, *, clear: bool) -> tuple[str, str, list[str], str, float]:
    """(target, fault, NAME=VALUE items, level, wait) of a request; ServiceError if malformed."""
    try:
        req = json.loads(payload or b"{}")
    except (ValueError, UnicodeDecodeError) as e:
        raise ServiceError(f"request is not JSON: {e}") from None
    if not isinstance(req, dict):
        raise ServiceError("request must be a JSON object")
    target, level = req.get("target"), req.get("level", "camera")
    fault = "clear" if clear else req.get("fault")
    params = {} if clear else req.get("params", {})
    wait = req.get("wait_s", DEFAULT_WAIT_S)
    if not isinstance(target, str) or not isinstance(fault, str):
        raise ServiceError("request needs 'target' and 'fault' strings")
    if level not in ("camera", "sensor"):
        raise ServiceError("'level' is camera or sensor")
    if not isinstance(params, dict) or not all(isinstance(v, int | float) for v in params.values()):
        raise ServiceError("'params' maps names to numbers")
    if not isinstance(wait, int | float) or not 0 < wait <= MAX_WAIT_S:
        raise ServiceError(f"'wait_s' is a number in (0, {MAX_WAIT_S:g}]")
    return target, fault, [f"{k}={v}" for k, v in params.items()], level, float(wait)


def call(payload: bytes, *, clear: bool, keys: Keys, stamper: Stamper, ask: Ask) -> bytes:
    """Run one call; the JSON response (exit code and every answer). A bad request raises
    ServiceError, which the server returns to the client as the call's error."""
    target, fault, items, level, wait = parse(payload, clear=clear)
    try:
        key, msg = fault_message(keys, stamper, target, fault, items, level)
    except ConfigError as e:
        raise ServiceError(str(e)) from None
    answers = ask(key, msg, wait)
    applied = all(ack.applied for _, ack in answers)
    code = EXIT_UNTAKEN if not answers else EXIT_OK if applied else EXIT_FAILED
    shown = {"target", "fault", "level", "code", "params", "reason"}
    return json.dumps({
        "exit_code": code,
        "answers": [ack.model_dump(mode="json", include=shown) for _, ack in answers],
    }).encode()


AskControl = Callable[[str, TaskControl, float], list[tuple[str, TaskControlAck]]]


def control(payload: bytes, *, action: str, keys: Keys, stamper: Stamper, ask: AskControl) -> bytes:
    """Pause or resume a manager's task: the manager answers whether it is paused now (a
    paused manager ends the move under way, then waits). Exit code 4: no manager answered."""
    try:
        req = json.loads(payload or b"{}")
    except (ValueError, UnicodeDecodeError) as e:
        raise ServiceError(f"request is not JSON: {e}") from None
    if not isinstance(req, dict):
        raise ServiceError("request must be a JSON object")
    manager, wait = req.get("manager", DEFAULT_MANAGER), req.get("wait_s", DEFAULT_WAIT_S)
    if not isinstance(wait, int | float) or not 0 < wait <= MAX_WAIT_S:
        raise ServiceError(f"'wait_s' is a number in (0, {MAX_WAIT_S:g}]")
    try:
        key = keys.manager_control(manager)
        msg = stamper.make(TaskControl, manager_id=manager, action=action)
    except (ProtocolError, ValueError) as e:
        raise ServiceError(f"bad request: {e}") from None
    answers = ask(key, msg, float(wait))
    return json.dumps({
        "exit_code": EXIT_OK if answers else EXIT_UNTAKEN,
        "answers": [ack.model_dump(mode="json", include={"manager_id", "task_id", "paused", "iteration"})
                    for _, ack in answers],
    }).encode()
