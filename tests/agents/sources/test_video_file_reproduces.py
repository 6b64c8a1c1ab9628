"""A unit reading a video file made from a run's frames tracks them as it tracked the run.

The run: the rendered PyBullet cell's robot making the servo's three test moves and four
corrections towards the hole, one camera's frames after each move (and two while it stands),
tracked as a live unit tracks them (`agents.sources.sight`). The frames go into a file with
cv2.VideoWriter in FFV1, a lossless codec this OpenCV build both writes and reads (MJPG, mp4v
and XVID change pixels by up to 254 grey levels; FFV1, HFYU and PNG-in-AVI read back
bit-identical: measured); a unit's file source reads it back frame by frame and a fresh
tracker must find every point the same, to the bit."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from agents.sources.capture import CaptureSource
from agents.sources.frame import Frame, pixel_digest
from agents.sources.sight import sight
from agents.vision.frames import Seen
from agents.vision.view_tracker import ViewTracker, colour_spec
from protocol import RefuseCode
from sim.contract import EncodedFrame
from sim.pybullet_backend import PybulletBackend
from sim.scenario import load_scenario
from tests.conftest import wait_until

MOVES_MM = [(0.0, 0.0, 50.0), (50.0, 0.0, 0.0), (0.0, 50.0, 0.0),
            (-20.0, 20.0, -30.0), (-10.0, 20.0, -20.0), (-5.0, 10.0, -10.0), (-2.0, 4.0, -5.0)]
CAMERA = "cam1"


@pytest.fixture(scope="module")
def run_frames() -> list[np.ndarray]:
    """One camera's pictures of a run, decoded as a unit decodes the sim's frames."""
    scenario = load_scenario("pybullet")  # TinyRenderer: no EGL probe, seconds less to start
    scenario = scenario.model_copy(update={"render": scenario.render.model_copy(
        update={"renderer": "tiny"})})
    world = PybulletBackend(scenario)
    images = []

    def look() -> None:
        seen = world.observe(CAMERA)
        assert isinstance(seen, EncodedFrame) and seen.data is not None
        images.append(cv2.imdecode(np.frombuffer(seen.data, np.uint8), cv2.IMREAD_COLOR))

    try:
        look()
        look()
        for i, move in enumerate(MOVES_MM):
            answer = world.move(move, now_s=10.0 * (i + 1))
            assert answer.accepted, answer.reason
            look()
        look()
    finally:
        world.close()
    return images


def track(frames: list[Frame]) -> list[Seen]:
    tracker = ViewTracker(colour_spec(load_scenario("pybullet").tracking.target_colour), 96)
    return [sight(tracker, f)[0] for f in frames]


def points(seen: list[Seen]) -> list[tuple[object, object]]:
    return [(s.tool_px, s.target_px) for s in seen]


def test_a_unit_reading_a_video_of_the_run_tracks_it_as_in_the_run(run_frames: list[np.ndarray],
                                                                    tmp_path: Path) -> None:
    live = track([Frame(im, i, i, pixel_digest(im)) for i, im in enumerate(run_frames)])
    found = [s.tool_px for s in live if s.tool_px is not None]
    assert len(found) >= len(MOVES_MM) - 1, "the run's tracking must have found the tool"
    assert all(s.target_px is not None for s in live)

    path = tmp_path / f"{CAMERA}.mkv"
    height, width = run_frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 20.0, (width, height))
    assert writer.isOpened(), "this OpenCV build writes no FFV1"
    for image in run_frames:
        writer.write(image)
    writer.release()

    source = CaptureSource(str(path), every_frame=True)
    replayed: list[Frame] = []
    try:
        source.start()

        def read_all() -> bool:
            frame = source.next(0.2)
            if frame is not None:
                replayed.append(frame)
            return len(replayed) == len(run_frames) or source.status.ended

        wait_until(read_all, 60.0, "every frame of the file")
        wait_until(lambda: source.refusal(0.0) is not None, 10.0, "the file's end")
        assert source.refusal(0.0).code is RefuseCode.SOURCE_ENDED
    finally:
        source.close()
    assert len(replayed) == len(run_frames) and source.dropped == 0
    assert all(np.array_equal(f.image, im) for f, im in zip(replayed, run_frames, strict=True))
    assert points(track(replayed)) == points(live)
