"""inference/imagefile.py: the size an image's header claims is the size OpenCV decodes, read without decoding;
an image over the caps, a file that is no supported image, a FIFO or a device is refused with one line naming
it (issue 27 item 9). On-vehicle: runs on Python 3.8."""
import os

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from image_bombs import jpeg_claiming, png_claiming, small_jpeg

from inference import imagefile
from inference.imagefile import ImageRefused, ImageTooLarge, decode_image, header_size, read_image

_IMG = np.random.default_rng(0).integers(0, 255, (37, 53, 3), np.uint8)  # not square: width and height differ
ENCODINGS = [(".jpg", [], "JPEG"), (".jpg", [cv2.IMWRITE_JPEG_PROGRESSIVE, 1], "JPEG"), (".png", [], "PNG"),
             (".bmp", [], "BMP"), (".ppm", [], "PNM"), (".tiff", [], "TIFF")]


def _encoded(ext, params, image=_IMG) -> bytes:
    ok, buf = cv2.imencode(ext, image, params)
    assert ok
    return buf.tobytes()


@pytest.mark.parametrize("ext, params, fmt", ENCODINGS + [(".pgm", [], "PNM")],
                         ids=["jpeg", "jpeg_progressive", "png", "bmp", "ppm", "pgm", "tiff"])
def test_the_header_size_is_the_decoded_size(ext, params, fmt):
    data = _encoded(ext, params, _IMG[:, :, 0] if ext == ".pgm" else _IMG)
    assert header_size(data) == (fmt, 53, 37)
    assert decode_image(data, "x").shape == (37, 53, 3)


def test_grey_16_bit_and_exif_padded_images_are_read():
    grey = _encoded(".jpg", [], _IMG[:, :, 0])
    assert header_size(grey) == ("JPEG", 53, 37)
    deep = _encoded(".png", [], (_IMG.astype(np.uint16) * 257))
    assert header_size(deep) == ("PNG", 53, 37)
    # A 60 kB APP1 segment (a camera's EXIF block with a thumbnail) before the frame header.
    padded = grey[:2] + b"\xff\xe1" + (60002).to_bytes(2, "big") + bytes(60000) + grey[2:]
    assert header_size(padded) == ("JPEG", 53, 37)
    assert decode_image(padded, "x").shape == (37, 53, 3)


@pytest.mark.parametrize("data, size", [(jpeg_claiming(20000, 20000), "20000x20000"),
                                        (jpeg_claiming(65000, 65000), "65000x65000"),
                                        (jpeg_claiming(imagefile.MAX_SIDE_PX + 1, 100), "%dx100" % (imagefile.MAX_SIDE_PX + 1)),
                                        (jpeg_claiming(5000, 5000), "5000x5000"),
                                        (png_claiming(30000, 30000), "30000x30000")],
                         ids=["jpeg_20000", "jpeg_65000", "jpeg_one_side", "jpeg_pixels", "png_30000"])
def test_a_header_claiming_too_much_is_refused_before_decoding(monkeypatch, data, size):
    def no_decode(*a, **kw):
        raise AssertionError("decoded an image the caps refuse")

    monkeypatch.setattr(imagefile.cv2, "imdecode", no_decode)
    with pytest.raises(ImageTooLarge) as exc:
        decode_image(data, "run/frames/000001.jpg")
    text = str(exc.value)
    assert text.startswith("run/frames/000001.jpg: ") and size + " px" in text and "\n" not in text
    assert "scale it down" in text


def test_the_caps_admit_a_4k_frame():
    assert 3840 * 2160 <= imagefile.MAX_PIXELS and 3840 <= imagefile.MAX_SIDE_PX
    assert imagefile.size_problem(3840, 2160) is None and imagefile.size_problem(4097, 4097) is not None


@pytest.mark.parametrize("data, reason", [(b"", "not a JPEG"), (b"GIF89a\x10\x00\x10\x00", "not a JPEG"),
                                          (_encoded(".webp", []), "not a JPEG"),
                                          (small_jpeg()[:40], "not a JPEG"),  # cut before its frame header
                                          (small_jpeg()[:400], "does not decode")])
def test_what_is_not_a_supported_image_is_refused_with_a_reason(data, reason):
    with pytest.raises(ImageRefused, match=reason) as exc:
        decode_image(data, "f.jpg")
    assert not isinstance(exc.value, ImageTooLarge)


def test_files_that_are_not_regular_or_too_big_are_never_read(tmp_path):
    fifo = tmp_path / "fifo.jpg"
    os.mkfifo(str(fifo))  # opening it would block until a writer comes
    with pytest.raises(ImageRefused, match="not a regular file"):
        read_image(fifo)
    with pytest.raises(ImageRefused, match="not a regular file"):
        read_image("/dev/zero")
    with pytest.raises(ImageRefused, match="cannot read it"):
        read_image(tmp_path / "missing.jpg")
    with pytest.raises(ImageRefused, match="NUL"):
        imagefile.read_image_bytes(str(tmp_path / "a\x00b.jpg"))
    sparse = tmp_path / "huge.jpg"
    with open(str(sparse), "wb") as f:  # a sparse file: its size costs no disk
        f.write(small_jpeg())
        f.truncate(imagefile.MAX_FILE_BYTES + 1)
    with pytest.raises(ImageTooLarge, match="bytes, more than"):
        read_image(sparse)


_SEEDS = [_encoded(ext, params) for ext, params, _ in ENCODINGS]


@settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck))
@given(seed=st.integers(0, len(_SEEDS) - 1),
       edits=st.lists(st.tuples(st.integers(0, 400), st.integers(0, 255)), min_size=1, max_size=4),
       cut=st.one_of(st.none(), st.integers(0, 2000)))
def test_fuzz_the_size_checked_is_the_size_decoded(seed, edits, cut):
    """Mutated real headers: header_size never raises, and where it names a size and OpenCV decodes the
    data, OpenCV's image has that size: what is checked is what would be allocated."""
    b = bytearray(_SEEDS[seed])
    for pos, value in edits:
        b[pos % len(b)] = value
    data = bytes(b[:cut] if cut is not None else b)
    got = header_size(data)
    try:
        image = decode_image(data, "f")
    except ImageRefused:
        return
    assert got is not None
    assert image.shape[:2] in ((got[2], got[1]), (got[1], got[2]))  # EXIF orientation may turn it
