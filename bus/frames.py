"""Acoustic-modem frames (bus/SCHEMA.md §8): a message's bytes followed by their CRC-32 (zlib
polynomial, 4 bytes little-endian), the frame check sequence every acoustic modem appends. The
world's channel sizes and corrupts frames, not bare messages; ``bus.schema.encode_frame`` and
``decode_frame`` frame and unframe its messages."""

from __future__ import annotations

import struct
import zlib

from bus.fields import SchemaError, as_bytes

__all__ = ["FRAME_CRC_BYTES", "frame", "unframe"]

FRAME_CRC_BYTES = 4


def frame(data: bytes) -> bytes:
    """``data`` and its CRC-32."""
    return data + struct.pack("<I", zlib.crc32(data))


def unframe(data: bytes) -> bytes:
    """The message bytes of a frame whose CRC-32 holds; a frame with flipped bytes is rejected
    with ``SchemaError`` at ``frame.crc`` (or ``frame`` when too short)."""
    data = as_bytes(data, "frame")
    if len(data) <= FRAME_CRC_BYTES:
        raise SchemaError("frame", f"expected more than {FRAME_CRC_BYTES} bytes, found {len(data)}")
    body = data[:-FRAME_CRC_BYTES]
    want, got = zlib.crc32(body), struct.unpack("<I", data[-FRAME_CRC_BYTES:])[0]
    if want != got:
        raise SchemaError("frame.crc", f"expected 0x{want:08x} (CRC-32 of the message), found 0x{got:08x}")
    return body
