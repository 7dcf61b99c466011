"""The simulated camera as a stream: over HTTP MJPEG (``MjpegServer``) or in-process (``SimCamera``).

``MjpegServer(host, port)`` serves, from its own threads:

* ``/stream.mjpg`` - ``multipart/x-mixed-replace; boundary=frame``: one ``image/jpeg`` part per published
  frame with ``Content-Length`` and ``X-Timestamp: <wall-clock seconds of the render>`` (the mjpg-streamer
  convention, which ``inference/camera.py`` turns into ``Frame.t_source_ns``, so ``drive`` can measure
  the latency from render to use). A browser shows it (``/`` is a page with the stream in an ``<img>``).
* ``/snapshot.jpg`` - the newest frame alone.

Each client gets the newest frame when it is ready for one; a slow client skips frames, it never queues
them. A frame is JPEG-encoded once, on publish, and only while someone is watching.

``SimCamera(renderer, pose, clock, fps)`` is the same camera for lockstep runs: it has the
``inference.camera.CameraSource`` interface (``start``, ``latest``, ``wait_frame``, ``stalled``,
``close``) and renders a new frame from ``pose()`` whenever the injected clock has advanced by a frame
period, so the drive loop reads it exactly as it reads a real camera, on simulated time.
"""
import logging
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Callable, Optional, Tuple

import cv2
import numpy as np

from firmware_bridge.errors import UserError
from inference.types import Frame

log = logging.getLogger(__name__)

BOUNDARY = "frame"
STREAM_PATH = "/stream.mjpg"
SNAPSHOT_PATH = "/snapshot.jpg"
TIMESTAMP_HEADER = "X-Timestamp"  # inference/camera.py TIMESTAMP_HEADER (case-insensitive)
# 85: ~10 kB per 320x240 frame, 200 kB/s at 20 Hz on loopback; visually lossless for the 200x88 model input.
JPEG_QUALITY = 85
# A client that has not taken a frame for this long is dropped (its socket is dead or stuck).
CLIENT_WAIT_S = 5.0
# A snapshot waits this long for a fresh frame (5 frame periods at 20 Hz), else returns the last one.
SNAPSHOT_WAIT_S = 0.25

_PAGE = (b"<!doctype html><html><head><title>branchpilot sitl camera</title></head>"
         b"<body style='margin:0;background:#222'><img src='" + STREAM_PATH.encode() + b"' "
         b"style='width:100%;image-rendering:pixelated'></body></html>")


class _Slot:
    """The newest encoded frame, with a condition clients wait on."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.seq = 0
        self.jpeg = b""
        self.t_wall_s = 0.0
        self.closed = False
        self.clients = 0


class _Handler(BaseHTTPRequestHandler):
    server_version = "branchpilot-sitl"
    protocol_version = "HTTP/1.0"  # the stream ends when the connection closes

    def log_message(self, fmt, *args) -> None:  # route http.server's stderr lines into logging
        log.debug("camera http %s: " + fmt, self.address_string(), *args)

    def do_GET(self) -> None:  # noqa: N802 - http.server's naming
        slot: _Slot = self.server.slot  # type: ignore[attr-defined]
        path = self.path.split("?", 1)[0]
        if path in ("/", "/index.html"):
            self._reply(200, "text/html", _PAGE)
        elif path == SNAPSHOT_PATH:
            with slot.cond:
                slot.clients += 1  # publish encodes while someone waits: take the next, fresh frame
                try:
                    seq0 = slot.seq
                    slot.cond.wait_for(lambda: slot.closed or (slot.seq != seq0 and slot.jpeg), timeout=SNAPSHOT_WAIT_S)
                    jpeg, t = slot.jpeg, slot.t_wall_s
                finally:
                    slot.clients -= 1
            if not jpeg:
                self._reply(503, "text/plain", b"no frame yet\n")
            else:
                self._reply(200, "image/jpeg", jpeg, {TIMESTAMP_HEADER: "%.6f" % t})
        elif path == STREAM_PATH:
            self._stream(slot)
        else:
            self._reply(404, "text/plain", b"not found: try " + STREAM_PATH.encode() + b"\n")

    def _reply(self, code: int, ctype: str, body: bytes, headers=None) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-cache")
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.end_headers()
        self.wfile.write(body)

    def _stream(self, slot: _Slot) -> None:
        self.send_response(200)
        self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=%s" % BOUNDARY)
        self.send_header("Cache-Control", "no-cache, no-store")
        self.send_header("Pragma", "no-cache")
        self.end_headers()
        seen = -1
        with slot.cond:
            slot.clients += 1
        try:
            while True:
                with slot.cond:
                    if not slot.cond.wait_for(lambda s=seen: slot.closed or (slot.seq != s and slot.jpeg),
                                              timeout=CLIENT_WAIT_S):
                        continue  # no new frame (simulator paused): keep the connection open
                    if slot.closed:
                        return
                    seen, jpeg, t = slot.seq, slot.jpeg, slot.t_wall_s
                head = ("--%s\r\nContent-Type: image/jpeg\r\nContent-Length: %d\r\n%s: %.6f\r\n\r\n"
                        % (BOUNDARY, len(jpeg), TIMESTAMP_HEADER, t)).encode("latin-1")
                self.wfile.write(head + jpeg + b"\r\n")
                self.wfile.flush()
        except (BrokenPipeError, ConnectionResetError, socket.timeout, OSError):
            log.debug("camera client %s went away", self.address_string())
        finally:
            with slot.cond:
                slot.clients -= 1


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True


class MjpegServer:
    """HTTP MJPEG server of published frames (see the module docstring); serving starts at construction."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8554, jpeg_quality: int = JPEG_QUALITY) -> None:
        self.slot = _Slot()
        self._quality = int(jpeg_quality)
        try:
            self._httpd = _Server((host, port), _Handler)
        except OSError as exc:
            raise UserError("camera stream: cannot listen on %s:%d (%s): pick another --camera-port"
                            % (host, port, exc.strerror or exc)) from None
        self._httpd.slot = self.slot  # type: ignore[attr-defined]
        self.host, self.port = self._httpd.server_address[:2]
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="mjpeg", daemon=True)
        self._thread.start()
        self.published = 0
        self.encoded = 0
        log.info("camera stream on %s", self.url)

    @property
    def url(self) -> str:
        return "http://%s:%d%s" % (self.host, self.port, STREAM_PATH)

    @property
    def clients(self) -> int:
        return self.slot.clients

    def publish(self, image_bgr: np.ndarray, t_wall_s: Optional[float] = None) -> None:
        """Offer a new frame rendered at wall-clock ``t_wall_s`` (default now) to every client."""
        self.published += 1
        slot = self.slot
        if slot.clients <= 0 and slot.jpeg:
            return  # nobody watching: skip the encode (the snapshot keeps the last encoded frame)
        ok, buf = cv2.imencode(".jpg", image_bgr, [cv2.IMWRITE_JPEG_QUALITY, self._quality])
        if not ok:
            raise ValueError("could not JPEG-encode an image of shape %r" % (image_bgr.shape,))
        self.encoded += 1
        with slot.cond:
            slot.jpeg = buf.tobytes()
            slot.t_wall_s = time.time() if t_wall_s is None else float(t_wall_s)
            slot.seq += 1
            slot.cond.notify_all()

    def close(self) -> None:
        with self.slot.cond:
            self.slot.closed = True
            self.slot.cond.notify_all()
        self._httpd.shutdown()
        self._httpd.server_close()
        self._thread.join(timeout=2.0)

    def __enter__(self) -> "MjpegServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


