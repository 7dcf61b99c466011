"""Encoded images entering the stack: the size a file's header claims, checked before anything decodes it.

A 6 MB JPEG can claim 20000x20000 px, and OpenCV then allocates 2.4 GB to decode it (issue 27): on the
TX2 that is the whole machine. Every reader of image files and stream parts (the importers, the training
loaders, recorded runs, the folder and MJPEG camera sources, int8 calibration) goes through
``read_image`` / ``decode_image`` here, which read the width and height from the header (JPEG SOF, PNG
IHDR, BMP, PNM, TIFF IFD0) and refuse an image over the caps below without decoding it. Data in any other
format, or a header this parser cannot make sense of, is not handed to OpenCV at all: what it would
allocate is unknown. Stdlib + numpy + cv2 only (on-vehicle code, Python 3.8).
"""
import os
import stat
import struct
from pathlib import Path
from typing import List, Optional, Tuple, Union

import cv2
import numpy as np

from firmware_bridge.errors import UserError

# Caps. OpenCV's decode of a JPEG was measured at ~6 bytes a pixel of peak memory (2.4 GB for the 20000x20000
# file of issue 27). 8192 px a side keeps any sane panorama; 4096 x 4096 = 16.8 MP holds a 4K UHD frame
# (3840x2160, 8.3 MP) twice over and decodes in ~100 MB, under 2% of the TX2's 8 GB. The frames this stack
# records are 640x480 (0.3 MP), Donkeycar tubs 160x120.
MAX_SIDE_PX = 8192
MAX_PIXELS = 4096 * 4096
# A file larger than an uncompressed 16-bit RGBA image at the pixel cap (8 bytes a pixel) plus 1 MiB of
# metadata is not an image of an allowed size: it is refused before it is read into memory.
MAX_FILE_BYTES = 8 * MAX_PIXELS + (1 << 20)
FORMATS = "JPEG, PNG, BMP, PNM or TIFF"

# JPEG start-of-frame markers (ITU T.81 table B.1): C0-CF except DHT (C4), JPG (C8) and DAC (CC).
_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
# Markers without a length field: TEM and RST0-7 (and a repeated SOI, which libjpeg refuses anyway).
_NO_LENGTH = frozenset([0x01, 0xD8] + list(range(0xD0, 0xD8)))


class ImageRefused(UserError):
    """An image file or stream part that is not read: missing, not a regular file, not a supported format,
    does not decode, or too large. ``detail`` is the reason without the file's name."""

    def __init__(self, where: str, detail: str):
        super().__init__("%s: %s" % (where, detail))
        self.where, self.detail = where, detail


class ImageTooLarge(ImageRefused):
    """The header claims more pixels than the caps (or the file has more bytes than such an image needs)."""


def _jpeg_size(b: bytes) -> Optional[Tuple[int, int]]:
    """(width, height) of the first SOF, walking the marker segments as libjpeg does (bytes between
    segments are skipped up to the next 0xFF, fill bytes 0xFF are skipped)."""
    i, n = 2, len(b)
    while True:
        while i < n and b[i] != 0xFF:
            i += 1
        while i < n and b[i] == 0xFF:
            i += 1
        if i >= n:
            return None
        marker = b[i]
        i += 1
        if marker == 0x00 or marker in _NO_LENGTH:
            continue
        if marker in (0xD9, 0xDA):  # EOI or SOS before any SOF: there is no frame to decode
            return None
        if i + 2 > n:
            return None
        length = struct.unpack_from(">H", b, i)[0]
        if length < 2:
            return None
        if marker in _SOF:
            if length < 7 or i + 7 > n:
                return None
            height, width = struct.unpack_from(">HH", b, i + 3)
            return width, height
        i += length


def _png_size(b: bytes) -> Optional[Tuple[int, int]]:
    if len(b) < 24 or b[12:16] != b"IHDR":  # libpng requires IHDR as the first chunk
        return None
    return struct.unpack_from(">II", b, 16)


def _bmp_size(b: bytes) -> Optional[Tuple[int, int]]:
    if len(b) < 18:
        return None
    header = struct.unpack_from("<I", b, 14)[0]
    if header == 12:  # BITMAPCOREHEADER: 16-bit sizes
        if len(b) < 22:
            return None
        return struct.unpack_from("<HH", b, 18)
    if header < 40 or len(b) < 26:
        return None
    width, height = struct.unpack_from("<ii", b, 18)
    if width < 0:
        return None
    return width, abs(height)  # a negative height is a top-down bitmap


def _pnm_size(b: bytes) -> Optional[Tuple[int, int]]:
    """P1-P6: magic, then width and height as decimal text, with '#' comments to the end of a line."""
    values: List[int] = []
    i, n = 2, len(b)
    while len(values) < 2:
        while i < n and (b[i:i + 1].isspace() or b[i] == 0x23):
            if b[i] == 0x23:
                while i < n and b[i] not in (0x0A, 0x0D):
                    i += 1
            else:
                i += 1
        j = i
        while j < n and 0x30 <= b[j] <= 0x39:
            j += 1
        if j == i or j - i > 10:
            return None
        values.append(int(b[i:j]))
        i = j
    return values[0], values[1]


