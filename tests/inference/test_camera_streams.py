"""Camera streams from real producers: ffmpeg's MJPEG over its own HTTP server and GStreamer's RTSP server.

ffmpeg (Debian's, `make streams`) serves `-f mpjpeg -listen 1` with Content-Type application/octet-stream and
no boundary parameter: accepted on its body. What it serves with other muxers is refused in one line naming
the URL and what came. RTSP comes from gst-rtsp-server (tests/inference/rtsp_server.py, run by Debian's Python)
and is read through OpenCV's FFmpeg backend. Tests that need a producer skip, naming `make streams`, where it is
missing; the recorded ffmpeg response under tests/data/streams/ runs everywhere. Loops are bounded by time.
"""
import os
import select
import shutil
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest

from firmware_bridge.errors import UserError
from inference.camera import FFMPEG_OPTIONS_ENV, STREAM_FIX, MjpegSource, RtspSource, open_camera
from inference.config import CameraConfig

HERE = Path(__file__).resolve().parent
DATA = HERE.parent / "data" / "streams"
FFMPEG = shutil.which("ffmpeg")
SYSTEM_PYTHON = "/usr/bin/python3"  # Debian's, with python3-gi; the venvs have no GObject bindings
CFG = CameraConfig(stall_timeout_s=1.0, dead_timeout_s=5.0)

needs_ffmpeg = pytest.mark.skipif(FFMPEG is None, reason="ffmpeg not installed: `make streams` (as root) "
                                  "installs Debian's")


def _has_rtsp_server() -> bool:
    if not os.access(SYSTEM_PYTHON, os.X_OK):
        return False
    probe = ("import gi; gi.require_version('Gst', '1.0'); gi.require_version('GstRtspServer', '1.0'); "
             "from gi.repository import Gst, GstRtspServer; Gst.init(None); "
             "assert all(Gst.ElementFactory.find(e) for e in ('videotestsrc', 'x264enc', 'jpegenc'))")
    try:
        return subprocess.run([SYSTEM_PYTHON, "-c", probe], capture_output=True, timeout=30).returncode == 0
    except subprocess.TimeoutExpired:
        return False


HAS_RTSP_SERVER = _has_rtsp_server()
needs_rtsp_server = pytest.mark.skipif(not HAS_RTSP_SERVER, reason="gst-rtsp-server with Debian's python3-gi, "
                                       "x264 and jpeg elements not installed: `make streams` (as root)")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _collect(src, n, timeout_s):
    got, last = [], -1
    deadline = time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < deadline:
        f = src.wait_frame(last, 0.2)
        if f is not None:
            got.append(f)
            last = f.frame_id
    return got


