"""VehicleLink: the one object that owns the MAVLink link to the autopilot.

Handshake (``connect``), telemetry decoding into ``Telemetry``, controls out (RC_CHANNELS_OVERRIDE or
MANUAL_CONTROL) behind the engagement gate, arming and modes with ACK checks, missions, ground-station
values, signing and the tlog. Everything that happens on the wire is driven by two non-blocking
calls: ``poll()`` (process pending bytes) and ``tick()`` (send what is due: 1 Hz companion heartbeat,
command retries, mission steps). ``start()`` runs them in a receive thread (about 50 Hz when idle,
at once when bytes arrive); a lockstep simulation calls them itself. Blocking calls (connect, arm,
set_mode, missions) only wait, with a timeout, for state those two calls produce.
"""
import collections
import dataclasses
import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Callable, Deque, Dict, List, Optional, Tuple

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from firmware_bridge import mavlink_helpers as mh
from firmware_bridge.config import ChannelConfig, LinkConfig, ServoChannel, channel_problem
from firmware_bridge.errors import UserError
from firmware_bridge.mission import MissionDownload, MissionUpload, navigation_items
from firmware_bridge.plausible import position_ok, speed_ok
from firmware_bridge.pwm import value_to_pwm
from firmware_bridge.rc import SwitchFilter
from firmware_bridge.signing import enable_signing, load_key
from firmware_bridge.tlog import TlogWriter
from firmware_bridge.transport import Transport, open_transport
from firmware_bridge.types import Controls, MissionItem, Telemetry

log = logging.getLogger(__name__)

# Companion heartbeat period: MAVLink's recommended 1 Hz; ArduPilot's GCS failsafe needs one within FS_GCS_TIMEOUT (5 s).
HEARTBEAT_PERIOD_S = 1.0
# Per-attempt ACK wait and attempts for COMMAND_LONG. ArduPilot answers within one 50 Hz GCS loop;
# 0.5 s also covers a 57600-baud telemetry radio's buffering. 3 attempts = MAVLink command protocol practice.
COMMAND_ACK_TIMEOUT_S = 0.5
COMMAND_ATTEMPTS = 3
# Per-attempt wait for a PARAM_VALUE; same reasoning as the command ACK.
PARAM_TIMEOUT_S = 0.5
PARAM_ATTEMPTS = 3
# Battery state changes over minutes; 1 Hz is plenty and keeps a 57600 radio free for the rest.
SYS_STATUS_RATE_HZ = 1.0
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
# Below this ground speed the velocity vector's direction is GPS noise (u-blox M8 speed accuracy ~0.05 m/s rms,
# so 0.3 m/s is 6 sigma).
COURSE_MIN_SPEED_MPS = 0.3

MAVLINK_STATUSTEXT_LEN = 50
MAV_RESULT_ACCEPTED = mavlink2.MAV_RESULT_ACCEPTED
MAV_RESULT_IN_PROGRESS = mavlink2.MAV_RESULT_IN_PROGRESS

# (message id, MAV_DATA_STREAM used by REQUEST_DATA_STREAM when SET_MESSAGE_INTERVAL is refused).
# Streams per ArduPilot GCS_Common: POSITION carries GLOBAL_POSITION_INT, EXTENDED_STATUS carries
# SYS_STATUS and GPS_RAW_INT, RC_CHANNELS carries RC_CHANNELS, EXTRA2 carries VFR_HUD.
_TELEMETRY_MESSAGES = (
    (mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink2.MAV_DATA_STREAM_POSITION),
    (mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT, mavlink2.MAV_DATA_STREAM_EXTENDED_STATUS),
    (mavlink2.MAVLINK_MSG_ID_VFR_HUD, mavlink2.MAV_DATA_STREAM_EXTRA2),
    (mavlink2.MAVLINK_MSG_ID_RC_CHANNELS, mavlink2.MAV_DATA_STREAM_RC_CHANNELS),
    (mavlink2.MAVLINK_MSG_ID_SYS_STATUS, mavlink2.MAV_DATA_STREAM_EXTENDED_STATUS),
    # Its item count tells a mission changed by a ground station while we drive (1 Hz, as SYS_STATUS).
    (mavlink2.MAVLINK_MSG_ID_MISSION_CURRENT, mavlink2.MAV_DATA_STREAM_EXTENDED_STATUS),
)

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