def _tiff_size(b: bytes) -> Optional[Tuple[int, int]]:
    """ImageWidth (256) and ImageLength (257) of the first image file directory: the page OpenCV decodes."""
    order = "<" if b[:2] == b"II" else ">"
    if len(b) < 8:
        return None
    ifd = struct.unpack_from(order + "I", b, 4)[0]
    if ifd + 2 > len(b):
        return None
    count = struct.unpack_from(order + "H", b, ifd)[0]
    found = {}
    for k in range(count):
        at = ifd + 2 + 12 * k
        if at + 12 > len(b):
            return None
        tag, kind = struct.unpack_from(order + "HH", b, at)
        if tag in (256, 257) and tag not in found:  # libtiff ignores a repeated tag: the first one counts
            if kind == 3:  # SHORT
                found[tag] = struct.unpack_from(order + "H", b, at + 8)[0]
            elif kind == 4:  # LONG
                found[tag] = struct.unpack_from(order + "I", b, at + 8)[0]
            else:
                return None
    if 256 not in found or 257 not in found:
        return None
    return found[256], found[257]


def header_size(data: bytes) -> Optional[Tuple[str, int, int]]:
    """(format, width, height) from the header of an encoded image, or None when ``data`` is not one of
    ``FORMATS`` (by its signature, as OpenCV picks a decoder) or its header is cut short or unusable."""
    b = bytes(data[:8]) if len(data) >= 8 else bytes(data)
    if b[:3] == b"\xff\xd8\xff":
        fmt, parse = "JPEG", _jpeg_size
    elif b[:8] == b"\x89PNG\r\n\x1a\n":
        fmt, parse = "PNG", _png_size
    elif b[:2] == b"BM":
        fmt, parse = "BMP", _bmp_size
    elif len(b) >= 3 and b[:1] == b"P" and b[1:2] in b"123456" and b[2:3].isspace():
        fmt, parse = "PNM", _pnm_size
    elif b[:4] in (b"II*\x00", b"MM\x00*"):
        fmt, parse = "TIFF", _tiff_size
    else:
        return None
    size = parse(bytes(data))
    if size is None or size[0] <= 0 or size[1] <= 0:
        return None
    return fmt, int(size[0]), int(size[1])


def size_problem(width: int, height: int) -> Optional[str]:
    """Why an image of this size is refused (over the caps), or None."""
    if width > MAX_SIDE_PX or height > MAX_SIDE_PX or width * height > MAX_PIXELS:
        return ("%dx%d px, more than the %d px a side and %.1f MP an image may have here (decoding it would "
                "take ~%d MB): scale it down to the camera's size" % (
                    width, height, MAX_SIDE_PX, MAX_PIXELS / 1e6, width * height * 6 // (1 << 20)))
    return None


def decode_image(data: bytes, where: str, flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    """``cv2.imdecode`` of ``data`` once its header's size is within the caps; ``where`` names it in errors.
    Raises ImageTooLarge (the header claims too much) or ImageRefused (not a supported image, does not decode)."""
    if len(data) > MAX_FILE_BYTES:
        raise ImageTooLarge(where, "%d bytes, more than the %d MB any image of at most %.1f MP needs" % (
            len(data), MAX_FILE_BYTES >> 20, MAX_PIXELS / 1e6))
    got = header_size(data)
    if got is None:
        raise ImageRefused(where, "not a %s image (or its header is damaged)" % FORMATS)
    fmt, width, height = got
    problem = size_problem(width, height)
    if problem:
        raise ImageTooLarge(where, "%s header claims %s" % (fmt, problem))
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error:
        image = None
    if image is None:
        raise ImageRefused(where, "%s image (%dx%d) does not decode: the file is damaged" % (fmt, width, height))
    return image


def read_image_bytes(path: Union[str, Path]) -> bytes:
    """The bytes of an image file: a regular file (not a FIFO or a device, which could block or never
    end) of at most MAX_FILE_BYTES. Raises ImageRefused / ImageTooLarge naming the path."""
    where = str(path)
    try:
        st = os.stat(where)
    except ValueError:  # a NUL in the name
        raise ImageRefused(repr(where), "not a valid file name (NUL byte)") from None
    except OSError as exc:
        raise ImageRefused(where, "cannot read it (%s)" % (exc.strerror or exc)) from None
    if not stat.S_ISREG(st.st_mode):
        raise ImageRefused(where, "not a regular file")
    if st.st_size > MAX_FILE_BYTES:
        raise ImageTooLarge(where, "%d bytes, more than the %d MB any image of at most %.1f MP needs" % (
            st.st_size, MAX_FILE_BYTES >> 20, MAX_PIXELS / 1e6))
    try:
        with open(where, "rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)  # the file may have grown since the stat
    except OSError as exc:
        raise ImageRefused(where, "cannot read it (%s)" % (exc.strerror or exc)) from None
    if not data:
        raise ImageRefused(where, "empty file")
    return data


def read_image(path: Union[str, Path], flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    """``cv2.imread`` with the checks of ``read_image_bytes`` and ``decode_image``."""
    return decode_image(read_image_bytes(path), str(path), flags)


__all__ = ("MAX_SIDE_PX", "MAX_PIXELS", "MAX_FILE_BYTES", "ImageRefused", "ImageTooLarge", "header_size",
           "size_problem", "decode_image", "read_image_bytes", "read_image")
