"""Contract types owned by the bridge: what the autopilot tells us, and what we tell it.

Frozen dataclasses, SI units in field names, timestamps from ``time.monotonic_ns()``.
Every default is the safe state: link not alive, not armed, no fix, controls neutral and not engaged.
Scaled MAVLink integers (degE7, cm/s, cdeg) are converted before they reach these types.
"""
import math
from dataclasses import dataclass
from typing import Optional, Tuple

from firmware_bridge.rc import plausible_pwm

NAN = float("nan")


def age_s(stamp_ns: int, now_ns: int) -> float:
    """Seconds since ``stamp_ns``; infinite for a value never received (stamp 0)."""
    if stamp_ns <= 0:
        return math.inf
    return max(0.0, (now_ns - stamp_ns) / 1e9)


@dataclass(frozen=True)
class Telemetry:
    """Newest autopilot state. Each group carries the monotonic time it arrived (0 = never)."""

    t_mono_ns: int = 0  # when this snapshot was assembled
    link_alive: bool = False
    heartbeat_t_ns: int = 0
    autopilot: str = ""  # "ArduPilot", "PX4", ...
    vehicle_type: str = ""  # "GROUND_ROVER", ...
    system_id: int = 0
    armed: bool = False
    mode: str = ""  # mode name, e.g. "MANUAL", "HOLD", "AUTO"
    # GPS_RAW_INT
    fix_type: int = 0  # GPS_FIX_TYPE: 0/1 no fix, 2 = 2D, 3 = 3D, 4+ = DGPS/RTK
    satellites: int = 0
    gps_t_ns: int = 0
    # GLOBAL_POSITION_INT
    lat_deg: float = NAN
    lon_deg: float = NAN
    alt_m: float = NAN
    position_t_ns: int = 0
    # speed and direction (VFR_HUD / GPS course over ground)
    ground_speed_mps: float = 0.0
    course_deg: float = NAN  # course over ground, 0 = north, clockwise
    heading_deg: float = NAN  # vehicle yaw, 0 = north, clockwise
    velocity_t_ns: int = 0
    # RC_CHANNELS: PWM per input channel, index 0 = channel 1
    rc_channels_pwm: Tuple[int, ...] = ()
    rc_t_ns: int = 0
    # SYS_STATUS / BATTERY_STATUS
    battery_voltage_v: float = NAN
    battery_remaining_pct: float = NAN
    battery_t_ns: int = 0
    # SERVO_OUTPUT_RAW (port 0): PWM per servo output, index 0 = output 1 (0 = output off), and the steering
    # and throttle outputs read back as the companion's values (firmware_bridge/echo.py ``echo_value``, through
    # SERVOn_MIN/TRIM/MAX read at connect): NaN when unknown (no calibration read, output off or not ours).
    servo_outputs_pwm: Tuple[int, ...] = ()
    servo_t_ns: int = 0
    steer_echo: float = NAN
    throttle_echo: float = NAN

    @property
    def has_fix(self) -> bool:
        return self.fix_type >= 3 and math.isfinite(self.lat_deg) and math.isfinite(self.lon_deg)

    def rc_pwm(self, channel: int) -> Optional[int]:
        """PWM of RC input ``channel`` (1-based), or None when not received, not present or a value no
        receiver reports (firmware_bridge/rc.py)."""
        if 1 <= channel <= len(self.rc_channels_pwm):
            pwm = self.rc_channels_pwm[channel - 1]
            return pwm if plausible_pwm(pwm) else None
        return None


@dataclass(frozen=True)
class Controls:
    """What the companion asks of the truck. steer in [-1, 1], +1 = full right; throttle in [-1, 1],
    negative = ESC brake/reverse. ``engaged=False`` means: release the channels to the human's radio."""

    steer: float = 0.0
    throttle: float = 0.0
    engaged: bool = False
    t_mono_ns: int = 0


NEUTRAL = Controls()


@dataclass(frozen=True)
class MissionItem:
    """One mission item as stored on the autopilot, in degrees and metres (MAV_FRAME_GLOBAL*)."""

    seq: int
    command: int  # MAV_CMD, e.g. 16 = NAV_WAYPOINT
    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0
    frame: int = 3  # MAV_FRAME_GLOBAL_RELATIVE_ALT
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    current: int = 0
    autocontinue: int = 1

    @property
    def is_navigation(self) -> bool:
        # MAV_CMD_NAV_* commands that carry a position a rover drives to: WAYPOINT 16, LOITER_* 17-19,
        # RETURN_TO_LAUNCH 20 has no position, LAND 21, TAKEOFF 22, SPLINE_WAYPOINT 82.
        return self.command in (16, 17, 18, 19, 21, 22, 31, 82)
