"""The parameter and ground-station parts of a ``VehicleLink``.

- ``Parameters``: autopilot parameters (PARAM_REQUEST_READ with retries, what PARAM_VALUE answered) and the
  handshake's checks on them (SYSID_MYGCS, the radio calibration the safety rests on).
- ``EchoCalibrationReader``: the outputs' calibration for the actuation echo (firmware_bridge/echo.py), read
  without blocking and published to the telemetry decoder.
- ``GcsMessages``: what the companion tells a ground station (NAMED_VALUE_*, STATUSTEXT).

Each is given the link's ``LinkCore`` (send, wait, lock, the autopilot's identity); the link calls their
``on_*``/``tick`` methods with the core's lock held.
"""
import logging
import math
from typing import Any, Dict, Optional, Sequence, Tuple

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from firmware_bridge import mavlink_helpers as mh
from firmware_bridge.config import ChannelConfig, switch_threshold_problem
from firmware_bridge.echo import STEERING, THROTTLE, calibration_param_names, output_calibration
from firmware_bridge.errors import UserError
from firmware_bridge.link_core import LinkCore
from firmware_bridge.telemetry import TelemetryDecoder

log = logging.getLogger("firmware_bridge.link")

# Per-attempt wait for a PARAM_VALUE; same reasoning as the command ACK (firmware_bridge/commands.py).
PARAM_TIMEOUT_S = 0.5
PARAM_ATTEMPTS = 3
MAVLINK_STATUSTEXT_LEN = 50
# The outputs' calibration for the actuation echo is asked for without waiting (connect does not block on
# it): again every second until answered, at most this many times (3 lost requests in a row at 30 % loss:
# 3 %; then the echo stays unknown and drive's echo monitor judges nothing).
ECHO_CALIBRATION_ATTEMPTS = 3
# Sent every drive step (FramePacker: same bytes as pymavlink, a fifth of the time).
_NAMED_FLOAT = mh.FramePacker(mavlink2.MAVLink_named_value_float_message)


def _name10(name: str) -> bytes:
    raw = name.encode("ascii")
    if not raw or len(raw) > 10:
        raise ValueError(f"NAMED_VALUE name must be 1-10 ASCII characters, got {name!r}")
    return raw


