"""Typed configuration owned by the bridge (filled from the vehicle TOML by ``inference.config``).

Each field's ``metadata`` may carry ``min``/``max``/``choices`` that the loader enforces, and ``help``.
Defaults are those of the Traxxas Maxx on an ArduPilot Rover Pixhawk (see deploy/vehicles/maxx.toml).
"""
import math
from dataclasses import dataclass, field
from typing import Any, Dict, Optional, Tuple


def spec(default: Any, *, min: Any = None, max: Any = None, choices: Any = None, help: str = "") -> Any:
    """A dataclass field with a range/choices check for the config loader."""
    md: Dict[str, Any] = {"help": help}
    if min is not None:
        md["min"] = min
    if max is not None:
        md["max"] = max
    if choices is not None:
        md["choices"] = tuple(choices)
    if isinstance(default, (list, dict)):
        raise TypeError("use tuples for sequence defaults")
    return field(default=default, metadata=md)


@dataclass(frozen=True)
class LinkConfig:
    # pymavlink spelling: /dev/ttyTHS2 (with baud), udp:HOST:PORT (listen), udpout:, tcp:
    connection: str = spec("/dev/ttyTHS2", help="MAVLink connection string as pymavlink spells it")
    baud: int = spec(921600, min=1200, max=4000000, help="serial baud (TELEM2 SERIAL2_BAUD=921)")
    # 255 is what ground stations use; ArduPilot only accepts RC override from SYSID_MYGCS.
    source_system: int = spec(255, min=1, max=255)
    # 191 = MAV_COMP_ID_ONBOARD_COMPUTER
    source_component: int = spec(191, min=1, max=255)
    heartbeat_timeout_s: float = spec(1.5, min=0.1, max=30.0, help="link is dead after this long without any message from the autopilot")
    connect_timeout_s: float = spec(10.0, min=0.5, max=300.0)
    telemetry_rate_hz: float = spec(10.0, min=0.5, max=50.0)
    control_message: str = spec("rc_override", choices=("rc_override", "manual_control"))
    allowed_modes: Tuple[str, ...] = spec(("MANUAL",), help="modes in which the companion may drive")
    signing_key_file: str = spec("", help="MAVLink 2 signing key (32 raw bytes or a passphrase); empty = off")
    tlog: str = spec("", help="write the whole MAVLink stream to this .tlog; empty = off")


@dataclass(frozen=True)
class ServoChannel:
    channel: int = spec(1, min=1, max=18)
    pwm_min: int = spec(1100, min=800, max=2200)
    pwm_trim: int = spec(1500, min=800, max=2200)
    pwm_max: int = spec(1900, min=800, max=2200)
    # The RC input's direction: must equal the autopilot's RCn_REVERSED (it applies it to the override too).
    reversed: bool = spec(False)
    # The output's direction: must equal the autopilot's SERVOn_REVERSED. True only where the servo or ESC is
    # mounted or wired mirrored and SERVOn_REVERSED=1 makes right on the radio right on the truck (checked on
    # the stand, docs/hardware.md "Calibration"); the actuation echo (firmware_bridge/echo.py) expects it.
    output_reversed: bool = spec(False, help="SERVOn_REVERSED of this output (true where the servo is mounted mirrored)")


@dataclass(frozen=True)
class ChannelConfig:
    steering: ServoChannel = field(default_factory=lambda: ServoChannel(channel=1))
    throttle: ServoChannel = field(default_factory=lambda: ServoChannel(channel=3))
    # The human's "autonomy allowed" switch on the radio; above the threshold = allowed. The range keeps it
    # inside every radio's travel (1000-2000 us at 100 % end points) by SWITCH_MARGIN_FRACTION of it: 800
    # would read a switch at 1000 (off) as on. At connect the link checks it against RCn_MIN/MAX as well.
    autonomy_switch_channel: int = spec(7, min=1, max=18)
    autonomy_switch_threshold_pwm: int = spec(1700, min=1200, max=1800)
    mode_channel: int = spec(8, min=1, max=18, help="ArduPilot MODE_CH")


@dataclass(frozen=True)
class LimitsConfig:
    # A 1/5 truck at 3 m/s covers a camera frame's worth of road every 33 ms; faster is not what it was trained at.
    speed_limit_mps: float = spec(3.0, min=0.0, max=30.0)
    # Fraction of full ESC throttle ever commanded; the Maxx on 4S is violent above ~50%.
    throttle_cap: float = spec(0.5, min=0.0, max=1.0)
    # Full lock to full lock (2.0 units) in 0.5 s: about what the servo can do, so no command outruns it.
    steer_rate_per_s: float = spec(4.0, min=0.1, max=100.0)
    reverse_allowed: bool = spec(False, help="negative throttle becomes brake only when False")
    # A frame older than this many loop periods is stale (ARCHITECTURE: > 3 loop periods).
    stale_frame_periods: float = spec(3.0, min=1.0, max=100.0)
    # Ground speed arrives at 10 Hz from two streams (GLOBAL_POSITION_INT, VFR_HUD): 0.4 s is 4 periods of
    # both lost (30 % loss: ~1e-4 per period); a silent autopilot is neutral 0.4 s + one loop step later.
    telemetry_timeout_s: float = spec(0.4, min=0.05, max=10.0)


