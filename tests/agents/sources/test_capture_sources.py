"""OpenCV sources for real: an HTTP MJPEG stream from the sim's server, a stream that stops, a
wrong URL, a missing file and a file that ends; none of them makes a reader wait past its
timeout."""

from __future__ import annotations

import itertools
import time
from pathlib import Path

import cv2
import numpy as np

from agents.cell.launcher import free_tcp_port
from agents.sources.capture import CaptureSource
from agents.sources.mjpeg_server import MjpegServer, stream_url
from protocol import RefuseCode
from tests.conftest import wait_until


def picture(i: int) -> np.ndarray:
    """A frame that tells its number: a white square that walks along the image."""
    image = np.full((120, 160, 3), 40, np.uint8)
    cv2.rectangle(image, (10 + 4 * i, 40), (30 + 4 * i, 60), (255, 255, 255), cv2.FILLED)
    return image


def square_x(image: np.ndarray) -> float:
    """Where the square is (its centroid's column)."""
    bright = image[:, :, 1] > 128
    return float(np.nonzero(bright)[1].mean())


def jpeg(image: np.ndarray) -> bytes:
    return cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()


def refused(source: CaptureSource) -> RefuseCode | None:
    r = source.refusal(time.monotonic())
    return None if r is None else r.code


def test_a_stream_is_read_frame_after_frame_then_its_stop_is_a_stall() -> None:
    server = MjpegServer(["cam0"]).start()
    source = CaptureSource(server.urls["cam0"], stall_s=0.5)
    try:
        source.start()
        got: list[float] = []
        sent = 0

        def next_one() -> bool:  # serve one new frame and see it come through
            nonlocal sent
            server.publish("cam0", jpeg(picture(sent)))
            sent += 1
            frame = source.next(0.5)
            if frame is not None:
                got.append(square_x(frame.image))
            return len(got) >= 10

        wait_until(next_one, 20.0, "ten frames through the stream")
        # Each frame is the newest one served when it came: the square walks 4 px a frame.
        assert all(b > a for a, b in itertools.pairwise(got))
        assert refused(source) is None
        t0 = time.monotonic()  # the stream stops: nothing more is published
        wait_until(lambda: refused(source) is RefuseCode.SOURCE_STALLED, 5.0, "the stall")
        assert time.monotonic() - t0 < 2.0
        assert source.next(0.1) is None  # nothing hangs
    finally:
        source.close()
        server.close()
    # The server is gone: the stream breaks off and does not open again.
    wait_until(lambda: refused(source) in (RefuseCode.SOURCE_UNAVAILABLE, RefuseCode.SOURCE_STALLED),
               5.0, "unavailable")


def test_a_wrong_url_and_a_missing_file_are_unavailable_at_once() -> None:
    port = free_tcp_port()  # nobody listens there
    for text in (stream_url("127.0.0.1", port, "cam0"), "/nonexistent/cam0.mkv"):
        source = CaptureSource(text)
        try:
            t0 = time.monotonic()
            source.start()
            wait_until(lambda s=source: s.status.error, 10.0, f"{text} tried")
            assert refused(source) is RefuseCode.SOURCE_UNAVAILABLE
            assert source.next(0.05) is None
            assert time.monotonic() - t0 < 5.0  # the open's timeout bounds it
        finally:
            source.close()
    server = MjpegServer(["cam0"]).start()
    source = CaptureSource(stream_url("127.0.0.1", server.port, "nosuchcam"))
    try:
        source.start()  # the server is there, the camera is not: 404
        wait_until(lambda: source.status.error, 10.0, "the 404 tried")
        assert refused(source) is RefuseCode.SOURCE_UNAVAILABLE
    finally:
        source.close()
        server.close()


def test_a_file_plays_at_its_rate_and_ends(tmp_path: Path) -> None:
    path = tmp_path / "clip.mkv"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 25.0, (160, 120))
    assert writer.isOpened()
    for i in range(10):
        writer.write(picture(i))
    writer.release()
    source = CaptureSource(str(path))
    try:
        t0 = time.monotonic()
        source.start()
        wait_until(lambda: refused(source) is RefuseCode.SOURCE_ENDED, 10.0, "the end of the file")
        assert time.monotonic() - t0 >= 9 / 25.0  # played at 25 frames/s, not at once
        assert source.status.frames == 10
        assert "ended after 10 frames" in source.refusal(time.monotonic()).reason
    finally:
        source.close()
