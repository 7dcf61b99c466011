"""Definitions the SimAutopilot parts share: mode tables, protocol constants, stream defaults, the
simulated RC transmitter, the clock, one MAVLink port (``_Link``) and ``Core``, the state that every part
reads (clock, parameters, links, vehicle, frame, armed, mode, home) with the STATUSTEXT every part may send."""
import logging
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable, Deque, Dict, Hashable, List, Optional, Set, Tuple, TypeVar

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from firmware_bridge.errors import UserError
from firmware_bridge.mavlink_helpers import ROVER_MODES
from firmware_bridge.signing import load_key
from inference.geodesy import LocalFrame
from sitl.params import ParamStore
from sitl.vehicle import BicycleModel

log = logging.getLogger("sitl.autopilot")

Clock = Callable[[], int]
T = TypeVar("T")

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
# What ArduPilot Rover drives to in AUTO (Rover/mode_auto.cpp ModeAuto::start_command): WAYPOINT and the
# LOITERs. TAKEOFF, LAND, SPLINE_WAYPOINT, ... it skips (planners write TAKEOFF and LAND at 0,0).
_NAV_WITH_POSITION = (16, 17, 18, 19)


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


class _Link:
    """One MAVLink port: its transport and codec, what it received, and the systems heard on it. What a
    part keeps per link (stream rates, the parameter queue, mission uploads) the part owns, keyed by link."""

    def __init__(self, transport, sysid: int, compid: int, name: str) -> None:
        self.transport = transport
        self.name = name
        self.mav = mavlink.MAVLink(_Writer(transport), srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.rx_messages = 0
        self.rx_rejected = 0
        self.seen_sysids: Set[int] = set()


# A message handler (link it came on, the decoded message, now in ns) and a stream sender (link, now) ->
# whether it sent (False: nothing to send yet, e.g. HOME_POSITION before home is set).
Handler = Callable[[_Link, Any, int], None]
Sender = Callable[[_Link, int], bool]


def _msg_id(name: str) -> int:
    return getattr(mavlink, "MAVLINK_MSG_ID_" + name)


class Core:
    """What the parts of the autopilot share: the clock and boot time, the parameters, the links, the
    vehicle and its ENU frame, armed and mode, HOME, and STATUSTEXT to every link. Each part owns the rest
    of its state; the one who changes armed, mode and home is ``SimAutopilot`` (arming, mode changes, HOME)."""

    def __init__(self, vehicle: BicycleModel, frame: LocalFrame, origin_alt_m: float, params: ParamStore,
                 clock: Clock, boot_ns: int, unix_at_boot_s: float) -> None:
        self.vehicle = vehicle
        self.frame = frame
        self.origin_alt_m = origin_alt_m
        self.params = params
        self.clock = clock
        self.boot_ns = boot_ns
        self.unix_at_boot_s = unix_at_boot_s
        self.sysid = params.int("SYSID_THISMAV", 1)
        self.compid = 1  # MAV_COMP_ID_AUTOPILOT1
        self.links: List[_Link] = []
        self.statustexts: Deque[Tuple[int, str]] = deque(maxlen=100)
        self.armed = False
        self.mode_number = params.int("INITIAL_MODE", 0)
        if self.mode_number not in MODES:
            self.mode_number = 0
        self.home: Optional[Tuple[float, float, float]] = None  # lat, lon, alt

    @property
    def mode(self) -> str:
        return MODES.get(self.mode_number, str(self.mode_number))

    def unix_time_s(self, now: int) -> float:
        return self.unix_at_boot_s + (now - self.boot_ns) / 1e9

    def time_boot_ms(self, now: int) -> int:
        return max(0, (now - self.boot_ns) // 1_000_000) & 0xFFFFFFFF

    def statustext(self, text: str, severity: int = 6) -> None:
        """STATUSTEXT to every link (50 characters, as the message holds)."""
        self.statustexts.append((severity, text))
        log.info("STATUSTEXT %d: %s", severity, text)
        for link in self.links:
            link.mav.statustext_send(severity, text.encode("ascii", "replace")[:50])


class DerivedParams:
    """Values derived from parameters, recomputed only after a parameter changed (the 100 Hz loop would
    otherwise format and look up dozens of names every step)."""

    def __init__(self, params: ParamStore) -> None:
        self._params = params
        self._values: Dict[Hashable, Any] = {}
        self._version = -1

    def get(self, key: Hashable, make: Callable[[], T]) -> T:
        if self._version != self._params.version:
            self._values.clear()
            self._version = self._params.version
        if key not in self._values:
            self._values[key] = make()
        return self._values[key]