# Modes in which the autopilot passes the pilot's (and so the companion's RC override) steering and throttle
# to the outputs: ArduPilot Rover MANUAL/ACRO/STEERING/SIMPLE, PX4 MANUAL/ACRO/STABILIZED. In any other mode
# (HOLD, AUTO, RTL, GUIDED...) the autopilot drives or holds and the overrides would do nothing visible.
PILOT_MODES = ("MANUAL", "ACRO", "STEERING", "SIMPLE", "STABILIZED")
# The autonomy switch's threshold sits at least this fraction of the switch's calibrated travel
# (RCn_MIN..RCn_MAX) away from either end: a switch's positions jitter by ~10 us, a 3-position switch's
# middle is at 50 %, so 20 % keeps "off" (low) and "on" (high) far from the line whichever positions it has.
SWITCH_MARGIN_FRACTION = 0.2


def link_problem(link: LinkConfig) -> Optional[Tuple[str, str]]:
    """(key, what is wrong and the fix) for a link config the bridge must not drive with, or None."""
    if not link.allowed_modes:
        return ("link.allowed_modes", "empty: the companion could never drive; give the modes it may drive in, "
                "e.g. [\"MANUAL\"]")
    for mode in link.allowed_modes:
        if str(mode).upper() not in PILOT_MODES:
            return ("link.allowed_modes", "%r is not a mode in which the autopilot passes RC steering and throttle "
                    "through (one of %s): use [\"MANUAL\"]" % (mode, ", ".join(PILOT_MODES)))
    return None


def switch_threshold_problem(threshold_pwm: int, rc_min: float, rc_max: float, channel: int) -> Optional[str]:
    """What is wrong with an autonomy switch threshold for a switch calibrated to ``rc_min``..``rc_max``
    (the autopilot's RCn_MIN/RCn_MAX), or None: it must lie strictly inside, SWITCH_MARGIN_FRACTION of the
    travel away from both ends."""
    if not (rc_min < rc_max):
        return ("RC%d_MIN %g is not below RC%d_MAX %g: calibrate the radio in the ground station"
                % (channel, rc_min, channel, rc_max))
    margin = SWITCH_MARGIN_FRACTION * (rc_max - rc_min)
    lo, hi = rc_min + margin, rc_max - margin
    if not lo <= threshold_pwm <= hi:
        return ("channels.autonomy_switch_threshold_pwm %d is not well inside the switch's calibrated travel "
                "RC%d_MIN..RC%d_MAX = %g..%g us (it must lie in %d..%d): set it between the switch's off and on "
                "positions (e.g. %d)" % (threshold_pwm, channel, channel, rc_min, rc_max, int(math.ceil(lo)),
                                         int(math.floor(hi)), int(round((rc_min + rc_max) / 2.0 + 0.25 * (rc_max - rc_min)))))
    return None


# A half range (trim to an end point) narrower than this is not a calibration: hobby servos and ESCs span
# ~400 us each side of trim, a deadband is ~5-10 us, and a typo (1500 for 1050) lands here.
MIN_HALF_SPAN_US = 100


def channel_problem(channels: ChannelConfig) -> Optional[Tuple[str, str]]:
    """(key, what is wrong and the fix) for the first calibration the bridge must not drive with, or None.

    The range checks of each field cannot see these: they are relations between fields.
    """
    for name in ("steering", "throttle"):
        ch = getattr(channels, name)
        key = "channels." + name
        if ch.pwm_min >= ch.pwm_max:
            return (key + ".pwm_min", "pwm_min %d is not below pwm_max %d: swapped end points would turn "
                    "forward into reverse; copy RC%d_MIN/RC%d_MAX from the autopilot"
                    % (ch.pwm_min, ch.pwm_max, ch.channel, ch.channel))
        if not ch.pwm_min < ch.pwm_trim < ch.pwm_max:
            return (key + ".pwm_trim", "pwm_trim %d is outside pwm_min..pwm_max (%d..%d): copy RC%d_TRIM from "
                    "the autopilot" % (ch.pwm_trim, ch.pwm_min, ch.pwm_max, ch.channel))
        if min(ch.pwm_trim - ch.pwm_min, ch.pwm_max - ch.pwm_trim) < MIN_HALF_SPAN_US:
            return (key + ".pwm_trim", "pwm_trim %d is within %d us of an end point (%d..%d): not a calibration; "
                    "copy RC%d_MIN/TRIM/MAX from the autopilot"
                    % (ch.pwm_trim, MIN_HALF_SPAN_US, ch.pwm_min, ch.pwm_max, ch.channel))
    st, th = channels.steering.channel, channels.throttle.channel
    if st == th:
        return ("channels.throttle.channel", "steering and throttle are both on channel %d: give each its own "
                "RC input (RCMAP_ROLL / RCMAP_THROTTLE)" % st)
    sw = channels.autonomy_switch_channel
    if sw in (st, th):
        return ("channels.autonomy_switch_channel", "channel %d is also the %s channel the companion overrides: "
                "the switch must be a radio channel nobody overrides (e.g. 7)" % (sw, "steering" if sw == st else "throttle"))
    mode = channels.mode_channel
    if mode in (st, th):
        return ("channels.mode_channel", "channel %d is also the %s channel the companion overrides: its "
                "override would change the flight mode; set MODE_CH's channel (e.g. 8)"
                % (mode, "steering" if mode == st else "throttle"))
    if mode == sw:
        return ("channels.autonomy_switch_channel", "channel %d is also the mode channel: one switch cannot both "
                "pick the mode and allow autonomy; put the autonomy switch on its own channel" % sw)
    return None
