"""LinkCore: what the parts of ``VehicleLink`` share, owned in one place.

The codec and the transport it writes to (and the tlog), the lock that guards the link's state, sending,
receiving (``poll``, and the receive thread that ``start`` runs), waiting with a timeout for the state those
produce, the autopilot's identity once its heartbeat was heard, and the counters behind ``LinkStats``.
Every part of the link (link.py's handshake and controls, link_missions.py's ``Missions``, link_gcs.py's
``Parameters``, ``EchoCalibrationReader`` and ``GcsMessages``) is given this object, and it is their whole
dependency on each other: no part reaches into another's state.

Each decoded message goes to ``on_message(msg, now_ns)`` (the link's dispatch) and each receive cycle ends
in ``on_tick()`` (the link's periodic sends); both are given at construction.
"""
import logging
import threading
from dataclasses import dataclass
from typing import Any, Callable, Dict, Optional, Tuple

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from firmware_bridge import mavlink_helpers as mh
from firmware_bridge.config import LinkConfig
from firmware_bridge.errors import UserError
from firmware_bridge.signing import enable_signing, load_key
from firmware_bridge.tlog import TlogWriter
from firmware_bridge.transport import Transport, UdpTransport, open_transport

log = logging.getLogger("firmware_bridge.link")

# Poll period of the receive thread when nothing arrives: bounds tick() latency (command retries,
# heartbeat jitter) to 20 ms.
THREAD_READ_TIMEOUT_S = 0.02
# At most one warning per this long about dropped bad data or implausible values (a noisy radio would
# otherwise fill the log).
WARN_EVERY_NS = 5_000_000_000


@dataclass(frozen=True)
class LinkStats:
    messages_received: int = 0
    messages_sent: int = 0
    bad_frames: int = 0  # CRC errors, garbage, truncated frames
    signature_rejects: int = 0  # unsigned or badly signed frames dropped while signing is on
    handler_errors: int = 0
    reconnects: int = 0
    mission_changes: int = 0
    implausible_values: int = 0  # decoded values no sensor reports (lat 214 deg, 463 m/s): dropped
    # Messages from another component of the autopilot's own system (a gimbal, a second companion, a forger
    # with the right system id): vehicle state comes only from the autopilot component, so they are dropped.
    foreign_component: int = 0