def _start_when_listening(src, timeout_s=10.0):
    """start() once the producer listens: until then the connection is refused (which costs it nothing)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            src.start()
            return
        except UserError as exc:
            if "refused" not in str(exc) or time.monotonic() > deadline:
                raise
            time.sleep(0.05)


# --------------------------------------------------------------------------- ffmpeg's recorded response

class _Replay:
    """Answers one GET with the bytes recorded from ffmpeg, exactly as ffmpeg sent them (chunked)."""

    def __init__(self, payload: bytes):
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(4)
        self.url = f"http://127.0.0.1:{self.sock.getsockname()[1]}/stream.mjpg"
        self.payload = payload
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self):
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            with conn:
                conn.recv(65536)
                try:
                    conn.sendall(self.payload)
                    time.sleep(0.5)  # ffmpeg keeps the connection until its last chunk; the reader must not need more
                except OSError:
                    pass

    def close(self):
        self.sock.close()


def test_ffmpegs_recorded_mpjpeg_response_is_read_as_a_stream():
    payload = (DATA / "ffmpeg-5.1.9_mpjpeg_listen.http").read_bytes()
    assert b"Content-Type: application/octet-stream" in payload.split(b"\r\n\r\n", 1)[0]
    srv = _Replay(payload)
    try:
        src = open_camera(srv.url, CFG)
        assert isinstance(src, MjpegSource)
        with src:
            frames = _collect(src, 4, 5.0)
        assert [f.image.shape for f in frames] == [(48, 64, 3)] * 4
        assert src.bad_parts == 0
    finally:
        srv.close()


# --------------------------------------------------------------------------- ffmpeg serving live

def _ffmpeg_serving(port, *muxer_args, seconds=6, size="160x120"):
    return subprocess.Popen(
        [FFMPEG, "-hide_banner", "-loglevel", "error", "-re", "-f", "lavfi", "-i", f"testsrc=size={size}:rate=20",
         "-t", str(seconds), *muxer_args, "-listen", "1", f"http://127.0.0.1:{port}/stream"],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _stop(proc):
    proc.kill()
    proc.wait(timeout=10)


@needs_ffmpeg
@pytest.mark.parametrize("declared", [[], ["-content_type", "multipart/x-mixed-replace;boundary=ffmpeg"]],
                         ids=["octet-stream", "declared-multipart"])
def test_ffmpeg_mpjpeg_over_its_http_server_drives(declared):
    port = _free_port()
    proc = _ffmpeg_serving(port, "-f", "mpjpeg", *declared)
    try:
        src = open_camera(f"http://127.0.0.1:{port}/stream", CFG, clock=lambda: time.monotonic_ns() + 10**12)
        before = time.monotonic_ns() + 10**12
        _start_when_listening(src)
        try:
            frames = _collect(src, 20, 8.0)
        finally:
            src.close()
        assert len(frames) == 20 and src.bad_parts == 0
        assert frames[0].image.shape == (120, 160, 3)
        # Stamped on arrival on the clock the source was given; ffmpeg sends no source time.
        assert all(before <= f.t_mono_ns <= time.monotonic_ns() + 10**12 for f in frames)
        assert all(b.t_mono_ns > a.t_mono_ns for a, b in zip(frames, frames[1:]))
        assert all(f.t_source_ns == 0 for f in frames)
    finally:
        _stop(proc)


@needs_ffmpeg
@pytest.mark.parametrize("muxer, what", [
    (["-f", "mjpeg"], "bare JPEG, no multipart boundary (a snapshot, or ffmpeg -f mjpeg)"),
    (["-c:v", "mpeg2video", "-f", "mpegts"], "an MPEG-TS stream"),
    (["-f", "flv"], "an FLV stream"),
    (["-c:v", "mjpeg", "-f", "matroska"], "a Matroska/WebM stream"),
    (["-c:v", "mjpeg", "-f", "mp4", "-movflags", "frag_keyframe+empty_moov"], "an MP4/QuickTime file"),
], ids=["mjpeg", "mpegts", "flv", "matroska", "mp4"])
def test_ffmpeg_streams_that_are_not_mjpeg_are_refused_in_one_line(muxer, what):
    port = _free_port()
    url = f"http://127.0.0.1:{port}/stream"
    proc = _ffmpeg_serving(port, *muxer)
    try:
        src = open_camera(url, CFG)
        with pytest.raises(UserError) as exc:
            _start_when_listening(src)
        msg = str(exc.value)
        assert "\n" not in msg and msg.startswith(f"camera {url}: cannot open it (not an MJPEG stream")
        assert f"it served 'application/octet-stream' with {what}: {STREAM_FIX}): check the device/URL" in msg
    finally:
        _stop(proc)


def test_a_boundary_stream_whose_parts_are_not_jpeg_is_refused_naming_the_part():
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(1)

    def serve():
        conn, _ = sock.accept()
        with conn:
            conn.recv(65536)
            conn.sendall(b"HTTP/1.0 200 OK\r\nContent-Type: application/octet-stream\r\n\r\n"
                         b"--part\r\nContent-Type: text/plain\r\nContent-Length: 5\r\n\r\nhello\r\n--part\r\n")
            time.sleep(0.5)

    threading.Thread(target=serve, daemon=True).start()
    try:
        with pytest.raises(UserError) as exc:
            open_camera(f"http://127.0.0.1:{sock.getsockname()[1]}/", CFG).start()
        msg = str(exc.value)
        assert f"its first part ('text/plain') is data starting b'hello', not JPEG: {STREAM_FIX})" in msg
        assert "\n" not in msg
    finally:
        sock.close()


# --------------------------------------------------------------------------- RTSP from gst-rtsp-server

H264 = ("( videotestsrc is-live=true ! video/x-raw,width=160,height=120,framerate=20/1 ! "
        "x264enc tune=zerolatency speed-preset=ultrafast key-int-max=20 ! rtph264pay name=pay0 pt=96 )")
RTP_JPEG = ("( videotestsrc is-live=true ! video/x-raw,format=I420,width=160,height=120,framerate=20/1 ! "
            "jpegenc ! rtpjpegpay name=pay0 pt=26 )")


class _RtspServer:
    def __init__(self, launch, port=0, mount="cam"):
        self.proc = subprocess.Popen([SYSTEM_PYTHON, str(HERE / "rtsp_server.py"), str(port), mount, launch],
                                     stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
        ready, _, _ = select.select([self.proc.stdout], [], [], 20.0)
        line = self.proc.stdout.readline().decode().split() if ready else []
        if line[:1] != ["ready"]:
            self.close()
            raise RuntimeError(f"rtsp_server.py did not start (said {line!r})")
        self.port = int(line[1])
        self.url = f"rtsp://127.0.0.1:{self.port}/{mount}"

    def close(self):
        self.proc.kill()
        self.proc.wait(timeout=10)


@pytest.fixture
def rtsp():
    servers = []

    def start(launch, **kw):
        servers.append(_RtspServer(launch, **kw))
        return servers[-1]

    yield start
    for s in servers:
        s.close()


@needs_rtsp_server
@pytest.mark.parametrize("launch", [H264, RTP_JPEG], ids=["h264", "rtp-jpeg"])
def test_rtsp_stream_from_gst_rtsp_server_arrives_at_the_stream_pace(rtsp, launch, monkeypatch):
    monkeypatch.delenv(FFMPEG_OPTIONS_ENV, raising=False)  # the source's own options (a user's replace them)
    srv = rtsp(launch)
    src = open_camera(srv.url, CFG, clock=lambda: time.monotonic_ns() + 10**12)
    assert isinstance(src, RtspSource)
    before = time.monotonic_ns() + 10**12
    with src:
        assert FFMPEG_OPTIONS_ENV not in os.environ  # set for the open only
        frames = _collect(src, 15, 8.0)
    assert len(frames) == 15
    assert frames[0].image.shape == (120, 160, 3)
    assert all(before <= f.t_mono_ns <= time.monotonic_ns() + 10**12 for f in frames)
    assert all(f.t_source_ns == 0 for f in frames)
    # No burst of frames buffered while the stream was probed at open (without fflags nobuffer: 21-27 frames
    # within a few ms, each stamped as new): they arrive one per 50 ms period, give or take the scheduler.
    gaps_ms = [(b.t_mono_ns - a.t_mono_ns) / 1e6 for a, b in zip(frames, frames[1:])]
    assert sum(g < 10 for g in gaps_ms) <= 2, gaps_ms
    assert src.stats()["reopens"] == 0


@needs_rtsp_server
def test_rtsp_h264_with_a_3_s_gop_waits_for_its_first_keyframe_on_one_connection(rtsp):
    # A new client of a shared H.264 stream decodes from the next keyframe: up to one GOP (here 3 s, 60 frames).
    srv = rtsp(H264.replace("key-int-max=20", "key-int-max=60"))
    with open_camera(srv.url, CameraConfig(stall_timeout_s=0.5, dead_timeout_s=8.0)) as src:
        frames = _collect(src, 3, 8.0)
        assert src.stats()["reopens"] == 0 and src.stats()["failures"] == 0
    assert len(frames) == 3


@needs_rtsp_server
def test_rtsp_server_restart_is_a_stall_then_a_reopen(rtsp, monkeypatch):
    import inference.camera as camera

    monkeypatch.setattr(camera, "REOPEN_FIRST_S", 0.05)
    monkeypatch.setattr(camera, "REOPEN_MAX_S", 0.1)
    srv = rtsp(H264)
    cfg = CameraConfig(stall_timeout_s=0.5, dead_timeout_s=5.0)
    with open_camera(srv.url, cfg) as src:
        assert len(_collect(src, 5, 8.0)) == 5
        srv.close()
        deadline = time.monotonic() + 5
        while not src.stalled() and time.monotonic() < deadline:
            time.sleep(0.02)
        assert src.stalled()
        rtsp(H264, port=srv.port)
        after = _collect(src, 5, 15.0)
        assert src._thread.is_alive()
    assert len(after) == 5 and src.reopens >= 1 and src.failures >= 1


@needs_rtsp_server
def test_rtsp_wrong_path_is_one_line_without_the_password(rtsp):
    srv = rtsp(RTP_JPEG)
    url = f"rtsp://pilot:hunter2@127.0.0.1:{srv.port}/nope"
    with pytest.raises(UserError) as exc:
        open_camera(url, CameraConfig(dead_timeout_s=2.0)).start()
    msg = str(exc.value)
    assert msg.startswith(f"camera rtsp://pilot:***@127.0.0.1:{srv.port}/nope: cannot open it")
    assert "hunter2" not in msg and "\n" not in msg and "check the host, port, path and credentials" in msg


def test_rtsp_nobody_listening_is_one_line_at_start():
    t = time.monotonic()
    with pytest.raises(UserError) as exc:
        open_camera(f"rtsp://127.0.0.1:{_free_port()}/cam", CameraConfig(dead_timeout_s=2.0)).start()
    assert "cannot open it" in str(exc.value) and "\n" not in str(exc.value)
    assert time.monotonic() - t < 4.0  # refused at once, or the open timeout: never OpenCV's 30 s


def test_the_users_ffmpeg_options_are_used_as_they_are(monkeypatch):
    seen = []

    class Capture:
        def __init__(self, target, api, params):
            seen.append((target, os.environ.get(FFMPEG_OPTIONS_ENV), params))

        def isOpened(self):
            return False

        def release(self):
            pass

    import inference.camera as camera

    monkeypatch.setattr(camera.cv2, "VideoCapture", Capture)
    for env in (None, "rtsp_transport;udp"):
        if env is None:
            monkeypatch.delenv(FFMPEG_OPTIONS_ENV, raising=False)
        else:
            monkeypatch.setenv(FFMPEG_OPTIONS_ENV, env)
        with pytest.raises(UserError):
            open_camera("rtsp://cam.local/stream", CameraConfig(stall_timeout_s=0.2, dead_timeout_s=3.0)).start()
        assert os.environ.get(FFMPEG_OPTIONS_ENV) == env
    assert [s[1] for s in seen] == [camera.RTSP_FFMPEG_OPTIONS, "rtsp_transport;udp"]
    # Open timeout = dead_timeout_s, read timeout half of it, never OpenCV's 30 s default.
    assert seen[0][2] == [camera.cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, 3000, camera.cv2.CAP_PROP_READ_TIMEOUT_MSEC, 1500]
