"""SimAutopilot, the simulated Pixhawk: an ArduPilot-Rover-like autopilot speaking MAVLink 2 over several links at once.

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
import logging
import math
import random
import time
from collections import deque
from typing import Callable, Deque, Dict, List, Optional, Tuple

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from firmware_bridge.signing import enable_signing
from firmware_bridge.types import MissionItem
from inference.geodesy import LocalFrame
from sitl.autopilot.base import (
    _ARM_FORCE_MAGIC,
    _MAX_READS_PER_STEP,
    DEFAULT_RATES_HZ,
    MODE_NUMBERS,
    MODES,
    Clock,
    GpsSample,
    RcTransmitter,
    _Link,
    _msg_id,
)
from sitl.autopilot.missions import MissionsSide
from sitl.autopilot.navigation import NavigationSide
from sitl.autopilot.parameters import ParametersSide
from sitl.autopilot.rc_failsafe import RcFailsafeSide
from sitl.autopilot.streams import StreamsSide
from sitl.params import ParamStore, default_parm_file
from sitl.vehicle import BicycleModel

log = logging.getLogger("sitl.autopilot")


class SimAutopilot(StreamsSide, ParametersSide, MissionsSide, RcFailsafeSide, NavigationSide):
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
