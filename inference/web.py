"""The live view: ``drive --web [HOST:]PORT`` serves one read-only page of what the truck sees and thinks.

Threads, and what the drive loop pays:
  * the loop calls ``LiveView.on_step(step)`` once per step (it is one of the loop's observers): one ``deque.append`` of
    three references it already has (immutable step result and telemetry, the frame it used);
  * an aggregator thread (``AGG_PERIOD_S``) drains that deque, keeps short histories (latency, step time,
    loop rate, the GPS trail) and, only while a page is watching, builds the state document;
  * ``ThreadingHTTPServer`` answers the page: ``/`` (the page), ``/state.json`` (the newest state),
    ``/frame.jpg`` (the newest frame the policy used, JPEG-encoded on request only and shared by all
    clients: a slow client simply gets fewer frames), ``/route.json`` (the route, once), ``/map.jpg``
    (the simulator's town map).

Read-only: only GET and HEAD; nothing here reaches the link. Binds to localhost unless told otherwise.
Runs on the truck's Python 3.8 with the core dependencies (stdlib http.server, numpy, cv2).

Hostile clients (this server and the labelling page's, ``finetune.labelweb``, share ``make_server`` and
``StaticHandler``):
  * Host and Origin: a request is answered only when its ``Host`` names this server (``HostRule``), so a
    DNS-rebinding page (``Host: attacker.example``) gets 403. Bound to a loopback address: that address,
    ``localhost``, ``127.0.0.1`` and ``[::1]``. Bound to a given address or name: that one and this
    machine's names (``hostname``, ``hostname.local``). Bound to every interface (``0.0.0.0``, ``::``):
    any IP address (an address in the URL cannot be rebound), ``localhost`` and this machine's names, so
    ``http://truck.local:8080/`` works from the LAN. The port is not compared (an SSH tunnel changes it).
    An ``Origin`` (or, on a POST without one, a ``Referer``) must be ``http://`` + that same Host.
  * Slow or silent clients: each connection's request line and headers must arrive within
    ``HEADER_TIMEOUT_S`` (a body within ``BODY_TIMEOUT_S`` of its headers; a response that the client stops
    reading is dropped after ``WRITE_TIMEOUT_S``), and at most ``MAX_CONNECTIONS`` are served at once: the
    rest get 503 at once, without a thread. Half-open or trickling sockets hold a thread for seconds, never
    longer, and never more than ``MAX_CONNECTIONS`` threads.
"""
import io
import ipaddress
import json
import logging
import math
import socket
import sys
import threading
import time
from collections import deque
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Deque, Dict, FrozenSet, List, Optional, Tuple
from urllib.parse import urlsplit

from firmware_bridge.errors import UserError
from inference.config import VehicleConfig
from inference.interfaces import CommandSource
from inference.route import planned_route
from inference.types import CommandCode

if TYPE_CHECKING:
    from inference.geodesy import LocalFrame

log = logging.getLogger(__name__)

STATIC = Path(__file__).resolve().parent / "static"
# The aggregator's period: the page polls state at about this rate (10 Hz is smooth to the eye).
AGG_PERIOD_S = 0.1
# A page counts as watching for this long after its last request: state is built and frames encoded
# only then.
WATCH_S = 2.0
# Sparkline length: 300 steps = 10 s at 30 Hz (the loop's own percentile window).
HISTORY = 300
# The trail: a point every TRAIL_STEP_M of travel, the last TRAIL_POINTS of them (600 x 0.5 m = 300 m).
TRAIL_STEP_M = 0.5
TRAIL_POINTS = 600
# The frame as the page gets it: at most FRAME_MAX_W pixels wide (the page shows it ~560 px wide; a 640x480
# frame is encoded at 480x360, 0.56 of the pixels), JPEG quality 75 (~20 kB). Encoding runs in the request's
# thread with the interpreter lock released (OpenCV releases it), on a frame only when asked for.
FRAME_MAX_W = 480
JPEG_QUALITY = 75
# Steps kept for the aggregator if it falls behind (2 s at 30 Hz; each holds its frame: <= ~60 MB at 640x480).
INBOX = 64
# A request line and its headers must arrive within this long of the connection opening (or of the last
# response, on a kept-alive connection): a browser sends them in one packet, so this only ever closes
# idle kept-alive sockets (the browser opens a new one) and silent or trickling ones (slowloris).
HEADER_TIMEOUT_S = 5.0
# A request body (the label page's save: ~1 MB for 100k frames) must arrive within this long of its headers.
BODY_TIMEOUT_S = 10.0
# A client that stops reading a response is dropped after this long (a 20 kB frame takes ms on Wi-Fi).
WRITE_TIMEOUT_S = 10.0
# A connection closed while its client may still be sending (a refused request's unread body) is read and
# dropped for up to this long and DRAIN_BYTES first: a close on unread data is a TCP reset, which can
# destroy the answer before the client reads it.
DRAIN_S = 1.0
DRAIN_BYTES = 16 << 20
# Connections served at once; more are answered 503 and closed without a thread. A browser opens at most 6
# per host, so this is ten pages, and 50 half-open sockets leave room for the real one.
MAX_CONNECTIONS = 64


