"""The sim's side of its views as IP cameras: an MJPEG server fed with every rendered picture."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable, Iterator

import cv2
import numpy as np

from agents.sources.mjpeg_server import MjpegServer, stream_url
from sim.contract import EncodedFrame, World
from sim.scenario import Scenario

log = logging.getLogger("sim.ip_cameras")


def as_jpeg(picture: EncodedFrame) -> bytes | None:
    """The picture as JPEG bytes (a PNG or raw one is encoded once more); None if it is none."""
    data = picture.data
    if not isinstance(data, bytes):
        return None
    if picture.encoding == "jpeg":
        return data
    raw = np.frombuffer(data, np.uint8)
    image = (raw.reshape(picture.height, picture.width, 3) if picture.encoding == "bgr8"
             else cv2.imdecode(raw, cv2.IMREAD_COLOR))
    ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])
    return jpeg.tobytes() if ok else None


@contextlib.contextmanager
def ip_cameras(world: World, port: int | None) -> Iterator[Callable[[EncodedFrame], None] | None]:
    """With a `port` (0: any free one), serve the world's views on loopback for as long as the
    block runs and give the function that takes each rendered picture; None without a port."""
    if port is None:
        yield None
        return
    server = MjpegServer(world.camera_ids, "127.0.0.1", port).start()
    for cam, url in server.urls.items():
        log.info("camera %s served at %s", cam, url)

    def picture(p: EncodedFrame) -> None:
        jpeg = as_jpeg(p)
        if jpeg is not None:
            server.publish(p.camera_id, jpeg)

    try:
        yield picture
    finally:
        server.close()


def served_over_http(scenario: Scenario, port: int) -> Scenario:
    """The scenario with every camera's source the sim's stream of it on loopback `port`."""
    cameras = tuple(c.model_copy(update={"source": stream_url("127.0.0.1", port, c.id)})
                    for c in scenario.cameras)
    return scenario.model_copy(update={"cameras": cameras})
