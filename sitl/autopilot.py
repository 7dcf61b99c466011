"""The simulated Pixhawk: an ArduPilot-Rover-like autopilot speaking MAVLink 2 over several links at once.

Role: replace the Pixhawk (and its GPS, compass and RC receiver) so that ``drive`` and independent ground
stations (MAVProxy, MAVSDK) talk to it exactly as to the truck. ``step(dt_s)`` is called by the owner at
>= 100 Hz (real time in ``sitl run``, simulated time in the lockstep benchmark) and runs, in order:
``receive`` (every link, non-blocking), ``rc_update`` (transmitter, overrides and their expiry, mode
switch), ``failsafe_update``, ``control_update`` (mode -> servo outputs -> vehicle), ``sensor_update``
(GPS at SIM_GPS_HZ with lag and noise) and ``publish`` (heartbeat and the per-link message streams).

What it implements, as ArduPilot Rover 4.x does (names in the comments are ArduPilot's):

* HEARTBEAT at 1 Hz: MAV_TYPE_GROUND_ROVER, MAV_AUTOPILOT_ARDUPILOTMEGA, the armed flag, Rover mode numbers.
* Streams with per-link rates: SET_MESSAGE_INTERVAL, REQUEST_MESSAGE, REQUEST_DATA_STREAM (the SRx groups).
* COMMAND_LONG / COMMAND_INT with COMMAND_ACK (UNSUPPORTED for what it does not do); arming with pre-arm
  checks (GPS 3D fix) and a STATUSTEXT reason; DO_SET_MODE and SET_MODE.
* Parameters (sitl/params.py): list, read by name or index, set, with the correct count and index.
* Mission protocol for mission, fence and rally (home at seq 0 of the mission), MISSION_ITEM and
  MISSION_ITEM_INT, re-request on timeout, CLEAR_ALL, SET_CURRENT, MISSION_ITEM_REACHED; AUTO and RTL
  drive with a simple navigator, and so does GUIDED (DO_REPOSITION, SET_POSITION_TARGET_GLOBAL_INT).
* RC_CHANNELS_OVERRIDE and MANUAL_CONTROL only from SYSID_MYGCS; overrides expire after RC_OVERRIDE_TIME;
  GCS (FS_GCS_*) and radio (FS_THR_*) failsafes -> FS_ACTION; optional MAVLink 2 signing (when a key is
  set, only signed messages are accepted, RADIO_STATUS excepted, as ArduPilot does).
* A simulated RC transmitter (``.rc``): the autonomy switch and mode channels are settable by tests/CLI.
"""
import dataclasses
import logging
import math
import random
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable, Deque, Dict, List, Optional, Tuple

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from firmware_bridge.config import ServoChannel
from firmware_bridge.errors import UserError
from firmware_bridge.mavlink_helpers import ROVER_MODES
from firmware_bridge.pwm import pwm_to_value, value_to_pwm
from firmware_bridge.signing import enable_signing, load_key
from firmware_bridge.types import MissionItem
from inference.geodesy import LocalFrame, bearing_deg, distance_m
from sitl.params import ParamStore, default_parm_file
from sitl.vehicle import BicycleModel

log = logging.getLogger(__name__)

Clock = Callable[[], int]

# Rover custom modes, the bridge's table (ArduPilot Rover/mode.h); LEARNING (2) is gone from Rover 4.x.
MODES: Dict[int, str] = {k: v for k, v in ROVER_MODES.items() if k != 2}
MODE_NUMBERS: Dict[str, int] = {v: k for k, v in MODES.items()}
# Modes in which the pilot's sticks (or overrides) drive the outputs directly.
_PILOT_MODES = (0, 1, 3, 7)
_NAV_MODES = (10, 11, 12, 15)

_ARM_FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2 that skips checks (MAVLink spec)
# ArduPilot's MissionItemProtocol gives up an upload after 8 s without progress and re-requests the
# missing item meanwhile; 0.5 s between requests is about what it does at telemetry rates.
_MISSION_UPLOAD_TIMEOUT_S = 8.0
_MISSION_REREQUEST_S = 0.5
# Parameters sent per step and link while streaming the list (ArduPilot trickles them too, ~50/s-1000/s).
_PARAMS_PER_STEP = 25
# Bound on reads per link per step so a flood cannot starve the control update.
_MAX_READS_PER_STEP = 32

# Default stream rates (Hz) on every link, so that a client that requests nothing still gets a usable
# picture (ArduPilot's SRx_* defaults are per port; these are close to what MAVProxy asks for).
DEFAULT_RATES_HZ: Dict[str, float] = {
    "HEARTBEAT": 1.0, "SYS_STATUS": 1.0, "SYSTEM_TIME": 1.0, "GPS_RAW_INT": 5.0,
    "GLOBAL_POSITION_INT": 10.0, "ATTITUDE": 10.0, "VFR_HUD": 4.0, "RC_CHANNELS": 5.0,
    "SERVO_OUTPUT_RAW": 2.0, "MISSION_CURRENT": 1.0, "BATTERY_STATUS": 1.0,
}
# REQUEST_DATA_STREAM groups (ArduPilot GCS_Common.cpp stream entries, the messages modelled here).
DATA_STREAMS: Dict[int, Tuple[str, ...]] = {
    1: (),  # RAW_SENSORS: IMU/baro, not modelled
    2: ("SYS_STATUS", "GPS_RAW_INT", "MISSION_CURRENT"),  # EXTENDED_STATUS
    3: ("RC_CHANNELS", "SERVO_OUTPUT_RAW"),  # RC_CHANNELS
    4: ("SERVO_OUTPUT_RAW",),  # RAW_CONTROLLER
    6: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),  # POSITION
    10: ("ATTITUDE",),  # EXTRA1
    11: ("VFR_HUD",),  # EXTRA2
    12: ("SYSTEM_TIME", "BATTERY_STATUS"),  # EXTRA3
}

# MAV_SYS_STATUS_SENSOR bits of what the simulated Pixhawk has.
_SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_GPS
            | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
            | mavlink.MAV_SYS_STATUS_AHRS | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
            | mavlink.MAV_SYS_STATUS_PREARM_CHECK)

_GLOBAL_FRAMES = (0, 3, 5, 6, 10, 11)  # MAV_FRAME_GLOBAL*, *_INT, TERRAIN_ALT(_INT)
_NAV_WITH_POSITION = (16, 17, 18, 19, 21, 31, 82)


def load_signing_key(path: str) -> bytes:
    """A MAVLink 2 signing key file (32 raw bytes or a passphrase), read as the bridge reads it."""
    return load_key(path)


@dataclass(frozen=True)
class GpsSample:
    t_ns: int  # when the receiver reported it
    measured_t_ns: int  # the instant it describes (t_ns - lag)
    east_m: float
    north_m: float
    vel_east_mps: float
    vel_north_mps: float
    fix_type: int
    satellites: int


class RcTransmitter:
    """The human's radio as the receiver sees it: PWM per channel (1-based), ``connected`` False = no pulses."""

    def __init__(self, n_channels: int = 16) -> None:
        self.pwm: List[int] = [1500] * n_channels
        self.pwm[2] = 1500  # throttle centred: a Rover car ESC has forward and reverse around trim
        self.pwm[6] = 1100  # channel 7: autonomy switch low = human drives
        self.pwm[7] = 1100  # channel 8: mode switch position 1
        self.connected = True

    def set(self, channel: int, pwm: int) -> None:
        if not 1 <= channel <= len(self.pwm):
            raise ValueError("RC channel %d out of range 1..%d" % (channel, len(self.pwm)))
        if not 800 <= int(pwm) <= 2200:
            raise ValueError("RC channel %d: PWM %r outside 800..2200 us" % (channel, pwm))
        self.pwm[channel - 1] = int(pwm)

    def get(self, channel: int) -> int:
        return self.pwm[channel - 1]