class _CommandOp:
    """One COMMAND_LONG waiting for its COMMAND_ACK, with retries (confirmation counts up)."""

    def __init__(self, command: int, params: Tuple[float, ...], timeout_s: float, attempts: int) -> None:
        self.command = command
        self.params = tuple(params) + (0.0,) * (7 - len(params))
        self.timeout_ns = int(timeout_s * 1e9)
        self.attempts = attempts
        self.sent = 0
        self.sent_ns = 0
        self.result: Optional[int] = None
        self.done = False


class _RateRequests:
    """SET_MESSAGE_INTERVAL for each telemetry message in turn (COMMAND_ACK does not say which
    message it answers, so one at a time); REQUEST_DATA_STREAM for those refused."""

    def __init__(self, items: Tuple[Tuple[int, float, int], ...]) -> None:
        self.items = list(items)  # (msg id, rate_hz, stream id)
        self.index = 0
        self.op: Optional[_CommandOp] = None
        self.accepted: List[int] = []
        self.fallback_streams: Dict[int, float] = {}
        self.done = False


def _plan_key(items: List[MissionItem], skip: int) -> List[Tuple]:
    """What makes two missions the same plan."""
    return [(it.seq, it.command, it.frame, round(it.lat_deg, 7), round(it.lon_deg, 7), round(it.alt_m, 2),
             round(it.param1, 4), round(it.param2, 4), round(it.param3, 4), round(it.param4, 4), it.autocontinue)
            for it in items if it.seq >= skip]


