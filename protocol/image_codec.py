"""Binary framing of an image: magic, header length, JSON `ImageFrame` header, pixel bytes."""

from __future__ import annotations

import struct

from protocol.base import ProtocolError
from protocol.codec import decode_as, encode
from protocol.measurement import ImageFrame

MAGIC = b"NFI1"
MAX_HEADER_BYTES = 1 << 16
MAX_IMAGE_BYTES = 64 << 20
_PREFIX = struct.Struct(">4sI")

# Cheap signature checks catch a garbage or mislabelled payload before a decoder sees it.
_SIGNATURES = {"png": b"\x89PNG\r\n\x1a\n", "jpeg": b"\xff\xd8\xff"}


def _check_pixels(header: ImageFrame, data: bytes) -> None:
    if not data:
        raise ProtocolError("image frame carries no pixel data")
    if len(data) > MAX_IMAGE_BYTES:
        raise ProtocolError(f"image data is {len(data)} bytes (limit {MAX_IMAGE_BYTES})")
    if header.encoding == "bgr8":
        want = header.width * header.height * 3
        if len(data) != want:
            raise ProtocolError(
                f"bgr8 {header.width}x{header.height} needs {want} bytes, got {len(data)}"
            )
    elif not data.startswith(_SIGNATURES[header.encoding]):
        raise ProtocolError(f"image data does not start with a {header.encoding} signature")


def encode_image_frame(header: ImageFrame, data: bytes) -> bytes:
    """Frame an encoded image with its header into one payload."""
    _check_pixels(header, bytes(data))
    head = encode(header)
    if len(head) > MAX_HEADER_BYTES:
        raise ProtocolError(f"image header is {len(head)} bytes (limit {MAX_HEADER_BYTES})")
    return _PREFIX.pack(MAGIC, len(head)) + head + bytes(data)


def decode_image_frame(payload: bytes | bytearray | memoryview) -> tuple[ImageFrame, bytes]:
    """Split a framed payload into its validated header and its pixel bytes."""
    data = bytes(payload)
    if len(data) < _PREFIX.size:
        raise ProtocolError(f"image payload of {len(data)} bytes is shorter than its prefix")
    magic, head_len = _PREFIX.unpack_from(data)
    if magic != MAGIC:
        raise ProtocolError("not an image frame (bad magic)")
    if head_len > MAX_HEADER_BYTES:
        raise ProtocolError(f"image header length {head_len} exceeds {MAX_HEADER_BYTES}")
    end = _PREFIX.size + head_len
    if len(data) < end:
        raise ProtocolError(f"image payload truncated in its header ({len(data)} < {end} bytes)")
    header = decode_as(data[_PREFIX.size : end], ImageFrame)
    pixels = data[end:]
    _check_pixels(header, pixels)
    return header, pixels
