"""VehicleLink: the one object that owns the MAVLink link to the autopilot.

Handshake (``connect``), liveness, controls out behind the engagement gate, arming and modes, signing and
the tlog live here; the concerns it composes have their own modules: telemetry decoding into ``Telemetry``
(telemetry.py), the engagement gate (safety.py ``engagement_gate``), RC_CHANNELS_OVERRIDE / MANUAL_CONTROL
packing (control_out.py), COMMAND_LONG/ACK and rate requests (commands.py), missions (link_missions.py),
parameters and ground-station values (link_gcs.py). Everything that happens on the wire is driven by two non-blocking
calls: ``poll()`` (process pending bytes) and ``tick()`` (send what is due: 1 Hz companion heartbeat,
command retries, mission steps). ``start()`` runs them in a receive thread (about 50 Hz when idle,
at once when bytes arrive); a lockstep simulation calls them itself. Blocking calls (connect, arm,
set_mode, missions) only wait, with a timeout, for state those two calls produce.
"""
import collections
import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Callable, Deque, Dict, List, Optional, Tuple

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from firmware_bridge import mavlink_helpers as mh
from firmware_bridge.commands import COMMAND_ATTEMPTS, MAV_RESULT_ACCEPTED, RATE_REQUESTS_BUDGET_S, Commands
from firmware_bridge.config import ChannelConfig, LinkConfig, channel_problem, link_problem
from firmware_bridge.control_out import Frame, drive_frame, release_frame
from firmware_bridge.errors import UserError
from firmware_bridge.link_gcs import GroundStationSide
from firmware_bridge.link_missions import MissionSide
from firmware_bridge.mission import MissionDownload
from firmware_bridge.rc import SwitchFilter
from firmware_bridge.safety import engagement_gate
from firmware_bridge.signing import enable_signing, load_key
from firmware_bridge.telemetry import TelemetryDecoder
from firmware_bridge.tlog import TlogWriter
from firmware_bridge.transport import Transport, open_transport
from firmware_bridge.types import Controls, MissionItem, Telemetry

log = logging.getLogger(__name__)

# Companion heartbeat period: MAVLink's recommended 1 Hz; ArduPilot's GCS failsafe needs one within FS_GCS_TIMEOUT (5 s).
HEARTBEAT_PERIOD_S = 1.0
# After a refused command, how long to wait for the STATUSTEXT that explains it (ArduPilot sends it
# in the same GCS loop as the ACK; 0.3 s covers reordering on a radio link).
REASON_GRACE_S = 0.3
# Poll period of the receive thread when nothing arrives: bounds tick() latency (command retries,
# heartbeat jitter) to 20 ms.
THREAD_READ_TIMEOUT_S = 0.02
# Heartbeats carry armed and mode. Liveness is judged by any message from the autopilot (10 Hz telemetry,
# so link.heartbeat_timeout_s holds many of them), but the armed/mode state is only as good as the last
# heartbeat: this long without one (5 of its 1 Hz periods; = ArduPilot's default FS_GCS_TIMEOUT) ends
# engagement even while telemetry flows. One or two lost heartbeats (30 % loss) never do.
HEARTBEAT_STATE_MAX_AGE_S = 5.0
# Recent STATUSTEXTs kept for error messages.
STATUSTEXT_KEEP = 32
# Distinct "TYPE from sys/comp" entries kept of what was heard besides the autopilot (the connect error
# lists them): bounded, so a sender spraying ids cannot grow it.
HEARD_KEEP = 64

# Heartbeats from these are not autopilots, whatever their autopilot field says.
_NOT_AUTOPILOT_TYPES = (
    mavlink2.MAV_TYPE_GCS, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_TYPE_GIMBAL,
    mavlink2.MAV_TYPE_ADSB, mavlink2.MAV_TYPE_CAMERA,
)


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