class VehicleLink:
    """See the module docstring. ``on_wait`` (optional) is called while a blocking call waits for a
    reply instead of sleeping: a lockstep simulation steps its autopilot there."""

    def __init__(
        self,
        link_cfg: LinkConfig,
        channels: ChannelConfig,
        transport: Optional[Transport] = None,
        clock: Callable[[], int] = time.monotonic_ns,
        on_wait: Optional[Callable[[], None]] = None,
    ) -> None:
        problem = channel_problem(channels)
        if problem is not None:  # the loader refuses these already; a link built by hand must too
            raise UserError(f"{problem[0]}: {problem[1]}")
        self.cfg = link_cfg
        self.channels = channels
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
        self._tel: Dict[str, object] = {}
        self._statustexts: Deque[Tuple[int, int, str]] = collections.deque(maxlen=STATUSTEXT_KEEP)
        self._params: Dict[str, Tuple[float, int]] = {}
        self._cmd_ops: Dict[int, _CommandOp] = {}
        self._rates: Optional[_RateRequests] = None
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
        self._peer_signs = False  # the autopilot's heartbeats carry a MAVLink 2 signature
        self._switch = SwitchFilter(channels.autonomy_switch_channel, channels.autonomy_switch_threshold_pwm)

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
            if self._target is None or src[0] != self._target[0]:
                key = f"{typ} from {src[0]}/{src[1]}"
                self._heard[key] = self._heard.get(key, 0) + 1
                return True
            self._heard_from_target(now)
            self._latest[typ] = (msg, now)
            handler = getattr(self, "_on_" + typ.lower(), None)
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
            key = "HEARTBEAT from {}/{} ({}, {})".format(
                src[0], src[1], mh.enum_name("MAV_TYPE", msg.type), mh.enum_name("MAV_AUTOPILOT", msg.autopilot))
            self._heard[key] = self._heard.get(key, 0) + 1
            return
        self._heard_from_target(now)
        flags = getattr(getattr(msg, "_header", None), "incompat_flags", 0)
        self._peer_signs = bool(flags & mavlink2.MAVLINK_IFLAG_SIGNED)
        confirm = getattr(self._transport, "confirm_source", None)
        if confirm is not None:
            confirm()  # UDP listen: from now on only this sender is the autopilot
        self._latest["HEARTBEAT"] = (msg, now)
        self._tel["heartbeat_t_ns"] = now
        self._tel["armed"] = bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
        self._tel["mode"] = mh.mode_name(self._autopilot, msg.custom_mode)

    def _heard_from_target(self, now: int) -> None:
        """Any message from the autopilot: liveness, and a reconnect when the link was dead before it."""
        prev = self._tel.get("rx_t_ns", 0)
        self._tel["rx_t_ns"] = now
        gap_s = (now - prev) / 1e9 if prev else 0.0
        if self._connected and prev and gap_s > self.cfg.heartbeat_timeout_s:
            self._on_reconnect(gap_s, now)

    def _on_reconnect(self, gap_s: float, now: int) -> None:
        """Heartbeats resumed after a gap (autopilot reboot, cable, radio): its stream rates are
        back to defaults and its mission may have changed, so ask again for both."""
        self._stats["reconnects"] += 1
        log.warning("autopilot heard again after %.1f s of silence: re-requesting rates%s", gap_s,
                    " and re-checking the mission" if self._mission is not None else "")
        self._start_rate_requests(now)
        self._start_mission_recheck(now)

    def _start_mission_recheck(self, now: int) -> None:
        if self._mission is not None and self._resync_download is None:
            dl = MissionDownload(self._send, self._target[0], self._target[1])
            self._resync_download = dl
            self._mission_ops.append(dl)
            dl.start(now)

    def _on_mission_current(self, msg, now: int) -> None:
        """A ground station replaced the mission while we are connected: its item count (or its
        mission_id, where the autopilot fills it) changes; re-read it as after a reconnect."""
        key = (int(getattr(msg, "total", 0)), int(getattr(msg, "mission_id", 0) or 0))
        seen = self._mission_count_seen
        self._mission_count_seen = key
        if seen is not None and key != seen:
            log.warning("MISSION_CURRENT says the mission changed (%d -> %d items): re-checking it", seen[0], key[0])
            self._start_mission_recheck(now)

    def _implausible(self, what: str, now: int) -> None:
        self._stats["implausible_values"] += 1
        if now - self._warned_bad_ns > 5_000_000_000:
            self._warned_bad_ns = now
            log.warning("dropping an implausible %s from the autopilot (corrupted or forged frame?)", what)

    def _on_gps_raw_int(self, msg, now: int) -> None:
        vel_mps = math.nan if msg.vel == mh.UINT16_MAX else msg.vel / 100.0
        if msg.fix_type >= 2 and not position_ok(mh.deg_e7(msg.lat), mh.deg_e7(msg.lon)):
            self._implausible("GPS fix position", now)
            return
        if math.isfinite(vel_mps) and not speed_ok(vel_mps):
            self._implausible("GPS speed", now)
            return
        self._tel.update(fix_type=int(msg.fix_type), satellites=int(msg.satellites_visible), gps_t_ns=now)
        cog = mh.cdeg_or_nan(msg.cog)
        if math.isfinite(cog):
            self._tel["gps_course_deg"] = cog

    def _on_global_position_int(self, msg, now: int) -> None:
        if msg.lat == 0 and msg.lon == 0 and msg.vx == 0 and msg.vy == 0:
            return  # ArduPilot's "no position estimate yet" (before the first fix): VFR_HUD has the speed
        lat, lon = mh.deg_e7(msg.lat), mh.deg_e7(msg.lon)
        if position_ok(lat, lon):
            self._tel.update(lat_deg=lat, lon_deg=lon, alt_m=msg.alt / 1000.0, position_t_ns=now)
        else:
            self._implausible("position", now)
        vn, ve = msg.vx / 100.0, msg.vy / 100.0  # cm/s NED -> m/s
        speed = math.hypot(vn, ve)
        if not speed_ok(speed):
            self._implausible("ground speed", now)
            return
        self._tel.update(ground_speed_mps=speed, velocity_t_ns=now, heading_deg=mh.cdeg_or_nan(msg.hdg))
        if speed >= COURSE_MIN_SPEED_MPS:
            self._tel["course_deg"] = math.degrees(math.atan2(ve, vn)) % 360.0
        else:
            self._tel["course_deg"] = self._tel.get("gps_course_deg", math.nan)

    def _on_vfr_hud(self, msg, now: int) -> None:
        speed = float(msg.groundspeed)
        if not speed_ok(speed):
            self._implausible("VFR_HUD ground speed", now)
            return
        if "position_t_ns" not in self._tel:  # GLOBAL_POSITION_INT is the primary source when present
            self._tel.update(ground_speed_mps=speed, heading_deg=float(msg.heading), velocity_t_ns=now)
        else:
            # The same EKF ground speed as GLOBAL_POSITION_INT's vx/vy, from a second 10 Hz stream: the
            # speed (and the drive loop's stale-telemetry check) stays fresh when one of the two is lost.
            self._tel.update(ground_speed_mps=speed, velocity_t_ns=now)

    def _on_rc_channels(self, msg, now: int) -> None:
        count = msg.chancount if 0 < msg.chancount <= 18 else 18
        chans = tuple(int(getattr(msg, f"chan{i}_raw")) for i in range(1, count + 1))
        self._tel["rc_channels_pwm"] = chans
        self._tel["rc_t_ns"] = now
        self._switch.update(chans, now)

    def _on_sys_status(self, msg, now: int) -> None:
        volts = math.nan if msg.voltage_battery == mh.UINT16_MAX else msg.voltage_battery / 1000.0
        pct = math.nan if msg.battery_remaining < 0 else float(msg.battery_remaining)
        self._tel.update(battery_voltage_v=volts, battery_remaining_pct=pct, battery_t_ns=now)

    def _on_statustext(self, msg, now: int) -> None:
        text = msg.text if isinstance(msg.text, str) else msg.text.decode("utf-8", "replace")
        text = text.rstrip("\x00")
        self._statustexts.append((now, int(msg.severity), text))
        log.info("autopilot: %s", text)

    def _on_param_value(self, msg, now: int) -> None:
        pid = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode("ascii", "replace")
        if not math.isfinite(msg.param_value):
            self._implausible("parameter value", now)
            return
        self._params[pid.rstrip("\x00")] = (float(msg.param_value), now)

    def _on_command_ack(self, msg, now: int) -> None:
        op = self._cmd_ops.get(msg.command)
        if op is None or op.done:
            return
        if msg.result == MAV_RESULT_IN_PROGRESS:
            op.sent_ns = now  # still working: restart its timeout
            return
        op.result = int(msg.result)
        op.done = True
        self._advance_rates(now)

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
            for op in list(self._cmd_ops.values()):
                if not op.done and now - op.sent_ns >= op.timeout_ns:
                    if op.sent >= op.attempts:
                        op.done = True  # result stays None: timed out
                    else:
                        self._send_command(op, now)
            self._advance_rates(now)
            for op in list(self._mission_ops):
                op.tick(now)
            self._finish_resync(now)
            alive = self._alive(now)
            if self._was_alive and not alive:
                log.warning("link lost: nothing from the autopilot for %.1f s (or no heartbeat for %.1f s)",
                            self.cfg.heartbeat_timeout_s, max(HEARTBEAT_STATE_MAX_AGE_S, self.cfg.heartbeat_timeout_s))
            self._was_alive = alive

    def _send_command(self, op: _CommandOp, now: int) -> None:
        assert self._target is not None
        self._send(mavlink2.MAVLink_command_long_message(
            self._target[0], self._target[1], op.command, op.sent, *op.params))
        op.sent += 1
        op.sent_ns = now

    def _start_command(self, command: int, params: Tuple[float, ...], timeout_s: float = COMMAND_ACK_TIMEOUT_S,
                       attempts: int = COMMAND_ATTEMPTS) -> _CommandOp:
        op = _CommandOp(command, params, timeout_s, attempts)
        with self._lock:
            self._cmd_ops[command] = op
            self._send_command(op, self._clock())
        return op

    def _start_rate_requests(self, now: int) -> None:
        rate = self.cfg.telemetry_rate_hz
        items = tuple(
            (mid, SYS_STATUS_RATE_HZ if mid in (mavlink2.MAVLINK_MSG_ID_SYS_STATUS,
                                                 mavlink2.MAVLINK_MSG_ID_MISSION_CURRENT) else rate, stream)
            for mid, stream in _TELEMETRY_MESSAGES
        )
        self._rates = _RateRequests(items)
        self._advance_rates(now)

    def _advance_rates(self, now: int) -> None:
        rr = self._rates
        if rr is None or rr.done:
            return
        while True:
            if rr.op is not None and not rr.op.done:
                return
            if rr.op is not None:
                mid, rate, stream = rr.items[rr.index]
                if rr.op.result == MAV_RESULT_ACCEPTED:
                    rr.accepted.append(mid)
                else:
                    rr.fallback_streams[stream] = max(rr.fallback_streams.get(stream, 0.0), rate)
                    log.info("SET_MESSAGE_INTERVAL %s %s: falling back to REQUEST_DATA_STREAM",
                             mavlink2.mavlink_map[mid].msgname,
                             "timed out" if rr.op.result is None else mh.enum_name("MAV_RESULT", rr.op.result))
                rr.index += 1
                rr.op = None
            if rr.index >= len(rr.items):
                for stream, rate in rr.fallback_streams.items():
                    self._send(mavlink2.MAVLink_request_data_stream_message(
                        self._target[0], self._target[1], stream, max(1, int(round(rate))), 1))
                rr.done = True
                with self._cond:
                    self._cond.notify_all()
                return
            mid, rate, _ = rr.items[rr.index]
            rr.op = _CommandOp(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, (mid, 1e6 / rate), COMMAND_ACK_TIMEOUT_S,
                               COMMAND_ATTEMPTS)
            self._cmd_ops[rr.op.command] = rr.op
            self._send_command(rr.op, now)

    def _finish_resync(self, now: int) -> None:
        dl = self._resync_download
        if dl is None or not dl.done:
            return
        self._mission_ops.remove(dl)
        self._resync_download = None
        if dl.error:
            # Still unknown: ask again (mission_recheck_pending stays true, nobody drives the old one).
            log.warning("mission re-check failed: %s; trying again", dl.error)
            self._start_mission_recheck(now)
            return
        items = navigation_items(dl.items, skip_home=self._skip_home())
        before = self._mission_all
        self._mission_all = sorted(dl.items, key=lambda it: it.seq)
        skip = 1 if self._skip_home() else 0
        # Every item but ArduPilot's home (re-set on each arming): the command marks count too; not the
        # `current` flag (progress, not plan) nor float noise below the 1e-7 deg of MISSION_ITEM_INT.
        if before is None or _plan_key(before, skip) != _plan_key(self._mission_all, skip):
            self._mission = items
            self._mission_version += 1
            self._stats["mission_changes"] += 1
            log.warning("the mission on the autopilot changed (%d waypoints now)", len(items))
        else:
            self._mission = items
            log.info("mission unchanged after the re-check")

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
        if self._mav is not None and self._target is not None:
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
        with self._lock:
            self._start_rate_requests(self._clock())
        budget = len(_TELEMETRY_MESSAGES) * COMMAND_ACK_TIMEOUT_S * COMMAND_ATTEMPTS + 1.0
        if not self._wait(lambda: self._rates is not None and self._rates.done, budget):
            raise UserError(f"autopilot on {name} stopped answering while telemetry rates were requested: check the link")
        with self._lock:
            self._connected = True
            self._was_alive = True
        self.statustext("branchpilot companion connected")

    def _check_gcs_sysid(self, name: str) -> None:
        # SYSID_MYGCS until ArduPilot 4.6, MAV_GCS_SYSID from 4.7: ask for both, take whichever answers.
        pname, raw = self._read_params(("SYSID_MYGCS", "MAV_GCS_SYSID"), PARAM_TIMEOUT_S * PARAM_ATTEMPTS)
        if raw is None and self._peer_signs and not self.cfg.signing_key_file:
            raise UserError(
                f"autopilot on {name} signs its MAVLink (MAVLink 2 signing is on) and ignores the companion's "
                "unsigned messages: set link.signing_key_file to the autopilot's signing key (or turn signing off "
                "on the autopilot)"
            )
        if raw is None:
            raise UserError(
                f"autopilot on {name} did not answer a read of SYSID_MYGCS/MAV_GCS_SYSID: without it RC override "
                "cannot be checked; check that the link carries parameters (not a one-way telemetry port)"
            )
        value = int(round(raw))
        if value != self.cfg.source_system:
            raise UserError(
                f"autopilot {pname}={value} but the companion sends as system {self.cfg.source_system}: ArduPilot would "
                f"silently drop its RC overrides; set link.source_system = {value} in the vehicle config or "
                f"{pname}={self.cfg.source_system} on the autopilot"
            )

    def read_param(self, name: str, timeout_s: float = 2.0) -> Optional[float]:
        """Autopilot parameter ``name`` (PARAM_REQUEST_READ, retried), or None when it did not answer
        within ``timeout_s`` (ArduPilot does not answer for a name it does not have)."""
        self._require_target()
        return self._read_params((name,), timeout_s)[1]

    def _read_params(self, names: Tuple[str, ...], timeout_s: float) -> Tuple[str, Optional[float]]:
        """(name, value) of the first of ``names`` the autopilot answers for, or ("", None)."""
        since = self._clock()

        def answered() -> Optional[str]:
            with self._lock:
                return next((p for p in names if p in self._params and self._params[p][1] >= since), None)

        per_try = timeout_s / PARAM_ATTEMPTS
        for _ in range(PARAM_ATTEMPTS):
            for pid in names:
                self._send(mavlink2.MAVLink_param_request_read_message(
                    self._target[0], self._target[1], pid.encode("ascii"), -1))
            if self._wait(lambda: answered() is not None, per_try):
                pname = answered()
                with self._lock:
                    return pname, self._params[pname][0]
        return "", None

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

    def _skip_home(self) -> bool:
        return self._autopilot == mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA

    # ------------------------------------------------------------------ telemetry

    def _alive(self, now: int) -> bool:
        """A message from the autopilot within heartbeat_timeout_s and its armed/mode state (the heartbeat)
        younger than HEARTBEAT_STATE_MAX_AGE_S (or the timeout, if longer)."""
        rx = self._tel.get("rx_t_ns", 0)
        hb = self._tel.get("heartbeat_t_ns", 0)
        hb_max_ns = max(HEARTBEAT_STATE_MAX_AGE_S, self.cfg.heartbeat_timeout_s) * 1e9
        return bool(hb) and (now - rx) <= self.cfg.heartbeat_timeout_s * 1e9 and (now - hb) <= hb_max_ns

    def telemetry(self) -> Telemetry:
        now = self._clock()
        with self._lock:
            t = self._tel
            return Telemetry(
                t_mono_ns=now,
                link_alive=self._alive(now),
                heartbeat_t_ns=t.get("heartbeat_t_ns", 0),
                autopilot=mh.AUTOPILOT_NAMES.get(self._autopilot, "") if self._target else "",
                vehicle_type=mh.enum_name("MAV_TYPE", self._vehicle_type) if self._target else "",
                system_id=self._target[0] if self._target else 0,
                armed=t.get("armed", False),
                mode=t.get("mode", ""),
                fix_type=t.get("fix_type", 0),
                satellites=t.get("satellites", 0),
                gps_t_ns=t.get("gps_t_ns", 0),
                lat_deg=t.get("lat_deg", math.nan),
                lon_deg=t.get("lon_deg", math.nan),
                alt_m=t.get("alt_m", math.nan),
                position_t_ns=t.get("position_t_ns", 0),
                ground_speed_mps=t.get("ground_speed_mps", 0.0),
                course_deg=t.get("course_deg", math.nan),
                heading_deg=t.get("heading_deg", math.nan),
                velocity_t_ns=t.get("velocity_t_ns", 0),
                rc_channels_pwm=t.get("rc_channels_pwm", ()),
                rc_t_ns=t.get("rc_t_ns", 0),
                battery_voltage_v=t.get("battery_voltage_v", math.nan),
                battery_remaining_pct=t.get("battery_remaining_pct", math.nan),
                battery_t_ns=t.get("battery_t_ns", 0),
            )

    # ------------------------------------------------------------------ controls

    def engagement(self) -> Tuple[bool, str]:
        """(allowed, reason): overrides go out only when armed, in an allowed mode, with the RC
        autonomy switch on and the link alive."""
        now = self._clock()
        with self._lock:  # read the state directly: this runs every loop step, a Telemetry snapshot costs more
            if self._target is None:
                return False, "not connected"
            alive = self._alive(now)
            armed = self._tel.get("armed", False)
            mode = self._tel.get("mode", "")
            rc_t = self._tel.get("rc_t_ns", 0)
            switch_on, switch_why = self._switch.state()
        if not alive:
            return False, "link lost"
        if not armed:
            return False, "disarmed"
        allowed_modes = tuple(m.upper() for m in self.cfg.allowed_modes)
        if mode.upper() not in allowed_modes:
            return False, f"mode {mode} not in {'/'.join(allowed_modes)}"
        # RC input older than the heartbeat timeout is as good as none (receiver or stream lost).
        if not (rc_t and (now - rc_t) <= self.cfg.heartbeat_timeout_s * 1e9):
            return False, f"no RC input on autonomy switch ch{self.channels.autonomy_switch_channel}"
        # Range, off-at-once and on-only-when-held: firmware_bridge/rc.py.
        return switch_on, switch_why

    def send_controls(self, controls: Controls) -> Controls:
        """Send ``controls`` if engagement allows it, a release otherwise; returns what was sent."""
        allowed, reason = self.engagement()
        stamp = controls.t_mono_ns or self._clock()
        finite = math.isfinite(controls.steer) and math.isfinite(controls.throttle)
        if controls.engaged and allowed and finite and self._target is not None:
            steer = max(-1.0, min(1.0, controls.steer))
            throttle = max(-1.0, min(1.0, controls.throttle))
            self._send_drive(steer, throttle)
            sent = Controls(steer=steer, throttle=throttle, engaged=True, t_mono_ns=stamp)
            why = "engaged"
        else:
            self._send_release()
            sent = Controls(engaged=False, t_mono_ns=stamp)
            why = reason if not allowed else ("non-finite controls" if not finite else "released by the companion")
        self._announce(sent.engaged, why)
        self._last_sent = sent
        return sent

    def release(self) -> None:
        """Hand the steering and throttle channels back to the radio now."""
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
        ts, tc = self._target
        st, th = self.channels.steering, self.channels.throttle
        if self.cfg.control_message == "manual_control":
            if self._autopilot == mavlink2.MAV_AUTOPILOT_PX4:
                # PX4: y = roll stick = steering, z = throttle stick 0..1000 with 500 = stop.
                y, z = int(round(steer * 1000)), int(round(500 + throttle * 500))
            else:
                y, z = self._ardupilot_axis(steer, st), self._ardupilot_axis(throttle, th)
            self._send_packed(_MANUAL_CONTROL, ts, mh.INT16_MAX, y, z, mh.INT16_MAX, 0)
            return
        chans = _override_ignore()
        chans[st.channel - 1] = value_to_pwm(steer, st)
        chans[th.channel - 1] = value_to_pwm(throttle, th)
        self._send_packed(_RC_OVERRIDE, ts, tc, *chans)

    @staticmethod
    def _ardupilot_axis(value: float, ch: ServoChannel) -> int:
        # ArduPilot Rover maps MANUAL_CONTROL y/z to RC input pwm = RC_MIN + (RC_MAX - RC_MIN) * (v + 1000) / 2000
        # (GCS_MAVLINK::manual_override); invert that so 0 still lands on the calibrated trim.
        pwm = value_to_pwm(value, ch)
        span = max(1, ch.pwm_max - ch.pwm_min)
        return max(-1000, min(1000, int(round((pwm - ch.pwm_min) * 2000.0 / span - 1000))))

    def _send_release(self) -> None:
        if self._target is None or self._mav is None:
            return
        ts, tc = self._target
        if self.cfg.control_message == "manual_control":
            if self._autopilot != mavlink2.MAV_AUTOPILOT_PX4:
                # INT16_MAX on an axis = "invalid": ArduPilot clears that channel's override.
                self._send_packed(_MANUAL_CONTROL, ts, mh.INT16_MAX, mh.INT16_MAX, mh.INT16_MAX, mh.INT16_MAX, 0)
            # PX4 has no release message: it returns to RC when MANUAL_CONTROL stops (COM_RC_IN_MODE).
            return
        chans = _override_ignore()
        for ch in (self.channels.steering.channel, self.channels.throttle.channel):
            # MAVLink: channels 1-8 release with 0; channels 9-18 release with UINT16_MAX - 1.
            chans[ch - 1] = 0 if ch <= 8 else mh.UINT16_MAX - 1
        self._send_packed(_RC_OVERRIDE, ts, tc, *chans)

    # ------------------------------------------------------------------ commands

    def _command(self, what: str, command: int, params: Tuple[float, ...], timeout_s: float) -> None:
        self._require_target()
        since = self._clock()
        op = self._start_command(command, params, timeout_s=max(0.05, timeout_s / COMMAND_ATTEMPTS))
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

    # ------------------------------------------------------------------ missions

    @property
    def mission_version(self) -> int:
        """Increments whenever a re-check (after a reconnect, or a change MISSION_CURRENT showed) found a
        different mission."""
        return self._mission_version

    @property
    def mission_recheck_pending(self) -> bool:
        """True while the mission is being re-read after a reconnect or a change: don't trust the old one."""
        with self._lock:
            return self._resync_download is not None

    def mission_items(self) -> Optional[List[MissionItem]]:
        """Every item of the last mission read (download or re-check), home (seq 0) included; None before any."""
        with self._lock:
            return None if self._mission_all is None else list(self._mission_all)

    @property
    def mission(self) -> Optional[List[MissionItem]]:
        """The last downloaded mission (navigation items), or None."""
        with self._lock:
            return None if self._mission is None else list(self._mission)

    def download_mission(self, timeout_s: float = 30.0, navigation_only: bool = True,
                         include_home: bool = False) -> List[MissionItem]:
        """The autopilot's mission in sequence order, ArduPilot's home (seq 0) skipped unless
        ``include_home``: navigation waypoints only, or every item (DO_ commands too) when
        ``navigation_only`` is False."""
        ts, tc = self._require_target()
        dl = MissionDownload(self._send, ts, tc)
        self._run_mission_op(dl, timeout_s, "download")
        items = navigation_items(dl.items, skip_home=self._skip_home() and not include_home)
        with self._lock:
            self._mission = navigation_items(dl.items, skip_home=self._skip_home())
            self._mission_all = sorted(dl.items, key=lambda it: it.seq)
        if not navigation_only:
            skip = 1 if self._skip_home() and not include_home else 0
            return [it for it in dl.items if it.seq >= skip]
        log.info("mission downloaded: %d items, %d navigation waypoints, %d retries",
                 dl.count or 0, len(items), dl.retries_used)
        return list(items)

    def upload_mission(self, items: List[MissionItem], timeout_s: float = 30.0) -> None:
        """Replace the autopilot's mission with ``items``. For ArduPilot a home item (seq 0, the first
        item's position) is put first, as ArduPilot expects and overwrites."""
        ts, tc = self._require_target()
        items = list(items)
        if self._skip_home() and items:
            first = items[0]
            home = MissionItem(seq=0, command=mavlink2.MAV_CMD_NAV_WAYPOINT, lat_deg=first.lat_deg,
                               lon_deg=first.lon_deg, alt_m=0.0, frame=mavlink2.MAV_FRAME_GLOBAL)
            items = [home] + items
        up = MissionUpload(self._send, ts, tc, items)
        self._run_mission_op(up, timeout_s, "upload")
        with self._lock:
            self._mission_all = [dataclasses.replace(it, seq=i) for i, it in enumerate(items)]
            self._mission = navigation_items(self._mission_all, skip_home=self._skip_home())

    def _run_mission_op(self, op, timeout_s: float, what: str) -> None:
        with self._lock:
            self._mission_ops.append(op)
            op.start(self._clock())
        try:
            finished = self._wait(lambda: op.done, timeout_s)
        finally:
            with self._lock:
                if op in self._mission_ops:
                    self._mission_ops.remove(op)
        if not finished:
            raise UserError(f"mission {what} did not finish within {timeout_s:.0f} s: check the link")
        if op.error:
            raise UserError(f"mission {what} failed: {op.error}")

    # ------------------------------------------------------------------ ground station

    def _boot_ms(self) -> int:
        return int((self._clock() - self._boot_ns) / 1e6) & 0xFFFFFFFF

    def send_named_float(self, name: str, value: float) -> None:
        """NAMED_VALUE_FLOAT (ground stations plot it); ``name`` at most 10 characters."""
        self._send_packed(_NAMED_FLOAT, self._boot_ms(), _name10(name), float(value))

    def send_named_int(self, name: str, value: int) -> None:
        self._send(mavlink2.MAVLink_named_value_int_message(self._boot_ms(), _name10(name), int(value)))

    def statustext(self, text: str, severity: int = 6) -> None:
        """STATUSTEXT to the ground station; longer than 50 characters goes out in MAVLink 2 chunks."""
        data = text.encode("utf-8", "replace")
        chunks = [data[i:i + MAVLINK_STATUSTEXT_LEN] for i in range(0, max(1, len(data)), MAVLINK_STATUSTEXT_LEN)]
        if len(chunks) == 1:
            self._send(mavlink2.MAVLink_statustext_message(severity, chunks[0]))
            return
        msg_id = (self._boot_ms() % 65535) + 1  # non-zero id ties the chunks together
        for seq, chunk in enumerate(chunks):
            self._send(mavlink2.MAVLink_statustext_message(severity, chunk, msg_id, seq))


class _CodecSink:
    """The file object the pymavlink codec writes packed frames to."""

    def __init__(self, link: VehicleLink) -> None:
        self._link = link

    def write(self, data: bytes) -> None:
        self._link._write_out(data)


# The messages of every drive step (FramePacker: same bytes as pymavlink, a fifth of the time).
_RC_OVERRIDE = mh.FramePacker(mavlink2.MAVLink_rc_channels_override_message)
_MANUAL_CONTROL = mh.FramePacker(mavlink2.MAVLink_manual_control_message)
_NAMED_FLOAT = mh.FramePacker(mavlink2.MAVLink_named_value_float_message)


def _override_ignore() -> List[int]:
    # MAVLink "leave unchanged": UINT16_MAX for channels 1-8, 0 for channels 9-18.
    return [mh.UINT16_MAX] * 8 + [0] * 10


def _name10(name: str) -> bytes:
    raw = name.encode("ascii")
    if not raw or len(raw) > 10:
        raise ValueError(f"NAMED_VALUE name must be 1-10 ASCII characters, got {name!r}")
    return raw