def parse_rc_assignments(items: List[str]) -> List[Tuple[int, int]]:
    """``["7=1900", "8=1100"]`` -> [(7, 1900), (8, 1100)]; UserError naming a malformed one."""
    out = []
    for item in items:
        try:
            ch_text, pwm_text = item.split("=", 1)
            ch, pwm = int(ch_text), int(pwm_text)
        except ValueError:
            raise UserError("--rc %r: expected CHANNEL=PWM, e.g. --rc 7=1900" % item) from None
        if not (1 <= ch <= 16 and 800 <= pwm <= 2200):
            raise UserError("--rc %r: channel must be 1..16 and PWM 800..2200 us" % item)
        out.append((ch, pwm))
    return out


class SimClock:
    """The simulated clock of lockstep runs: a zero-argument callable returning monotonic ns."""

    def __init__(self, start_ns: int = 1_000_000_000) -> None:
        self.now_ns = int(start_ns)

    def __call__(self) -> int:
        return self.now_ns

    def advance(self, dt_s: float) -> int:
        self.now_ns += int(round(dt_s * 1e9))
        return self.now_ns


class _Writer:
    """File-like shim: pymavlink's encoder writes packed frames into the transport."""

    def __init__(self, transport) -> None:
        self.transport = transport

    def write(self, data) -> None:
        self.transport.write(bytes(data))


class _Upload:
    def __init__(self, mission_type: int, count: int, sysid: int, compid: int, now_ns: int) -> None:
        self.mission_type = mission_type
        self.count = count
        self.sysid = sysid
        self.compid = compid
        self.items: List[MissionItem] = []
        self.started_ns = now_ns
        self.last_progress_ns = now_ns
        self.last_request_ns = 0


