"""SimAutopilot, telemetry streams: per-link rates (SET_MESSAGE_INTERVAL, REQUEST_MESSAGE, REQUEST_DATA_STREAM) and the messages they publish.

Owns each link's message intervals and next due times, and the table of senders (message id -> the
function that encodes it from the parts' state). Reads, never changes, the other parts: the core (armed,
mode, HOME, clock), the sensors, RC and failsafe, the control outputs and battery, the missions, and the
pre-arm check it is given.
"""
import math
from typing import Callable, Dict

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl.autopilot.base import (
    _NAV_MODES,
    _PILOT_MODES,
    _SENSORS,
    DATA_STREAMS,
    DEFAULT_RATES_HZ,
    Core,
    Sender,
    _Link,
    _msg_id,
)
from sitl.autopilot.missions import Missions
from sitl.autopilot.navigation import Control
from sitl.autopilot.rc_failsafe import RcFailsafe
from sitl.autopilot.sensors import Sensors


class _Schedule:
    """One link's streams: message id -> interval, and when each is next due."""

    def __init__(self) -> None:
        self.intervals_s: Dict[int, float] = {}
        self.next_due_ns: Dict[int, int] = {}


class Streams:
    """See the module docstring."""

    def __init__(self, core: Core, sensors: Sensors, rc: RcFailsafe, control: Control, missions: Missions,
                 prearm_failure: Callable[[], str]) -> None:
        self._core = core
        self._sensors = sensors
        self._rc = rc
        self._control = control
        self._missions = missions
        self._prearm_failure = prearm_failure
        self._schedules: Dict[_Link, _Schedule] = {}
        self._senders: Dict[int, Sender] = {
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

    def attach(self, link: _Link) -> None:
        """A new link starts with DEFAULT_RATES_HZ, so a client that requests nothing still gets a picture."""
        schedule = _Schedule()
        for msg_name, hz in DEFAULT_RATES_HZ.items():
            schedule.intervals_s[_msg_id(msg_name)] = 1.0 / hz
        self._schedules[link] = schedule

    # ------------------------------------------------------------------ rates

    def set_interval(self, link: _Link, mid: int, interval_us: float, now: int) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL: < 0 stops, 0 the default rate, > 0 that interval; the MAV_RESULT."""
        if mid not in self._senders:
            return mavlink.MAV_RESULT_DENIED  # as ArduPilot 4.7 answers a message it cannot stream (conformance)
        schedule = self._schedules[link]
        if interval_us < 0:
            schedule.intervals_s.pop(mid, None)
        elif interval_us == 0:
            name = mavlink.mavlink_map[mid].msgname if mid in mavlink.mavlink_map else ""
            hz = DEFAULT_RATES_HZ.get(name)
            if hz:
                schedule.intervals_s[mid] = 1.0 / hz
            else:
                schedule.intervals_s.pop(mid, None)
        else:
            schedule.intervals_s[mid] = max(interval_us / 1e6, 0.001)
        schedule.next_due_ns[mid] = now
        return mavlink.MAV_RESULT_ACCEPTED

    def report_interval(self, link: _Link, mid: int) -> None:
        """MAV_CMD_GET_MESSAGE_INTERVAL: MESSAGE_INTERVAL with the interval in us, -1 = not streamed."""
        iv = self._schedules[link].intervals_s.get(mid)
        link.mav.message_interval_send(mid, int(iv * 1e6) if iv else -1)

    def on_request_data_stream(self, link: _Link, msg, now: int) -> None:
        schedule = self._schedules[link]
        groups = list(DATA_STREAMS) if msg.req_stream_id == 0 else [msg.req_stream_id]
        for g in groups:
            for name in DATA_STREAMS.get(g, ()):
                mid = _msg_id(name)
                if msg.start_stop and msg.req_message_rate > 0:
                    schedule.intervals_s[mid] = 1.0 / msg.req_message_rate
                    schedule.next_due_ns[mid] = now
                else:
                    schedule.intervals_s.pop(mid, None)

    # ------------------------------------------------------------------ sending

    def send(self, link: _Link, mid: int, now: int) -> bool:
        """Send message ``mid`` now (REQUEST_MESSAGE and the like); False when it cannot be sent."""
        sender = self._senders.get(mid)
        return bool(sender and sender(link, now))

    def publish(self, now: int) -> None:
        """Every message that is due on every link (once per step)."""
        senders = self._senders
        for link in self._core.links:
            schedule = self._schedules[link]
            for mid, interval in list(schedule.intervals_s.items()):
                due = schedule.next_due_ns.get(mid, now)
                if now >= due:
                    sender = senders.get(mid)
                    if sender is not None:
                        sender(link, now)
                    # Schedule from the due time (no drift), but never in a burst after a stall.
                    nxt = due + int(interval * 1e9)
                    schedule.next_due_ns[mid] = nxt if nxt > now else now + int(interval * 1e9)

    # ------------------------------------------------------------------ the messages

    def _base_mode(self) -> int:
        R = mavlink
        mode_number = self._core.mode_number
        bm = R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if mode_number in _PILOT_MODES:
            bm |= R.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if mode_number in (3, 4, 5):
            bm |= R.MAV_MODE_FLAG_STABILIZE_ENABLED
        if mode_number in _NAV_MODES:
            bm |= R.MAV_MODE_FLAG_GUIDED_ENABLED | R.MAV_MODE_FLAG_STABILIZE_ENABLED | R.MAV_MODE_FLAG_AUTO_ENABLED
        if self._core.armed:
            bm |= R.MAV_MODE_FLAG_SAFETY_ARMED
        return bm

    def _send_heartbeat(self, link: _Link, now: int) -> bool:
        R = mavlink
        core = self._core
        status = R.MAV_STATE_CRITICAL if self._rc.failsafe else R.MAV_STATE_ACTIVE if core.armed else R.MAV_STATE_STANDBY
        link.mav.heartbeat_send(R.MAV_TYPE_GROUND_ROVER, R.MAV_AUTOPILOT_ARDUPILOTMEGA, self._base_mode(),
                                core.mode_number, status)
        return True

    def _send_sys_status(self, link: _Link, now: int) -> bool:
        # GEOFENCE is healthy while the fence is not breached, present or not (GCS::update_sensor_status_flags);
        # without the bit MAVProxy announces "fence breach".
        health = _SENSORS | mavlink.MAV_SYS_STATUS_GEOFENCE
        if not self._sensors.has_3d_fix():
            health &= ~mavlink.MAV_SYS_STATUS_SENSOR_GPS
        if not self._rc.transmitter.connected:
            health &= ~mavlink.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
        if self._prearm_failure():
            health &= ~mavlink.MAV_SYS_STATUS_PREARM_CHECK
        volt, amps, pct = self._control.battery()
        link.mav.sys_status_send(_SENSORS, _SENSORS, health, 100, int(volt * 1000), int(amps * 100), int(pct),
                                 0, 0, 0, 0, 0, 0)
        return True

    def _send_battery_status(self, link: _Link, now: int) -> bool:
        volt, amps, pct = self._control.battery()
        cells = [int(volt * 250)] * 4 + [65535] * 6
        link.mav.battery_status_send(0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767,
                                     cells, int(amps * 100), int(self._control.battery_used_mah), -1, int(pct))
        return True

    def _send_system_time(self, link: _Link, now: int) -> bool:
        unix_us = int(self._core.unix_time_s(now) * 1e6)
        link.mav.system_time_send(unix_us, self._core.time_boot_ms(now))
        return True

    def _send_gps_raw_int(self, link: _Link, now: int) -> bool:
        core = self._core
        g = self._sensors.gps
        if g is None or g.fix_type < 2:
            link.mav.gps_raw_int_send(int((now - core.boot_ns) // 1000), 1 if g is None else g.fix_type, 0, 0, 0,
                                      65535, 65535, 0, 65535, 0)
            return True
        lat, lon = core.frame.to_geodetic(g.east_m, g.north_m)
        speed = math.hypot(g.vel_east_mps, g.vel_north_mps)
        cog = (math.degrees(math.atan2(g.vel_east_mps, g.vel_north_mps)) % 360.0) if speed > 0.05 else 0.0
        hdop = core.params.get("SIM_GPS_HDOP", 1.2)
        link.mav.gps_raw_int_send(int((g.t_ns - core.boot_ns) // 1000), g.fix_type, int(round(lat * 1e7)),
                                  int(round(lon * 1e7)), int(core.origin_alt_m * 1000), int(hdop * 100),
                                  int(hdop * 150), int(round(speed * 100)), int(round(cog * 100)) % 36000,
                                  g.satellites)
        return True

    def _send_global_position_int(self, link: _Link, now: int) -> bool:
        core = self._core
        est = self._sensors.estimate_enu(now)
        s = core.vehicle.state
        if est is None:
            link.mav.global_position_int_send(core.time_boot_ms(now), 0, 0, 0, 0, 0, 0, 0, 65535)
            return True
        lat, lon = core.frame.to_geodetic(*est)
        ve, vn = s.velocity_enu_mps
        rel = 0 if core.home is None else int((core.origin_alt_m - core.home[2]) * 1000)
        link.mav.global_position_int_send(core.time_boot_ms(now), int(round(lat * 1e7)), int(round(lon * 1e7)),
                                          int(core.origin_alt_m * 1000), rel, int(round(vn * 100)),
                                          int(round(ve * 100)), 0, int(round(s.heading_deg * 100)) % 36000)
        return True

    def _send_local_position_ned(self, link: _Link, now: int) -> bool:
        est = self._sensors.estimate_enu(now)
        if est is None:
            return False
        ve, vn = self._core.vehicle.state.velocity_enu_mps
        link.mav.local_position_ned_send(self._core.time_boot_ms(now), est[1], est[0], 0.0, vn, ve, 0.0)
        return True

    def _send_attitude(self, link: _Link, now: int) -> bool:
        s = self._core.vehicle.state
        yaw_ned = math.radians(s.heading_deg)
        if yaw_ned > math.pi:
            yaw_ned -= 2 * math.pi
        link.mav.attitude_send(self._core.time_boot_ms(now), 0.0, 0.0, yaw_ned, 0.0, 0.0, -s.yaw_rate_rad_s)
        return True

    def _send_vfr_hud(self, link: _Link, now: int) -> bool:
        s = self._core.vehicle.state
        link.mav.vfr_hud_send(abs(s.speed_mps), abs(s.speed_mps), int(round(s.heading_deg)) % 360,
                              int(round(abs(self._control.throttle_out) * 100)), self._core.origin_alt_m, 0.0)
        return True

    def _send_rc_channels(self, link: _Link, now: int) -> bool:
        ch = [p if p else 0 for p in self._rc.rc_in] + [0, 0]
        link.mav.rc_channels_send(self._core.time_boot_ms(now), 16 if self._rc.has_signal() else 0, *ch[:18], 255)
        return True

    def _send_servo_output_raw(self, link: _Link, now: int) -> bool:
        # uint16 on the wire: a SERVOn_MIN/TRIM/MAX set out of its 800-2200 range by a ground station would
        # otherwise be unpackable and stop the simulator (ArduPilot's outputs are uint16 too).
        link.mav.servo_output_raw_send(int((now - self._core.boot_ns) // 1000) & 0xFFFFFFFF, 0,
                                       *(min(max(int(p), 0), 0xFFFF) for p in self._control.servo_pwm[:16]))
        return True

    def _send_mission_current(self, link: _Link, now: int) -> bool:
        R = mavlink
        missions = self._missions
        auto = self._core.mode_number == 10
        if not missions.nav_items():
            state = R.MISSION_STATE_NO_MISSION
        elif missions.complete:
            state = R.MISSION_STATE_COMPLETE
        elif auto:
            state = R.MISSION_STATE_ACTIVE
        elif missions.current > 1:
            state = R.MISSION_STATE_PAUSED
        else:
            state = R.MISSION_STATE_NOT_STARTED
        link.mav.mission_current_send(missions.current, missions.total(), state, 1 if auto else 0)
        return True

    def _send_home_position(self, link: _Link, now: int) -> bool:
        home = self._core.home
        if home is None:
            return False
        lat, lon, alt = home
        e, n = self._core.frame.to_enu(lat, lon)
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
        uid = 0x5349544C00000000 | self._core.sysid  # "SITL" + sysid
        link.mav.autopilot_version_send(caps, sw, 0, 0, 0, b"sitl\x00\x00\x00\x00", [0] * 8, [0] * 8, 0x1209, 0x5741,
                                        uid)
        return True
