"""SimAutopilot, Telemetry streams: per-link rates (SET_MESSAGE_INTERVAL, REQUEST_MESSAGE, REQUEST_DATA_STREAM) and the messages they publish.

A mixin of ``SimAutopilot`` (sitl/autopilot/core.py): its methods use the state that ``SimAutopilot.__init__`` sets up.
"""
import math
from typing import Callable, Dict, Optional, Tuple

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl.autopilot.base import (
    _NAV_MODES,
    _PILOT_MODES,
    _SENSORS,
    DATA_STREAMS,
    DEFAULT_RATES_HZ,
    _Link,
    _msg_id,
)


class StreamsSide:
    """See the module docstring."""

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
        # GEOFENCE is healthy while the fence is not breached, present or not (GCS::update_sensor_status_flags);
        # without the bit MAVProxy announces "fence breach".
        health = _SENSORS | mavlink.MAV_SYS_STATUS_GEOFENCE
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