class Parameters:
    """The autopilot's parameters as answered, each with the time it arrived (see the module docstring)."""

    def __init__(self, core: LinkCore, channels: ChannelConfig) -> None:
        self._core = core
        self._channels = channels
        self._values: Dict[str, Tuple[float, int]] = {}  # name -> (value, monotonic ns it arrived)

    def read(self, name: str, timeout_s: float) -> Optional[float]:
        """See ``VehicleLink.read_param``."""
        self._core.require_target()
        return self._read_first((name,), timeout_s)[1]

    def request(self, names: Sequence[str]) -> None:
        """PARAM_REQUEST_READ for each of ``names``, without waiting."""
        ts, tc = self._core.require_target()
        for pid in names:
            self._core.send(mavlink2.MAVLink_param_request_read_message(ts, tc, pid.encode("ascii"), -1))

    def answered(self, names: Sequence[str], since_ns: int) -> Dict[str, float]:
        """Those of ``names`` the autopilot answered for at or after ``since_ns``, with their values."""
        with self._core.lock:
            return {p: self._values[p][0] for p in names if p in self._values and self._values[p][1] >= since_ns}

    def _read_first(self, names: Tuple[str, ...], timeout_s: float) -> Tuple[str, Optional[float]]:
        """(name, value) of the first of ``names`` the autopilot answers for, or ("", None)."""
        since = self._core.clock()

        def first() -> Optional[str]:
            got = self.answered(names, since)
            return next((p for p in names if p in got), None)

        per_try = timeout_s / PARAM_ATTEMPTS
        for _ in range(PARAM_ATTEMPTS):
            self.request(names)
            if self._core.wait(lambda: first() is not None, per_try):
                pname = first()
                if pname is not None:
                    with self._core.lock:
                        return pname, self._values[pname][0]
        return "", None

    def read_set(self, names: Tuple[str, ...], timeout_s: float) -> Dict[str, float]:
        """Every one of ``names`` the autopilot answers for within ``timeout_s`` (asked together, retried)."""
        since = self._core.clock()
        per_try = timeout_s / PARAM_ATTEMPTS
        for _ in range(PARAM_ATTEMPTS):
            got = self.answered(names, since)
            self.request([p for p in names if p not in got])
            if self._core.wait(lambda: len(self.answered(names, since)) == len(names), per_try):
                break
        return self.answered(names, since)

    def on_param_value(self, msg: Any, now: int) -> bool:
        """PARAM_VALUE: stored, unless its value is not finite (counted as implausible). Returns whether stored."""
        pid = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode("ascii", "replace")
        if not math.isfinite(msg.param_value):
            self._core.implausible("parameter value", now)
            return False
        self._values[pid.rstrip("\x00")] = (float(msg.param_value), now)
        return True

    # ------------------------------------------------------------------ the handshake's checks

    def check_gcs_sysid(self, name: str, peer_signs: bool) -> None:
        """SYSID_MYGCS (MAV_GCS_SYSID) must be the companion's system id, or ArduPilot drops its RC overrides.
        ``peer_signs``: the autopilot's heartbeats are signed (then no answer means a missing key)."""
        cfg = self._core.cfg
        # SYSID_MYGCS until ArduPilot 4.6, MAV_GCS_SYSID from 4.7: ask for both, take whichever answers.
        pname, raw = self._read_first(("SYSID_MYGCS", "MAV_GCS_SYSID"), PARAM_TIMEOUT_S * PARAM_ATTEMPTS)
        if raw is None and peer_signs and not cfg.signing_key_file:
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
        if value != cfg.source_system:
            raise UserError(
                f"autopilot {pname}={value} but the companion sends as system {cfg.source_system}: ArduPilot would "
                f"silently drop its RC overrides; set link.source_system = {value} in the vehicle config or "
                f"{pname}={cfg.source_system} on the autopilot"
            )

    def check_channel_params(self, name: str) -> None:
        """The radio calibration the companion's safety rests on, read back from ArduPilot at connect:
        the autonomy switch threshold must lie well inside the switch's RCn_MIN..RCn_MAX (issue 27: a
        threshold of 800 read a switch at 1000 us, off, as on), and the override channels' RCn_REVERSED must
        match the config's ``reversed`` (a mismatch turns forward throttle into reverse). UserError naming
        the parameter and the fix; a parameter the autopilot does not answer for is logged, not guessed."""
        ch = self._channels
        sw, st, th = ch.autonomy_switch_channel, ch.steering, ch.throttle
        names = ("RC%d_MIN" % sw, "RC%d_MAX" % sw, "RC%d_REVERSED" % st.channel, "RC%d_REVERSED" % th.channel)
        got = self.read_set(names, PARAM_TIMEOUT_S * PARAM_ATTEMPTS)
        missing = [n for n in names if n not in got]
        if missing:
            log.warning("autopilot on %s did not answer %s: the autonomy switch threshold and the channels' "
                        "direction are checked against the vehicle config only", name, ", ".join(missing))
        if names[0] in got and names[1] in got:
            problem = switch_threshold_problem(ch.autonomy_switch_threshold_pwm, got[names[0]], got[names[1]], sw)
            if problem is not None:
                raise UserError(f"autopilot on {name}: {problem}")
        for what, sc in (("steering", st), ("throttle", th)):
            pname = "RC%d_REVERSED" % sc.channel
            if pname in got and bool(int(round(got[pname]))) != sc.reversed:
                raise UserError(
                    f"autopilot on {name}: {pname}={int(round(got[pname]))} but channels.{what}.reversed = "
                    f"{str(sc.reversed).lower()}: the companion's {what} would arrive reversed (forward as reverse "
                    f"for the throttle); set channels.{what}.reversed = {str(bool(int(round(got[pname])))).lower()} "
                    "to match the autopilot's radio calibration")


