"""Pure decisions about frame sources: what a source text names, when a source cannot serve and
what the unit then says in its bids and measurement replies."""

from __future__ import annotations

import pytest

from agents.contract_net import Ability, ContractSide
from agents.contract_net.common import Refusal
from agents.sources.health import SourceStatus, paced_wait_s, source_refusal
from agents.sources.kinds import SourceKind, shown, source_kind
from protocol import AcceptProposal, CallForProposals, Failure, FailureCode, Refuse, RefuseCode, Stamper
from protocol.measurement import MeasureRequest


@pytest.mark.parametrize("text, kind", [
    (None, SourceKind.ZENOH), ("zenoh", SourceKind.ZENOH), ("0", SourceKind.DEVICE),
    ("/dev/video2", SourceKind.DEVICE), ("http://10.0.0.5:8080/video", SourceKind.STREAM),
    ("RTSP://cam/stream1", SourceKind.STREAM), ("runs/cam0.mkv", SourceKind.FILE),
])  # fmt: skip
def test_a_source_text_names_its_kind(text: str | None, kind: SourceKind) -> None:
    assert source_kind(text) is kind


def test_credentials_in_a_url_are_not_shown() -> None:
    assert shown("rtsp://admin:secret@10.0.0.5/s1") == "rtsp://10.0.0.5/s1"
    assert shown("http://10.0.0.5/v.mjpg") == "http://10.0.0.5/v.mjpg"


def test_a_source_is_judged_from_what_its_grab_thread_knew() -> None:
    never = SourceStatus("u", error="OpenCV could not open it")
    assert source_refusal(never, 5.0) == Refusal(RefuseCode.SOURCE_UNAVAILABLE,
                                                 "u is not open: OpenCV could not open it")
    opened = SourceStatus("u", opened_s=10.0)
    assert source_refusal(opened, 11.9, stall_s=2.0) is None  # no frame yet, not for long
    assert source_refusal(opened, 12.1, stall_s=2.0).code is RefuseCode.SOURCE_STALLED
    flowing = SourceStatus("u", opened_s=10.0, last_frame_s=20.0, frames=9)
    assert source_refusal(flowing, 21.0, stall_s=2.0) is None
    late = source_refusal(flowing, 22.5, stall_s=2.0)
    assert late.code is RefuseCode.SOURCE_STALLED and "for 2.5 s" in late.reason
    assert source_refusal(flowing, 99.0, stall_s=None) is None  # silence judged elsewhere
    ended = SourceStatus("f.mkv", opened_s=1.0, last_frame_s=2.0, ended=True, frames=40)
    assert source_refusal(ended, 2.1) == Refusal(RefuseCode.SOURCE_ENDED, "f.mkv ended after 40 frames")


def test_a_file_is_paced_at_its_frame_rate() -> None:
    assert paced_wait_s(100.0, 10, 20.0, 100.2) == pytest.approx(0.3)
    assert paced_wait_s(100.0, 10, 20.0, 101.0) == 0.0  # behind: at once
    assert paced_wait_s(100.0, 10, 0.0, 100.0) == 0.0  # no rate known
    assert paced_wait_s(100.0, 10, 90000.0, 100.0) == 0.0  # a nonsense rate


def _contracted(source: Refusal | None) -> ContractSide:
    able = Ability(sees_tool=True, sees_target=True, tracking_ok=True, quality=0.9, noise_px=0.3)
    side = ContractSide("u1", "cam0", ability=able)
    cfp = Stamper("m").make(CallForProposals, conversation_id="c1", manager_id="m", task_id="t",
                            reply_by_ns=10**18, max_contractors=3)
    side, _ = side.on_cfp(cfp, 1)
    award = Stamper("m").make(AcceptProposal, conversation_id="c1", contract_id="k1", unit_id="u1",
                              manager_id="m")
    side, agree = side.on_request(award, 2)
    assert agree.accepted
    return side.with_ability(Ability(**{**able.__dict__, "source": source}))


def _ask(side: ContractSide) -> Failure | None:
    req = Stamper("m").make(MeasureRequest, contract_id="k1", unit_id="u1", newer_than_ns=0,
                            timeout_ms=500)
    return side.screen_measure(req, 3)[1]


@pytest.mark.parametrize("code", [RefuseCode.SOURCE_UNAVAILABLE, RefuseCode.SOURCE_STALLED,
                                  RefuseCode.SOURCE_ENDED])
def test_a_source_fault_is_said_in_bids_and_measurement_replies(code: RefuseCode) -> None:
    side = _contracted(Refusal(code, "why"))
    cfp = Stamper("m2").make(CallForProposals, conversation_id="c2", manager_id="m", task_id="t",
                             reply_by_ns=10**18, max_contractors=3)
    _, bid = side.on_cfp(cfp, 4)
    assert isinstance(bid, Refuse) and bid.code is code  # named as the source, not as tracking
    failure = _ask(side)
    if code is RefuseCode.SOURCE_STALLED:
        assert failure is None  # it may deliver again within the deadline: the request waits
    else:
        assert failure is not None and failure.code is FailureCode(code.value)
    assert _ask(_contracted(None)) is None
