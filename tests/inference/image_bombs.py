"""Decompression bombs for the image-size tests: small, valid-looking files whose header claims a huge size
(what a 6 MB JPEG of 20000x20000 px does, without making one). Shared by tests/inference and tests/faults."""
import struct
import zlib

import cv2
import numpy as np


def small_jpeg(h: int = 120, w: int = 160, value: int = 90) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.full((h, w, 3), value, np.uint8))
    assert ok
    return buf.tobytes()


def jpeg_claiming(width: int, height: int, h: int = 120, w: int = 160) -> bytes:
    """A real JPEG of w x h whose SOF0 says width x height (the entropy data stays the small image's)."""
    b = bytearray(small_jpeg(h, w))
    i = 2
    while True:
        assert b[i] == 0xFF
        marker, length = b[i + 1], struct.unpack_from(">H", b, i + 2)[0]
        if marker == 0xC0:
            struct.pack_into(">HH", b, i + 5, height, width)
            return bytes(b)
        i += 2 + length


def png_claiming(width: int, height: int) -> bytes:
    """A real 16x12 PNG whose IHDR says width x height (its CRC fixed, so the chunk itself is well-formed)."""
    ok, buf = cv2.imencode(".png", np.zeros((12, 16, 3), np.uint8))
    b = bytearray(buf.tobytes())
    struct.pack_into(">II", b, 16, width, height)
    struct.pack_into(">I", b, 29, zlib.crc32(bytes(b[12:29])) & 0xFFFFFFFF)
    return bytes(b)
