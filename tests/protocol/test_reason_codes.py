"""Reason codes: a Refuse, a Failure and the manager's events carry a code beside their text;
the code decides, the text explains. Round trips, the units' codes, and no decision on prose."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from agents.contract_net import Ability, ContractSide
from agents.contract_net.common import BOTH, Needs, Refusal
from agents.vision.frames import Seen, Unmeasured, measure
from protocol import (
    CallForProposals,
    Event,
    EventKind,
    Failure,
    FailureCode,
    ProtocolError,
    Refuse,
    RefuseCode,
    Stamper,
    decode,
    decode_as,
    encode,
)
from sim.scenario import view_fault, view_refusal

ROOT = Path(__file__).parents[2]


@pytest.mark.parametrize("code", list(RefuseCode))
def test_every_refuse_code_survives_the_wire(code: RefuseCode) -> None:
    msg = Stamper("u1").make(Refuse, conversation_id="c1", unit_id="u1", code=code, reason="why")
    back = decode(encode(msg), Refuse)
    assert back == msg and back.code is code


@pytest.mark.parametrize("code", list(FailureCode))
def test_every_failure_code_survives_the_wire(code: FailureCode) -> None:
    msg = Stamper("u1").make(Failure, contract_id="k1", unit_id="u1", code=code, reason="why")
    back = decode(encode(msg), Failure)
    assert back == msg and back.code is code


def test_a_refuse_or_failure_without_a_known_code_is_refused() -> None:
    ok = encode(Stamper("u1").make(Failure, contract_id="k1", unit_id="u1",
                                   code=FailureCode.NO_FRAME, reason="late"))
    for bad in (ok.replace(b'"code":"no_frame",', b""), ok.replace(b"no_frame", b"late")):
        with pytest.raises(ProtocolError, match="code"):
            decode_as(bad, Failure)
    with pytest.raises(ProtocolError, match="code"):
        Stamper("u1").make(Refuse, conversation_id="c1", unit_id="u1", reason="busy")


@pytest.mark.parametrize("kind, code", [
    *((EventKind.REFUSE, c) for c in RefuseCode),
    *((k, c) for k in (EventKind.FAILURE, EventKind.CANCEL, EventKind.LATE) for c in FailureCode),
])  # fmt: skip
def test_an_event_keeps_its_code_and_the_enum_its_kind_names(kind: EventKind, code: str) -> None:
    event = Event(kind=kind, unit_id="u1", detail="d", iteration=2, code=code)
    back = Event.model_validate_json(event.model_dump_json())
    assert back == event and back.code is code
    # "tracking" is in both enums: a refuse event's is a RefuseCode, any other a FailureCode
    want = RefuseCode if kind is EventKind.REFUSE else FailureCode
    assert type(back.code) is want


def test_events_of_old_recordings_have_no_code_and_a_wrong_one_is_refused() -> None:
    old = Event.model_validate_json('{"kind":"failure","unit_id":"u1","detail":"x","iteration":0}')
    assert old.code is None
    with pytest.raises(ValueError, match="RefuseCode"):
        Event(kind=EventKind.REFUSE, iteration=0, code=FailureCode.FROZEN)
    with pytest.raises(ValueError, match="FailureCode"):
        Event(kind=EventKind.FAILURE, iteration=0, code=RefuseCode.BUSY)


def _seen(n: int, tool: bool, target: bool) -> list[Seen]:
    return [Seen(i, i + 1, (1.0, 2.0) if tool else None, (3.0, 4.0) if target else None)
            for i in range(n)]


def test_measure_says_why_not_with_a_code() -> None:
    def code(frames: list[Seen], needs_target: bool = True) -> FailureCode | None:
        got = measure(frames, want=4, needs_target=needs_target)
        return got.code if isinstance(got, Unmeasured) else None

    assert code([]) is FailureCode.NO_FRAME
    assert code(_seen(4, tool=False, target=True)) is FailureCode.NO_TOOL
    assert code(_seen(4, tool=True, target=False)) is FailureCode.NO_TARGET
    assert code(_seen(4, tool=True, target=False), needs_target=False) is None
    assert code(_seen(4, tool=True, target=True)) is None


@pytest.mark.parametrize("ability, needs, want", [
    (Ability(True, True, False), BOTH, RefuseCode.TRACKING),
    (Ability(False, True, True), BOTH, RefuseCode.NO_TOOL),
    (Ability(True, False, True), BOTH, RefuseCode.NO_TARGET),
    (Ability(False, False, True), BOTH, RefuseCode.NO_TOOL_OR_TARGET),
    (Ability(False, False, True), Needs(tool=False, target=True), RefuseCode.NO_TARGET),
    (Ability(True, False, True), Needs(tool=True, target=False), None),
])  # fmt: skip
def test_a_unit_refuses_and_fails_with_the_code_of_its_shortfall(
    ability: Ability, needs: Needs, want: RefuseCode | None
) -> None:
    why = ability.cannot_serve(needs)
    assert (why and why.code) == want
    cfp = CallForProposals(sender="mgr", seq=0, stamp_ns=0, conversation_id="mgr.r1",
                           manager_id="mgr", task_id="t", reply_by_ns=9, max_contractors=1,
                           needs_tool=needs.tool, needs_target=needs.target)
    _, reply = ContractSide("u0", "c0").with_ability(ability).on_cfp(cfp, 1)
    assert (reply.code if isinstance(reply, Refuse) else None) == want
    if why is not None:  # met during a contract, the same shortfall is a Failure of that value
        assert why.as_failure.value == want


def test_only_busy_and_term_have_no_failure_of_their_value() -> None:
    """A held contract can fail for every shortfall a cfp can be refused for, but BUSY and TERM:
    they are about the caller (another manager holds the unit, a newer term drives the task),
    not the view; a contract of an older term is void, not failed."""
    failing = {c for c in RefuseCode if c.value in {f.value for f in FailureCode}}
    assert set(RefuseCode) - failing == {RefuseCode.BUSY, RefuseCode.TERM}
    with pytest.raises(ValueError):
        _ = Refusal(RefuseCode.BUSY, "contracted elsewhere").as_failure


@pytest.mark.parametrize("eye, at, up, field", [
    ((1, 2, 3), (1, 2, 3), (0, 0, 1), "look_at_mm"),
    ((0, 0, 1000), (0, 0, 0), (0, 0, 1), "up"),
    ((1000, 0, 0), (0, 0, 0), (0, 0, 0), "up"),
    ((float("nan"), 0, 0), (0, 0, 0), (0, 0, 1), "eye_mm"),
    ((1000, 0, 0), (0, 0), (0, 0, 1), "look_at_mm"),
])  # fmt: skip
def test_a_pose_without_a_view_names_its_field(eye, at, up, field: str) -> None:
    fault = view_fault(eye, at, up)
    assert fault is not None and fault.field == field and fault.why == view_refusal(eye, at, up)
    assert view_fault((1000, 0, 0), (0, 0, 0), (0, 0, 1)) is None


PROSE_NAMES = {"reason", "why", "detail"}
KNOWN_PROSE_DECISIONS: set[tuple[str, str]] = set()


def _prose(node: ast.AST) -> bool:
    name = node.attr if isinstance(node, ast.Attribute) else getattr(node, "id", None)
    return name in PROSE_NAMES


def prose_decisions(root: Path, base: Path = ROOT) -> set[tuple[str, str]]:
    """Comparisons (==, !=, in, not in) and startswith/endswith on a reason's text, by file
    (relative to `base`)."""
    found = set()
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            compares = isinstance(node, ast.Compare) and any(
                _prose(x) for x in (node.left, *node.comparators)
            ) and not all(isinstance(op, ast.Is | ast.IsNot) for op in node.ops)
            affix = (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                     and node.func.attr in ("startswith", "endswith") and _prose(node.func.value))
            if compares or affix:
                found.add((str(path.relative_to(base)), ast.unparse(node)))
    return found


def test_no_control_decision_compares_prose(tmp_path: Path) -> None:
    """The agents, the core, the protocol, the recordings and the sim (with the scenario, which
    was scanned in the core before it moved there) decide on codes, never on text."""
    found = set().union(*(prose_decisions(ROOT / d) for d in ("agents", "netfusion", "protocol",
                                                             "recordings", "sim")))
    assert found == KNOWN_PROSE_DECISIONS
    # the scan does see one: it is not a test that cannot fail
    (tmp_path / "decides.py").write_text("if track.ok or 'ratio' in track.reason:\n    pass\n")
    assert prose_decisions(tmp_path, tmp_path) == {("decides.py", "'ratio' in track.reason")}
