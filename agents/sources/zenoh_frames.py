"""The sim's rendered frames over Zenoh as a `FrameSource` (today's path, wrapped).

Zenoh's callback only drops the payload into a latest-only mailbox (decoding there would stall
all receiving in the process); `next` decodes on the unit's tracking thread. A silent key is not
judged here: the sim publishes at its own pace, and a measurement that gets no newer frame fails
by its deadline, as it always did.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np
import zenoh

from agents.contract_net.common import Refusal
from agents.sources.frame import Frame, pixel_digest
from agents.vision.frames import Latest
from protocol.base import ProtocolError
from protocol.image_codec import decode_image_frame

Admit = Callable[[str, int], str]
"""A key's gate: '' to pass a payload of that many bytes on that key, else why not."""


class ZenohFrames:
    """Frames of one camera from the sim's `cam/<id>/frame` key, each passed by `admit` (the
    key's size and rate) before it is kept: decoding waits for the tracker's thread."""

    def __init__(self, session: zenoh.Session, key: str, camera_id: str,
                 admit: Admit | None = None) -> None:
        self.session, self.key, self.camera_id, self.admit = session, key, camera_id, admit
        self.where = f"zenoh {key}"
        self._box: Latest[bytes] = Latest()
        self._sub: zenoh.Subscriber | None = None

    def start(self) -> None:
        self._sub = self.session.declare_subscriber(self.key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        if self.admit is None or not self.admit(str(sample.key_expr), len(payload)):
            self._box.put(payload)

    def next(self, timeout_s: float) -> Frame | None:
        """The newest frame; ProtocolError for a payload that is not one of this camera."""
        payload = self._box.take(timeout_s)
        return None if payload is None else decode_frame(payload, self.camera_id)

    def refusal(self, now_s: float) -> Refusal | None:
        return None

    def close(self) -> None:
        self._box.close()
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None


def decode_frame(payload: bytes, camera_id: str) -> Frame:
    """One framed image of `camera_id` (header and encoded pixels) as a Frame."""
    header, pixels = decode_image_frame(payload)
    if header.camera_id != camera_id:
        raise ProtocolError(f"frame of camera {header.camera_id} on {camera_id}'s key")
    raw = np.frombuffer(pixels, np.uint8)
    if header.encoding == "bgr8":
        image = raw.reshape(header.height, header.width, 3)
    else:
        image = cv2.imdecode(raw, cv2.IMREAD_COLOR)
    if image is None or image.shape[:2] != (header.height, header.width):
        raise ProtocolError(f"{header.encoding} data does not decode to the header's size")
    return Frame(image, header.frame_seq, header.capture_ns, pixel_digest(pixels), header.world_id)
