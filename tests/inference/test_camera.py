"""Every camera source kind, newest-frame semantics, stall detection and reopen. Loops bounded by time."""
import http.server
import socketserver
import threading
import time

import cv2
import numpy as np
import pytest

from firmware_bridge.errors import UserError
from inference.camera import CameraSource, FolderSource, MjpegSource, OpenCVSource, has_gstreamer, open_camera
from inference.config import CameraConfig
from inference.types import Frame, PreparedFrame

CFG = CameraConfig(fps=100.0, stall_timeout_s=0.3)


def _img(i, h=60, w=80):
    img = np.zeros((h, w, 3), np.uint8)
    img[:, :, 1] = (i * 20) % 250  # frame number readable after JPEG
    return img


def _level(frame):
    return int(round(frame.image[:, :, 1].mean() / 20.0))


def _collect(src, n, timeout_s=5.0):
    got, last = [], -1
    deadline = time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < deadline:
        f = src.wait_frame(last, 0.2)
        if f is not None:
            got.append(f)
            last = f.frame_id
    return got


def test_video_file(tmp_path):
    path = tmp_path / "clip.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (80, 60))
    assert vw.isOpened()
    for i in range(12):
        vw.write(_img(i))
    vw.release()
    src = open_camera(str(path), CFG)
    assert isinstance(src, OpenCVSource) and src.finite
    with src:
        frames = _collect(src, 12)
        deadline = time.monotonic() + 3
        while not src.ended and time.monotonic() < deadline:
            time.sleep(0.01)
    assert src.ended
    assert [f.frame_id for f in frames] == sorted(f.frame_id for f in frames)
    assert frames[0].image.shape == (60, 80, 3)
    levels = [_level(f) for f in frames]
    assert levels == sorted(levels) and levels[-1] == 11


def test_image_folder_sorted_and_paced(tmp_path):
    for i in (3, 0, 2, 1, 4):
        cv2.imwrite(str(tmp_path / f"{i:04d}.png"), _img(i))
    (tmp_path / "notes.txt").write_text("not an image")
    src = open_camera(str(tmp_path), CameraConfig(fps=20.0, stall_timeout_s=0.3))
    assert isinstance(src, FolderSource)
    t0 = time.monotonic()
    with src:
        frames = _collect(src, 5)
    took = time.monotonic() - t0
    assert [_level(f) for f in frames] == [0, 1, 2, 3, 4]
    assert took >= 4 * (1 / 20.0) * 0.8  # paced at --camera-fps, not as fast as the disk allows
    assert all(b.t_mono_ns > a.t_mono_ns for a, b in zip(frames, frames[1:]))


def test_empty_folder_is_a_user_error(tmp_path):
    src = open_camera(str(tmp_path), CFG)
    with pytest.raises(UserError, match="cannot open it.*no images"):
        src.start()


class _Burst(CameraSource):
    """Produces frames as fast as it can (ids are the only content)."""

    def _open(self):
        self.n = 0

    def _read(self):
        self.n += 1
        time.sleep(0.001)
        return np.full((2, 2, 3), self.n % 256, np.uint8), 0

    def _release(self):
        pass


def test_slow_consumer_never_sees_an_old_frame():
    src = _Burst("burst", CFG)
    with src:
        seen = []
        for _ in range(8):
            # A consumer slower than the producer: at least 3 frames arrive between two reads.
            target = src._next_id + 3
            deadline = time.monotonic() + 3.0
            while src._next_id < target and time.monotonic() < deadline:
                time.sleep(0.005)
            newest_before = src._next_id - 1
            f = src.latest()
            seen.append(f.frame_id)
            assert f.frame_id >= newest_before  # the newest at the time of asking, not a queued one
    assert all(b - a >= 3 for a, b in zip(seen, seen[1:]))  # frames in between were dropped, not queued
    assert src.dropped >= 7 * 2


