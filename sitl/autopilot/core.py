"""SimAutopilot, the simulated Pixhawk: an ArduPilot-Rover-like autopilot speaking MAVLink 2 over several links at once.

Role: replace the Pixhawk (and its GPS, compass and RC receiver) so that ``drive`` and independent ground
stations (MAVProxy, MAVSDK) talk to it exactly as to the truck. ``step(dt_s)`` is called by the owner at
>= 100 Hz (real time in ``sitl run``, simulated time in the lockstep benchmark) and runs, in order:
``rc_update`` (transmitter, overrides and their expiry, mode switch), ``receive`` (every link,
non-blocking, each message to its handler in the dispatch table), ``failsafe_update``, ``control_update``
(mode -> servo outputs -> vehicle), ``sensor_update`` (GPS at SIM_GPS_HZ with lag and noise) and
``publish`` (heartbeat and the per-link message streams).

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
import time
from typing import Deque, Dict, List, Optional, Tuple

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from firmware_bridge.signing import enable_signing
from firmware_bridge.types import MissionItem
from inference.geodesy import LocalFrame
from sitl.autopilot.base import (
    _ARM_FORCE_MAGIC,
    _MAX_READS_PER_STEP,
    MODE_NUMBERS,
    MODES,
    Clock,
    Core,
    GpsSample,
    Handler,
    RcTransmitter,
    _Link,
)
from sitl.autopilot.missions import Missions
from sitl.autopilot.navigation import Control, Navigator
from sitl.autopilot.parameters import Parameters
from sitl.autopilot.rc_failsafe import RcFailsafe
from sitl.autopilot.sensors import Sensors
from sitl.autopilot.streams import Streams
from sitl.params import ParamStore, default_parm_file
from sitl.vehicle import BicycleModel, VehicleState

log = logging.getLogger("sitl.autopilot")


class SimAutopilot:
    """ArduPilot Rover on a simulated Pixhawk. ``home_lat_deg/home_lon_deg`` is the origin of the vehicle's
    ENU frame (the town's reference point); the autopilot's HOME is set at the first GPS fix and on arming,
    as Rover does, unless a ground station set it (DO_SET_HOME).

    Made of parts that each own their state (sitl/autopilot/__init__.py lists them), given the shared
    ``Core`` and the other parts they read at construction. This class owns the links, the message dispatch
    table, the commands, arming, mode changes and HOME, and runs the step."""

    def __init__(self, vehicle: BicycleModel, home_lat_deg: float, home_lon_deg: float,
                 params_file: Optional[str] = None, clock: Clock = time.monotonic_ns, *,
                 home_alt_m: float = 0.0, signing_key: Optional[bytes] = None, seed: int = 0,
                 use_default_parm: bool = False, unix_epoch_s: Optional[float] = None, routing: bool = True) -> None:
        boot_ns = clock()
        unix_at_boot_s = time.time() if unix_epoch_s is None else unix_epoch_s
        params = ParamStore()
        parm = params_file or (str(default_parm_file()) if use_default_parm and default_parm_file() else None)
        if parm:
            n = params.load_file(parm)
            log.info("loaded %d parameters from %s", n, parm)
        self.core = Core(vehicle, LocalFrame(home_lat_deg, home_lon_deg, home_alt_m), home_alt_m, params, clock,
                         boot_ns, unix_at_boot_s)
        self.signing_key = signing_key
        self.routing = routing
        self._home_locked = False  # a ground station set HOME: arming no longer moves it

        self.sensors = Sensors(self.core, seed)
        self.radio = RcFailsafe(self.core, self.set_mode)
        self.mission_protocol = Missions(self.core)
        self.navigator = Navigator(self.core, self.sensors, self.mission_protocol)
        self.control = Control(self.core, self.radio, self.navigator)
        self.parameters = Parameters(self.core)
        self.streams = Streams(self.core, self.sensors, self.radio, self.control, self.mission_protocol,
                               self._prearm_failure)
        # What each received message is for (by type); MISSION_ACK, the end of a download, needs nothing.
        self._handlers: Dict[str, Handler] = {
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode,
            "SET_POSITION_TARGET_GLOBAL_INT": self._on_set_position_target_global_int,
            "REQUEST_DATA_STREAM": self.streams.on_request_data_stream,
            "PARAM_REQUEST_LIST": self.parameters.on_request_list,
            "PARAM_REQUEST_READ": self.parameters.on_request_read,
            "PARAM_SET": self.parameters.on_set,
            "MISSION_COUNT": self.mission_protocol.on_count,
            "MISSION_ITEM_INT": self.mission_protocol.on_item_int,
            "MISSION_ITEM": self.mission_protocol.on_item,
            "MISSION_REQUEST_LIST": self.mission_protocol.on_request_list,
            "MISSION_REQUEST_INT": self.mission_protocol.on_request_int,
            "MISSION_REQUEST": self.mission_protocol.on_request,
            "MISSION_CLEAR_ALL": self.mission_protocol.on_clear_all,
            "MISSION_SET_CURRENT": self._on_mission_set_current,
            "RC_CHANNELS_OVERRIDE": self.radio.on_rc_channels_override,
            "MANUAL_CONTROL": self.radio.on_manual_control,
        }

    # ================================================================== public API

    def add_link(self, transport, name: Optional[str] = None) -> int:
        """Serve MAVLink on ``transport`` (a firmware_bridge Transport); returns the link index."""
        core = self.core
        link = _Link(transport, core.sysid, core.compid, name or getattr(transport, "name", "link%d" % len(core.links)))
        self.streams.attach(link)
        self.parameters.attach(link)
        self.mission_protocol.attach(link)
        if self.signing_key is not None:
            # ArduPilot accepts only RADIO_STATUS unsigned once signing is on (GCS_Signing.cpp).
            enable_signing(link.mav, self.signing_key, link_id=len(core.links),
                           allowed_unsigned_ids=(mavlink.MAVLINK_MSG_ID_RADIO_STATUS, mavlink.MAVLINK_MSG_ID_RADIO),
                           wall_clock=lambda: core.unix_time_s(core.clock()))
        core.links.append(link)
        return len(core.links) - 1

    def now_ns(self) -> int:
        return self.core.clock()

    def set_mode(self, mode, reason: str = "GCS") -> bool:
        """Change mode by name or number; False (and a STATUSTEXT) when the mode cannot be entered."""
        core = self.core
        number = MODE_NUMBERS.get(str(mode).upper()) if not isinstance(mode, int) else mode
        if number is None or number not in MODES or number == 16:
            return False
        if number == 10 and not self.mission_protocol.nav_items():
            core.statustext("Mode change to AUTO failed: no mission", 4)
            return False
        if number in (11, 12) and core.home is None:
            core.statustext("Mode change to RTL failed: no home", 4)
            return False
        if number != core.mode_number:
            log.info("mode %s -> %s (%s)", core.mode, MODES[number], reason)
            if number == 10:
                self.mission_protocol.start()
            core.mode_number = number
        return True

    def arm(self, arm: bool = True, force: bool = False) -> Tuple[bool, str]:
        """Arm (with pre-arm checks unless forced) or disarm; (ok, reason)."""
        core = self.core
        if not arm:
            if core.armed:
                core.statustext("Disarming motors", 6)
            core.armed = False
            return True, ""
        if core.armed:
            return True, ""
        if not force and core.params.int("ARMING_CHECK", 1) != 0:
            reason = self._prearm_failure()
            if reason:
                core.statustext("PreArm: " + reason, 2)
                return False, reason
        core.armed = True
        if not self._home_locked:
            self._set_home_here()
        core.statustext("Arming motors", 6)
        return True, ""

    def statustext(self, text: str, severity: int = 6) -> None:
        """STATUSTEXT to every link (50 characters, as the message holds)."""
        self.core.statustext(text, severity)

    def mission_items(self, mission_type: int = 0) -> List[MissionItem]:
        return self.mission_protocol.items(mission_type)

    def estimate_enu(self, now: int) -> Optional[Tuple[float, float]]:
        """The EKF's position (sitl/autopilot/sensors.py)."""
        return self.sensors.estimate_enu(now)

    def rc_value(self, ch: int) -> float:
        """The normalised [-1, 1] input of RC channel ``ch`` (with overrides and dead zone); 0 without signal."""
        return self.radio.value(ch)

    # ------------------------------------------------------------------ state, owned by the parts

    @property
    def vehicle(self) -> BicycleModel:
        return self.core.vehicle

    @property
    def state(self) -> VehicleState:
        return self.core.vehicle.state

    @property
    def frame(self) -> LocalFrame:
        return self.core.frame

    @property
    def origin_alt_m(self) -> float:
        return self.core.origin_alt_m

    @property
    def boot_ns(self) -> int:
        return self.core.boot_ns

    @property
    def params(self) -> ParamStore:
        return self.core.params

    @property
    def sysid(self) -> int:
        return self.core.sysid

    @property
    def compid(self) -> int:
        return self.core.compid

    @property
    def links(self) -> List[_Link]:
        return self.core.links

    @property
    def statustexts(self) -> Deque[Tuple[int, str]]:
        return self.core.statustexts

    @property
    def armed(self) -> bool:
        return self.core.armed

    @property
    def mode_number(self) -> int:
        return self.core.mode_number

    @property
    def mode(self) -> str:
        return self.core.mode

    @property
    def home(self) -> Optional[Tuple[float, float, float]]:
        return self.core.home

    @property
    def gps(self) -> Optional[GpsSample]:
        return self.sensors.gps

    @property
    def rc(self) -> RcTransmitter:
        return self.radio.transmitter

    @property
    def overrides(self) -> Dict[int, int]:
        return self.radio.overrides

    @property
    def rc_in(self) -> List[int]:
        return self.radio.rc_in

    @property
    def failsafe(self) -> str:
        return self.radio.failsafe

    @property
    def servo_pwm(self) -> List[int]:
        return self.control.servo_pwm

    @property
    def steer_out(self) -> float:
        return self.control.steer_out

    @property
    def throttle_out(self) -> float:
        return self.control.throttle_out

    @property
    def battery_used_mah(self) -> float:
        return self.control.battery_used_mah

    @property
    def missions(self) -> Dict[int, List[MissionItem]]:
        return self.mission_protocol.store

    @property
    def mission_current(self) -> int:
        return self.mission_protocol.current

    @property
    def mission_complete(self) -> bool:
        return self.mission_protocol.complete

    @property
    def reached(self) -> List[int]:
        return self.mission_protocol.reached

    @property
    def guided_target(self) -> Optional[Tuple[float, float]]:
        return self.navigator.guided_target

    # ================================================================== the step

    def step(self, dt_s: float) -> None:
        """Advance the autopilot and the vehicle by ``dt_s`` (call at >= 100 Hz)."""
        now = self.core.clock()
        self.rc_update(now)  # first: the mode switch read at boot must not undo a mode set over MAVLink
        self.receive(now)
        self.failsafe_update(now)
        self.control_update(now, dt_s)
        self.sensor_update(now)
        self.publish(now)

    def rc_update(self, now: int) -> None:
        self.radio.update(now)

    def failsafe_update(self, now: int) -> None:
        self.radio.failsafe_update(now)

    def control_update(self, now: int, dt_s: float) -> None:
        self.control.update(now, dt_s)

    def sensor_update(self, now: int) -> None:
        if self.sensors.update(now) and self.core.home is None:
            self._set_home_here()

    def publish(self, now: int) -> None:
        self.streams.publish(now)

    # ------------------------------------------------------------------ receive

    def receive(self, now: int) -> None:
        for link in self.core.links:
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
            self.mission_protocol.upload_timer(link, now)
            self.parameters.trickle(link)

    def _for_me(self, msg) -> bool:
        # Addressed to this system (or broadcast) and to the autopilot component (or any component).
        return (getattr(msg, "target_system", 0) in (0, self.core.sysid)
                and getattr(msg, "target_component", 0) in (0, self.core.compid))

    def _route(self, link: _Link, msg) -> None:
        """Forward to the other links as ArduPilot's MAVLink_routing does: broadcasts to every other link,
        a message for another system to the links that system was heard on. So a ground station on TELEM1
        sees the companion's STATUSTEXT and NAMED_VALUE_FLOAT, and the companion sees the GCS."""
        links = self.core.links
        src = msg.get_srcSystem()
        if src == self.core.sysid:
            return
        link.seen_sysids.add(src)
        target = getattr(msg, "target_system", 0)
        if target == self.core.sysid or len(links) < 2:
            return
        raw = bytes(msg.get_msgbuf())
        for other in links:
            if other is not link and (target == 0 or target in other.seen_sysids):
                other.transport.write(raw)

    def _handle(self, link: _Link, msg, now: int) -> None:
        t = msg.get_type()
        src = msg.get_srcSystem()
        if self.routing:
            self._route(link, msg)
        if t == "HEARTBEAT":
            if src == self.core.params.int("SYSID_MYGCS", 255):
                self.radio.gcs_heard(now)
            return
        handler = self._handlers.get(t)
        if handler is None or not self._for_me(msg):
            return
        handler(link, msg, now)

    # ------------------------------------------------------------------ commands

    @staticmethod
    def _ack(link: _Link, msg, command: int, result: int) -> None:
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
            return self.streams.set_interval(link, int(p[0]), p[1], now)
        if cmd == R.MAV_CMD_GET_MESSAGE_INTERVAL:
            self.streams.report_interval(link, int(p[0]))
            return R.MAV_RESULT_ACCEPTED
        if cmd == R.MAV_CMD_REQUEST_MESSAGE:
            return R.MAV_RESULT_ACCEPTED if self.streams.send(link, int(p[0]), now) else R.MAV_RESULT_FAILED
        if cmd == R.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self.streams.send(link, R.MAVLINK_MSG_ID_AUTOPILOT_VERSION, now)
            return R.MAV_RESULT_ACCEPTED
        if cmd == R.MAV_CMD_GET_HOME_POSITION:
            return R.MAV_RESULT_ACCEPTED if self.streams.send(link, R.MAVLINK_MSG_ID_HOME_POSITION, now) else R.MAV_RESULT_FAILED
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
            if self.core.mode_number != 15 and not (int(p[1]) & 1 and self.set_mode(15)):
                return R.MAV_RESULT_DENIED
            self.navigator.guided_target = (lat, lon)
            return R.MAV_RESULT_ACCEPTED
        if cmd == R.MAV_CMD_DO_CHANGE_SPEED:
            if p[1] > 0:
                self.core.params.set("WP_SPEED", p[1])
                return R.MAV_RESULT_ACCEPTED
            return R.MAV_RESULT_DENIED
        return R.MAV_RESULT_UNSUPPORTED

    def _on_set_position_target_global_int(self, link: _Link, msg, now: int) -> None:
        # GUIDED only, position part only (type_mask bits 0-2 clear), as Rover's GCS_MAVLINK_Rover does.
        if self.core.mode_number != 15 or msg.type_mask & 0b111:
            return
        self.navigator.guided_target = (msg.lat_int / 1e7, msg.lon_int / 1e7)

    def _on_set_mode(self, link: _Link, msg, now: int) -> None:
        # SET_MODE has no ACK of its own; ArduPilot answers with a COMMAND_ACK for MAV_CMD_DO_SET_MODE.
        ok = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) and self.set_mode(int(msg.custom_mode))
        self._ack(link, msg, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_FAILED)

    def _prearm_failure(self) -> str:
        if self.core.params.int("SIM_GPS_DISABLE", 0) or not self.sensors.has_3d_fix():
            return "GPS 1: Bad fix"
        if not self.radio.has_signal():
            return "RC not found"
        return ""

    def _set_current(self, seq: int) -> bool:
        if not self.mission_protocol.set_current(seq):
            return False
        for link in self.core.links:
            self.streams.send(link, mavlink.MAVLINK_MSG_ID_MISSION_CURRENT, self.core.clock())
        return True

    def _on_mission_set_current(self, link: _Link, msg, now: int) -> None:
        self._set_current(msg.seq)

    # ------------------------------------------------------------------ home

    def _set_home_here(self) -> None:
        core = self.core
        est = self.sensors.estimate_enu(core.clock())
        if est is None:
            return
        lat, lon = core.frame.to_geodetic(*est)
        self._set_home(lat, lon, core.origin_alt_m)

    def _set_home(self, lat: float, lon: float, alt: float) -> None:
        self.core.home = (lat, lon, alt)
        self.mission_protocol.home_moved()
        for link in self.core.links:
            self.streams.send(link, mavlink.MAVLINK_MSG_ID_HOME_POSITION, self.core.clock())