class EchoCalibrationReader:
    """SERVOn_FUNCTION/MIN/TRIM/MAX of the steering and throttle outputs, read without waiting: ``request``
    asks (at connect, and after a reconnect: the autopilot may have rebooted with other values), ``tick``
    asks again for what is missing, ``on_param_value`` completes it and sets ``decoder.echo_calibration``
    (None = echo unknown)."""

    def __init__(self, core: LinkCore, params: Parameters, channels: ChannelConfig,
                 decoder: TelemetryDecoder) -> None:
        self._core = core
        self._params = params
        self._channels = channels
        self._decoder = decoder
        self._names = calibration_param_names(channels.steering.channel) + \
            calibration_param_names(channels.throttle.channel)
        self._pending = False
        self._since_ns = 0
        self._tries = 0
        self._next_ns = 0

    def request(self, now: int) -> None:
        with self._core.lock:
            self._decoder.echo_calibration = None
            self._pending = True
            self._since_ns = now
            self._tries = 0
            self._next_ns = now
        self.tick(now)

    def tick(self, now: int) -> None:
        if not self._pending or now < self._next_ns or self._core.target is None:
            return
        if self._tries >= ECHO_CALIBRATION_ATTEMPTS:
            self._pending = False
            log.warning("autopilot did not answer %s: the actuation echo is not judged (drive --check names it)",
                        ", ".join(self._missing()))
            return
        self._tries += 1
        self._next_ns = now + int(1e9)
        self._params.request(self._missing())

    def _missing(self) -> Tuple[str, ...]:
        got = self._params.answered(self._names, self._since_ns)
        return tuple(n for n in self._names if n not in got)

    def on_param_value(self, now: int) -> None:
        """A parameter arrived: the calibration is complete once every name has answered."""
        if not self._pending or self._missing():
            return
        self._pending = False
        params = self._params.answered(self._names, self._since_ns)
        ch = self._channels
        steer = output_calibration(params, STEERING, ch.steering)
        throttle = output_calibration(params, THROTTLE, ch.throttle)
        if steer is None or throttle is None:
            log.warning("the autopilot's SERVO%d/SERVO%d_FUNCTION are not GroundSteering/Throttle (26/70): the "
                        "actuation echo is not judged (drive --check names it)", ch.steering.channel,
                        ch.throttle.channel)
            return
        self._decoder.echo_calibration = (steer, throttle)
        log.info("actuation echo: SERVO%d %g/%g/%g us, SERVO%d %g/%g/%g us", steer.channel, steer.servo_min,
                 steer.servo_trim, steer.servo_max, throttle.channel, throttle.servo_min, throttle.servo_trim,
                 throttle.servo_max)


class GcsMessages:
    """What the companion tells a ground station: NAMED_VALUE_FLOAT/INT (plotted) and STATUSTEXT."""

    def __init__(self, core: LinkCore) -> None:
        self._core = core

    def send_named_float(self, name: str, value: float) -> None:
        self._core.send_packed(_NAMED_FLOAT, self._core.boot_ms(), _name10(name), float(value))

    def send_named_int(self, name: str, value: int) -> None:
        self._core.send(mavlink2.MAVLink_named_value_int_message(self._core.boot_ms(), _name10(name), int(value)))

    def statustext(self, text: str, severity: int) -> None:
        data = text.encode("utf-8", "replace")
        chunks = [data[i:i + MAVLINK_STATUSTEXT_LEN] for i in range(0, max(1, len(data)), MAVLINK_STATUSTEXT_LEN)]
        if len(chunks) == 1:
            self._core.send(mavlink2.MAVLink_statustext_message(severity, chunks[0]))
            return
        msg_id = (self._core.boot_ms() % 65535) + 1  # non-zero id ties the chunks together
        for seq, chunk in enumerate(chunks):
            self._core.send(mavlink2.MAVLink_statustext_message(severity, chunk, msg_id, seq))
