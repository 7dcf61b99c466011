"""Camera sources behind one interface, chosen by a URI (``camera.source`` or ``drive --camera``).

  0, 1, /dev/video0     V4L2 device (USB camera on the truck)
  file.mp4 / .avi ...   a video file, played once at ``camera.fps``
  DIR                   a folder of images (sorted by name), played once at ``camera.fps``
  gst:PIPELINE          a GStreamer pipeline (the Jetson's CSI camera); needs an OpenCV built with GStreamer
  http://HOST/PATH      an MJPEG stream (multipart parts of JPEG, whatever Content-Type the server declares),
                        e.g. the simulator's camera or ffmpeg's ``-f mpjpeg``
  rtsp://HOST/PATH      an RTSP stream (IP cameras, GStreamer's rtsp-server), read by OpenCV's FFmpeg backend

Each source runs one capture thread that only fills a "newest frame" slot with the frame, its
capture time on this machine's monotonic clock and an id: frames the consumer was too slow to take
are dropped, never queued. ``stalled()`` says no new frame arrived for ``camera.stall_timeout_s``.
A live source (device, pipeline, stream) that fails, with whatever exception (a stream answering garbage
raises ``http.client`` errors, a driver may raise anything), is closed and reopened with a backoff until
``close()``. A finite source (file, folder) that ends without one readable frame sets ``error``; the
drive loop turns that, and a live source dead for ``camera.dead_timeout_s``, into a one-line error.

``prepare`` (given when the source is built: the model's ``Preprocessor``, see
``inference.drive.capture_preprocessor``) runs in the capture thread on every new frame, after its
capture time is stamped, and the frame goes out as a ``PreparedFrame`` carrying its result: the work is
done once per frame, while the drive thread waits for the frame, on an image still in cache. If it
raises, the frame goes out as a plain ``Frame`` and the consumer's own preprocess meets the error on its
thread (where the drive loop's fail-safe is).
"""
import logging
import os
import re
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Callable, Dict, List, Optional, Protocol, Tuple

import cv2
import numpy as np

from firmware_bridge.errors import UserError
from inference.config import CameraConfig
from inference.imagefile import MAX_FILE_BYTES, ImageRefused, decode_image, read_image, size_problem
from inference.interfaces import PrepareHook
from inference.types import Frame, PreparedFrame

# What a source's ``_read`` delivers: the BGR image, the source's own time stamp (0 = none) and the encoded
# bytes it was decoded from (None for a raw source).
Captured = Tuple[np.ndarray, int, Optional[bytes]]

log = logging.getLogger(__name__)

Clock = Callable[[], int]
MjpegPart = Tuple[Dict[str, str], bytes]  # (part headers, lower-cased names; the part's bytes)


class _Body(Protocol):
    """What MjpegSource reads an HTTP response through (urllib's response, a test's stand-in)."""

    def readline(self, limit: int = -1) -> bytes: ...

    def read(self, amt: int = -1) -> bytes: ...

    def close(self) -> None: ...
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".ppm", ".pgm", ".tif", ".tiff")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".mjpg", ".mjpeg", ".webm", ".m4v", ".mpg", ".mpeg")
# Reopen backoff: quick first retry (a USB camera re-enumerates in ~0.5 s), then every 0.5 s: one open
# attempt twice a second costs nothing a policy would notice, and a camera that comes back drives again
# within 0.5 s (a 2 s cap left the truck standing up to 2 s after the camera was back).
REOPEN_FIRST_S = 0.25
REOPEN_MAX_S = 0.5
# Multipart part header the MJPEG stream may carry with the frame's source time: wall-clock seconds
# (the mjpg-streamer convention, "X-Timestamp: 1700000000.123456").
TIMESTAMP_HEADER = "x-timestamp"
# An MJPEG stream is told by its body, not its declared type: a multipart boundary line (RFC 2046: 1-70
# characters of this set, no trailing space) and a first part starting with a JPEG SOI marker.
_BOUNDARY = re.compile(rb"[0-9A-Za-z'()+_,\-./:=? ]{0,69}[0-9A-Za-z'()+_,\-./:=?]")
JPEG_MAGIC = b"\xff\xd8\xff"
STREAM_FIX = "serve multipart MJPEG (ffmpeg -f mpjpeg) or give rtsp://"
# What a stream that is not MJPEG is, from its first bytes, for the one line that refuses it.
_MAGIC = (
    (JPEG_MAGIC, "bare JPEG, no multipart boundary (a snapshot, or ffmpeg -f mjpeg)"),
    (b"\x89PNG", "a PNG image"),
    (b"\x1a\x45\xdf\xa3", "a Matroska/WebM stream"),
    (b"FLV", "an FLV stream"),
    (b"\x47", "an MPEG-TS stream"),
)


