"""The messages of a target named in one view: one model per exchange, checked on its key."""

from __future__ import annotations

import base64

import pytest

from protocol import (
    SearchVolume,
    Stamper,
    TargetFound,
    TargetNaming,
    TargetSearch,
    TargetTemplate,
    decode,
    encode,
)
from protocol.base import ProtocolError
from protocol.key_rules import RULES, refusal, size_refusal
from protocol.keys import Keys
from protocol.target import MAX_TEMPLATE_B64

K = Keys("nf")
PNG = base64.b64encode(b"\x89PNG not checked here").decode()


def template(stamper: Stamper, **over) -> TargetTemplate:
    fields = dict(unit_id="unit-cam0", camera_id="cam0", pixel=(120.0, 80.0), box=(100, 60, 141, 101),
                  origin=(59, 19), width=123, height=123, png_b64=PNG)
    return stamper.make(TargetTemplate, **(fields | over))


def test_the_exchanges_round_trip_and_pass_their_key() -> None:
    s = Stamper("manager")
    naming = s.make(TargetNaming, contract_id="c1", unit_id="unit-cam0", pixel=(120.0, 80.0),
                    box=(100, 60, 141, 101), margin_px=41)
    t = template(Stamper("unit-cam0"))
    fit = tuple(float(i) for i in range(12))
    search = s.make(TargetSearch, contract_id="c2", unit_id="unit-cam1", template=t, named_fit=fit,
                    own_fit=fit, volume=SearchVolume(lo_mm=(-1.0, -1.0, -1.0), hi_mm=(1.0, 1.0, 1.0)))
    found = Stamper("unit-cam1").make(TargetFound, contract_id="c2", unit_id="unit-cam1",
                                      camera_id="cam1", pixel=(300.5, 200.25), score=0.8, line_px=0.4)
    for msg in (naming, t, search, found):
        assert decode(encode(msg), type(msg)) == msg
    key = K.sensor_target("unit-cam1")
    assert refusal(K, key, "target_search", "manager") == ""
    assert refusal(K, key, "target_found", "unit-cam1", reply=True) == ""
    assert refusal(K, key, "failure", "unit-cam1", reply=True) == ""
    assert "from unit-cam2" in refusal(K, key, "target_found", "unit-cam2", reply=True)
    assert "kind target_found" in refusal(K, key, "target_found", "manager")
    # A search carries its template: well within the key's limit for the largest patch.
    assert size_refusal(K, key, len(encode(search))) == ""
    assert RULES["sensor_target"].max_bytes >= 2 * MAX_TEMPLATE_B64


@pytest.mark.parametrize(
    ("over", "why"),
    [
        ({"origin": (110, 19)}, "not inside the patch"),
        ({"box": (100, 60, 103, 101)}, "at least 5 x 5"),
        ({"png_b64": "not base64!"}, "not base64"),
        ({"width": 600}, "less than or equal to 512"),
    ],
)
def test_a_template_that_cannot_be_used_is_refused(over: dict, why: str) -> None:
    with pytest.raises(ProtocolError, match=why):
        template(Stamper("unit-cam0"), **over)


def test_a_search_needs_two_whole_fits_and_an_ordered_volume() -> None:
    s = Stamper("manager")
    t = template(Stamper("unit-cam0"))
    ok = dict(contract_id="c2", unit_id="unit-cam1", template=t, named_fit=(0.0,) * 12,
              own_fit=(0.0,) * 12, volume=SearchVolume(lo_mm=(0.0,) * 3, hi_mm=(1.0,) * 3))
    with pytest.raises(ProtocolError, match="named_fit"):
        s.make(TargetSearch, **(ok | {"named_fit": (0.0,) * 11}))
    with pytest.raises(ValueError, match="below hi_mm"):
        SearchVolume(lo_mm=(0.0, 2.0, 0.0), hi_mm=(1.0, 1.0, 1.0))