class LinkCore:
    """See the module docstring. ``lock`` guards the link's state, the parts' included; ``counts`` holds
    the ``LinkStats`` counters by field name."""

    def __init__(
        self,
        cfg: LinkConfig,
        transport: Optional[Transport],
        clock: Callable[[], int],
        on_wait: Optional[Callable[[], None]],
        on_message: Callable[[Any, int], bool],
        on_tick: Callable[[], None],
    ) -> None:
        self.cfg = cfg
        self.clock = clock
        self._on_wait = on_wait
        self._on_message = on_message
        self._on_tick = on_tick
        self._transport = transport
        self._mav: Optional[Any] = None  # the pymavlink codec, created on first use (no work in __init__)
        self._tlog: Optional[TlogWriter] = None
        self._send_lock = threading.Lock()
        self._rx_lock = threading.Lock()
        self.lock = threading.RLock()
        self._cond = threading.Condition(self.lock)
        self._thread: Optional[threading.Thread] = None
        self._stop = threading.Event()
        self.boot_ns = clock()
        # (system id, component id) and MAV_AUTOPILOT of the autopilot, set by the link from its first heartbeat
        self.target: Optional[Tuple[int, int]] = None
        self.autopilot: int = mavlink2.MAV_AUTOPILOT_INVALID
        self.counts: Dict[str, int] = {k: 0 for k in LinkStats.__dataclass_fields__}
        self._warned_bad_ns = 0

    # ------------------------------------------------------------------ codec and transport

    def codec(self) -> Any:
        """The pymavlink codec, created (with the transport, the tlog and signing) on first use."""
        if self._mav is None:
            transport = self.open()
            if isinstance(transport, UdpTransport):
                # UDP listen: another sender may take over only once this link calls the autopilot dead.
                transport.relock_after_s = self.cfg.heartbeat_timeout_s
            if self.cfg.tlog and self._tlog is None:
                self._tlog = TlogWriter(self.cfg.tlog)
            mav = mh.new_codec(_CodecSink(self), self.cfg.source_system, self.cfg.source_component)
            if self.cfg.signing_key_file:
                enable_signing(mav, load_key(self.cfg.signing_key_file))
            self._mav = mav
        return self._mav

    def open(self) -> Transport:
        """The transport, opened from ``cfg.connection`` if none was given."""
        if self._transport is None:
            self._transport = open_transport(self.cfg.connection, self.cfg.baud)
        return self._transport

    @property
    def transport(self) -> Optional[Transport]:
        return self._transport

    @property
    def codec_ready(self) -> bool:
        return self._mav is not None

    @property
    def is_ardupilot(self) -> bool:
        return self.autopilot == mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA

    def require_target(self) -> Tuple[int, int]:
        if self.target is None:
            raise UserError("not connected to an autopilot: call connect() first")
        return self.target

    def stats(self) -> LinkStats:
        with self.lock:
            return LinkStats(**self.counts)

    def boot_ms(self) -> int:
        """Milliseconds since the link was made, as MAVLink's uint32 time_boot_ms."""
        return int((self.clock() - self.boot_ns) / 1e6) & 0xFFFFFFFF

    # ------------------------------------------------------------------ send

    def write_out(self, data: bytes) -> None:
        """Every outgoing frame: to the transport and the tlog."""
        assert self._transport is not None
        self._transport.write(data)
        if self._tlog is not None:
            self._tlog.write(data)

    def send(self, msg: Any) -> None:
        mav = self.codec()
        with self._send_lock:
            mav.send(msg)
        self.counts["messages_sent"] += 1

    def send_packed(self, packer: mh.FramePacker, *values: Any) -> None:
        """What ``send(packer.cls(*values))`` sends, without building the message object (hot path)."""
        mav = self.codec()
        if mav.signing.sign_outgoing:
            self.send(packer.cls(*values))
            return
        with self._send_lock:
            buf = packer.pack(mav, *values)
            mav.file.write(buf)
            mav.seq = (mav.seq + 1) % 256
            mav.total_packets_sent += 1
            mav.total_bytes_sent += len(buf)
        self.counts["messages_sent"] += 1

    # ------------------------------------------------------------------ receive

    def poll(self, max_messages: int = 1000) -> int:
        """Process whatever bytes are pending, without blocking; returns messages handled. A no-op while
        the receive thread runs: two readers of one byte stream would interleave its frames."""
        if self.receiving:
            return 0
        self.codec()
        transport = self.open()
        handled = 0
        while handled < max_messages:
            data = transport.read(0.0)
            if not data:
                break
            handled += self.feed(data)
        return handled

    def feed(self, data: bytes) -> int:
        with self._rx_lock:
            mav = self.codec()
            try:
                msgs = mh.parse_resync(mav, data)
            except Exception as exc:  # robust parsing should not raise; a codec bug must not kill the link
                self.counts["bad_frames"] += 1
                log.warning("MAVLink parser error (%s); parser reset", exc)
                mav.buf = bytearray()
                mav.buf_index = 0
                mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
                msgs = []
            n = 0
            for msg in msgs:
                try:
                    if self._receive(msg):
                        n += 1
                except Exception:
                    self.counts["handler_errors"] += 1
                    log.exception("error handling %s", msg.get_type())
        self.notify()
        return n

    def _receive(self, msg: Any) -> bool:
        """Bad data is counted here; every good frame goes to the tlog, then to the link."""
        now = self.clock()
        if msg.get_type() == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            with self.lock:
                if "signature" in reason:
                    self.counts["signature_rejects"] += 1
                else:
                    self.counts["bad_frames"] += 1
            if now - self._warned_bad_ns > WARN_EVERY_NS:
                self._warned_bad_ns = now
                log.warning("dropping bad MAVLink data (%s)", reason)
            return False
        if self._tlog is not None:
            self._tlog.write(msg.get_msgbuf())
        return self._on_message(msg, now)

    def implausible(self, what: str, now: int) -> None:
        """A decoded value no sensor reports: counted, and named in the log (at most every 5 s)."""
        self.counts["implausible_values"] += 1
        if now - self._warned_bad_ns > WARN_EVERY_NS:
            self._warned_bad_ns = now
            log.warning("dropping an implausible %s from the autopilot (corrupted or forged frame?)", what)

    # ------------------------------------------------------------------ waiting

    def notify(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def wait(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Until ``predicate()`` holds or ``timeout_s`` passed (on the link's clock); returns the predicate.
        Without the receive thread it reads and ticks itself; ``on_wait`` runs on every turn."""
        deadline = self.clock() + int(timeout_s * 1e9)
        while True:
            if predicate():
                return True
            if self.clock() >= deadline:
                return predicate()
            if self._on_wait is not None:
                self._on_wait()
            if self.receiving:
                with self._cond:
                    self._cond.wait(0.01)
            else:
                data = self.open().read(0.0 if self._on_wait is not None else 0.005)
                if data:
                    self.feed(data)
                self._on_tick()

    # ------------------------------------------------------------------ thread

    @property
    def receiving(self) -> bool:
        """The receive thread runs."""
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> None:
        """Start the receive thread (read + ``on_tick``); idempotent."""
        self.codec()
        if self.receiving:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="mavlink-rx", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        transport = self.open()
        while not self._stop.is_set():
            try:
                data = transport.read(THREAD_READ_TIMEOUT_S)
                if data:
                    self.feed(data)
                self._on_tick()
            except Exception:  # the link must outlive any single bad input or bug
                self.counts["handler_errors"] += 1
                log.exception("MAVLink receive loop error")
                self._stop.wait(0.01)

    def close(self) -> None:
        """Stop the thread, close the transport and the tlog."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        if self._transport is not None:
            self._transport.close()
        if self._tlog is not None:
            self._tlog.close()


class _CodecSink:
    """The file object the pymavlink codec writes packed frames to."""

    def __init__(self, core: LinkCore) -> None:
        self._core = core

    def write(self, data: bytes) -> None:
        self._core.write_out(data)