def test_prepare_runs_in_the_capture_thread_after_the_capture_stamp():
    started = []

    def prepare(image):
        started.append((time.monotonic_ns(), threading.current_thread().name))
        time.sleep(0.01)
        return image.astype(np.float32) * 2.0

    src = _Burst("burst", CFG, prepare=prepare)
    with src:
        frames = _collect(src, 3)
    assert len(frames) == 3
    for f in frames:
        assert isinstance(f, PreparedFrame) and f.model_input.dtype == np.float32
        np.testing.assert_array_equal(f.model_input, f.image * 2.0)
        assert f.prepare_s >= 0.009
    assert {name for _, name in started} == {"camera"}
    # The capture time is stamped before prepare: frame age and capture->send latency include its cost.
    assert all(any(t <= s for s, _ in started) for t in (f.t_mono_ns for f in frames))


def test_prepare_that_raises_leaves_the_frame_unprepared():
    def prepare(image):
        raise ValueError("bad crop")

    src = _Burst("burst", CFG, prepare=prepare)
    with src:
        frames = _collect(src, 2)
    assert len(frames) == 2 and all(type(f) is Frame for f in frames)


class _Stalling(CameraSource):
    """Delivers frames, then hangs without failing until ``resume`` is set."""

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.resume = threading.Event()
        self.n = 0

    def _open(self):
        pass

    def _read(self):
        self.n += 1
        if self.n == 5:
            self.resume.wait(5)
        time.sleep(0.01)
        return np.zeros((2, 2, 3), np.uint8), 0

    def _release(self):
        pass


def test_stall_detection():
    src = _Stalling("stall", CameraConfig(stall_timeout_s=0.15))
    assert src.stalled()  # not started: no frame ever
    with src:
        assert len(_collect(src, 4, 2.0)) >= 1
        deadline = time.monotonic() + 2
        while not src.stalled() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert src.stalled()
        src.resume.set()
        deadline = time.monotonic() + 2
        while src.stalled() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not src.stalled()


# --------------------------------------------------------------------------- MJPEG served from the test

class _Stream:
    """A tiny MJPEG server: multipart parts with X-Timestamp; optional Content-Length; can drop clients."""

    def __init__(self, with_length=True, rate_hz=50.0, clock_ahead_s=0.0):
        self.with_length = with_length
        self.clock_ahead_s = clock_ahead_s  # the sender's wall clock ahead of ours
        self.rate_hz = rate_hz
        self.served = 0
        self.connections = 0
        self.stop_after = None  # close the connection after this many parts (then the client must reopen)
        outer = self

        class H(http.server.BaseHTTPRequestHandler):
            def log_message(self, *a):
                pass

            def do_GET(self):
                outer.connections += 1
                self.send_response(200)
                self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
                self.end_headers()
                n = 0
                deadline = time.monotonic() + 10
                while time.monotonic() < deadline and not outer.closing:
                    ok, jpg = cv2.imencode(".jpg", _img(outer.served))
                    head = f"--frame\r\nContent-Type: image/jpeg\r\nX-Timestamp: {time.time() + outer.clock_ahead_s:.6f}\r\n"
                    if outer.with_length:
                        head += f"Content-Length: {len(jpg)}\r\n"
                    try:
                        self.wfile.write(head.encode() + b"\r\n" + jpg.tobytes() + b"\r\n")
                        self.wfile.flush()
                    except OSError:
                        return
                    outer.served += 1
                    n += 1
                    if outer.stop_after is not None and n >= outer.stop_after:
                        outer.stop_after = None
                        return
                    time.sleep(1.0 / outer.rate_hz)

        self.closing = False
        socketserver.TCPServer.allow_reuse_address = True
        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), H)
        self.server.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/stream.mjpg"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def close(self):
        self.closing = True
        self.server.shutdown()
        self.server.server_close()


@pytest.mark.parametrize("with_length", [True, False])
def test_mjpeg_stream_with_source_timestamps(with_length):
    srv = _Stream(with_length=with_length)
    try:
        src = open_camera(srv.url, CFG)
        assert isinstance(src, MjpegSource)
        with src:
            frames = _collect(src, 10)
        assert len(frames) == 10
        assert frames[0].image.shape == (60, 80, 3)
        levels = [_level(f) for f in frames]
        assert levels == sorted(levels)
        for f in frames:  # the render stamp maps onto our clock just before the capture time
            assert 0 < f.t_source_ns <= f.t_mono_ns + 5_000_000
            assert f.t_mono_ns - f.t_source_ns < 2_000_000_000  # loose: the CPUs may be busy
        assert src.bad_parts == 0
    finally:
        srv.close()


