"""Telemetry decoding: autopilot MAVLink messages -> the newest state -> frozen ``Telemetry`` snapshots.

``TelemetryDecoder`` holds one typed, ``__slots__`` field per value (a misspelt name raises instead of
silently reading a default). Scaled MAVLink integers (degE7, cm/s, cdeg, mV) are converted here, and
values no sensor reports (firmware_bridge/plausible.py) are dropped and named to ``on_implausible(what,
now_ns)`` (the link counts them in ``LinkStats.implausible_values``). Not thread-safe: ``VehicleLink``
calls it under its own lock.
"""
import math
from typing import Callable, Optional, Tuple

from firmware_bridge import mavlink_helpers as mh
from firmware_bridge.echo import OutputCalibration
from firmware_bridge.plausible import position_ok, speed_ok
from firmware_bridge.types import Telemetry

# Below this ground speed the velocity vector's direction is GPS noise (u-blox M8 speed accuracy ~0.05 m/s rms,
# so 0.3 m/s is 6 sigma).
COURSE_MIN_SPEED_MPS = 0.3
# RC_CHANNELS carries at most 18 channels.
RC_MAX_CHANNELS = 18
# SERVO_OUTPUT_RAW carries servo1..servo16 (9-16 in MAVLink 2 extensions; 0 where absent).
SERVO_MAX_OUTPUTS = 16


