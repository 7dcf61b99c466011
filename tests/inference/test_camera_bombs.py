"""Image bombs at the camera sources (issue 27 item 9): a folder image, an MJPEG part or a video whose header
claims more pixels than inference.imagefile allows is never decoded; the source says so, naming the size, and
goes on with the next frame. Loops bounded by time."""
import logging
import socket
import threading
import time

import cv2
import numpy as np
import pytest
from image_bombs import jpeg_claiming, small_jpeg

from firmware_bridge.errors import UserError
from inference.camera import open_camera
from inference.config import CameraConfig

CFG = CameraConfig(fps=100.0, stall_timeout_s=0.5)


def _collect(src, n, timeout_s=5.0):
    got, last = [], -1
    deadline = time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < deadline:
        f = src.wait_frame(last, 0.2)
        if f is not None:
            got.append(f)
            last = f.frame_id
    return got


def test_a_folder_image_claiming_65000_px_is_skipped_naming_its_size(tmp_path, caplog):
    (tmp_path / "000.jpg").write_bytes(jpeg_claiming(65000, 65000))
    for i in range(1, 4):
        (tmp_path / ("%03d.jpg" % i)).write_bytes(small_jpeg(value=60 * i))
    src = open_camera(str(tmp_path), CFG)
    with caplog.at_level(logging.WARNING, logger="inference.camera"):
        with src:
            frames = _collect(src, 3)
    assert len(frames) == 3 and src.unreadable == 1 and not src.error
    assert any("000.jpg" in r.getMessage() and "65000x65000 px" in r.getMessage() for r in caplog.records)


class _Server:
    """A raw MJPEG server: each connection sends ``first`` (a hostile part) and then good JPEG parts; with
    ``close_after_first`` only the first connection sends it (a part header with a hostile Content-Length),
    and closes there."""

    def __init__(self, first: bytes, close_after_first: bool):
        self.first, self.close_after_first = first, close_after_first
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(8)
        self.url = "http://127.0.0.1:%d/stream.mjpg" % self.sock.getsockname()[1]
        self.connections = 0
        self.closing = False
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self):
        good = small_jpeg(24, 32)
        while not self.closing:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            self.connections += 1
            try:
                conn.recv(4096)
                conn.sendall(b"HTTP/1.0 200 OK\r\nContent-Type: multipart/x-mixed-replace; boundary=f\r\n\r\n")
                once = self.close_after_first
                if not once or self.connections == 1:
                    conn.sendall(self.first)
                if not (once and self.connections == 1):
                    for _ in range(200):
                        conn.sendall(b"--f\r\nContent-Type: image/jpeg\r\nContent-Length: %d\r\n\r\n" % len(good)
                                     + good + b"\r\n")
                        time.sleep(0.01)
            except OSError:
                pass
            conn.close()

    def close(self):
        self.closing = True
        self.sock.close()


def test_an_mjpeg_part_claiming_65000_px_is_a_bad_part_not_a_decode(caplog):
    bomb = jpeg_claiming(65000, 65000)
    srv = _Server(b"--f\r\nContent-Type: image/jpeg\r\nContent-Length: %d\r\n\r\n" % len(bomb) + bomb + b"\r\n",
                  close_after_first=False)
    try:
        with caplog.at_level(logging.WARNING, logger="inference.camera"):
            with open_camera(srv.url, CFG) as src:
                frames = _collect(src, 5)
        assert len(frames) == 5 and frames[0].image.shape == (24, 32, 3)
        assert src.bad_parts == 1 and srv.connections == 1  # skipped, the stream goes on
        assert any("65000x65000 px" in r.getMessage() for r in caplog.records)
    finally:
        srv.close()


def test_an_mjpeg_part_announcing_3_gb_is_not_read(monkeypatch, caplog):
    import inference.camera as camera

    monkeypatch.setattr(camera, "REOPEN_FIRST_S", 0.02)
    srv = _Server(b"--f\r\nContent-Type: image/jpeg\r\nContent-Length: 3000000000\r\n\r\n", close_after_first=True)
    try:
        with caplog.at_level(logging.WARNING, logger="inference.camera"):
            with open_camera(srv.url, CFG) as src:
                frames = _collect(src, 5, 8.0)
        assert len(frames) == 5 and src.reopens >= 1
        assert any("Content-Length 3000000000" in r.getMessage() for r in caplog.records)
    finally:
        srv.close()


def test_a_video_whose_frames_exceed_the_caps_is_refused_at_start(tmp_path, monkeypatch):
    from inference import imagefile

    path = tmp_path / "clip.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (80, 60))
    assert vw.isOpened()
    for _ in range(3):
        vw.write(np.zeros((60, 80, 3), np.uint8))
    vw.release()
    monkeypatch.setattr(imagefile, "MAX_SIDE_PX", 64)  # an 80x60 video stands in for a 20000x20000 one
    with pytest.raises(UserError, match="80x60 px, more than the 64 px a side"):
        open_camera(str(path), CFG).start()
