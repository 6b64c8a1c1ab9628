"""What a camera channel shows: the frame a unit sees, as a CompressedImage's bytes and format.

A rendered frame's JPEG or PNG goes out as it came; raw BGR is compressed once. A kinematic
world sends no pixels, only the tracked image points (FeatureFrame): they are drawn on a plain
background of the frame's size, so the view shows what the unit was given.
"""

from __future__ import annotations

import cv2
import numpy as np

from protocol import FeatureFrame, ImageFrame

BACKGROUND = 48
JPEG_QUALITY = 80
TOOL_BGR, TARGET_BGR = (40, 40, 230), (40, 210, 230)


def _jpeg(image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:  # OpenCV encodes any 8-bit BGR image: a failure is a bug, not input
        raise RuntimeError("JPEG encoding failed")
    return data.tobytes()


def image_bytes(header: ImageFrame, pixels: bytes) -> tuple[bytes, str]:
    """(data, format) of an image frame for a CompressedImage."""
    if header.encoding == "bgr8":
        image = np.frombuffer(pixels, np.uint8).reshape(header.height, header.width, 3)
        return _jpeg(image), "jpeg"
    return pixels, header.encoding


def features_bytes(frame: FeatureFrame) -> tuple[bytes, str]:
    """(data, format): the frame's tool and target points drawn at their pixel positions."""
    image = np.full((frame.height, frame.width, 3), BACKGROUND, np.uint8)
    for point, colour in ((frame.target_px, TARGET_BGR), (frame.tool_px, TOOL_BGR)):
        if point is not None and all(np.isfinite(point)):
            centre = (round(point[0]), round(point[1]))
            cv2.circle(image, centre, 6, colour, -1, lineType=cv2.LINE_AA)
    return _jpeg(image), "jpeg"