class VehicleLink(MissionSide, GroundStationSide):
    """See the module docstring. ``on_wait`` (optional) is called while a blocking call waits for a
    reply instead of sleeping: a lockstep simulation steps its autopilot there."""

    def __init__(
        self,
        link_cfg: LinkConfig,
        channels: ChannelConfig,
        transport: Optional[Transport] = None,
        clock: Callable[[], int] = time.monotonic_ns,
        on_wait: Optional[Callable[[], None]] = None,
        read_only: bool = False,
    ) -> None:
        problem = channel_problem(channels) or link_problem(link_cfg)
        if problem is not None:  # the loader refuses these already; a link built by hand must too
            raise UserError(f"{problem[0]}: {problem[1]}")
        self.cfg = link_cfg
        self.channels = channels
        # Shadow mode (drive --shadow): the link listens and talks to the ground station, but no RC override
        # ever leaves it, not even a release: the human's radio has the truck throughout.
        self.read_only = read_only
        self._clock = clock
        self._on_wait = on_wait
        self._transport = transport
        self._mav = None  # codec, created on first use (no work in __init__ beyond fields)
        self._tlog: Optional[TlogWriter] = None
        self._send_lock = threading.Lock()
        self._rx_lock = threading.Lock()
        self._lock = threading.RLock()  # state below
        self._cond = threading.Condition(self._lock)
        self._thread: Optional[threading.Thread] = None
        self._stop = threading.Event()
        self._boot_ns = clock()

        self._target: Optional[Tuple[int, int]] = None
        self._autopilot = mavlink2.MAV_AUTOPILOT_INVALID
        self._vehicle_type = 0
        self._connected = False
        self._heard: Dict[str, int] = collections.OrderedDict()
        self._latest: Dict[str, Tuple[object, int]] = {}
        self._tel = TelemetryDecoder(self._implausible)
        self._statustexts: Deque[Tuple[int, int, str]] = collections.deque(maxlen=STATUSTEXT_KEEP)
        self._params: Dict[str, Tuple[float, int]] = {}
        self._commands = Commands(self._send, self._require_target, self._notify)
        self._mission_ops: List[object] = []
        self._mission: Optional[List[MissionItem]] = None
        self._mission_version = 0
        self._mission_all: Optional[List[MissionItem]] = None  # every item as downloaded, home (seq 0) included
        self._mission_count_seen: Optional[Tuple[int, int]] = None  # MISSION_CURRENT (total, mission_id)
        self._resync_download: Optional[MissionDownload] = None
        self._next_heartbeat_ns = 0
        self._was_alive = False
        self._last_sent = Controls()
        self._gate_reason = ""
        self._stats = {k: 0 for k in LinkStats.__dataclass_fields__}
        self._warned_bad_ns = 0
        self._warned_foreign_ns: Optional[int] = None
        self._peer_signs = False  # the autopilot's heartbeats carry a MAVLink 2 signature
        self._switch = SwitchFilter(channels.autonomy_switch_channel, channels.autonomy_switch_threshold_pwm)
        # The outputs' calibration for the actuation echo, read without blocking (link_gcs.py)
        self._echo_cal_pending = False
        self._echo_cal_since_ns = 0
        self._echo_cal_tries = 0
        self._echo_cal_next_ns = 0

    # ------------------------------------------------------------------ plumbing

    def _codec(self):
        if self._mav is None:
            if self._transport is None:
                self._transport = open_transport(self.cfg.connection, self.cfg.baud)
            if hasattr(self._transport, "relock_after_s"):
                # UDP listen: another sender may take over only once this link calls the autopilot dead.
                self._transport.relock_after_s = self.cfg.heartbeat_timeout_s
            if self.cfg.tlog and self._tlog is None:
                self._tlog = TlogWriter(self.cfg.tlog)
            mav = mh.new_codec(_CodecSink(self), self.cfg.source_system, self.cfg.source_component)
            if self.cfg.signing_key_file:
                enable_signing(mav, load_key(self.cfg.signing_key_file))
            self._mav = mav
        return self._mav

    def _write_out(self, data: bytes) -> None:
        """Every outgoing frame: to the transport and the tlog."""
        assert self._transport is not None
        self._transport.write(data)
        if self._tlog is not None:
            self._tlog.write(data)

    def _send(self, msg) -> None:
        mav = self._codec()
        with self._send_lock:
            mav.send(msg)
        self._stats["messages_sent"] += 1

    def _send_packed(self, packer: mh.FramePacker, *values) -> None:
        """What ``_send(packer.cls(*values))`` sends, without building the message object (hot path)."""
        mav = self._codec()
        if mav.signing.sign_outgoing:
            self._send(packer.cls(*values))
            return
        with self._send_lock:
            buf = packer.pack(mav, *values)
            mav.file.write(buf)
            mav.seq = (mav.seq + 1) % 256
            mav.total_packets_sent += 1
            mav.total_bytes_sent += len(buf)
        self._stats["messages_sent"] += 1

    @property
    def transport(self) -> Optional[Transport]:
        return self._transport

    @property
    def target(self) -> Optional[Tuple[int, int]]:
        """(system id, component id) of the autopilot, once its heartbeat was heard."""
        return self._target

    def stats(self) -> LinkStats:
        with self._lock:
            return LinkStats(**self._stats)

    def latest(self, msg_type: str) -> Optional[Tuple[object, float]]:
        """Newest message of ``msg_type`` from the autopilot and its age in seconds, or None."""
        with self._lock:
            entry = self._latest.get(msg_type)
        if entry is None:
            return None
        return entry[0], max(0.0, (self._clock() - entry[1]) / 1e9)

    def statustexts(self, since_ns: int = 0) -> List[Tuple[int, str]]:
        """(severity, text) of the autopilot STATUSTEXTs received after ``since_ns``."""
        with self._lock:
            return [(sev, text) for t, sev, text in self._statustexts if t > since_ns]

    # ------------------------------------------------------------------ receive

    def poll(self, max_messages: int = 1000) -> int:
        """Process whatever bytes are pending, without blocking; returns messages handled. A no-op while
        the receive thread runs: two readers of one byte stream would interleave its frames."""
        if self._thread is not None and self._thread.is_alive():
            return 0
        self._codec()
        transport = self._transport
        handled = 0
        while handled < max_messages:
            data = transport.read(0.0)
            if not data:
                break
            handled += self._feed(data)
        return handled

    def _feed(self, data: bytes) -> int:
        with self._rx_lock:
            mav = self._codec()
            try:
                msgs = mh.parse_resync(mav, data)
            except Exception as exc:  # robust parsing should not raise; a codec bug must not kill the link
                self._stats["bad_frames"] += 1
                log.warning("MAVLink parser error (%s); parser reset", exc)
                mav.buf = bytearray()
                mav.buf_index = 0
                mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
                msgs = []
            n = 0
            for msg in msgs:
                try:
                    if self._handle(msg):
                        n += 1
                except Exception:
                    self._stats["handler_errors"] += 1
                    log.exception("error handling %s", msg.get_type())
        with self._cond:
            self._cond.notify_all()
        return n

    def _handle(self, msg) -> bool:
        now = self._clock()
        typ = msg.get_type()
        if typ == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            with self._lock:
                if "signature" in reason:
                    self._stats["signature_rejects"] += 1
                else:
                    self._stats["bad_frames"] += 1
            if now - self._warned_bad_ns > 5_000_000_000:
                self._warned_bad_ns = now
                log.warning("dropping bad MAVLink data (%s)", reason)
            return False
        if self._tlog is not None:
            self._tlog.write(msg.get_msgbuf())
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        with self._lock:
            self._stats["messages_received"] += 1
            if typ == "HEARTBEAT":
                self._on_heartbeat(msg, src, now)
                return True
            if self._target is None or src != self._target:
                # Vehicle state only from the autopilot component itself (issue 27: a GLOBAL_POSITION_INT from
                # component 2 of system 1 moved the truck to 10 deg, 10 deg; its RC_CHANNELS reached the switch).
                self._note_heard(f"{typ} from {src[0]}/{src[1]}")
                if self._target is not None and src[0] == self._target[0]:
                    self._foreign(typ, src, now)
                return True
            self._heard_from_target(now)
            self._latest[typ] = (msg, now)
            name = typ.lower()
            # The link's own handlers first; the telemetry values (GPS, position, speed, battery) are the decoder's.
            handler = getattr(self, "_on_" + name, None) or getattr(self._tel, "on_" + name, None)
            if handler is not None:
                handler(msg, now)
            for op in list(self._mission_ops):
                op.on_message(msg, now)
        return True

    def _on_heartbeat(self, msg, src: Tuple[int, int], now: int) -> None:
        is_autopilot = msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID and msg.type not in _NOT_AUTOPILOT_TYPES
        if self._target is None and is_autopilot:
            self._target = src
            self._autopilot = msg.autopilot
            self._vehicle_type = msg.type
        if self._target != src:
            self._note_heard("HEARTBEAT from {}/{} ({}, {})".format(
                src[0], src[1], mh.enum_name("MAV_TYPE", msg.type), mh.enum_name("MAV_AUTOPILOT", msg.autopilot)))
            return
        self._heard_from_target(now)
        flags = getattr(getattr(msg, "_header", None), "incompat_flags", 0)
        self._peer_signs = bool(flags & mavlink2.MAVLINK_IFLAG_SIGNED)
        confirm = getattr(self._transport, "confirm_source", None)
        if confirm is not None:
            confirm()  # UDP listen: from now on only this sender is the autopilot
        self._latest["HEARTBEAT"] = (msg, now)
        self._tel.on_heartbeat(bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED),
                               mh.mode_name(self._autopilot, msg.custom_mode), now)

    def _note_heard(self, key: str) -> None:
        if key in self._heard or len(self._heard) < HEARD_KEEP:
            self._heard[key] = self._heard.get(key, 0) + 1

    def _foreign(self, typ: str, src: Tuple[int, int], now: int) -> None:
        self._stats["foreign_component"] += 1
        if self._warned_foreign_ns is None or now - self._warned_foreign_ns > 5_000_000_000:
            self._warned_foreign_ns = now
            log.warning("dropping %s from component %d of the autopilot's system %d: vehicle state is taken only "
                        "from the autopilot (component %d)", typ, src[1], src[0], self._target[1])

    def _heard_from_target(self, now: int) -> None:
        """Any message from the autopilot: liveness, and a reconnect when the link was dead before it."""
        prev = self._tel.rx_t_ns
        self._tel.rx_t_ns = now
        gap_s = (now - prev) / 1e9 if prev else 0.0
        if self._connected and prev and gap_s > self.cfg.heartbeat_timeout_s:
            self._on_reconnect(gap_s, now)

    def _on_reconnect(self, gap_s: float, now: int) -> None:
        """Heartbeats resumed after a gap (autopilot reboot, cable, radio): its stream rates are
        back to defaults and its mission may have changed, so ask again for both."""
        self._stats["reconnects"] += 1
        log.warning("autopilot heard again after %.1f s of silence: re-requesting rates%s", gap_s,
                    " and re-checking the mission" if self._mission is not None else "")
        self._commands.start_rate_requests(self.cfg.telemetry_rate_hz, now)
        if self._autopilot == mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA:
            self._request_echo_calibration(now)
        self._start_mission_recheck(now)

    def _implausible(self, what: str, now: int) -> None:
        self._stats["implausible_values"] += 1
        if now - self._warned_bad_ns > 5_000_000_000:
            self._warned_bad_ns = now
            log.warning("dropping an implausible %s from the autopilot (corrupted or forged frame?)", what)

    def _on_rc_channels(self, msg, now: int) -> None:
        self._switch.update(self._tel.on_rc_channels(msg, now), now)

    def _on_statustext(self, msg, now: int) -> None:
        text = msg.text if isinstance(msg.text, str) else msg.text.decode("utf-8", "replace")
        text = text.rstrip("\x00")
        self._statustexts.append((now, int(msg.severity), text))
        log.info("autopilot: %s", text)

    def _on_command_ack(self, msg, now: int) -> None:
        self._commands.on_ack(msg.command, msg.result, now)

    # ------------------------------------------------------------------ periodic

    def tick(self) -> None:
        """Send what is due (companion heartbeat, retries, mission steps). Non-blocking."""
        now = self._clock()
        if now >= self._next_heartbeat_ns:
            self._next_heartbeat_ns = now + int(HEARTBEAT_PERIOD_S * 1e9)
            self._send(mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
                mavlink2.MAV_STATE_ACTIVE, 3))
        with self._lock:
            self._commands.tick(now)
            self._echo_calibration_tick(now)
            for op in list(self._mission_ops):
                op.tick(now)
            self._finish_resync(now)
            alive = self._alive(now)
            if self._was_alive and not alive:
                log.warning("link lost: nothing from the autopilot for %.1f s (or no heartbeat for %.1f s)",
                            self.cfg.heartbeat_timeout_s, max(HEARTBEAT_STATE_MAX_AGE_S, self.cfg.heartbeat_timeout_s))
            self._was_alive = alive

    def _notify(self) -> None:
        with self._cond:
            self._cond.notify_all()

    # ------------------------------------------------------------------ waiting

    def _wait(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        deadline = self._clock() + int(timeout_s * 1e9)
        while True:
            if predicate():
                return True
            if self._clock() >= deadline:
                return predicate()
            if self._on_wait is not None:
                self._on_wait()
            if self._thread is not None and self._thread.is_alive():
                with self._cond:
                    self._cond.wait(0.01)
            else:
                data = self._transport.read(0.0 if self._on_wait is not None else 0.005)
                if data:
                    self._feed(data)
                self.tick()

    # ------------------------------------------------------------------ thread

    def start(self) -> None:
        """Start the receive thread (poll + tick); idempotent."""
        self._codec()
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="mavlink-rx", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        transport = self._transport
        while not self._stop.is_set():
            try:
                data = transport.read(THREAD_READ_TIMEOUT_S)
                if data:
                    self._feed(data)
                self.tick()
            except Exception:  # the link must outlive any single bad input or bug
                self._stats["handler_errors"] += 1
                log.exception("MAVLink receive loop error")
                self._stop.wait(0.01)

    def close(self) -> None:
        """Release the channels, stop the thread, close the transport and the tlog."""
        if self._mav is not None and self._target is not None and not self.read_only:
            try:
                self.release()
            except Exception:
                log.exception("release on close failed")
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        if self._transport is not None:
            self._transport.close()
        if self._tlog is not None:
            self._tlog.close()

    # ------------------------------------------------------------------ handshake

    def connect(self, timeout_s: Optional[float] = None) -> None:
        """Wait for the autopilot heartbeat, identify it, refuse non-ground vehicles, check
        SYSID_MYGCS (ArduPilot), request telemetry rates. UserError naming the problem otherwise."""
        timeout = self.cfg.connect_timeout_s if timeout_s is None else timeout_s
        self._codec()
        name = self._transport.name
        self.tick()
        if not self._wait(lambda: self._target is not None, timeout):
            raise UserError(
                f"no autopilot heartbeat on {name} within {timeout:.1f} s; heard: {self._heard_summary()}; "
                "check the cable, the baud rate, SERIALn_PROTOCOL=2 and the connection string"
            )
        sysid, compid = self._target
        ap_name = mh.AUTOPILOT_NAMES.get(self._autopilot, mh.enum_name("MAV_AUTOPILOT", self._autopilot))
        type_name = mh.enum_name("MAV_TYPE", self._vehicle_type)
        if self._vehicle_type not in mh.GROUND_TYPES:
            raise UserError(
                f"autopilot {sysid}/{compid} on {name} is a {type_name} ({ap_name}), not a ground rover: "
                "refusing to drive it; connect to a Rover (ArduPilot Rover or PX4 rover airframe)"
            )
        log.info("autopilot %s %s at system %d component %d on %s", ap_name, type_name, sysid, compid, name)
        if self._autopilot == mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA:
            self._check_gcs_sysid(name)
            self._check_channel_params(name)
        with self._lock:
            self._commands.start_rate_requests(self.cfg.telemetry_rate_hz, self._clock())
        if not self._wait(lambda: self._commands.rates_done, RATE_REQUESTS_BUDGET_S):
            raise UserError(f"autopilot on {name} stopped answering while telemetry rates were requested: check the link")
        with self._lock:
            self._connected = True
            self._was_alive = True
        if self._autopilot == mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA:
            self._request_echo_calibration(self._clock())
        self.statustext("branchpilot companion connected")

    def _heard_summary(self) -> str:
        with self._lock:
            parts = [f"{k} x{n}" for k, n in list(self._heard.items())[:8]]
            bad = self._stats["bad_frames"] + self._stats["signature_rejects"]
        if self._stats["signature_rejects"]:
            parts.append(f"{self._stats['signature_rejects']} frames with a missing or wrong signature (signing key?)")
        elif bad:
            parts.append(f"{bad} chunks of non-MAVLink bytes (wrong baud rate?)")
        return ", ".join(parts) if parts else "nothing"

    def _require_target(self) -> Tuple[int, int]:
        if self._target is None:
            raise UserError("not connected to an autopilot: call connect() first")
        return self._target

    # ------------------------------------------------------------------ telemetry

    def _alive(self, now: int) -> bool:
        """A message from the autopilot within heartbeat_timeout_s and its armed/mode state (the heartbeat)
        younger than HEARTBEAT_STATE_MAX_AGE_S (or the timeout, if longer)."""
        rx = self._tel.rx_t_ns
        hb = self._tel.heartbeat_t_ns
        hb_max_ns = max(HEARTBEAT_STATE_MAX_AGE_S, self.cfg.heartbeat_timeout_s) * 1e9
        return bool(hb) and (now - rx) <= self.cfg.heartbeat_timeout_s * 1e9 and (now - hb) <= hb_max_ns

    def telemetry(self) -> Telemetry:
        now = self._clock()
        with self._lock:
            known = self._target is not None
            return self._tel.snapshot(
                now, self._alive(now),
                autopilot=mh.AUTOPILOT_NAMES.get(self._autopilot, "") if known else "",
                vehicle_type=mh.enum_name("MAV_TYPE", self._vehicle_type) if known else "",
                system_id=self._target[0] if known else 0)

    # ------------------------------------------------------------------ controls

    def engagement(self) -> Tuple[bool, str]:
        """(allowed, reason): overrides go out only when armed, in an allowed mode, with the RC
        autonomy switch on and the link alive."""
        now = self._clock()
        with self._lock:  # read the state directly: this runs every loop step, a Telemetry snapshot costs more
            tel = self._tel
            connected = self._target is not None
            return engagement_gate(
                connected=connected, link_alive=connected and self._alive(now), armed=tel.armed, mode=tel.mode,
                allowed_modes=self.cfg.allowed_modes, rc_t_ns=tel.rc_t_ns, now_ns=now,
                rc_timeout_s=self.cfg.heartbeat_timeout_s, switch_channel=self.channels.autonomy_switch_channel,
                switch=self._switch.state())

    def send_controls(self, controls: Controls) -> Controls:
        """Send ``controls`` if engagement allows it, a release otherwise; returns what was sent.

        The range of ``controls`` is the safety layer's to enforce (``firmware_bridge.safety`` clamps them,
        once): here a value outside [-1, 1], or not finite, is refused (a release), never clamped."""
        allowed, reason = self.engagement()
        stamp = controls.t_mono_ns or self._clock()
        if self.read_only:
            return Controls(engaged=False, t_mono_ns=stamp)
        steer, throttle = controls.steer, controls.throttle
        finite = math.isfinite(steer) and math.isfinite(throttle)
        in_range = finite and -1.0 <= steer <= 1.0 and -1.0 <= throttle <= 1.0
        if controls.engaged and allowed and in_range and self._target is not None:
            self._send_drive(steer, throttle)
            sent = Controls(steer=steer, throttle=throttle, engaged=True, t_mono_ns=stamp)
            why = "engaged"
        else:
            self._send_release()
            sent = Controls(engaged=False, t_mono_ns=stamp)
            why = (reason if not allowed else "non-finite controls" if not finite
                   else "controls out of range" if not in_range else "released by the companion")
        self._announce(sent.engaged, why)
        self._last_sent = sent
        return sent

    def send_echo_test(self, steer: float) -> bool:
        """``drive --check``'s actuation echo: one RC override of ``steer`` (in [-1, 1]) with the throttle at its
        trim, sent only while the autopilot is an ArduPilot that reports itself disarmed on a live link (a
        disarmed Rover holds its throttle output at trim or off whatever comes in, and in MANUAL passes the
        steering through: docs/ardupilot.md). Returns whether it was sent; ``release()`` ends the test. Outside
        the engagement gate on purpose: the gate is for driving, this moves the steering of a truck that
        cannot drive."""
        now = self._clock()
        with self._lock:
            ok = (self._target is not None and not self.read_only and self._alive(now) and not self._tel.armed
                  and self._autopilot == mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA and math.isfinite(steer)
                  and -1.0 <= steer <= 1.0)
        if not ok:
            return False
        self._send_frame(drive_frame("rc_override", self._autopilot, self.channels, self._target, steer, 0.0))
        return True

    def release(self) -> None:
        """Hand the steering and throttle channels back to the radio now (a read-only link never took them)."""
        if self.read_only:
            return
        self._send_release()
        self._announce(False, "released by the companion")
        self._last_sent = Controls(t_mono_ns=self._clock())

    def _announce(self, engaged: bool, why: str) -> None:
        """Log every engaged <-> released transition and tell the ground station with STATUSTEXT."""
        was = self._last_sent.engaged
        if engaged and not was:
            log.warning("companion control ENGAGED")
            self.statustext("companion ON: engaged", severity=mavlink2.MAV_SEVERITY_NOTICE)
        elif was and not engaged:
            log.warning("companion control released: %s", why)
            self.statustext(f"companion off: {why}", severity=mavlink2.MAV_SEVERITY_WARNING)
        elif not engaged and why != self._gate_reason:
            log.info("companion control not engaged: %s", why)
        self._gate_reason = why

    def _send_drive(self, steer: float, throttle: float) -> None:
        self._send_frame(drive_frame(self.cfg.control_message, self._autopilot, self.channels, self._target,
                                     steer, throttle))

    def _send_release(self) -> None:
        if self._target is None or self._mav is None:
            return
        frame = release_frame(self.cfg.control_message, self._autopilot, self.channels, self._target)
        if frame is not None:
            self._send_frame(frame)

    def _send_frame(self, frame: Frame) -> None:
        packer, values = frame
        self._send_packed(packer, *values)

    # ------------------------------------------------------------------ commands

    def _command(self, what: str, command: int, params: Tuple[float, ...], timeout_s: float) -> None:
        self._require_target()
        since = self._clock()
        with self._lock:
            op = self._commands.start(command, params, self._clock(), timeout_s=max(0.05, timeout_s / COMMAND_ATTEMPTS))
        self._wait(lambda: op.done, timeout_s + 0.1)
        if op.result == MAV_RESULT_ACCEPTED:
            return
        if op.result is None:
            raise UserError(f"{what}: no COMMAND_ACK from the autopilot within {timeout_s:.1f} s: check the link")
        self._wait(lambda: bool(self.statustexts(since)), REASON_GRACE_S)
        reasons = "; ".join(t for _, t in self.statustexts(since)) or "no reason given"
        raise UserError(f"{what} refused by the autopilot ({mh.enum_name('MAV_RESULT', op.result)}): {reasons}")

    def arm(self, arm: bool, timeout_s: float = 3.0) -> None:
        """Arm (True) or disarm (False) with MAV_CMD_COMPONENT_ARM_DISARM; UserError on refusal."""
        self._command("arm" if arm else "disarm", mavlink2.MAV_CMD_COMPONENT_ARM_DISARM,
                      (1.0 if arm else 0.0,), timeout_s)

    def set_mode(self, name: str, timeout_s: float = 3.0) -> None:
        """Set the flight mode by name (e.g. MANUAL, HOLD, AUTO) with MAV_CMD_DO_SET_MODE."""
        self._require_target()
        nums = mh.mode_number(self._autopilot, name)
        if nums is None:
            raise UserError(f"mode {name!r} unknown for this autopilot: use one of {', '.join(mh.mode_names(self._autopilot))}")
        self._command(f"set mode {name.upper()}", mavlink2.MAV_CMD_DO_SET_MODE,
                      (float(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(nums[0]), float(nums[1])), timeout_s)


class _CodecSink:
    """The file object the pymavlink codec writes packed frames to."""

    def __init__(self, link: VehicleLink) -> None:
        self._link = link

    def write(self, data: bytes) -> None:
        self._link._write_out(data)