def parse_address(text: str, what: str = "--web") -> Tuple[str, int]:
    """``PORT`` (localhost) or ``HOST:PORT`` -> (host, port); port 0 picks a free one."""
    t = str(text).strip()
    host, sep, port_text = t.rpartition(":")
    if not sep:
        host, port_text = "127.0.0.1", t
    host = host.strip("[]") or "127.0.0.1"
    try:
        port = int(port_text)
    except ValueError:
        port = -1
    if not 0 <= port <= 65535:
        raise UserError("%s %r: give [HOST:]PORT, e.g. 8080 (localhost) or 0.0.0.0:8080 (every interface)"
                        % (what, text))
    return host, port


def _num(x: Any, nd: int = 4) -> Optional[float]:
    try:
        f = float(x)
    except (TypeError, ValueError):
        return None
    return round(f, nd) if math.isfinite(f) else None


def _pcts(values: List[Optional[float]]) -> Dict[str, Optional[float]]:
    vals = sorted([v for v in values if v is not None])
    if not vals:
        return {"p50": None, "p99": None}

    def q(p: float) -> float:
        pos = (len(vals) - 1) * p
        lo = int(pos)
        hi = min(lo + 1, len(vals) - 1)
        return vals[lo] + (vals[hi] - vals[lo]) * (pos - lo)

    return {"p50": round(q(0.50), 3), "p99": round(q(0.99), 3)}


def _host_of(netloc: str) -> Optional[str]:
    """``name:port``, ``[v6]:port`` or ``name`` -> the name, lower case, without brackets or a trailing dot;
    None when it is not a host[:port] at all."""
    if not netloc or any(c in netloc for c in "/?#@\\ \t\r\n"):
        return None
    try:
        parts = urlsplit("//" + netloc)
        parts.port  # noqa: B018 - raises ValueError on a port that is not a number in 0..65535
    except ValueError:
        return None
    name = (parts.hostname or "").rstrip(".")
    return name or None


def _ip(name: str) -> Optional[Any]:
    try:
        return ipaddress.ip_address(name.partition("%")[0])
    except ValueError:
        return None


def machine_names(hostname: Optional[str] = None) -> FrozenSet[str]:
    """This machine's own names: ``hostname`` (``socket.gethostname()`` unless given), its first label and
    its mDNS name ``label.local``; no DNS lookup (a truck without a network must not wait on a resolver)."""
    name = (socket.gethostname() if hostname is None else hostname).lower().rstrip(".")
    if not name:
        return frozenset()
    short = name.split(".")[0]
    return frozenset({name, short, short + ".local"})


class HostRule:
    """Which names in a request's Host header this server answers to (the module docstring has the rule)."""

    LOOPBACK = frozenset({"localhost", "127.0.0.1", "::1"})

    def __init__(self, bound: str, hostname: Optional[str] = None) -> None:
        b = self.bound = bound.strip("[]").lower().rstrip(".")
        ip = _ip(b) if b else None
        self.any_ip = b in ("", "0.0.0.0", "::")
        self.loopback = b == "localhost" or (ip is not None and ip.is_loopback)
        allowed = {b} if b and not self.any_ip else set()
        if self.loopback or self.any_ip:
            allowed |= self.LOOPBACK
        if not self.loopback:
            allowed |= machine_names(hostname)
        self.names = frozenset(allowed)

    def allows(self, host: str) -> bool:
        if host in self.names:
            return True
        return self.any_ip and _ip(host) is not None

    def hint(self, port: int) -> str:
        """How to open the page so that it is allowed."""
        names = sorted(self.names, key=lambda n: (n != self.bound, _ip(n) is not None, n))
        if self.any_ip:
            names = [n for n in names if _ip(n) is None]
        urls = ["http://%s:%d/" % ("[%s]" % n if ":" in n else n, port) for n in names]
        return "open %s%s" % ("it by an IP address of this machine or " if self.any_ip else "", " or ".join(urls))


