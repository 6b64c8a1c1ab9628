"""The shipped Foxglove layout is the one the builder makes, and it names the view's topics."""

from __future__ import annotations

import json

from agents.live.interest import ANNOTATIONS, CONTRACTS, EVENTS, FILTER, IMAGE, SCENE, camera_topic
from agents.live.layout import SHIPPED, SHIPPED_CAMERAS, layout
from agents.live.services import CLEAR, INJECT


def test_the_shipped_layout_is_built_from_the_views_own_names() -> None:
    shipped = json.loads(SHIPPED.read_text())
    assert shipped == json.loads(layout(SHIPPED_CAMERAS).to_json())
    text = json.dumps(shipped)
    for cam in SHIPPED_CAMERAS:
        assert camera_topic(cam, IMAGE) in text and camera_topic(cam, ANNOTATIONS) in text
        assert f"{FILTER}.nis.{cam}" in text
    for name in (SCENE, EVENTS, CONTRACTS, INJECT, CLEAR):
        assert f'"{name}' in text