class TelemetryDecoder:
    """Newest decoded autopilot state; each group with the monotonic time it arrived (0 = never)."""

    __slots__ = (
        "rx_t_ns", "heartbeat_t_ns", "armed", "mode",
        "fix_type", "satellites", "gps_t_ns", "gps_course_deg",
        "lat_deg", "lon_deg", "alt_m", "position_t_ns", "has_position",
        "ground_speed_mps", "course_deg", "heading_deg", "velocity_t_ns",
        "rc_channels_pwm", "rc_t_ns",
        "battery_voltage_v", "battery_remaining_pct", "battery_t_ns", "_implausible",
        "servo_outputs_pwm", "servo_t_ns", "steer_echo", "throttle_echo", "echo_calibration",
    )

    def __init__(self, on_implausible: Callable[[str, int], None] = lambda what, now: None) -> None:
        self._implausible = on_implausible
        self.rx_t_ns = 0  # any message from the autopilot (liveness)
        self.heartbeat_t_ns = 0
        self.armed = False
        self.mode = ""
        self.fix_type = 0
        self.satellites = 0
        self.gps_t_ns = 0
        self.gps_course_deg = math.nan  # GPS_RAW_INT cog: the course below COURSE_MIN_SPEED_MPS
        self.lat_deg = math.nan
        self.lon_deg = math.nan
        self.alt_m = math.nan
        self.position_t_ns = 0
        self.has_position = False  # a GLOBAL_POSITION_INT position arrived (then it is the speed's primary source)
        self.ground_speed_mps = 0.0
        self.course_deg = math.nan
        self.heading_deg = math.nan
        self.velocity_t_ns = 0
        self.rc_channels_pwm: Tuple[int, ...] = ()
        self.rc_t_ns = 0
        self.battery_voltage_v = math.nan
        self.battery_remaining_pct = math.nan
        self.battery_t_ns = 0
        self.servo_outputs_pwm: Tuple[int, ...] = ()
        self.servo_t_ns = 0
        self.steer_echo = math.nan
        self.throttle_echo = math.nan
        # (steering, throttle) output calibration, set by the link once it has read it; None = echo unknown
        self.echo_calibration: Optional[Tuple[OutputCalibration, OutputCalibration]] = None

    def on_heartbeat(self, armed: bool, mode: str, now: int) -> None:
        self.heartbeat_t_ns = now
        self.armed = armed
        self.mode = mode

    def on_gps_raw_int(self, msg, now: int) -> None:
        vel_mps = math.nan if msg.vel == mh.UINT16_MAX else msg.vel / 100.0
        if msg.fix_type >= 2 and not position_ok(mh.deg_e7(msg.lat), mh.deg_e7(msg.lon)):
            self._implausible("GPS fix position", now)
            return
        if math.isfinite(vel_mps) and not speed_ok(vel_mps):
            self._implausible("GPS speed", now)
            return
        self.fix_type = int(msg.fix_type)
        self.satellites = int(msg.satellites_visible)
        self.gps_t_ns = now
        cog = mh.cdeg_or_nan(msg.cog)
        if math.isfinite(cog):
            self.gps_course_deg = cog

    def on_global_position_int(self, msg, now: int) -> None:
        if msg.lat == 0 and msg.lon == 0 and msg.vx == 0 and msg.vy == 0:
            return  # ArduPilot's "no position estimate yet" (before the first fix): VFR_HUD has the speed
        lat, lon = mh.deg_e7(msg.lat), mh.deg_e7(msg.lon)
        if position_ok(lat, lon):
            self.lat_deg, self.lon_deg, self.alt_m = lat, lon, msg.alt / 1000.0
            self.position_t_ns = now
            self.has_position = True
        else:
            self._implausible("position", now)
        vn, ve = msg.vx / 100.0, msg.vy / 100.0  # cm/s NED -> m/s
        speed = math.hypot(vn, ve)
        if not speed_ok(speed):
            self._implausible("ground speed", now)
            return
        self.ground_speed_mps = speed
        self.velocity_t_ns = now
        self.heading_deg = mh.cdeg_or_nan(msg.hdg)
        if speed >= COURSE_MIN_SPEED_MPS:
            self.course_deg = math.degrees(math.atan2(ve, vn)) % 360.0
        else:
            self.course_deg = self.gps_course_deg

    def on_vfr_hud(self, msg, now: int) -> None:
        speed = float(msg.groundspeed)
        if not speed_ok(speed):
            self._implausible("VFR_HUD ground speed", now)
            return
        self.ground_speed_mps = speed
        self.velocity_t_ns = now
        if not self.has_position:  # GLOBAL_POSITION_INT is the primary source of the heading when present
            self.heading_deg = float(msg.heading)
        # Otherwise this is the same EKF ground speed as GLOBAL_POSITION_INT's vx/vy, from a second 10 Hz
        # stream: the speed (and the drive loop's stale-telemetry check) stays fresh when one of the two is lost.

    def on_rc_channels(self, msg, now: int) -> Tuple[int, ...]:
        """Stores and returns the channels (the autonomy switch filter reads them too)."""
        count = msg.chancount if 0 < msg.chancount <= RC_MAX_CHANNELS else RC_MAX_CHANNELS
        chans = tuple(int(getattr(msg, f"chan{i}_raw")) for i in range(1, count + 1))
        self.rc_channels_pwm = chans
        self.rc_t_ns = now
        return chans

    def on_servo_output_raw(self, msg, now: int) -> None:
        if int(getattr(msg, "port", 0)) != 0:
            return  # ArduPilot sends outputs 1-16 on port 0; another port numbers its outputs from 1 again
        outs = tuple(int(getattr(msg, "servo%d_raw" % i, 0) or 0) for i in range(1, SERVO_MAX_OUTPUTS + 1))
        self.servo_outputs_pwm = outs
        self.servo_t_ns = now
        cal = self.echo_calibration
        if cal is None:
            self.steer_echo = self.throttle_echo = math.nan
        else:
            self.steer_echo, self.throttle_echo = cal[0].value(outs), cal[1].value(outs)

    def on_sys_status(self, msg, now: int) -> None:
        self.battery_voltage_v = math.nan if msg.voltage_battery == mh.UINT16_MAX else msg.voltage_battery / 1000.0
        self.battery_remaining_pct = math.nan if msg.battery_remaining < 0 else float(msg.battery_remaining)
        self.battery_t_ns = now

    def snapshot(self, now: int, link_alive: bool, autopilot: str, vehicle_type: str, system_id: int) -> Telemetry:
        return Telemetry(
            t_mono_ns=now,
            link_alive=link_alive,
            heartbeat_t_ns=self.heartbeat_t_ns,
            autopilot=autopilot,
            vehicle_type=vehicle_type,
            system_id=system_id,
            armed=self.armed,
            mode=self.mode,
            fix_type=self.fix_type,
            satellites=self.satellites,
            gps_t_ns=self.gps_t_ns,
            lat_deg=self.lat_deg,
            lon_deg=self.lon_deg,
            alt_m=self.alt_m,
            position_t_ns=self.position_t_ns,
            ground_speed_mps=self.ground_speed_mps,
            course_deg=self.course_deg,
            heading_deg=self.heading_deg,
            velocity_t_ns=self.velocity_t_ns,
            rc_channels_pwm=self.rc_channels_pwm,
            rc_t_ns=self.rc_t_ns,
            battery_voltage_v=self.battery_voltage_v,
            battery_remaining_pct=self.battery_remaining_pct,
            battery_t_ns=self.battery_t_ns,
            servo_outputs_pwm=self.servo_outputs_pwm,
            servo_t_ns=self.servo_t_ns,
            steer_echo=self.steer_echo,
            throttle_echo=self.throttle_echo,
        )