_BUSY = b"the server is busy: too many connections open; try again in a few seconds\n"
_BUSY_RESPONSE = (b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: text/plain\r\nContent-Length: %d\r\n"
                  b"Retry-After: 5\r\nConnection: close\r\n\r\n%s" % (len(_BUSY), _BUSY))


class _Server(ThreadingHTTPServer):
    """ThreadingHTTPServer with at most ``max_connections`` connection threads (the rest get 503 without a
    thread), a ``HostRule`` for its address, and connection errors logged as one line."""

    daemon_threads = True
    allow_reuse_address = True
    # The listen backlog: socketserver's 5 drops the SYNs of a burst (a page's parallel requests, or a flood)
    # and the client waits a second to retry; connections past the cap are answered at once anyway.
    request_queue_size = MAX_CONNECTIONS

    def __init__(self, address: Tuple[str, int], handler: type, max_connections: int = MAX_CONNECTIONS) -> None:
        super().__init__(address, handler)
        self.host_rule = HostRule(address[0])
        self._slots = threading.BoundedSemaphore(max_connections)
        self.refused_busy = 0

    def process_request(self, request: Any, client_address: Any) -> None:
        if not self._slots.acquire(blocking=False):
            self._busy(request)
            return
        try:
            threading.Thread(target=self._serve_one, args=(request, client_address), name="web-conn",
                             daemon=True).start()
        except RuntimeError:  # no thread to be had: the same answer as a full house
            self._slots.release()
            self._busy(request)

    def _serve_one(self, request: Any, client_address: Any) -> None:
        try:
            self.process_request_thread(request, client_address)
        finally:
            self._slots.release()

    def _busy(self, request: Any) -> None:
        self.refused_busy += 1
        try:
            request.setblocking(False)  # a fresh socket's send buffer takes it; never wait on this client
            request.send(_BUSY_RESPONSE)
        except OSError:
            pass
        self.shutdown_request(request)

    def handle_error(self, request: Any, client_address: Any) -> None:
        exc = sys.exc_info()[1]
        who = client_address[0] if isinstance(client_address, tuple) and client_address else client_address
        if isinstance(exc, (ConnectionError, socket.timeout)):
            log.debug("web: connection from %s dropped: %s", who, exc)
            return
        log.error("web: a request from %s failed (%s: %s): the server goes on; run with -v for the traceback",
                  who, type(exc).__name__, exc)
        log.debug("web: the failed request's traceback", exc_info=True)


def make_server(host: str, port: int, handler: type, what: str = "--web",
                max_connections: int = MAX_CONNECTIONS) -> "_Server":
    try:
        return _Server((host, port), handler, max_connections)
    except OSError as exc:
        raise UserError("%s %s:%d: cannot listen there (%s): pick another port, or 0 for a free one"
                        % (what, host, port, exc.strerror or exc)) from None


def url_of(server: ThreadingHTTPServer) -> str:
    host, port = server.socket.getsockname()[:2]  # = server.server_address, typed as the socket's
    shown = "127.0.0.1" if host in ("0.0.0.0", "") else host
    return "http://%s:%d/" % (shown, port)


class _DeadlineReader(io.RawIOBase):
    """The connection as a raw stream whose reads end at the handler's ``deadline`` (socket.timeout then,
    which http.server answers by closing): a per-read timeout alone lets a client that sends one byte every
    few seconds hold its thread for ever."""

    def __init__(self, handler: "StaticHandler") -> None:
        super().__init__()
        self._handler = handler

    def readable(self) -> bool:
        return True

    def readinto(self, b: Any) -> int:
        h = self._handler
        left = h.deadline - time.monotonic()
        if left <= 0:
            raise socket.timeout("the request did not arrive within its time")
        h.connection.settimeout(left)
        try:
            return h.connection.recv_into(b)
        finally:
            h.connection.settimeout(h.timeout)  # what writes wait, at most