Pose = Tuple[float, float, float]


class SimCamera:
    """In-process camera on the injected (simulated) clock: an ``inference.interfaces.FrameSource``."""

    uri = "sim:in-process"
    ended = False  # rendering on demand never ends
    error = ""

    def __init__(self, renderer, pose: Callable[[], Pose], clock: Callable[[], int] = time.monotonic_ns,
                 fps: float = 20.0, stall_timeout_s: float = 1.0,
                 sim_time_s: Optional[Callable[[], float]] = None) -> None:
        self.renderer = renderer
        self._pose = pose
        self._clock = clock
        self._period_ns = int(round(1e9 / fps))
        self._stall_ns = int(stall_timeout_s * 1e9)
        self._sim_time_s = sim_time_s
        self._frame: Optional[Frame] = None
        self._next_id = 0
        self._started = False
        self._closed = False
        self.frozen = False  # set to simulate a camera that stopped delivering frames
        self.frames = 0

    def start(self) -> None:
        self._started = True

    def _due(self, now: int) -> bool:
        return self._frame is None or now - self._frame.t_mono_ns >= self._period_ns

    def _render(self, now: int) -> Frame:
        x, y, yaw = self._pose()
        t_s = self._sim_time_s() if self._sim_time_s is not None else now / 1e9
        image = self.renderer.render(x, y, yaw, t_s=t_s)
        # The frame is captured at ``now`` on a whole frame period of the clock, as a camera would.
        t = now if self._frame is None else self._frame.t_mono_ns + self._period_ns * max(
            1, (now - self._frame.t_mono_ns) // self._period_ns)
        self._frame = Frame(image=image, t_mono_ns=t, frame_id=self._next_id, t_source_ns=t)
        self._next_id += 1
        self.frames += 1
        return self._frame

    def latest(self) -> Optional[Frame]:
        """The newest frame; renders one when a frame period has passed on the clock."""
        if not self._started or self._closed or self.frozen:
            return self._frame
        now = self._clock()
        if self._due(now):
            self._render(now)
        return self._frame

    def wait_frame(self, after_id: int, timeout_s: float = 0.0) -> Optional[Frame]:
        """A frame newer than ``after_id`` if one is due on the clock, else None at once: in lockstep
        the caller advances the clock, waiting here could never help."""
        f = self.latest()
        return f if f is not None and f.frame_id > after_id else None

    def stalled(self) -> bool:
        """Rendering on demand never stalls; ``frozen`` (a test's failed camera) stalls after the timeout."""
        if not self._started or self._closed:
            return True
        if not self.frozen or self._frame is None:
            return False
        return self._clock() - self._frame.t_mono_ns > self._stall_ns

    def close(self) -> None:
        self._closed = True

    def stats(self):
        return {"frames": self.frames, "dropped": 0, "reopens": 0, "failures": 0}

    def __enter__(self) -> "SimCamera":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()
