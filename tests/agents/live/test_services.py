"""The viewer's fault calls are checked as `netfusion inject` checks them, before anything is sent."""

from __future__ import annotations

import pytest

from agents.live import services
from protocol import Keys, Stamper


def never_sent(key, msg, wait_s):
    raise AssertionError(f"a bad request was sent to {key}")


@pytest.mark.parametrize(("payload", "why"), [
    (b"not json", "not JSON"),
    (b"[1]", "JSON object"),
    (b'{"fault": "noisy"}', "'target'"),
    (b'{"target": "cam0", "fault": "noisy", "level": "robot"}', "'level'"),
    (b'{"target": "cam0", "fault": "noisy", "params": {"sigma_px": "big"}}', "'params'"),
    (b'{"target": "cam0", "fault": "noisy", "wait_s": 0}', "'wait_s'"),
    (b'{"target": "cam0", "fault": "noisy", "params": {"bogus": 1}}', "bogus"),
    (b'{"target": "cam0", "fault": "no_such_fault"}', "no_such_fault"),
    (b'{"target": "cam/0", "fault": "noisy"}', "cam/0"),
])
def test_a_bad_request_is_refused_with_its_reason_and_not_sent(payload: bytes, why: str) -> None:
    with pytest.raises(services.ServiceError, match=why):
        services.call(payload, clear=False, keys=Keys("nf"), stamper=Stamper("view"), ask=never_sent)


def test_clear_takes_no_fault_and_no_params() -> None:
    request = b'{"target": "unit-cam0", "level": "sensor", "fault": "noisy", "params": {"sigma_px": 3}}'
    parsed = services.parse(request, clear=True)
    assert parsed == ("unit-cam0", "clear", [], "sensor", services.DEFAULT_WAIT_S)