class StaticHandler(BaseHTTPRequestHandler):
    """GET/HEAD only; subclasses map paths to bytes in ``route()``. Refuses requests for another Host or
    from another Origin (``check_origin``) and reads each request against a deadline."""

    server_version = "branchpilot"
    protocol_version = "HTTP/1.1"
    default_request_version = "HTTP/1.0"  # no HTTP/0.9: every answer, an error too, has a status line
    timeout = WRITE_TIMEOUT_S  # the socket's timeout outside reads (StreamRequestHandler sets it)
    deadline = 0.0
    server: _Server  # make_server's, which gives each handler its HostRule

    def setup(self) -> None:
        super().setup()
        self.rfile.close()  # the plain socket file: reads go through the deadline instead
        self.rfile = io.BufferedReader(_DeadlineReader(self))

    def handle_one_request(self) -> None:
        self.deadline = time.monotonic() + HEADER_TIMEOUT_S
        super().handle_one_request()

    def parse_request(self) -> bool:
        ok = super().parse_request()
        self.deadline = time.monotonic() + BODY_TIMEOUT_S
        if ok and self.command != "POST" and (self.headers.get("Content-Length", "0").strip() not in ("", "0")
                                              or "Transfer-Encoding" in self.headers):
            self.close_connection = True  # a body nobody reads must not be taken for the next request
        return ok

    def finish(self) -> None:
        super().finish()
        if self.close_connection:
            self._drain()

    def _drain(self) -> None:
        """Say we are done (FIN), then read and drop what the client still sends, until it closes, DRAIN_S
        or DRAIN_BYTES."""
        sock = self.connection
        end = time.monotonic() + DRAIN_S
        got = 0
        try:
            sock.shutdown(socket.SHUT_WR)
            while got < DRAIN_BYTES:
                left = end - time.monotonic()
                if left <= 0:
                    break
                sock.settimeout(left)
                chunk = sock.recv(65536)
                if not chunk:
                    break
                got += len(chunk)
        except OSError:
            pass

    def log_message(self, fmt: str, *args: Any) -> None:  # noqa: D102 - quiet: debug only
        log.debug("web %s: " + fmt, self.address_string(), *args)

    def _refuse_request(self, status: int, why: str) -> None:
        self.close_connection = True  # any body is left unread
        self._send(status, (why + "\n").encode("utf-8", "replace"), "text/plain; charset=utf-8",
                   self.command == "HEAD")

    def check_origin(self, writing: bool = False) -> bool:
        """Whether the request's Host names this server and its Origin (on a write without one, Referer) is
        this same page; if not, a 403 (400 for a missing or doubled Host) has been sent."""
        hosts = self.headers.get_all("Host") or []
        if len(hosts) != 1:
            self._refuse_request(400, "refused: %s Host header: send exactly one"
                                 % ("no" if not hosts else "more than one"))
            return False
        host_hdr = hosts[0].strip()
        rule = self.server.host_rule
        name = _host_of(host_hdr)
        if name is None or not rule.allows(name):
            self._refuse_request(403, "refused: Host %s is not an address of this server (a page elsewhere "
                                 "may be rebinding its name to it): %s"
                                 % (_show(host_hdr), rule.hint(self.server.server_address[1])))
            return False
        origins = self.headers.get_all("Origin") or []
        source, what = (origins[-1], "Origin") if origins else (None, "")
        if source is None and writing:
            source, what = self.headers.get("Referer"), "Referer"
        if len(origins) > 1 or (source is not None and not _same_origin(source, host_hdr)):
            self._refuse_request(403, "refused: %s %s is not this page (http://%s): save from the page this "
                                 "server serves" % (what, _show(source), host_hdr))
            return False
        return True

    def route(self, path: str, query: Dict[str, str]) -> Optional[Tuple[bytes, str]]:  # pragma: no cover
        raise NotImplementedError

    def _query(self) -> Tuple[str, Dict[str, str]]:
        path, _, qs = self.path.partition("?")
        query = {}
        for part in qs.split("&"):
            k, _, v = part.partition("=")
            if k:
                query[k] = v
        return path, query

    def cacheable(self, path: str) -> bool:
        """Whether the browser may keep this response (immutable files such as recorded frames)."""
        return False

    def _send(self, status: int, body: bytes, ctype: str, head: bool = False) -> None:
        try:
            self.send_response(status)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            cache = status == 200 and self.cacheable(self.path.partition("?")[0])
            self.send_header("Cache-Control", "max-age=3600" if cache else "no-store")
            if self.close_connection:
                self.send_header("Connection", "close")
            self.end_headers()
            if not head:
                self.wfile.write(body)
        except OSError as exc:  # the client went away or stopped reading (WRITE_TIMEOUT_S)
            self.close_connection = True
            log.debug("web %s: response not delivered: %s", self.address_string(), exc)

    def _get(self, head: bool) -> None:
        if not self.check_origin():
            return
        path, query = self._query()
        try:
            got = self.route(path, query)
        except Exception:  # noqa: BLE001 - a page request must never take the process down
            log.exception("web: %s failed", path)
            self._send(500, b"internal error\n", "text/plain", head)
            return
        if got is None:
            self._send(404, b"not found\n", "text/plain", head)
        else:
            self._send(200, got[0], got[1], head)

    def do_GET(self) -> None:  # noqa: N802 - http.server's naming
        self._get(False)

    def do_HEAD(self) -> None:  # noqa: N802
        self._get(True)

    def _refuse(self) -> None:
        if self.check_origin(writing=True):
            self._refuse_request(405, "read-only: this server answers GET and HEAD only")

    do_POST = do_PUT = do_DELETE = do_PATCH = _refuse  # noqa: N815