class _Link:
    """One MAVLink port: codec, per-message stream intervals, parameter queue, mission upload state."""

    def __init__(self, transport, sysid: int, compid: int, name: str) -> None:
        self.transport = transport
        self.name = name
        self.mav = mavlink.MAVLink(_Writer(transport), srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.intervals_s: Dict[int, float] = {}
        self.next_due_ns: Dict[int, int] = {}
        self.param_queue: Deque[int] = deque()
        self.upload: Optional[_Upload] = None
        self.rx_messages = 0
        self.rx_rejected = 0
        self.seen_sysids: set = set()


def _msg_id(name: str) -> int:
    return getattr(mavlink, "MAVLINK_MSG_ID_" + name)


class SimAutopilot:
    """ArduPilot Rover on a simulated Pixhawk. ``home_lat_deg/home_lon_deg`` is the origin of the vehicle's
    ENU frame (the town's reference point); the autopilot's HOME is set at the first GPS fix and on arming,
    as Rover does, unless a ground station set it (DO_SET_HOME)."""

    def __init__(self, vehicle: BicycleModel, home_lat_deg: float, home_lon_deg: float,
                 params_file: Optional[str] = None, clock: Clock = time.monotonic_ns, *,
                 home_alt_m: float = 0.0, signing_key: Optional[bytes] = None, seed: int = 0,
                 use_default_parm: bool = False, unix_epoch_s: Optional[float] = None, routing: bool = True) -> None:
        self.vehicle = vehicle
        self.frame = LocalFrame(home_lat_deg, home_lon_deg, home_alt_m)
        self.origin_alt_m = home_alt_m
        self._clock = clock
        self.boot_ns = clock()
        self._unix_at_boot_s = time.time() if unix_epoch_s is None else unix_epoch_s
        self.params = ParamStore()
        parm = params_file or (str(default_parm_file()) if use_default_parm and default_parm_file() else None)
        if parm:
            n = self.params.load_file(parm)
            log.info("loaded %d parameters from %s", n, parm)
        self.sysid = self.params.int("SYSID_THISMAV", 1)
        self.compid = 1  # MAV_COMP_ID_AUTOPILOT1
        self.signing_key = signing_key
        self.routing = routing
        self._rng = random.Random(seed)
        self.links: List[_Link] = []
        self.rc = RcTransmitter()

        self.armed = False
        self.mode_number = self.params.int("INITIAL_MODE", 0)
        if self.mode_number not in MODES:
            self.mode_number = 0
        self._mode_switch_pos: Optional[int] = None  # None = apply the switch at the first RC read
        self.overrides: Dict[int, int] = {}  # channel -> PWM
        self._override_t_ns: Dict[int, int] = {}
        self.rc_in: List[int] = [0] * 16  # what the autopilot reads after overrides (RC_CHANNELS)
        self.servo_pwm: List[int] = [0] * 16
        self.steer_out = 0.0
        self.throttle_out = 0.0
        self.failsafe = ""  # active failsafe reason ("" = none)
        self._fs_bits: Dict[str, int] = {}  # failsafe kind -> since ns
        self._fs_acted = False
        self._gcs_last_seen_ns = 0
        self.battery_used_mah = 0.0
        self._cache: Dict[object, object] = {}
        self._cache_version = -1
        self._sender_table: Optional[Dict[int, Callable[[_Link, int], bool]]] = None

        # GPS: truth history for the lag, the latest sample, and the next sample time.
        self._truth: Deque[Tuple[int, float, float, float, float]] = deque()
        self.gps: Optional[GpsSample] = None
        self._next_gps_ns = self.boot_ns
        # HOME and missions
        self.home: Optional[Tuple[float, float, float]] = None  # lat, lon, alt
        self._home_locked = False
        self.missions: Dict[int, List[MissionItem]] = {0: [], 1: [], 2: []}
        self.mission_current = 0
        self.mission_complete = False
        self.guided_target: Optional[Tuple[float, float]] = None  # GUIDED destination (lat, lon)
        self.reached: List[int] = []
        self.statustexts: Deque[Tuple[int, str]] = deque(maxlen=100)
        self._last_step_ns = self.boot_ns

    # ================================================================== public API

    def add_link(self, transport, name: Optional[str] = None) -> int:
        """Serve MAVLink on ``transport`` (a firmware_bridge Transport); returns the link index."""
        link = _Link(transport, self.sysid, self.compid, name or getattr(transport, "name", "link%d" % len(self.links)))
        for msg_name, hz in DEFAULT_RATES_HZ.items():
            link.intervals_s[_msg_id(msg_name)] = 1.0 / hz
        if self.signing_key is not None:
            # ArduPilot accepts only RADIO_STATUS unsigned once signing is on (GCS_Signing.cpp).
            enable_signing(link.mav, self.signing_key, link_id=len(self.links),
                           allowed_unsigned_ids=(mavlink.MAVLINK_MSG_ID_RADIO_STATUS, mavlink.MAVLINK_MSG_ID_RADIO),
                           wall_clock=lambda: self._unix_at_boot_s + (self._clock() - self.boot_ns) / 1e9)
        self.links.append(link)
        return len(self.links) - 1

    @property
    def mode(self) -> str:
        return MODES.get(self.mode_number, str(self.mode_number))

    @property
    def state(self):
        return self.vehicle.state

    def now_ns(self) -> int:
        return self._clock()

    def position_truth(self) -> Tuple[float, float]:
        """True (lat_deg, lon_deg) of the vehicle."""
        s = self.vehicle.state
        return self.frame.to_geodetic(s.x_m, s.y_m)

    def set_mode(self, mode, reason: str = "GCS") -> bool:
        """Change mode by name or number; False (and a STATUSTEXT) when the mode cannot be entered."""
        number = MODE_NUMBERS.get(str(mode).upper()) if not isinstance(mode, int) else mode
        if number is None or number not in MODES or number == 16:
            return False
        if number == 10 and not self._nav_items():
            self.statustext("Mode change to AUTO failed: no mission", 4)
            return False
        if number in (11, 12) and self.home is None:
            self.statustext("Mode change to RTL failed: no home", 4)
            return False
        if number != self.mode_number:
            log.info("mode %s -> %s (%s)", self.mode, MODES[number], reason)
            if number == 10:
                self._start_mission()
            self.mode_number = number
        return True

    def arm(self, arm: bool = True, force: bool = False) -> Tuple[bool, str]:
        """Arm (with pre-arm checks unless forced) or disarm; (ok, reason)."""
        if not arm:
            if self.armed:
                self.statustext("Disarming motors", 6)
            self.armed = False
            return True, ""
        if self.armed:
            return True, ""
        if not force and self.params.int("ARMING_CHECK", 1) != 0:
            reason = self._prearm_failure()
            if reason:
                self.statustext("PreArm: " + reason, 2)
                return False, reason
        self.armed = True
        if not self._home_locked:
            self._set_home_here()
        self.statustext("Arming motors", 6)
        return True, ""

    def statustext(self, text: str, severity: int = 6) -> None:
        """STATUSTEXT to every link (50 characters, as the message holds)."""
        self.statustexts.append((severity, text))
        log.info("STATUSTEXT %d: %s", severity, text)
        for link in self.links:
            link.mav.statustext_send(severity, text.encode("ascii", "replace")[:50])

    def overrides_active(self) -> bool:
        return bool(self.overrides)

    # ================================================================== the step

    def step(self, dt_s: float) -> None:
        """Advance the autopilot and the vehicle by ``dt_s`` (call at >= 100 Hz)."""
        now = self._clock()
        self.rc_update(now)  # first: the mode switch read at boot must not undo a mode set over MAVLink
        self.receive(now)
        self.failsafe_update(now)
        self.control_update(now, dt_s)
        self.sensor_update(now)
        self.publish(now)
        self._last_step_ns = now

    # ------------------------------------------------------------------ receive

    def receive(self, now: int) -> None:
        for link in self.links:
            for _ in range(_MAX_READS_PER_STEP):
                data = link.transport.read(0.0)
                if not data:
                    break
                try:
                    msgs = link.mav.parse_buffer(data) or []
                except Exception as exc:  # pymavlink raises MAVError on some malformed input even when robust
                    log.debug("%s: undecodable bytes: %s", link.name, exc)
                    link.rx_rejected += 1
                    continue
                for msg in msgs:
                    if msg.get_type() == "BAD_DATA":
                        link.rx_rejected += 1
                        continue
                    link.rx_messages += 1
                    self._handle(link, msg, now)
            self._mission_upload_timer(link, now)
            self._param_trickle(link)

    def _for_me(self, msg) -> bool:
        # Addressed to this system (or broadcast) and to the autopilot component (or any component).
        return (getattr(msg, "target_system", 0) in (0, self.sysid)
                and getattr(msg, "target_component", 0) in (0, self.compid))

    def _route(self, link: _Link, msg) -> None:
        """Forward to the other links as ArduPilot's MAVLink_routing does: broadcasts to every other link,
        a message for another system to the links that system was heard on. So a ground station on TELEM1
        sees the companion's STATUSTEXT and NAMED_VALUE_FLOAT, and the companion sees the GCS."""
        src = msg.get_srcSystem()
        if src == self.sysid:
            return
        link.seen_sysids.add(src)
        target = getattr(msg, "target_system", 0)
        if target == self.sysid or len(self.links) < 2:
            return
        raw = bytes(msg.get_msgbuf())
        for other in self.links:
            if other is not link and (target == 0 or target in other.seen_sysids):
                other.transport.write(raw)

    def _handle(self, link: _Link, msg, now: int) -> None:
        t = msg.get_type()
        src = msg.get_srcSystem()
        if self.routing:
            self._route(link, msg)
        if t == "HEARTBEAT":
            if src == self.params.int("SYSID_MYGCS", 255):
                self._gcs_last_seen_ns = now
            return
        handler = getattr(self, "_on_" + t.lower(), None)
        if handler is None or not self._for_me(msg):
            return
        handler(link, msg, now)

    # ------------------------------------------------------------------ commands

    def _ack(self, link: _Link, msg, command: int, result: int) -> None:
        link.mav.command_ack_send(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def _on_command_long(self, link: _Link, msg, now: int) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._ack(link, msg, msg.command, self._command(link, msg.command, p, msg, now, is_int=False))

    def _on_command_int(self, link: _Link, msg, now: int) -> None:
        x, y = msg.x, msg.y
        p = (msg.param1, msg.param2, msg.param3, msg.param4, x, y, msg.z)
        self._ack(link, msg, msg.command, self._command(link, msg.command, p, msg, now, is_int=True))

    def _command(self, link: _Link, cmd: int, p, msg, now: int, is_int: bool) -> int:
        R = mavlink
        if cmd == R.MAV_CMD_COMPONENT_ARM_DISARM:
            ok, _ = self.arm(p[0] >= 0.5, force=int(round(p[1])) == _ARM_FORCE_MAGIC)
            return R.MAV_RESULT_ACCEPTED if ok else R.MAV_RESULT_FAILED
        if cmd == R.MAV_CMD_DO_SET_MODE:
            if not int(p[0]) & R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return R.MAV_RESULT_UNSUPPORTED
            return R.MAV_RESULT_ACCEPTED if self.set_mode(int(p[1])) else R.MAV_RESULT_FAILED
        if cmd == R.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return R.MAV_RESULT_ACCEPTED if self.set_mode(11) else R.MAV_RESULT_FAILED
        if cmd == R.MAV_CMD_MISSION_START:
            return R.MAV_RESULT_ACCEPTED if self.set_mode(10) else R.MAV_RESULT_FAILED
        if cmd == R.MAV_CMD_DO_SET_MISSION_CURRENT:
            return R.MAV_RESULT_ACCEPTED if self._set_current(int(p[0])) else R.MAV_RESULT_FAILED
        if cmd == R.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(link, int(p[0]), p[1], now)
        if cmd == R.MAV_CMD_GET_MESSAGE_INTERVAL:
            mid = int(p[0])
            iv = link.intervals_s.get(mid)
            link.mav.message_interval_send(mid, int(iv * 1e6) if iv else -1)
            return R.MAV_RESULT_ACCEPTED
        if cmd == R.MAV_CMD_REQUEST_MESSAGE:
            return R.MAV_RESULT_ACCEPTED if self._send_by_id(link, int(p[0]), now) else R.MAV_RESULT_FAILED
        if cmd == R.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._send_by_id(link, R.MAVLINK_MSG_ID_AUTOPILOT_VERSION, now)
            return R.MAV_RESULT_ACCEPTED
        if cmd == R.MAV_CMD_GET_HOME_POSITION:
            return R.MAV_RESULT_ACCEPTED if self._send_by_id(link, R.MAVLINK_MSG_ID_HOME_POSITION, now) else R.MAV_RESULT_FAILED
        if cmd == R.MAV_CMD_DO_SET_HOME:
            if p[0] >= 0.5:
                self._set_home_here()
            else:
                lat, lon = (p[4] / 1e7, p[5] / 1e7) if is_int else (p[4], p[5])
                if not (math.isfinite(lat) and math.isfinite(lon)) or abs(lat) > 90 or abs(lon) > 180:
                    return R.MAV_RESULT_DENIED
                self._set_home(lat, lon, p[6] if math.isfinite(p[6]) else 0.0)
            self._home_locked = True
            return R.MAV_RESULT_ACCEPTED
        if cmd == R.MAV_CMD_DO_REPOSITION:
            # Rover: drive to (lat, lon) in GUIDED (entered when param2 has MAV_DO_REPOSITION_FLAGS_CHANGE_MODE).
            lat, lon = (p[4] / 1e7, p[5] / 1e7) if is_int else (p[4], p[5])
            if not (math.isfinite(lat) and math.isfinite(lon)) or abs(lat) > 90 or abs(lon) > 180:
                return R.MAV_RESULT_DENIED
            if self.mode_number != 15 and not (int(p[1]) & 1 and self.set_mode(15)):
                return R.MAV_RESULT_DENIED
            self.guided_target = (lat, lon)
            return R.MAV_RESULT_ACCEPTED
        if cmd == R.MAV_CMD_DO_CHANGE_SPEED:
            if p[1] > 0:
                self.params.set("WP_SPEED", p[1])
                return R.MAV_RESULT_ACCEPTED
            return R.MAV_RESULT_DENIED
        return R.MAV_RESULT_UNSUPPORTED

    def _on_set_position_target_global_int(self, link: _Link, msg, now: int) -> None:
        # GUIDED only, position part only (type_mask bits 0-2 clear), as Rover's GCS_MAVLINK_Rover does.
        if self.mode_number != 15 or msg.type_mask & 0b111:
            return
        self.guided_target = (msg.lat_int / 1e7, msg.lon_int / 1e7)

    def _on_set_mode(self, link: _Link, msg, now: int) -> None:
        # SET_MODE has no ACK of its own; ArduPilot answers with a COMMAND_ACK for MAV_CMD_DO_SET_MODE.
        ok = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) and self.set_mode(int(msg.custom_mode))
        self._ack(link, msg, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_FAILED)

    def _prearm_failure(self) -> str:
        if self.params.int("SIM_GPS_DISABLE", 0) or self.gps is None or self.gps.fix_type < 3:
            return "GPS 1: Bad fix"
        if not self.rc.connected and not self.overrides:
            return "RC not found"
        return ""

    # ------------------------------------------------------------------ streams

    def _set_interval(self, link: _Link, mid: int, interval_us: float, now: int) -> int:
        if mid not in self._senders():
            return mavlink.MAV_RESULT_DENIED  # as ArduPilot 4.7 answers a message it cannot stream (conformance)
        if interval_us < 0:
            link.intervals_s.pop(mid, None)
        elif interval_us == 0:
            name = mavlink.mavlink_map[mid].msgname if mid in mavlink.mavlink_map else ""
            hz = DEFAULT_RATES_HZ.get(name)
            if hz:
                link.intervals_s[mid] = 1.0 / hz
            else:
                link.intervals_s.pop(mid, None)
        else:
            link.intervals_s[mid] = max(interval_us / 1e6, 0.001)
        link.next_due_ns[mid] = now
        return mavlink.MAV_RESULT_ACCEPTED

    def _on_request_data_stream(self, link: _Link, msg, now: int) -> None:
        groups = list(DATA_STREAMS) if msg.req_stream_id == 0 else [msg.req_stream_id]
        for g in groups:
            for name in DATA_STREAMS.get(g, ()):
                mid = _msg_id(name)
                if msg.start_stop and msg.req_message_rate > 0:
                    link.intervals_s[mid] = 1.0 / msg.req_message_rate
                    link.next_due_ns[mid] = now
                else:
                    link.intervals_s.pop(mid, None)

    def _senders(self) -> Dict[int, Callable[[_Link, int], bool]]:
        if self._sender_table is None:
            self._sender_table = self._make_senders()
        return self._sender_table

    def _make_senders(self) -> Dict[int, Callable[[_Link, int], bool]]:
        return {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._send_heartbeat,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self._send_sys_status,
            mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: self._send_system_time,
            mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: self._send_gps_raw_int,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._send_global_position_int,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._send_local_position_ned,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: self._send_attitude,
            mavlink.MAVLINK_MSG_ID_VFR_HUD: self._send_vfr_hud,
            mavlink.MAVLINK_MSG_ID_RC_CHANNELS: self._send_rc_channels,
            mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: self._send_servo_output_raw,
            mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: self._send_mission_current,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: self._send_home_position,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._send_autopilot_version,
            mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: self._send_battery_status,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._send_extended_sys_state,
        }

    def _send_by_id(self, link: _Link, mid: int, now: int) -> bool:
        sender = self._senders().get(mid)
        return bool(sender and sender(link, now))

    def publish(self, now: int) -> None:
        senders = self._senders()
        for link in self.links:
            for mid, interval in list(link.intervals_s.items()):
                due = link.next_due_ns.get(mid, now)
                if now >= due:
                    sender = senders.get(mid)
                    if sender is not None:
                        sender(link, now)
                    # Schedule from the due time (no drift), but never in a burst after a stall.
                    nxt = due + int(interval * 1e9)
                    link.next_due_ns[mid] = nxt if nxt > now else now + int(interval * 1e9)

    def _time_boot_ms(self, now: int) -> int:
        return max(0, (now - self.boot_ns) // 1_000_000) & 0xFFFFFFFF

    def _base_mode(self) -> int:
        R = mavlink
        bm = R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.mode_number in _PILOT_MODES:
            bm |= R.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self.mode_number in (3, 4, 5):
            bm |= R.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode_number in _NAV_MODES:
            bm |= R.MAV_MODE_FLAG_GUIDED_ENABLED | R.MAV_MODE_FLAG_STABILIZE_ENABLED | R.MAV_MODE_FLAG_AUTO_ENABLED
        if self.armed:
            bm |= R.MAV_MODE_FLAG_SAFETY_ARMED
        return bm

    def _send_heartbeat(self, link: _Link, now: int) -> bool:
        R = mavlink
        status = R.MAV_STATE_CRITICAL if self.failsafe else R.MAV_STATE_ACTIVE if self.armed else R.MAV_STATE_STANDBY
        link.mav.heartbeat_send(R.MAV_TYPE_GROUND_ROVER, R.MAV_AUTOPILOT_ARDUPILOTMEGA, self._base_mode(),
                                self.mode_number, status)
        return True

    def _gps_ok(self) -> bool:
        return self.gps is not None and self.gps.fix_type >= 3

    def _send_sys_status(self, link: _Link, now: int) -> bool:
        health = _SENSORS
        if not self._gps_ok():
            health &= ~mavlink.MAV_SYS_STATUS_SENSOR_GPS
        if not self.rc.connected:
            health &= ~mavlink.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
        if self._prearm_failure():
            health &= ~mavlink.MAV_SYS_STATUS_PREARM_CHECK
        volt, amps, pct = self._battery()
        link.mav.sys_status_send(_SENSORS, _SENSORS, health, 100, int(volt * 1000), int(amps * 100), int(pct),
                                 0, 0, 0, 0, 0, 0)
        return True

    def _battery(self) -> Tuple[float, float, float]:
        # A 4S LiPo: 16.8 V full, ~3.7 V/cell nominal under load; current grows with throttle.
        cap = max(1.0, self.params.get("BATT_CAPACITY", 5000.0))
        pct = max(0.0, 100.0 * (1.0 - self.battery_used_mah / cap))
        volt = 14.0 + 2.8 * pct / 100.0
        amps = 1.0 + 40.0 * abs(self.throttle_out)
        return volt, amps, pct

    def _send_battery_status(self, link: _Link, now: int) -> bool:
        volt, amps, pct = self._battery()
        cells = [int(volt * 250)] * 4 + [65535] * 6
        link.mav.battery_status_send(0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767,
                                     cells, int(amps * 100), int(self.battery_used_mah), -1, int(pct))
        return True

    def _send_system_time(self, link: _Link, now: int) -> bool:
        unix_us = int((self._unix_at_boot_s + (now - self.boot_ns) / 1e9) * 1e6)
        link.mav.system_time_send(unix_us, self._time_boot_ms(now))
        return True

    def _send_gps_raw_int(self, link: _Link, now: int) -> bool:
        g = self.gps
        if g is None or g.fix_type < 2:
            link.mav.gps_raw_int_send(int((now - self.boot_ns) // 1000), 1 if g is None else g.fix_type, 0, 0, 0,
                                      65535, 65535, 0, 65535, 0)
            return True
        lat, lon = self.frame.to_geodetic(g.east_m, g.north_m)
        speed = math.hypot(g.vel_east_mps, g.vel_north_mps)
        cog = (math.degrees(math.atan2(g.vel_east_mps, g.vel_north_mps)) % 360.0) if speed > 0.05 else 0.0
        hdop = self.params.get("SIM_GPS_HDOP", 1.2)
        link.mav.gps_raw_int_send(int((g.t_ns - self.boot_ns) // 1000), g.fix_type, int(round(lat * 1e7)),
                                  int(round(lon * 1e7)), int(self.origin_alt_m * 1000), int(hdop * 100),
                                  int(hdop * 150), int(round(speed * 100)), int(round(cog * 100)) % 36000,
                                  g.satellites)
        return True

    def estimate_enu(self, now: int) -> Optional[Tuple[float, float]]:
        """The EKF's position: the newest GPS fix moved by the (IMU-sensed) true motion since it was
        measured, so GLOBAL_POSITION_INT has the GPS noise but neither its lag nor its 5 Hz steps."""
        g = self.gps
        if g is None or g.fix_type < 3:
            return None
        s = self.vehicle.state
        past = self._truth_at(g.measured_t_ns)
        dx, dy = (s.x_m - past[1], s.y_m - past[2]) if past else (0.0, 0.0)
        return g.east_m + dx, g.north_m + dy

    def _send_global_position_int(self, link: _Link, now: int) -> bool:
        est = self.estimate_enu(now)
        s = self.vehicle.state
        if est is None:
            link.mav.global_position_int_send(self._time_boot_ms(now), 0, 0, 0, 0, 0, 0, 0, 65535)
            return True
        lat, lon = self.frame.to_geodetic(*est)
        ve, vn = s.velocity_enu_mps
        rel = 0 if self.home is None else int((self.origin_alt_m - self.home[2]) * 1000)
        link.mav.global_position_int_send(self._time_boot_ms(now), int(round(lat * 1e7)), int(round(lon * 1e7)),
                                          int(self.origin_alt_m * 1000), rel, int(round(vn * 100)),
                                          int(round(ve * 100)), 0, int(round(s.heading_deg * 100)) % 36000)
        return True

    def _send_local_position_ned(self, link: _Link, now: int) -> bool:
        est = self.estimate_enu(now)
        if est is None:
            return False
        ve, vn = self.vehicle.state.velocity_enu_mps
        link.mav.local_position_ned_send(self._time_boot_ms(now), est[1], est[0], 0.0, vn, ve, 0.0)
        return True

    def _send_attitude(self, link: _Link, now: int) -> bool:
        s = self.vehicle.state
        yaw_ned = math.radians(s.heading_deg)
        if yaw_ned > math.pi:
            yaw_ned -= 2 * math.pi
        link.mav.attitude_send(self._time_boot_ms(now), 0.0, 0.0, yaw_ned, 0.0, 0.0, -s.yaw_rate_rad_s)
        return True

    def _send_vfr_hud(self, link: _Link, now: int) -> bool:
        s = self.vehicle.state
        link.mav.vfr_hud_send(abs(s.speed_mps), abs(s.speed_mps), int(round(s.heading_deg)) % 360,
                              int(round(abs(self.throttle_out) * 100)), self.origin_alt_m, 0.0)
        return True

    def _send_rc_channels(self, link: _Link, now: int) -> bool:
        ch = [p if p else 0 for p in self.rc_in] + [0, 0]
        link.mav.rc_channels_send(self._time_boot_ms(now), 16 if self.rc.connected or self.overrides else 0,
                                  *ch[:18], 255)
        return True

    def _send_servo_output_raw(self, link: _Link, now: int) -> bool:
        link.mav.servo_output_raw_send(int((now - self.boot_ns) // 1000) & 0xFFFFFFFF, 0, *self.servo_pwm[:16])
        return True

    def _mission_total(self) -> int:
        return max(0, len(self.missions[0]) - 1)

    def _send_mission_current(self, link: _Link, now: int) -> bool:
        R = mavlink
        if not self._nav_items():
            state = R.MISSION_STATE_NO_MISSION
        elif self.mission_complete:
            state = R.MISSION_STATE_COMPLETE
        elif self.mode_number == 10:
            state = R.MISSION_STATE_ACTIVE
        elif self.mission_current > 1:
            state = R.MISSION_STATE_PAUSED
        else:
            state = R.MISSION_STATE_NOT_STARTED
        link.mav.mission_current_send(self.mission_current, self._mission_total(), state,
                                      1 if self.mode_number == 10 else 0)
        return True

    def _send_home_position(self, link: _Link, now: int) -> bool:
        if self.home is None:
            return False
        lat, lon, alt = self.home
        e, n = self.frame.to_enu(lat, lon)
        link.mav.home_position_send(int(round(lat * 1e7)), int(round(lon * 1e7)), int(alt * 1000), n, e, 0.0,
                                    [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)
        return True

    def _send_extended_sys_state(self, link: _Link, now: int) -> bool:
        link.mav.extended_sys_state_send(mavlink.MAV_VTOL_STATE_UNDEFINED, mavlink.MAV_LANDED_STATE_ON_GROUND)
        return True

    def _send_autopilot_version(self, link: _Link, now: int) -> bool:
        R = mavlink
        caps = (R.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | R.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | R.MAV_PROTOCOL_CAPABILITY_MISSION_INT | R.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | R.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT | R.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | R.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE | R.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY)
        # Rover 4.5.7 official (FIRMWARE_VERSION_TYPE_OFFICIAL = 255), the version this behaviour follows.
        sw = (4 << 24) | (5 << 16) | (7 << 8) | 255
        uid = 0x5349544C00000000 | self.sysid  # "SITL" + sysid
        link.mav.autopilot_version_send(caps, sw, 0, 0, 0, b"sitl\x00\x00\x00\x00", [0] * 8, [0] * 8, 0x1209, 0x5741,
                                        uid)
        return True

    # ------------------------------------------------------------------ parameters

    def _param_value(self, link: _Link, name: str) -> None:
        link.mav.param_value_send(name.encode("ascii"), self.params[name], self.params.type_of(name),
                                  len(self.params), self.params.index_of(name))

    def _on_param_request_list(self, link: _Link, msg, now: int) -> None:
        link.param_queue = deque(range(len(self.params)))

    def _param_trickle(self, link: _Link) -> None:
        for _ in range(min(_PARAMS_PER_STEP, len(link.param_queue))):
            name = self.params.name_at(link.param_queue.popleft())
            if name is not None:
                self._param_value(link, name)

    @staticmethod
    def _param_name(raw) -> str:
        if isinstance(raw, bytes):
            raw = raw.decode("ascii", "replace")
        return raw.split("\x00", 1)[0].strip()

    def _on_param_request_read(self, link: _Link, msg, now: int) -> None:
        if msg.param_index >= 0:
            name = self.params.name_at(msg.param_index)
        else:
            name = self._param_name(msg.param_id)
        if name is not None and name in self.params:
            self._param_value(link, name)

    def _on_param_set(self, link: _Link, msg, now: int) -> None:
        name = self._param_name(msg.param_id)
        if name not in self.params or not math.isfinite(msg.param_value):
            return  # ArduPilot ignores an unknown parameter (the sender times out)
        self.params.set(name, msg.param_value)
        log.info("param %s = %s (from %d)", name, self.params[name], msg.get_srcSystem())
        for other in self.links:  # ArduPilot tells every link
            self._param_value(other, name)

    # ------------------------------------------------------------------ missions

    def _nav_items(self) -> List[MissionItem]:
        return [it for it in self.missions[0][1:] if it.command in _NAV_WITH_POSITION]

    def mission_items(self, mission_type: int = 0) -> List[MissionItem]:
        return list(self.missions[mission_type])

    def _item_from_msg(self, msg, is_int: bool) -> MissionItem:
        if is_int and msg.frame in _GLOBAL_FRAMES:
            lat, lon = msg.x / 1e7, msg.y / 1e7
        else:
            lat, lon = float(msg.x), float(msg.y)
        return MissionItem(seq=msg.seq, command=msg.command, lat_deg=lat, lon_deg=lon, alt_m=float(msg.z),
                           frame=msg.frame, param1=msg.param1, param2=msg.param2, param3=msg.param3,
                           param4=msg.param4, current=msg.current, autocontinue=msg.autocontinue)

    def _home_item(self) -> MissionItem:
        lat, lon, alt = self.home if self.home else (self.frame.lat0_deg, self.frame.lon0_deg, self.origin_alt_m)
        return MissionItem(seq=0, command=16, lat_deg=lat, lon_deg=lon, alt_m=alt, frame=0)

    def _on_mission_count(self, link: _Link, msg, now: int) -> None:
        mt = getattr(msg, "mission_type", 0)
        if mt not in self.missions:
            link.mav.mission_ack_send(msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_UNSUPPORTED, mt)
            return
        if msg.count == 0:
            self._clear(mt)
            link.mav.mission_ack_send(msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_ACCEPTED, mt)
            return
        link.upload = _Upload(mt, msg.count, msg.get_srcSystem(), msg.get_srcComponent(), now)
        self._request_next(link, now)

    def _request_next(self, link: _Link, now: int) -> None:
        up = link.upload
        link.mav.mission_request_int_send(up.sysid, up.compid, len(up.items), up.mission_type)
        up.last_request_ns = now

    def _on_mission_item_int(self, link: _Link, msg, now: int) -> None:
        self._upload_item(link, msg, now, True)

    def _on_mission_item(self, link: _Link, msg, now: int) -> None:
        self._upload_item(link, msg, now, False)

    def _upload_item(self, link: _Link, msg, now: int, is_int: bool) -> None:
        up = link.upload
        mt = getattr(msg, "mission_type", 0)
        if up is None or mt != up.mission_type:
            return
        if msg.seq != len(up.items):
            self._request_next(link, now)  # out of order or a duplicate: ask again for the one we need
            return
        up.items.append(self._item_from_msg(msg, is_int))
        up.last_progress_ns = now
        if len(up.items) < up.count:
            self._request_next(link, now)
            return
        items = up.items
        if mt == 0:
            items = [self._home_item()] + [dataclasses.replace(it, seq=i) for i, it in enumerate(items) if i > 0]
        self.missions[mt] = items
        link.upload = None
        if mt == 0:
            self.mission_current = 0
            self.mission_complete = False
        link.mav.mission_ack_send(up.sysid, up.compid, mavlink.MAV_MISSION_ACCEPTED, mt)
        log.info("%s: received %d %s items", link.name, len(items), ("mission", "fence", "rally")[mt])

    def _mission_upload_timer(self, link: _Link, now: int) -> None:
        up = link.upload
        if up is None:
            return
        if now - up.last_progress_ns > _MISSION_UPLOAD_TIMEOUT_S * 1e9:
            link.mav.mission_ack_send(up.sysid, up.compid, mavlink.MAV_MISSION_OPERATION_CANCELLED, up.mission_type)
            link.upload = None
            log.info("%s: mission upload timed out", link.name)
        elif now - up.last_request_ns > _MISSION_REREQUEST_S * 1e9:
            self._request_next(link, now)

    def _on_mission_request_list(self, link: _Link, msg, now: int) -> None:
        mt = getattr(msg, "mission_type", 0)
        if mt not in self.missions:
            link.mav.mission_ack_send(msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_UNSUPPORTED, mt)
            return
        items = self._download_items(mt)
        link.mav.mission_count_send(msg.get_srcSystem(), msg.get_srcComponent(), len(items), mt)

    def _download_items(self, mt: int) -> List[MissionItem]:
        if mt == 0:
            return [self._home_item()] + self.missions[0][1:]
        return self.missions[mt]

    def _send_item(self, link: _Link, msg, is_int: bool) -> None:
        mt = getattr(msg, "mission_type", 0)
        items = self._download_items(mt) if mt in self.missions else []
        if not 0 <= msg.seq < len(items):
            link.mav.mission_ack_send(msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_INVALID_SEQUENCE, mt)
            return
        it = items[msg.seq]
        cur = 1 if msg.seq == self.mission_current and mt == 0 else 0
        if is_int:
            glob = it.frame in _GLOBAL_FRAMES
            x = int(round(it.lat_deg * 1e7)) if glob else int(it.lat_deg)
            y = int(round(it.lon_deg * 1e7)) if glob else int(it.lon_deg)
            link.mav.mission_item_int_send(msg.get_srcSystem(), msg.get_srcComponent(), msg.seq, it.frame, it.command,
                                           cur, it.autocontinue, it.param1, it.param2, it.param3, it.param4, x, y,
                                           it.alt_m, mt)
        else:
            link.mav.mission_item_send(msg.get_srcSystem(), msg.get_srcComponent(), msg.seq, it.frame, it.command, cur,
                                       it.autocontinue, it.param1, it.param2, it.param3, it.param4, it.lat_deg,
                                       it.lon_deg, it.alt_m, mt)

    def _on_mission_request_int(self, link: _Link, msg, now: int) -> None:
        self._send_item(link, msg, True)

    def _on_mission_request(self, link: _Link, msg, now: int) -> None:
        self._send_item(link, msg, False)

    def _clear(self, mt: int) -> None:
        self.missions[mt] = [self._home_item()] if mt == 0 else []
        if mt == 0:
            self.mission_current = 0
            self.mission_complete = False

    def _on_mission_clear_all(self, link: _Link, msg, now: int) -> None:
        mt = getattr(msg, "mission_type", 0)
        if mt == 255:  # MAV_MISSION_TYPE_ALL
            for k in self.missions:
                self._clear(k)
        elif mt in self.missions:
            self._clear(mt)
        else:
            link.mav.mission_ack_send(msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_UNSUPPORTED, mt)
            return
        link.mav.mission_ack_send(msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_ACCEPTED, mt)

    def _set_current(self, seq: int) -> bool:
        if not 0 <= seq < len(self.missions[0]):
            return False
        self.mission_current = seq
        self.mission_complete = False
        for link in self.links:
            self._send_mission_current(link, self._clock())
        return True

    def _on_mission_set_current(self, link: _Link, msg, now: int) -> None:
        self._set_current(msg.seq)

    def _on_mission_ack(self, link: _Link, msg, now: int) -> None:
        pass  # end of a download; nothing to do

    # ------------------------------------------------------------------ RC input

    def _on_rc_channels_override(self, link: _Link, msg, now: int) -> None:
        if msg.get_srcSystem() != self.params.int("SYSID_MYGCS", 255):
            return  # ArduPilot ignores overrides from anyone but its GCS
        self._gcs_last_seen_ns = now
        if self.params.get("RC_OVERRIDE_TIME", 3.0) == 0:
            return  # 0 = overrides disabled
        for ch in range(1, 19):
            v = getattr(msg, "chan%d_raw" % ch, 0)
            if ch <= 8:
                if v == 65535:
                    continue  # UINT16_MAX: leave the channel as it is
                if v == 0:
                    self._release(ch)
                    continue
            else:
                if v in (0, 65535):
                    continue
                if v == 65534:  # UINT16_MAX - 1: release
                    self._release(ch)
                    continue
            if ch <= 16:
                self.overrides[ch] = int(v)
                self._override_t_ns[ch] = now

    def _release(self, ch: int) -> None:
        self.overrides.pop(ch, None)
        self._override_t_ns.pop(ch, None)

    def _on_manual_control(self, link: _Link, msg, now: int) -> None:
        # ArduPilot Rover (GCS_MAVLINK_Rover::handle_manual_control_axes): y -> steering, z -> throttle,
        # each -1000..1000 mapped onto the channel's RCx_MIN..RCx_MAX; INT16_MAX = axis unused.
        if msg.get_srcSystem() != self.params.int("SYSID_MYGCS", 255) or msg.target not in (0, self.sysid):
            return
        self._gcs_last_seen_ns = now
        if self.params.get("RC_OVERRIDE_TIME", 3.0) == 0:
            return
        for axis, ch in ((msg.y, self.params.int("RCMAP_ROLL", 1)), (msg.z, self.params.int("RCMAP_THROTTLE", 3))):
            if axis == 32767:
                continue
            v = max(-1000, min(1000, int(axis)))
            lo, hi = self.params.int("RC%d_MIN" % ch, 1100), self.params.int("RC%d_MAX" % ch, 1900)
            self.overrides[ch] = int(round(lo + (v + 1000) * (hi - lo) / 2000.0))
            self._override_t_ns[ch] = now

    def _cached(self, key, make):
        """A value derived from parameters, recomputed only after a parameter changed (the 100 Hz loop
        would otherwise format and look up dozens of names every step)."""
        if self._cache_version != self.params.version:
            self._cache.clear()
            self._cache_version = self.params.version
        if key not in self._cache:
            self._cache[key] = make()
        return self._cache[key]

    def _rc_cal(self, ch: int) -> ServoChannel:
        return self._cached(("rc", ch), lambda: self._make_rc_cal(ch))

    def _servo_cal(self, ch: int) -> ServoChannel:
        return self._cached(("servo", ch), lambda: self._make_servo_cal(ch))

    def _make_rc_cal(self, ch: int) -> ServoChannel:
        p = self.params
        return ServoChannel(channel=ch, pwm_min=p.int("RC%d_MIN" % ch, 1100), pwm_trim=p.int("RC%d_TRIM" % ch, 1500),
                            pwm_max=p.int("RC%d_MAX" % ch, 1900), reversed=bool(p.int("RC%d_REVERSED" % ch, 0)))

    def _make_servo_cal(self, ch: int) -> ServoChannel:
        p = self.params
        return ServoChannel(channel=ch, pwm_min=p.int("SERVO%d_MIN" % ch, 1100),
                            pwm_trim=p.int("SERVO%d_TRIM" % ch, 1500), pwm_max=p.int("SERVO%d_MAX" % ch, 1900),
                            reversed=bool(p.int("SERVO%d_REVERSED" % ch, 0)))

    def rc_value(self, ch: int) -> float:
        """The normalised [-1, 1] input of RC channel ``ch`` (with overrides and dead zone); 0 without signal."""
        pwm = self.rc_in[ch - 1]
        if not pwm:
            return 0.0
        cal = self._rc_cal(ch)
        dz = self._cached(("dz", ch), lambda: self.params.int("RC%d_DZ" % ch, 0))
        if abs(pwm - cal.pwm_trim) <= dz:
            return 0.0
        return pwm_to_value(pwm, cal)

    def rc_update(self, now: int) -> None:
        timeout = self.params.get("RC_OVERRIDE_TIME", 3.0)
        if timeout > 0:
            for ch, t in list(self._override_t_ns.items()):
                if now - t > timeout * 1e9:
                    self._release(ch)
        elif timeout == 0 and self.overrides:
            self.overrides.clear()
            self._override_t_ns.clear()
        for i in range(16):
            ch = i + 1
            if ch in self.overrides:
                self.rc_in[i] = self.overrides[ch]
            else:
                self.rc_in[i] = self.rc.pwm[i] if self.rc.connected else 0
        self._mode_switch()

    def _mode_switch(self) -> None:
        ch = self.params.int("MODE_CH", 8)
        if not 1 <= ch <= 16:
            return
        pwm = self.rc_in[ch - 1]
        if not pwm or pwm < 900:
            return  # no valid signal: keep the mode (the radio failsafe handles it)
        # ArduPilot RC_Channel::read_mode_switch position bands.
        pos = 0 if pwm <= 1230 else 1 if pwm <= 1360 else 2 if pwm <= 1490 else 3 if pwm <= 1620 else 4 if pwm <= 1749 else 5
        if pos != self._mode_switch_pos:
            self._mode_switch_pos = pos
            mode = self.params.int("MODE%d" % (pos + 1), 0)
            if not self.set_mode(mode, reason="mode switch"):
                log.info("mode switch position %d: cannot enter %s", pos + 1, MODES.get(mode, mode))

    # ------------------------------------------------------------------ failsafes

    def _fs_set(self, kind: str, on: bool, now: int) -> None:
        if on:
            self._fs_bits.setdefault(kind, now)
        else:
            self._fs_bits.pop(kind, None)

    def failsafe_update(self, now: int) -> None:
        p = self.params
        gcs_enable = p.int("FS_GCS_ENABLE", 0)
        gcs_lost = (gcs_enable != 0 and self._gcs_last_seen_ns != 0
                    and now - self._gcs_last_seen_ns >= p.get("FS_GCS_TIMEOUT", 5.0) * 1e9)
        self._fs_set("GCS", gcs_lost, now)
        thr_ch = p.int("RCMAP_THROTTLE", 3)
        radio_lost = p.int("FS_THR_ENABLE", 1) != 0 and (
            not (self.rc.connected or self.overrides) or 0 < self.rc_in[thr_ch - 1] < p.int("FS_THR_VALUE", 910)
            or self.rc_in[thr_ch - 1] == 0)
        self._fs_set("RC", radio_lost, now)
        if not self._fs_bits:
            if self.failsafe:
                self.statustext("Failsafe cleared", 6)
            self.failsafe = ""
            self._fs_acted = False
            return
        kinds = ",".join(sorted(self._fs_bits))
        if self.failsafe != kinds:
            self.failsafe = kinds
            self.statustext("Failsafe started: %s" % kinds, 2)
        first = min(self._fs_bits.values())
        if self._fs_acted or now - first < p.get("FS_TIMEOUT", 1.5) * 1e9 or not self.armed:
            return
        self._fs_acted = True
        if set(self._fs_bits) == {"GCS"} and gcs_enable == 2 and self.mode_number == 10:
            return  # FS_GCS_ENABLE 2: continue the mission in AUTO
        action = p.int("FS_ACTION", 2)
        if action == 0:
            return
        target = 11 if action in (1, 3) and self.home is not None else 4
        if self.mode_number != target:
            self.set_mode(target, reason="failsafe")
            self.statustext("Failsafe: %s -> %s" % (kinds, MODES[self.mode_number]), 2)

    # ------------------------------------------------------------------ control

    def control_update(self, now: int, dt_s: float) -> None:
        steer, throttle = 0.0, 0.0
        if self.armed:
            if self.mode_number in _PILOT_MODES:
                steer = self.rc_value(self.params.int("RCMAP_ROLL", 1))
                throttle = self.rc_value(self.params.int("RCMAP_THROTTLE", 3))
            elif self.mode_number in (10, 11, 12, 15):
                steer, throttle = self._navigate(now)
            # HOLD and the rest: stopped, wheels straight.
        thr_max = max(0.0, min(100.0, self.params.get("MOT_THR_MAX", 100.0))) / 100.0
        throttle = max(-thr_max, min(thr_max, throttle))
        self.steer_out, self.throttle_out = steer, throttle
        # Outputs through the SERVOn calibration, and back into the physical actuators' [-1, 1].
        steer_ch, thr_ch = self._output_channel(26, 1), self._output_channel(70, 3)
        self.servo_pwm = list(self._cached("servo_idle", lambda: [
            self.params.int("SERVO%d_TRIM" % ch, 1500) if self.params.int("SERVO%d_FUNCTION" % ch, 0) else 0
            for ch in range(1, 17)]))
        self.servo_pwm[steer_ch - 1] = value_to_pwm(steer, self._servo_cal(steer_ch))
        self.servo_pwm[thr_ch - 1] = value_to_pwm(throttle, self._servo_cal(thr_ch))
        steer_cmd = pwm_to_value(self.servo_pwm[steer_ch - 1], self._servo_cal(steer_ch))
        thr_cmd = pwm_to_value(self.servo_pwm[thr_ch - 1], self._servo_cal(thr_ch))
        self.vehicle.step(steer_cmd, thr_cmd, dt_s)
        self.battery_used_mah += self._battery()[1] * 1000.0 * dt_s / 3600.0

    def _output_channel(self, function: int, default: int) -> int:
        return self._cached(("out", function), lambda: self._find_output(function, default))

    def _find_output(self, function: int, default: int) -> int:
        for ch in range(1, 17):
            if self.params.int("SERVO%d_FUNCTION" % ch, 0) == function:
                return ch
        return default

    # ------------------------------------------------------------------ navigator (AUTO / RTL)

    def _start_mission(self) -> None:
        if self.mission_current < 1 or self.mission_complete:
            self.mission_current = 1
            self.mission_complete = False
        self._skip_non_nav()

    def _skip_non_nav(self) -> None:
        items = self.missions[0]
        while 0 < self.mission_current < len(items) and items[self.mission_current].command not in _NAV_WITH_POSITION:
            self.mission_current += 1

    def _navigate(self, now: int) -> Tuple[float, float]:
        """Drive towards the current target (waypoint, or home in RTL): steering from the bearing error,
        throttle from CRUISE_THROTTLE scaled by the wanted speed, stopping at the end."""
        est = self.estimate_enu(now)
        if est is None:
            return 0.0, 0.0
        lat, lon = self.frame.to_geodetic(*est)
        if self.mode_number == 10:
            items = self.missions[0]
            if self.mission_complete or not 0 < self.mission_current < len(items):
                return 0.0, 0.0
            tgt = items[self.mission_current]
            tlat, tlon = tgt.lat_deg, tgt.lon_deg
        elif self.mode_number == 15:
            if self.guided_target is None:
                return 0.0, 0.0
            tlat, tlon = self.guided_target
        else:
            if self.home is None:
                return 0.0, 0.0
            tlat, tlon = self.home[0], self.home[1]
        dist = distance_m(lat, lon, tlat, tlon)
        if dist <= max(0.1, self.params.get("WP_RADIUS", 2.0)):
            if self.mode_number == 10:
                self._reached(self.mission_current)
            else:
                return 0.0, 0.0
            return 0.0, 0.0
        heading = self.vehicle.state.heading_deg
        err = (bearing_deg(lat, lon, tlat, tlon) - heading + 540.0) % 360.0 - 180.0  # + = target to the right
        steer = max(-1.0, min(1.0, err / 45.0))
        speed = self.params.get("WP_SPEED", 0.0) or self.params.get("CRUISE_SPEED", 2.0)
        speed = min(speed, max(0.5, dist))  # slow for the last metres
        speed *= max(0.3, 1.0 - abs(err) / 120.0)  # and in sharp turns
        cruise_speed = max(0.1, self.params.get("CRUISE_SPEED", 2.0))
        ff = self.params.get("CRUISE_THROTTLE", 25.0) / 100.0 * speed / cruise_speed
        throttle = ff + 0.2 * (speed - abs(self.vehicle.state.speed_mps))
        return steer, max(0.0, min(1.0, throttle))

    def _reached(self, seq: int) -> None:
        self.reached.append(seq)
        for link in self.links:
            link.mav.mission_item_reached_send(seq)
        self.statustext("Reached waypoint #%d" % seq, 6)
        self.mission_current += 1
        self._skip_non_nav()
        if self.mission_current >= len(self.missions[0]):
            self.mission_current = len(self.missions[0]) - 1
            self.mission_complete = True
            self.statustext("Mission Complete", 6)

    # ------------------------------------------------------------------ sensors

    def _truth_at(self, t_ns: int) -> Optional[Tuple[int, float, float, float, float]]:
        """The recorded true state nearest before ``t_ns`` (the history spans the GPS lag)."""
        best = None
        for rec in self._truth:
            if rec[0] <= t_ns:
                best = rec
            else:
                break
        return best if best is not None else (self._truth[0] if self._truth else None)

    def sensor_update(self, now: int) -> None:
        s = self.vehicle.state
        ve, vn = s.velocity_enu_mps
        self._truth.append((now, s.x_m, s.y_m, ve, vn))
        lag_ns = int(max(0, self.params.get("SIM_GPS_LAG_MS", 100)) * 1e6)
        while len(self._truth) > 2 and self._truth[1][0] <= now - lag_ns - 100_000_000:
            self._truth.popleft()
        if now < self._next_gps_ns:
            return
        hz = max(1.0, min(20.0, self.params.get("SIM_GPS_HZ", 5)))
        self._next_gps_ns = max(self._next_gps_ns + int(1e9 / hz), now)
        if self.params.int("SIM_GPS_DISABLE", 0) or now - self.boot_ns < self.params.get("SIM_GPS_LOCKTIME", 0) * 1e9:
            self.gps = GpsSample(now, now, 0.0, 0.0, 0.0, 0.0, 1, 0)
            return
        past = self._truth_at(now - lag_ns)
        sigma = max(0.0, self.params.get("SIM_GPS_NOISE", 0.0))
        ne = self._rng.gauss(0.0, sigma) if sigma else 0.0
        nn = self._rng.gauss(0.0, sigma) if sigma else 0.0
        self.gps = GpsSample(now, past[0], past[1] + ne, past[2] + nn, past[3], past[4], 3,
                             self.params.int("SIM_GPS_NUMSATS", 10))
        if self.home is None:
            self._set_home_here()

    # ------------------------------------------------------------------ home

    def _set_home_here(self) -> None:
        est = self.estimate_enu(self._clock())
        if est is None:
            return
        lat, lon = self.frame.to_geodetic(*est)
        self._set_home(lat, lon, self.origin_alt_m)

    def _set_home(self, lat: float, lon: float, alt: float) -> None:
        self.home = (lat, lon, alt)
        if self.missions[0]:
            self.missions[0][0] = self._home_item()
        else:
            self.missions[0] = [self._home_item()]
        for link in self.links:
            self._send_home_position(link, self._clock())