def test_a_sender_clock_ahead_never_makes_a_frame_from_the_future():
    # The frame's age is judged on t_mono_ns, stamped on the loop's clock as the frame is published; a
    # sender's clock (here 2 s ahead) reaches only t_source_ns. So firmware_bridge.safety.frame_stale can
    # hold every negative age neutral without a skew allowance.
    srv = _Stream(clock_ahead_s=2.0)
    try:
        with open_camera(srv.url, CFG) as src:
            ages, ahead = [], []
            last = -1
            deadline = time.monotonic() + 5.0
            while len(ages) < 10 and time.monotonic() < deadline:
                f = src.wait_frame(last, 0.2)
                if f is not None:
                    ages.append(time.monotonic_ns() - f.t_mono_ns)
                    ahead.append(f.t_source_ns - f.t_mono_ns)
                    last = f.frame_id
        assert len(ages) == 10
        assert min(ages) >= 0
        assert min(ahead) > 1_500_000_000  # the sender's stamp is kept, ahead, where it does no harm
    finally:
        srv.close()


def test_mjpeg_reopens_after_the_server_drops_the_connection():
    srv = _Stream(rate_hz=100.0)
    srv.stop_after = 5
    try:
        src = open_camera(srv.url, CameraConfig(stall_timeout_s=0.5))
        with src:
            frames = _collect(src, 15, timeout_s=8.0)
        assert len(frames) == 15
        assert src.reopens >= 1 and srv.connections >= 2
    finally:
        srv.close()


def test_mjpeg_unreachable_and_wrong_type():
    with pytest.raises(UserError, match="cannot open it"):
        open_camera("http://127.0.0.1:9/none.mjpg", CFG).start()

    class Plain(http.server.BaseHTTPRequestHandler):
        def log_message(self, *a):
            pass

        def do_GET(self):
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.end_headers()
            self.wfile.write(b"<html></html>")

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Plain)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        with pytest.raises(UserError, match="not an MJPEG stream"):
            open_camera(f"http://127.0.0.1:{server.server_address[1]}/", CFG).start()
    finally:
        server.shutdown()
        server.server_close()


def test_uri_errors(tmp_path):
    with pytest.raises(UserError, match="no such device"):
        open_camera("/dev/video_nope", CFG)
    with pytest.raises(UserError, match="no such file, folder or device"):
        open_camera(str(tmp_path / "missing.mp4"), CFG)
    img = tmp_path / "one.png"
    cv2.imwrite(str(img), _img(0))
    with pytest.raises(UserError, match="single image"):
        open_camera(str(img), CFG)
    with pytest.raises(UserError, match="empty"):
        open_camera(" ", CFG)
    assert isinstance(open_camera("0", CFG), OpenCVSource)


def test_gstreamer_without_support_is_one_line():
    if has_gstreamer():
        pytest.skip("this OpenCV has GStreamer")
    with pytest.raises(UserError) as exc:
        open_camera("gst:nvarguscamerasrc ! nvvidconv ! appsink", CFG)
    assert "no GStreamer support" in str(exc.value) and "\n" not in str(exc.value)


class _Flaky(CameraSource):
    """Delivers 5 frames, then the device vanishes (read fails) and refuses to open twice, then returns."""

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.opens = 0
        self.n = 0

    def _open(self):
        self.opens += 1
        if 2 <= self.opens <= 3:
            raise OSError("no such device")

    def _read(self):
        self.n += 1
        if self.n == 6:
            return None
        time.sleep(0.005)
        return np.zeros((2, 2, 3), np.uint8), 0

    def _release(self):
        pass


def test_device_that_comes_back_is_reopened(monkeypatch):
    import inference.camera as camera

    monkeypatch.setattr(camera, "REOPEN_FIRST_S", 0.01)
    monkeypatch.setattr(camera, "REOPEN_MAX_S", 0.02)
    src = _Flaky("flaky", CFG)
    with src:
        frames = _collect(src, 12, timeout_s=5.0)
    assert len(frames) == 12
    assert src.failures == 1 and src.reopens == 1 and src.opens == 4