def _show(value: Optional[str], n: int = 80) -> str:
    """A client's header value for a message: quoted, control characters escaped, at most ``n`` characters."""
    text = repr(value if value is not None else "")
    return text if len(text) <= n else text[:n - 4] + "...'"


def _same_origin(source: str, host_hdr: str) -> bool:
    """Whether an Origin or Referer is ``http://`` + this request's Host (default port 80 either way)."""
    try:
        parts = urlsplit(source.strip())
    except ValueError:
        return False
    if parts.scheme.lower() != "http" or parts.username is not None or parts.password is not None:
        return False

    def norm(netloc: str) -> str:
        n = netloc.lower()
        return n[:-3] if n.endswith(":80") else n

    return bool(parts.netloc) and norm(parts.netloc) == norm(host_hdr)


def static_file(name: str) -> bytes:
    return (STATIC / name).read_bytes()


class LiveView:
    """The live view of one drive loop. ``attach(loop)``, ``start()``, ``close()``."""

    def __init__(self, config: VehicleConfig, route: Optional[CommandSource] = None, host: str = "127.0.0.1",
                 port: int = 0,
                 map_dir: Optional[Path] = None, title: str = "", clock: Callable[[], int] = time.monotonic_ns) -> None:
        self.config = config
        self._clock = clock
        self._inbox: Deque[Tuple[Any, Any, Any]] = deque(maxlen=INBOX)
        self._overruns = 0
        self._started = False
        self._closed = False
        self._title = title or config.name or "truck"
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._watch_until = 0.0
        # aggregated (aggregator thread only, read under _lock by handlers)
        self._latest: Optional[Tuple[Any, Any, Any]] = None
        self._lat_ms: Deque[Optional[float]] = deque(maxlen=HISTORY)
        self._step_ms: Deque[Optional[float]] = deque(maxlen=HISTORY)
        self._rate_hz: Deque[Optional[float]] = deque(maxlen=HISTORY)
        self._prev_t_ns = 0
        self._t0_ns = 0
        self._trail: Deque[Tuple[float, float]] = deque(maxlen=TRAIL_POINTS)
        # The same histories as JSON text, one string per sample, made once as each sample arrives: the
        # state document joins them (tens of microseconds) instead of encoding 1,500 numbers each time.
        self._txt: Dict[str, Deque[str]] = {k: deque(maxlen=TRAIL_POINTS if k == "trail" else HISTORY)
                                            for k in ("lat", "step", "rate", "trail")}
        self._last_reason = ("", None)  # (reason, t_s)
        self._reason_now = ""
        self._engaged_since: Optional[float] = None
        self._steps_seen = 0
        self._state = b"{}"
        self._frame_cache: Tuple[int, bytes] = (-2, b"")
        self._encode_lock = threading.Lock()
        self._agg_lock = threading.Lock()  # the aggregator thread and a first page request both aggregate
        self.frames_encoded = 0
        # CPU seconds of the view's own threads (aggregation, requests; JPEG encoding apart), in total and per
        # call: the longest such call bounds how long the loop's thread can wait for the interpreter lock
        # behind it (bench_web).
        self.busy_s = 0.0
        self.encode_s = 0.0  # of which resizing + JPEG encoding, done with the interpreter lock released
        self.chunks_s: Deque[float] = deque(maxlen=4096)
        self.states_built = 0
        self._frame: Optional[LocalFrame] = None  # for the map
        self._route_doc = self._route_json(route, map_dir)
        self._map_jpg: Optional[bytes] = None
        if map_dir is not None:
            from inference.report import map_jpeg

            got = map_jpeg(map_dir)  # the town map, downscaled once (the PNG is megabytes)
            self._map_jpg = got[0] if got is not None else None
        self._server = make_server(host, port, self._handler())
        self._threads: List[threading.Thread] = []

    # ------------------------------------------------------------------ the loop's side
    # An observer of the drive loop (inference/interfaces.py StepObserver), given to it at construction.
    best_effort = True  # a failing view is dropped by the loop; it never stops the truck

    def on_step(self, step: Any) -> None:
        """Called by the drive loop once per step (``inference.observers.StepRecord``): a deque append."""
        self._inbox.append((step.result, step.telemetry, step.frame))
        self._overruns = step.overruns

    # ------------------------------------------------------------------ life cycle
    @property
    def url(self) -> str:
        return url_of(self._server)

    def start(self) -> "LiveView":
        self._started = True
        for name, target in (("web-http", self._server.serve_forever), ("web-agg", self._aggregate_forever)):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def close(self) -> None:
        """Stop serving (idempotent: the drive loop closes its observers when it finishes, the CLI again)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._started:
            self._server.shutdown()  # blocks until serve_forever returns: only once it runs
        self._server.server_close()
        for t in self._threads:
            t.join(timeout=2)

    def _chunk_since(self, t: float) -> float:
        now = time.thread_time()
        self._chunk(now - t)
        return time.thread_time()

    def _chunk(self, dt_s: float) -> None:
        self.busy_s += dt_s
        self.chunks_s.append(dt_s)

    @property
    def watching(self) -> bool:
        return time.monotonic() < self._watch_until

    # ------------------------------------------------------------------ aggregation
    def _route_json(self, route: Optional[CommandSource], map_dir: Optional[Path]) -> bytes:
        from inference.geodesy import LocalFrame

        r = planned_route(route)
        wps = [(w.lat_deg, w.lon_deg) for w in r.waypoints] if r is not None else []
        geo = None
        if map_dir is not None and (map_dir / "map.json").is_file():
            try:
                geo = json.loads((map_dir / "map.json").read_text())
            except ValueError:
                geo = None
        if geo is not None:
            self._frame = LocalFrame(geo["home_lat_deg"], geo["home_lon_deg"])
        elif wps:
            self._frame = LocalFrame(wps[0][0], wps[0][1])
        doc: Dict[str, Any] = {"title": self._title, "route": [], "map": None}
        if self._frame is not None:
            doc["route"] = [[round(v, 2) for v in self._frame.to_enu(lat, lon)] for lat, lon in wps]
        if geo is not None:
            w, h, m = geo["width_px"], geo["height_px"], geo["m_per_px"]
            doc["map"] = {"url": "map.jpg", "east0_m": geo["origin_east_m"], "north0_m": geo["origin_north_m"],
                          "width_m": w * m, "height_m": h * m}
        cam = self.config.camera
        doc["camera"] = {"width": cam.width, "height": cam.height, "crop_top": cam.crop_top,
                         "crop_bottom": cam.crop_bottom}
        return json.dumps(doc).encode()

    def _aggregate_forever(self) -> None:
        while not self._stop.wait(AGG_PERIOD_S):
            try:
                self.aggregate()
            except Exception:  # noqa: BLE001 - the view degrades, the drive goes on
                log.exception("live view aggregation failed")

    def aggregate(self) -> None:
        """Drain the loop's deque into the histories; build the state while a page watches."""
        with self._agg_lock:
            self._aggregate()

    def _aggregate(self) -> None:
        t = time.thread_time()
        got = False
        while True:
            try:
                item = self._inbox.popleft()
            except IndexError:
                break
            got = True
            self._take(*item)
        self._chunk(time.thread_time() - t)
        if self.watching and (got or self.states_built == 0):
            state = self._state_json()
            with self._lock:
                self._state = state
            self.states_built += 1

    def _take(self, r: Any, tel: Any, frame: Any) -> None:
        self._steps_seen += 1
        t = r.t_mono_ns
        if not self._t0_ns:
            self._t0_ns = t
        # Rounded once here, so the state document is a C-speed list copy and json.dumps of plain floats.
        if self._prev_t_ns and t > self._prev_t_ns:
            self._rate_hz.append(round(1e9 / (t - self._prev_t_ns), 1))
            self._txt["rate"].append(repr(self._rate_hz[-1]))
        self._prev_t_ns = t
        lat = r.timings_s.get("latency")
        self._lat_ms.append(round(1e3 * lat, 2) if lat is not None and math.isfinite(lat) else None)
        self._txt["lat"].append("null" if self._lat_ms[-1] is None else repr(self._lat_ms[-1]))
        st = r.timings_s.get("step")
        self._step_ms.append(round(1e3 * st, 3) if st is not None and math.isfinite(st) else None)
        self._txt["step"].append("null" if self._step_ms[-1] is None else repr(self._step_ms[-1]))
        t_s = (t - self._t0_ns) / 1e9
        if r.reason and r.reason != self._reason_now:
            self._last_reason = (r.reason, t_s)
        self._reason_now = r.reason
        if r.sent.engaged and self._engaged_since is None:
            self._engaged_since = t_s
        elif not r.sent.engaged:
            self._engaged_since = None
        if self._frame is None and tel.has_fix:
            from inference.geodesy import LocalFrame

            self._frame = LocalFrame(tel.lat_deg, tel.lon_deg)  # no route (--command): the map starts here
        if self._frame is not None and tel.has_fix:
            e, n = self._frame.to_enu(tel.lat_deg, tel.lon_deg)
            if not self._trail or math.hypot(e - self._trail[-1][0], n - self._trail[-1][1]) >= TRAIL_STEP_M:
                self._trail.append((round(e, 2), round(n, 2)))
                self._txt["trail"].append("[%r,%r]" % self._trail[-1])
        self._latest = (r, tel, frame)

    def _state_json(self) -> bytes:
        """``state()`` serialised in three pieces with the interpreter lock offered back between them
        (``time.sleep(0)``): no piece holds it long enough to delay the drive loop's thread noticeably."""
        dumps = json.JSONEncoder(separators=(",", ":")).encode
        t = time.thread_time()
        timing = dumps(self._timing(spark=False))
        sparks = {k: "[" + ",".join(self._txt[k]) + "]" for k in ("lat", "step", "rate")}
        for key, k in (("latency_ms", "lat"), ("step_ms", "step"), ("rate_hz", "rate")):
            timing = timing.replace('"%s":{' % key, '"%s":{"spark":%s,' % (key, sparks[k]), 1)
        trail = "[" + ",".join(self._txt["trail"]) + "]"
        t = self._chunk_since(t)
        time.sleep(0)
        main = dumps(self.state(parts=False))
        self._chunk_since(t)
        return ('%s,"timing":%s,"trail":%s}' % (main[:-1], timing, trail)).encode()

    def _timing(self, spark: bool = True) -> Dict[str, Any]:
        lat_hist, step_hist, rate_hist = list(self._lat_ms), list(self._step_ms), list(self._rate_hz)
        doc: Dict[str, Dict[str, Any]] = {"latency_ms": _pcts(lat_hist), "step_ms": _pcts(step_hist),
               "rate_hz": dict(_pcts(rate_hist), target=_num(self.config.loop_rate_hz, 1))}
        if spark:
            for key, hist in (("latency_ms", lat_hist), ("step_ms", step_hist), ("rate_hz", rate_hist)):
                doc[key]["spark"] = hist
        return doc

    def state(self, parts: bool = True) -> Dict[str, Any]:
        """The page's document: everything shown, SI units, None for unknown (``parts=False``: without
        ``timing`` and ``trail``, which ``_state_json`` serialises apart)."""
        latest = self._latest
        doc: Dict[str, Any] = {"title": self._title, "steps": self._steps_seen, "overruns": int(self._overruns)}
        if parts:
            doc["timing"] = self._timing()
            doc["trail"] = list(self._trail)
        doc["last_reason"] = {"reason": self._last_reason[0], "t_s": _num(self._last_reason[1], 1)}
        if latest is None:
            doc["step"] = None
            return doc
        r, tel, frame = latest
        t_s = (r.t_mono_ns - self._t0_ns) / 1e9
        cmd = r.command
        pred = r.prediction
        doc["step"] = {"t_s": round(t_s, 2), "frame_id": r.frame_id, "frame_age_ms": _num(1e3 * r.frame_age_s, 1),
                       "fired": list(r.fired)}
        doc["command"] = None if cmd is None else {
            "name": CommandCode(int(cmd.code)).name, "code": int(cmd.code), "valid": bool(cmd.valid),
            "distance_to_turn_m": _num(cmd.distance_to_turn_m, 1), "stop": bool(cmd.stop),
            "goal_reached": bool(cmd.goal_reached), "reason": cmd.reason}
        doc["controls"] = {k: {"steer": _num(c.steer), "throttle": _num(c.throttle), "engaged": bool(c.engaged)}
                           for k, c in (("requested", r.requested), ("applied", r.applied), ("sent", r.sent))}
        # Whether the model ran on this step, and if not why. A route stop brakes through post-processing
        # with a made-up Prediction: that is no model output, so ``raw``, the branches and the predicted
        # speed are shown only for steps the model ran.
        ran = r.policy_ran
        doc["policy"] = {"ran": ran, "not_run_reason": None if ran else r.reason}
        pred = pred if ran else None
        doc["raw"] = None if pred is None else {"steer": _num(pred.steer), "gas": _num(pred.gas),
                                               "brake": _num(pred.brake), "branch": int(pred.branch)}
        branches = pred.branches if pred is not None else None
        doc["branches"] = None if pred is None or branches is None else [
            {"name": c.name, "steer": _num(branches[c.branch][0]), "gas": _num(branches[c.branch][1]),
             "brake": _num(branches[c.branch][2]), "active": pred.branch == c.branch} for c in CommandCode]
        doc["speed"] = {"measured_mps": _num(tel.ground_speed_mps, 2),
                        "predicted_mps": _num(pred.speed_pred_mps, 2) if pred is not None else None}
        switch = tel.rc_pwm(self.config.channels.autonomy_switch_channel)
        doc["engagement"] = {"engaged": bool(r.sent.engaged), "armed": bool(tel.armed), "mode": tel.mode,
                             "link_alive": bool(tel.link_alive), "autonomy_switch_pwm": switch,
                             "reason": r.reason, "engaged_for_s": _num(t_s - self._engaged_since, 1)
                             if self._engaged_since is not None else None}
        heading = tel.heading_deg if math.isfinite(tel.heading_deg) else tel.course_deg
        pos = None
        if self._frame is not None and tel.has_fix:
            e, n = self._frame.to_enu(tel.lat_deg, tel.lon_deg)
            pos = {"east_m": round(e, 2), "north_m": round(n, 2), "heading_deg": _num(heading, 1),
                   "lat_deg": _num(tel.lat_deg, 7), "lon_deg": _num(tel.lon_deg, 7)}
        doc["position"] = pos
        return doc

    # ------------------------------------------------------------------ HTTP
    def _state_bytes(self) -> bytes:
        first = not self.watching
        self._watch_until = time.monotonic() + WATCH_S
        if first:  # the first request after a quiet spell: build it now rather than send a stale one
            self.aggregate()
        with self._lock:
            return self._state

    def _frame_jpeg(self) -> Optional[bytes]:
        import cv2

        self._watch_until = time.monotonic() + WATCH_S
        latest = self._latest
        if latest is None or latest[2] is None:
            return None
        frame = latest[2]
        with self._encode_lock:  # clients share one encode per frame
            if self._frame_cache[0] != frame.frame_id:
                t = time.thread_time()
                img = frame.image
                if img.shape[1] > FRAME_MAX_W:
                    h = int(round(img.shape[0] * FRAME_MAX_W / img.shape[1]))
                    img = cv2.resize(img, (FRAME_MAX_W, h), interpolation=cv2.INTER_AREA)
                ok, buf = cv2.imencode(".jpg", img, [int(cv2.IMWRITE_JPEG_QUALITY), JPEG_QUALITY])
                self.encode_s += time.thread_time() - t
                if not ok:
                    return None
                self._frame_cache = (frame.frame_id, buf.tobytes())
                self.frames_encoded += 1
            return self._frame_cache[1]

    def _handler(self) -> type:
        view = self

        class Handler(StaticHandler):
            def route(self, path: str, query: Dict[str, str]) -> Optional[Tuple[bytes, str]]:
                t, enc = time.thread_time(), view.encode_s
                try:
                    return self._route(path)
                finally:
                    view._chunk(time.thread_time() - t - (view.encode_s - enc))

            def _route(self, path: str) -> Optional[Tuple[bytes, str]]:
                if path in ("/", "/index.html"):
                    return static_file("live.html"), "text/html; charset=utf-8"
                if path == "/state.json":
                    return view._state_bytes(), "application/json"
                if path == "/route.json":
                    return view._route_doc, "application/json"
                if path == "/frame.jpg":
                    jpg = view._frame_jpeg()
                    return (jpg, "image/jpeg") if jpg is not None else None
                if path == "/map.jpg" and view._map_jpg is not None:
                    return view._map_jpg, "image/jpeg"
                if path.startswith("/static/") and "/" not in path[len("/static/"):]:
                    name = path[len("/static/"):]
                    if (STATIC / name).is_file():
                        ctype = "text/css" if name.endswith(".css") else "application/javascript"
                        return static_file(name), ctype
                return None

        return Handler


def start_live_view(spec: Optional[str], cfg: VehicleConfig, route: Optional[CommandSource],
                    map_dir: Optional[Path] = None) -> Optional[LiveView]:
    """``--web [HOST:]PORT``: the live view started and its URL printed, to be given to the drive loop as an
    observer; None if off."""
    if not spec or spec.strip().lower() == "off":
        return None
    host, port = parse_address(spec)
    view = LiveView(cfg, route, host=host, port=port, map_dir=map_dir)
    view.start()
    print("drive: live view at %s (read-only)" % view.url, file=sys.stderr, flush=True)
    return view
