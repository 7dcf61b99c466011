"""Issue 17 item 4: any exception in capture means reopen, a camera dead past camera.dead_timeout_s
ends the drive loop with one line (neutral and release first), and a folder of only corrupt images is
an error, not a clean end after 0 steps."""
import socket
import threading
import time

import cv2
import numpy as np
import pytest
from fakes import FakeCamera, FakeClock, FakeLink

from firmware_bridge.errors import UserError
from inference.camera import CameraSource, open_camera
from inference.config import CameraConfig, load_vehicle_config
from inference.drive import DriveLoop, FixedCommand


def _collect(src, n, timeout_s):
    got, last = [], -1
    deadline = time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < deadline:
        f = src.wait_frame(last, 0.2)
        if f is not None:
            got.append(f)
            last = f.frame_id
    return got


class _Raising(CameraSource):
    """Reads raise an exception no camera code anticipates (KeyError), then work again."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.n = 0

    def _open(self):
        pass

    def _read(self):
        self.n += 1
        if self.n in (4, 5):
            raise KeyError("driver bug")
        time.sleep(0.005)
        return np.zeros((2, 2, 3), np.uint8), 0

    def _release(self):
        pass


def test_any_exception_in_read_goes_to_the_reopen_backoff(monkeypatch):
    import inference.camera as camera

    monkeypatch.setattr(camera, "REOPEN_FIRST_S", 0.01)
    src = _Raising("raising", CameraConfig(stall_timeout_s=0.3))
    with src:
        frames = _collect(src, 10, 5.0)
        assert src._thread.is_alive()
    assert len(frames) == 10 and src.failures == 2 and src.reopens == 2


class _GarbageWhileRestarting:
    """A raw HTTP server: the first connection streams a few JPEG parts then drops; the next two answer
    garbage (``http.client.BadStatusLine`` in the client); then it streams again."""

    def __init__(self):
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(8)
        self.url = "http://127.0.0.1:%d/stream.mjpg" % self.sock.getsockname()[1]
        self.connections = 0
        self.closing = False
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self):
        ok, jpg = cv2.imencode(".jpg", np.full((24, 32, 3), 90, np.uint8))
        while not self.closing:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            self.connections += 1
            n = self.connections
            try:
                conn.recv(4096)
                if n in (2, 3):
                    conn.sendall(b"GARBAGE\x00\xff not http\r\n\r\n")
                    conn.close()
                    continue
                conn.sendall(b"HTTP/1.0 200 OK\r\nContent-Type: multipart/x-mixed-replace; boundary=f\r\n\r\n")
                for _ in range(5 if n == 1 else 200):
                    conn.sendall(b"--f\r\nContent-Type: image/jpeg\r\nContent-Length: %d\r\n\r\n" % len(jpg)
                                 + jpg.tobytes() + b"\r\n")
                    time.sleep(0.01)
            except OSError:
                pass
            conn.close()

    def close(self):
        self.closing = True
        self.sock.close()


def test_mjpeg_garbage_answer_while_restarting_is_reopened(monkeypatch):
    import inference.camera as camera

    monkeypatch.setattr(camera, "REOPEN_FIRST_S", 0.02)
    monkeypatch.setattr(camera, "REOPEN_MAX_S", 0.05)
    srv = _GarbageWhileRestarting()
    try:
        src = open_camera(srv.url, CameraConfig(stall_timeout_s=0.5))
        with src:
            frames = _collect(src, 12, 8.0)
            assert src._thread.is_alive()
        assert len(frames) == 12 and srv.connections >= 4
    finally:
        srv.close()


def _loop(cam, clock, **camera):
    base = load_vehicle_config("sim", ["loop.rate_hz=20"] + [f"camera.{k}={v}" for k, v in camera.items()])
    link = FakeLink(clock, base.channels)
    return DriveLoop(cam, None, FixedCommand("FOLLOW"), link, clock, base), link


def test_camera_dead_past_the_timeout_ends_the_loop_neutral_first():
    clock = FakeClock()
    cam = FakeCamera(clock, lambda i: 0.5)
    cam.uri = "http://sim/stream.mjpg"
    loop, link = _loop(cam, clock, dead_timeout_s=2.0)
    loop.step()
    cam.stall = True
    steps = 0
    with pytest.raises(UserError) as exc:
        while steps < 100:
            clock.advance(0.05)
            loop.step()
            steps += 1
    assert "camera http://sim/stream.mjpg: no frame for 2.0" in str(exc.value)
    assert "camera.dead_timeout_s" in str(exc.value) and "\n" not in str(exc.value)
    assert 39 <= steps <= 41  # 2 s at 20 Hz (the last frame was 5 ms old at the first step)
    assert link.events[-2:] == ["send", "release"] and not link.sent[-1].engaged


def test_a_short_stall_is_only_neutral():
    clock = FakeClock()
    cam = FakeCamera(clock, lambda i: 0.5)
    loop, link = _loop(cam, clock, dead_timeout_s=2.0)
    cam.stall = True
    for _ in range(30):  # 1.5 s
        clock.advance(0.05)
        assert loop.step().reason == "camera stalled"


def test_folder_of_only_corrupt_jpegs_is_an_error(tmp_path):
    for i in range(5):
        (tmp_path / f"{i:03d}.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg" * (i + 1))
    src = open_camera(str(tmp_path), CameraConfig(fps=50.0))
    clock = FakeClock()
    base = load_vehicle_config("sim", ["loop.rate_hz=20"])
    link = FakeLink(clock, base.channels)
    with src:
        loop = DriveLoop(src, None, FixedCommand("FOLLOW"), link, config=base)
        with pytest.raises(UserError) as exc:
            loop.run(duration_s=5.0)
    assert "none of the 5 images in the folder is readable (5 corrupt)" in str(exc.value)
    assert "release" in link.events


def test_drive_cli_on_a_folder_of_corrupt_jpegs_is_one_line_and_exit_2(tmp_path, root):
    import os
    import subprocess
    import sys

    from probe_models import DATA

    model = DATA / "probe_cil.onnx"
    if not model.exists():
        pytest.skip("probe model missing")
    for i in range(3):
        (tmp_path / f"{i:03d}.jpg").write_bytes(b"\xff\xd8 truncated")
    env = dict(os.environ, PYTHONPATH=str(root))
    p = subprocess.run([sys.executable, "-m", "branchpilot.drive", "--vehicle", "sim", "--model", str(model),
                        "--camera", str(tmp_path), "--command", "FOLLOW", "--dry-run", "--set",
                        'policy.providers=["CPUExecutionProvider"]', "--set", "policy.warmup_runs=1"],
                       capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 2, p.stderr[-2000:]
    errors = [line for line in p.stderr.splitlines() if line.startswith("drive: error:")]
    assert len(errors) == 1 and "none of the 3 images in the folder is readable" in errors[0]
    assert "Traceback" not in p.stderr
    assert "release" in p.stdout.splitlines()  # neutral/release before the error
