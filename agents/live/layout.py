"""The Foxglove layout of the live view, built with the SDK's typed layout API (so its fields are
Foxglove's own): the cameras with their overlays, the 3D scene, the filter's plots, the contract
table, the events, and the fault calls.

    python -m agents.live.layout CAMERA... > layout.json

`netfusion.layout.json` beside this module is the layout of the rendered cell (cam0, cam1, cam2).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path

import foxglove.layouts as fl

from agents.live.interest import ANNOTATIONS, CONTRACTS, EVENTS, FILTER, IMAGE, SCENE, camera_topic
from agents.live.services import CLEAR, INJECT

SHIPPED = Path(__file__).with_name("netfusion.layout.json")
SHIPPED_CAMERAS = ("cam0", "cam1", "cam2")


def _camera(cam: str) -> fl.SplitItem:
    return fl.SplitItem(content=fl.ImagePanel(title=cam, config=fl.ImageConfig(image_mode=fl.ImageModeConfig(
        image_topic=camera_topic(cam, IMAGE),
        annotations={camera_topic(cam, ANNOTATIONS): fl.ImageAnnotationSettings(visible=True)},
        synchronize=True))))


def _plot(title: str, paths: list[str]) -> fl.SplitItem:
    return fl.SplitItem(content=fl.PlotPanel(title=title, config=fl.PlotConfig(
        paths=[fl.PlotSeries(value=p) for p in paths], show_legend=True)))


def layout(cameras: Sequence[str]) -> fl.Layout:
    views = fl.SplitContainer(direction="row", items=[_camera(c) for c in cameras])
    three_d = fl.ThreeDeePanel(title="scene", config=fl.ThreeDeeConfig(
        follow_tf="world", topics={SCENE: fl.BaseRendererSceneUpdateTopicSettings(visible=True)}))
    plots = fl.SplitContainer(direction="column", items=[
        _plot("distance to the goal (mm)", [f"{FILTER}.distance_mm", f"{FILTER}.distance_sigma_mm"]),
        _plot("NIS per view", [f"{FILTER}.nis.{c}" for c in cameras]),
        _plot("residual per view (px)", [f"{FILTER}.residual_norm_px.{c}" for c in cameras]),
    ])
    side = fl.TabContainer(tabs=[
        fl.TabItem(title="events", content=fl.LogPanel(config=fl.LogConfig(topic_to_render=EVENTS))),
        fl.TabItem(title="contracts", content=fl.RawMessagesPanel(config=fl.RawMessagesConfig(
            topic_path=CONTRACTS, expansion="all"))),
        fl.TabItem(title="faults", content=fl.SplitContainer(direction="column", items=[
            fl.SplitItem(content=fl.ServiceCallPanel(title="inject", config=fl.ServiceCallConfig(
                service_name=INJECT, button_text="inject",
                request_payload=json.dumps({"target": cameras[0], "fault": "noisy",
                                            "params": {"sigma_px": 5}})))),
            fl.SplitItem(content=fl.ServiceCallPanel(title="clear", config=fl.ServiceCallConfig(
                service_name=CLEAR, button_text="clear",
                request_payload=json.dumps({"target": cameras[0]})))),
        ])),
    ])
    bottom = fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=2, content=three_d), fl.SplitItem(proportion=2, content=plots),
        fl.SplitItem(proportion=1, content=side)])
    return fl.Layout(content=fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=1, content=views), fl.SplitItem(proportion=2, content=bottom)]))


def main(argv: list[str]) -> int:
    print(layout(argv or SHIPPED_CAMERAS).to_json())
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