class CameraSource:
    """Base class: the capture thread, the newest-frame slot and stall detection.

    Subclasses implement ``_open()`` (raise OSError/RuntimeError on failure), ``_read()`` returning
    ``(image_bgr, t_source_ns)`` or None on a failure or the end of a finite source, and ``_release()``.
    """

    finite = False  # a file or folder: its end is final, not a failure to recover from

    def __init__(self, uri: str, cfg: CameraConfig, clock: Clock = time.monotonic_ns,
                 prepare: Optional[PrepareHook] = None) -> None:
        self.uri = uri
        self.cfg = cfg
        self._clock = clock
        self._cond = threading.Condition()
        self._frame: Optional[Frame] = None
        self._taken_id = -1
        self._next_id = 0
        self._closed = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self._started_ns = 0
        self.ended = False
        self.frames = 0
        self.dropped = 0  # frames overwritten before anyone took them
        self.reopens = 0
        self.failures = 0
        self.prepare = prepare
        self.error = ""  # set when the source can never deliver a frame (see the module docstring)

    # ------------------------------------------------------------------ subclass hooks
    def _open(self) -> None:
        raise NotImplementedError

    def _read(self) -> Optional[Captured]:
        raise NotImplementedError

    def _release(self) -> None:
        raise NotImplementedError

    # ------------------------------------------------------------------ public
    def start(self) -> None:
        """Open the source (a UserError if that fails) and start the capture thread."""
        if self._thread is not None:
            return
        try:
            self._open()
        except Exception as exc:  # noqa: BLE001 - any failure to open is the user's camera/URL to fix
            self._safe_release()
            raise UserError(f"camera {self.uri}: cannot open it ({_one_line(exc)}): check the device/URL "
                            "or give --camera") from None
        self._started_ns = self._clock()
        self._thread = threading.Thread(target=self._loop, name="camera", daemon=True)
        self._thread.start()

    def latest(self) -> Optional[Frame]:
        """The newest frame (None before the first one). Never an older frame than one already returned."""
        with self._cond:
            f = self._frame
            if f is not None:
                self._taken_id = f.frame_id
            return f

    def wait_frame(self, after_id: int, timeout_s: float) -> Optional[Frame]:
        """The newest frame once its id is above ``after_id``, waiting at most ``timeout_s``; else None."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        with self._cond:
            while self._frame is None or self._frame.frame_id <= after_id:
                left = deadline - time.monotonic()
                if left <= 0 or self._closed.is_set():
                    return None
                self._cond.wait(left)
            self._taken_id = self._frame.frame_id
            return self._frame

    def stalled(self) -> bool:
        """No new frame for ``stall_timeout_s`` (counting from start before the first frame)."""
        with self._cond:
            last = self._frame.t_mono_ns if self._frame is not None else self._started_ns
        if last == 0:
            return True
        return (self._clock() - last) > self.cfg.stall_timeout_s * 1e9

    def close(self) -> None:
        self._closed.set()
        self._safe_release()  # unblocks a read in progress (sockets, pipelines)
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._safe_release()

    def stats(self) -> Dict[str, int]:
        return {"frames": self.frames, "dropped": self.dropped, "reopens": self.reopens,
                "failures": self.failures}

    def __enter__(self) -> "CameraSource":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ thread
    def _publish(self, image: np.ndarray, t_source_ns: int, encoded: Optional[bytes] = None) -> None:
        now = self._clock()  # capture time: before ``prepare``, so frame age and latency include it
        prepared = None
        if self.prepare is not None:
            t = time.perf_counter()
            try:
                prepared = self.prepare(image)
            except Exception:  # noqa: BLE001 - the consumer's preprocess raises it on the drive thread
                log.debug("camera %s: prepare failed", self.uri, exc_info=True)
            took = time.perf_counter() - t
        with self._cond:
            if self._frame is not None and self._frame.frame_id != self._taken_id:
                self.dropped += 1
            frame_id = self._next_id
            if prepared is None:
                self._frame = Frame(image=image, t_mono_ns=now, frame_id=frame_id, t_source_ns=t_source_ns,
                                    encoded=encoded)
            else:
                self._frame = PreparedFrame(image=image, t_mono_ns=now, frame_id=frame_id, t_source_ns=t_source_ns,
                                            encoded=encoded, model_input=prepared, prepare_s=took)
            self._next_id += 1
            self.frames += 1
            self._cond.notify_all()

    def _safe_release(self) -> None:
        try:
            self._release()
        except Exception:  # noqa: BLE001 - releasing a broken device must not mask why it broke
            log.debug("camera %s: release failed", self.uri, exc_info=True)

    def _loop(self) -> None:
        backoff = REOPEN_FIRST_S
        while not self._closed.is_set():
            try:
                got = self._read()
            except Exception as exc:  # noqa: BLE001 - any capture failure means reopen, never a dead thread
                if self._closed.is_set():
                    break
                log.warning("camera %s: read failed (%s: %s)", self.uri, type(exc).__name__, _one_line(exc))
                got = None
            if got is not None:
                self._publish(*got)
                backoff = REOPEN_FIRST_S
                continue
            if self._closed.is_set():
                break
            if self.finite:
                log.info("camera %s: end of source after %d frames", self.uri, self.frames)
                if self.frames == 0:
                    self.error = self._no_frames_error()
                self.ended = True
                break
            self.failures += 1
            self._safe_release()
            while not self._closed.is_set():
                log.warning("camera %s: no frame; reopening in %.2f s", self.uri, backoff)
                if self._closed.wait(backoff):
                    break
                backoff = min(REOPEN_MAX_S, backoff * 2)
                try:
                    self._open()
                    self.reopens += 1
                    log.warning("camera %s: reopened", self.uri)
                    break
                except Exception as exc:  # noqa: BLE001 - keep trying until close()
                    self._safe_release()
                    log.debug("camera %s: reopen failed (%s)", self.uri, _one_line(exc))
        with self._cond:
            self._cond.notify_all()


    def _no_frames_error(self) -> str:
        return f"camera {self.uri}: the source ended without one readable frame: give a valid video or image folder"


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return (text[0] if text else type(exc).__name__)[:200]


class _Pacer:
    """Deadline pacing at ``rate_hz`` for files and folders; after a hiccup it restarts, never bursts."""

    def __init__(self, rate_hz: float, stop: threading.Event) -> None:
        self.period_s = 1.0 / rate_hz
        self._next: Optional[float] = None
        self._stop = stop

    def wait(self) -> None:
        now = time.monotonic()
        if self._next is None or now - self._next > self.period_s:
            self._next = now
        delay = self._next - now
        if delay > 0:
            self._stop.wait(delay)
        self._next = self._next + self.period_s


class OpenCVSource(CameraSource):
    """cv2.VideoCapture: V4L2 device, GStreamer pipeline, or video file."""

    def __init__(self, uri: str, target, api: int, cfg: CameraConfig, clock: Clock = time.monotonic_ns,
                 finite: bool = False, prepare: Optional[PrepareHook] = None) -> None:
        super().__init__(uri, cfg, clock, prepare)
        self._target = target
        self._api = api
        self.finite = finite
        self._cap = None
        self._pacer = _Pacer(cfg.fps, self._closed) if finite else None

    def _capture(self):
        if self._api != cv2.CAP_FFMPEG:
            return cv2.VideoCapture(self._target, self._api)
        with _FFMPEG_ENV_LOCK:  # never opened while an RTSP source has its options in the environment
            return cv2.VideoCapture(self._target, self._api)

    def _not_opened(self) -> str:
        return f"OpenCV could not open {self._target!r}"

    def _open(self) -> None:
        cap = self._capture()
        if not cap.isOpened():
            cap.release()
            raise OSError(self._not_opened())
        if self._api == cv2.CAP_V4L2:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.cfg.width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.cfg.height)
            cap.set(cv2.CAP_PROP_FPS, self.cfg.fps)
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # the driver's queue would otherwise add frames of latency
        # The size the backend reports (0 while unknown, e.g. a pipeline before its first buffer), checked
        # before frames are read: each would cost its full decode (inference.imagefile).
        problem = size_problem(int(cap.get(cv2.CAP_PROP_FRAME_WIDTH) or 0), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT) or 0))
        if problem:
            cap.release()
            raise OSError(f"its frames are {problem}")
        self._cap = cap

    def _read(self) -> Optional[Captured]:
        cap = self._cap
        if cap is None:
            return None
        if self._pacer is not None:
            self._pacer.wait()
        ok, image = cap.read()
        if not ok or image is None:
            return None
        if image.ndim == 2:
            image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        return image, 0, None

    def _release(self) -> None:
        cap, self._cap = self._cap, None
        if cap is not None:
            cap.release()


# OpenCV's FFmpeg backend takes its demuxer and decoder options from this variable, read at each open
# ("key;value|key;value"). Where the user has set it, it is used as it is, in place of RTSP_FFMPEG_OPTIONS.
FFMPEG_OPTIONS_ENV = "OPENCV_FFMPEG_CAPTURE_OPTIONS"
# Measured on gst-rtsp-server 1.22 (H.264 and RTP/JPEG, 20 fps) with opencv-python-headless 5.1:
# - rtsp_transport tcp: whole frames or none; over UDP a lost packet smears a frame that still decodes.
# - fflags nobuffer: the packets read while probing the stream at open are dropped; without it they came out
#   as a burst of 21-27 frames (1.0-1.35 s of stream) within a few ms, each stamped on arrival as new.
# - flags low_delay: the decoder hands out each frame as soon as it has it.
# - analyzeduration 0, probesize 32: the open takes 0.08-0.2 s instead of 1.1-1.5 s (a reopen too).
RTSP_FFMPEG_OPTIONS = "rtsp_transport;tcp|fflags;nobuffer|flags;low_delay|analyzeduration;0|probesize;32"
_FFMPEG_ENV_LOCK = threading.Lock()
# A failed read that returns sooner than this read nothing: the capture is dead (OpenCV 4.10 after a read
# timeout answers every read at once, in 0-16 ms measured; 5.1 waiting for a keyframe fails after >= 46 ms).
DEAD_READ_S = 0.005


class RtspSource(OpenCVSource):
    """An RTSP stream through OpenCV's FFmpeg backend, with the demuxer options above.

    The open times out after ``dead_timeout_s`` and a read after half of it (OpenCV's default is 30 s for
    both); a stream that ends, fails or stays silent that long is reopened with the backoff like any live
    source (stalled, hence neutral, after ``stall_timeout_s`` as ever). The read timeout is that long because
    an H.264 stream decodes only from its next keyframe: a new connection may wait a whole GOP (1-4 s on IP
    cameras) for its first frame, and OpenCV 4.10's FFmpeg read cannot go on after a timeout (5.1's can:
    there a new connection's failed reads are waited through for up to ``dead_timeout_s``; a capture that
    fails at once is dead and is reopened). Frames are stamped on arrival (``t_source_ns`` 0): the
    encoder's, the network's and the decoder's delay before that are not seen (docs/interfaces.md).
    Credentials in the URL are kept out of every message (``uri`` has the password as ``***``).
    """

    def __init__(self, uri: str, cfg: CameraConfig, clock: Clock = time.monotonic_ns,
                 prepare: Optional[PrepareHook] = None) -> None:
        super().__init__(_redacted(uri), uri, cv2.CAP_FFMPEG, cfg, clock, prepare=prepare)
        self._read_timeout_s = max(0.5, cfg.stall_timeout_s, cfg.dead_timeout_s / 2)
        # cv2.VideoCapture is not safe to release while another thread is in its read().
        self._cap_lock = threading.Lock()
        self._opened_s = 0.0
        self._delivered = False  # this connection has given a frame

    def _capture(self):
        params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, int(self.cfg.dead_timeout_s * 1000),
                  cv2.CAP_PROP_READ_TIMEOUT_MSEC, int(self._read_timeout_s * 1000)]
        with _FFMPEG_ENV_LOCK:
            ours = FFMPEG_OPTIONS_ENV not in os.environ
            if ours:
                os.environ[FFMPEG_OPTIONS_ENV] = RTSP_FFMPEG_OPTIONS
            try:
                cap = cv2.VideoCapture(self._target, cv2.CAP_FFMPEG, params)
            finally:
                if ours:
                    os.environ.pop(FFMPEG_OPTIONS_ENV, None)
        self._opened_s = time.monotonic()
        self._delivered = False
        return cap

    def _not_opened(self) -> str:
        return (f"OpenCV's FFmpeg backend found no video stream there within {self.cfg.dead_timeout_s:g} s: "
                "check the host, port, path and credentials")

    def _read(self) -> Optional[Captured]:
        with self._cap_lock:
            while not self._closed.is_set() and self._cap is not None:
                t = time.monotonic()
                ok, image = self._cap.read()
                if ok and image is not None:
                    self._delivered = True
                    return (cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image), 0, None
                dead = time.monotonic() - t < DEAD_READ_S
                waiting_s = time.monotonic() - self._opened_s
                if self._delivered or dead or waiting_s >= self.cfg.dead_timeout_s:
                    return None  # ended, failed, or silent past the read timeout: reopen
                log.debug("camera %s: no keyframe yet after %.1f s", self.uri, waiting_s)
        return None

    def _release(self) -> None:
        # From close(): wait for a read in progress (at most the read timeout); if it does not end, the
        # capture thread releases the capture itself when it does (close() releases again after the join).
        if not self._cap_lock.acquire(timeout=self._read_timeout_s + 1.0):
            return
        try:
            super()._release()
        finally:
            self._cap_lock.release()


def _redacted(uri: str) -> str:
    """``uri`` with the password of its user info replaced by ``***``."""
    parts = urllib.parse.urlsplit(uri)
    if parts.password is None:
        return uri
    host = parts.netloc.rsplit("@", 1)[1]
    return urllib.parse.urlunsplit(parts._replace(netloc=f"{parts.username}:***@{host}"))


def has_ffmpeg() -> bool:
    for line in cv2.getBuildInformation().splitlines():
        if line.strip().startswith("FFMPEG:"):
            return "YES" in line.upper()
    return False


class FolderSource(CameraSource):
    """A folder of images, sorted by name, played once at ``camera.fps``."""

    finite = True

    def __init__(self, uri: str, folder: Path, cfg: CameraConfig, clock: Clock = time.monotonic_ns,
                 prepare: Optional[PrepareHook] = None) -> None:
        super().__init__(uri, cfg, clock, prepare)
        self._folder = folder
        self._files: List[Path] = []
        self._index = 0
        self._pacer = _Pacer(cfg.fps, self._closed)
        self.unreadable = 0

    def _no_frames_error(self) -> str:
        return (f"camera {self.uri}: none of the {len(self._files)} images in the folder is readable "
                f"({self.unreadable} corrupt): give a folder of valid images")

    def _open(self) -> None:
        self._files = sorted(p for p in self._folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self._files:
            raise OSError("no images ({}) in the folder".format(", ".join(IMAGE_SUFFIXES)))
        self._index = 0

    def _read(self) -> Optional[Captured]:
        while self._index < len(self._files):
            p = self._files[self._index]
            self._index += 1
            try:
                image = read_image(p)
            except ImageRefused as exc:
                log.warning("camera %s: %s: %s: skipped", self.uri, p.name, exc.detail)
                self.unreadable += 1
                continue
            self._pacer.wait()
            return image, 0, None
        return None

    def _release(self) -> None:
        pass


class MjpegSource(CameraSource):
    """An HTTP MJPEG stream (multipart/x-mixed-replace of JPEG parts), parsed here so that the part
    headers are visible: ``X-Timestamp`` (wall-clock seconds), when present, becomes ``Frame.t_source_ns``.
    Without a multipart Content-Type and boundary the body decides: a boundary line, then a part that starts
    as a JPEG (FF D8 FF), is a stream (ffmpeg's ``-f mpjpeg -listen 1`` declares application/octet-stream);
    anything else is refused at open naming the Content-Type and what the body is."""

    def __init__(self, uri: str, cfg: CameraConfig, clock: Clock = time.monotonic_ns,
                 prepare: Optional[PrepareHook] = None) -> None:
        super().__init__(uri, cfg, clock, prepare)
        self._resp: Optional[_Body] = None
        self._marker = b""
        self._at_part = False  # the boundary line of the next part was already consumed
        self._pending: Optional[MjpegPart] = None  # a part read by _open's sniffing
        self.bad_parts = 0
        self._warned_refused = False

    def _open(self) -> None:
        try:
            resp = urllib.request.urlopen(self.uri, timeout=max(0.5, self.cfg.stall_timeout_s))
        except urllib.error.HTTPError as exc:
            raise OSError(f"HTTP {exc.code} {exc.reason}") from None
        except urllib.error.URLError as exc:
            raise OSError(str(exc.reason)) from None
        ctype = resp.headers.get("Content-Type", "")
        m = re.search(r'boundary="?([^";]+)"?', ctype, re.I)
        self._pending = None
        self._resp = resp
        if "multipart" in ctype.lower() and m:
            boundary = m.group(1).strip()
            self._marker = b"--" + (boundary[2:] if boundary.startswith("--") else boundary).encode("latin-1")
            self._at_part = False
            return
        # Declared otherwise (ffmpeg's mpjpeg muxer over its own HTTP server says application/octet-stream,
        # with no boundary): the body decides. A boundary line followed by a JPEG part is an MJPEG stream.
        try:
            self._sniff(resp, ctype)
        except BaseException:
            self._resp = None
            resp.close()
            raise

    def _sniff(self, resp: _Body, ctype: str) -> None:
        first = b""
        for _ in range(8):  # blank lines before the first boundary
            first = resp.readline(256)
            if not first or first.strip():
                break
        token = first.strip()
        if not (token.startswith(b"--") and _BOUNDARY.fullmatch(token[2:])):
            raise OSError(f"not an MJPEG stream: it served {ctype[:32] or 'no Content-Type'!r} with "
                          f"{_what_is(first)}: {STREAM_FIX}")
        self._marker = token
        self._at_part = True
        part = self._read_part()
        if part is None:
            raise OSError(f"the stream ({ctype[:32] or 'no Content-Type'!r}, boundary {token[:40].decode('latin-1')!r}) "
                          "ended before its first part")
        headers, data = part
        if not data.startswith(JPEG_MAGIC):
            declared = headers.get("content-type", "no Content-Type")[:32]
            raise OSError(f"not an MJPEG stream: its first part ({declared!r}) is {_what_is(data)}, not JPEG: "
                          f"{STREAM_FIX}")
        self._pending = part  # the first frame, delivered by the first _read

    def _read(self) -> Optional[Captured]:
        for _ in range(10):  # skip a few undecodable parts before calling it a failure
            part, self._pending = (self._pending or self._read_part()), None
            if part is None:
                return None
            headers, data = part
            try:
                image = decode_image(data, f"camera {self.uri}: part {self.bad_parts + self.frames}")
            except ImageRefused as exc:
                self.bad_parts += 1
                # Once as a warning (it names the reason, e.g. the size a part claims), then at debug level.
                (log.debug if self._warned_refused else log.warning)("%s: skipped", exc)
                self._warned_refused = True
                continue
            return image, self._source_time_ns(headers.get(TIMESTAMP_HEADER)), bytes(data)
        return None

    def _source_time_ns(self, stamp: Optional[str]) -> int:
        if not stamp:
            return 0
        try:
            wall_s = float(stamp.strip())
        except ValueError:
            return 0
        # Same machine (simulator) or an NTP-synced one: map the wall-clock stamp onto our monotonic clock.
        t = self._clock() - int((time.time() - wall_s) * 1e9)
        return t if t > 0 else 0

    def _read_part(self) -> Optional[MjpegPart]:
        """The next part, or None at the end of the stream; OSError on a stream that breaks the format."""
        resp = self._resp
        if resp is None:
            return None
        if not self._at_part and not self._skip_to_boundary(resp):
            return None
        self._at_part = False
        headers = _part_headers(resp)
        if headers is None:
            return None
        length = headers.get("content-length")
        if length is not None and length.isdigit():
            if int(length) > MAX_FILE_BYTES:
                raise OSError(f"a part of Content-Length {length}, more than the {MAX_FILE_BYTES >> 20} MB "
                              "any image this reads may have")
            data = _read_exact(resp, int(length))
            return (headers, data) if data is not None else None
        data = self._read_to_boundary(resp)
        return (headers, data) if data is not None else None

    def _skip_to_boundary(self, resp: _Body) -> bool:
        """Past the next boundary line (preamble and blank lines before it); False at the end of the stream."""
        for _ in range(1000):
            line = resp.readline(65536)
            if not line:
                return False
            if line.strip().startswith(self._marker):
                return True
        raise OSError(f"no multipart boundary {self._marker!r} in the stream")

    def _read_to_boundary(self, resp: _Body) -> Optional[bytes]:
        """A part without a Content-Length: everything up to the next boundary line is the JPEG (None at the
        end of the stream)."""
        chunks = []
        size = 0
        while True:
            line = resp.readline(1 << 20)
            if not line:
                return None
            if line.strip().startswith(self._marker):
                self._at_part = True
                break
            chunks.append(line)
            size += len(line)
            if size > MAX_FILE_BYTES:
                raise OSError(f"a part of more than {MAX_FILE_BYTES >> 20} MB without a boundary")
        data = b"".join(chunks)
        if data.endswith(b"\r\n"):
            data = data[:-2]
        elif data.endswith(b"\n"):
            data = data[:-1]
        return data

    def _release(self) -> None:
        resp, self._resp = self._resp, None
        if resp is not None:
            resp.close()


def _what_is(head: bytes) -> str:
    """A few words on what ``head`` (a stream's or part's first bytes) is."""
    if not head:
        return "nothing"
    for magic, what in _MAGIC:
        if head.startswith(magic) and (magic != b"\x47" or len(head) < 189 or head[188] == 0x47):
            return what
    if head[4:8] == b"ftyp":
        return "an MP4/QuickTime file"
    if head.lstrip().startswith(b"<"):
        return "an HTML/XML document"
    return f"data starting {head[:12]!r}"


def _part_headers(resp: _Body) -> Optional[Dict[str, str]]:
    """A part's header lines up to the blank line, names lower-cased; None at the end of the stream."""
    headers: Dict[str, str] = {}
    for _ in range(100):
        line = resp.readline(65536)
        if not line:
            return None
        text = line.decode("latin-1").strip()
        if not text:
            break
        if ":" in text:
            k, v = text.split(":", 1)
            headers[k.strip().lower()] = v.strip()
    return headers


def _read_exact(resp: _Body, n: int) -> Optional[bytes]:
    buf = bytearray()
    while len(buf) < n:
        chunk = resp.read(n - len(buf))
        if not chunk:
            return None
        buf += chunk
    return bytes(buf)


def has_gstreamer() -> bool:
    for line in cv2.getBuildInformation().splitlines():
        if line.strip().startswith("GStreamer:"):
            return "YES" in line.upper()
    return False


def open_camera(uri: str, cfg: CameraConfig, clock: Clock = time.monotonic_ns,
                prepare: Optional[PrepareHook] = None) -> CameraSource:
    """A (not yet started) source for ``uri``; UserError for a URI that cannot work on this machine.
    ``prepare``: the capture thread's preprocessing (module docstring), None for plain frames."""
    text = str(uri).strip()
    if not text:
        raise UserError("camera source is empty: give --camera (0, /dev/video0, file.mp4, DIR, gst:..., http://..., "
                        "rtsp://...)")
    if text.startswith("gst:"):
        return _gstreamer_source(text, cfg, clock, prepare)
    if text.startswith(("http://", "https://")):
        return MjpegSource(text, cfg, clock, prepare)
    if text.lower().startswith("rtsp://"):
        return _rtsp_source(text, cfg, clock, prepare)
    if text.isdigit():
        return OpenCVSource(text, int(text), cv2.CAP_V4L2, cfg, clock, prepare=prepare)
    return _local_source(text, cfg, clock, prepare)


def _gstreamer_source(text: str, cfg: CameraConfig, clock: Clock, prepare: Optional[PrepareHook]) -> CameraSource:
    pipeline = text[4:].strip()
    if not has_gstreamer():
        raise UserError(f"camera {text[:60]}: this OpenCV build has no GStreamer support: install JetPack's "
                        "python3-opencv (built with GStreamer) or use a V4L2 camera (--camera 0)")
    if "appsink" not in pipeline:
        # Newest frame only: the appsink drops instead of queueing behind a slow consumer.
        pipeline += " ! videoconvert ! video/x-raw,format=BGR ! appsink drop=true max-buffers=1 sync=false"
    return OpenCVSource(text, pipeline, cv2.CAP_GSTREAMER, cfg, clock, prepare=prepare)


def _rtsp_source(text: str, cfg: CameraConfig, clock: Clock, prepare: Optional[PrepareHook]) -> CameraSource:
    shown = _redacted(text)
    if not has_ffmpeg():
        raise UserError(f"camera {shown}: this OpenCV build has no FFmpeg backend for RTSP: install "
                        "opencv-python-headless (deploy/jetson/requirements.txt) or give gst:rtspsrc location=...")
    if not hasattr(cv2, "CAP_PROP_READ_TIMEOUT_MSEC"):  # the OpenCV build's version, not a part's abilities
        raise UserError(f"camera {shown}: OpenCV {cv2.__version__} cannot time out a stalled RTSP read "
                        "(4.5.2 and later can): install opencv-python-headless (deploy/jetson/requirements.txt)")
    return RtspSource(text, cfg, clock, prepare)


def _local_source(text: str, cfg: CameraConfig, clock: Clock, prepare: Optional[PrepareHook]) -> CameraSource:
    """A device node, a folder of images or a video file."""
    p = Path(text).expanduser()
    if text.startswith("/dev/"):
        if not p.exists():
            raise UserError(f"camera {text}: no such device: check the cable and `ls /dev/video*`")
        if not os.access(str(p), os.R_OK):
            raise UserError(f"camera {text}: permission denied: add the user to the video group")
        return OpenCVSource(text, str(p), cv2.CAP_V4L2, cfg, clock, prepare=prepare)
    if p.is_dir():
        return FolderSource(text, p, cfg, clock, prepare)
    if p.is_file():
        if p.suffix.lower() in IMAGE_SUFFIXES:
            raise UserError(f"camera {text}: a single image is not a camera: give the folder that holds it")
        return OpenCVSource(text, str(p), cv2.CAP_FFMPEG if p.suffix.lower() in VIDEO_SUFFIXES else cv2.CAP_ANY,
                            cfg, clock, finite=True, prepare=prepare)
    raise UserError(f"camera {text}: no such file, folder or device: give 0, /dev/video0, file.mp4, DIR, gst:..., "
                    "http://... or rtsp://...")
