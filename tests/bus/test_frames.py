"""Acoustic frames: CRC-32 frame check sequence (bus/SCHEMA.md §8)."""

import struct
import zlib

import numpy as np
import pytest

from bus import schema
from bus.messages import Packet
from faults.history import corrupt_bytes

PKT = Packet(sender=2, seq=17, t_sent=12.3, p=(2500.0, 2400.5), v=(1.0, -0.5),
             capability=2.0, r_sense_m=600.0, workload=1800.25, ratio=900.125)


def test_frame_round_trip_and_layout():
    frame = schema.encode_frame(PKT)
    body = schema.encode(PKT)
    assert frame[:-4] == body
    assert struct.unpack("<I", frame[-4:])[0] == zlib.crc32(body)
    assert schema.decode_frame(frame) == PKT


def test_every_corrupted_frame_is_rejected():
    rng = np.random.default_rng(7)
    frame = schema.encode_frame(PKT)
    rejected = 0
    for _ in range(20000):
        bad = corrupt_bytes(frame, rng)
        with pytest.raises(schema.SchemaError):
            schema.decode_frame(bad)
        rejected += 1
    assert rejected == 20000


def test_frame_errors_name_the_field():
    with pytest.raises(schema.SchemaError, match=r"^frame: expected more than 4 bytes, found 3$"):
        schema.decode_frame(b"abc")
    frame = bytearray(schema.encode_frame(PKT))
    frame[-1] ^= 0xFF
    with pytest.raises(schema.SchemaError, match=r"^frame\.crc: expected 0x[0-9a-f]{8} \(CRC-32 of the message\), found 0x[0-9a-f]{8}$"):
        schema.decode_frame(bytes(frame))
    with pytest.raises(schema.SchemaError, match=r"^frame: expected bytes, found "):
        schema.decode_frame("not bytes")
