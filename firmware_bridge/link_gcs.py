"""The ground-station side of ``VehicleLink``: autopilot parameters (PARAM_REQUEST_READ with retries, the
SYSID_MYGCS check of the handshake) and what the companion tells a ground station (NAMED_VALUE_*, STATUSTEXT).

A mixin: its methods use the link's state (``_lock``, ``_send``, ``_params``, ``_wait``, ``cfg``), set up by
``VehicleLink.__init__``.
"""
import logging
import math
from typing import Dict, Optional, Tuple

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from firmware_bridge import mavlink_helpers as mh
from firmware_bridge.config import switch_threshold_problem
from firmware_bridge.echo import STEERING, THROTTLE, calibration_param_names, output_calibration
from firmware_bridge.errors import UserError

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


class GroundStationSide:
    """Parameter and ground-station methods of ``VehicleLink`` (see the module docstring)."""

    def read_param(self, name: str, timeout_s: float = 2.0) -> Optional[float]:
        """Autopilot parameter ``name`` (PARAM_REQUEST_READ, retried), or None when it did not answer
        within ``timeout_s`` (ArduPilot does not answer for a name it does not have)."""
        self._require_target()
        return self._read_params((name,), timeout_s)[1]

    def _read_params(self, names: Tuple[str, ...], timeout_s: float) -> Tuple[str, Optional[float]]:
        """(name, value) of the first of ``names`` the autopilot answers for, or ("", None)."""
        since = self._clock()

        def answered() -> Optional[str]:
            with self._lock:
                return next((p for p in names if p in self._params and self._params[p][1] >= since), None)

        per_try = timeout_s / PARAM_ATTEMPTS
        for _ in range(PARAM_ATTEMPTS):
            for pid in names:
                self._send(mavlink2.MAVLink_param_request_read_message(
                    self._target[0], self._target[1], pid.encode("ascii"), -1))
            if self._wait(lambda: answered() is not None, per_try):
                pname = answered()
                with self._lock:
                    return pname, self._params[pname][0]
        return "", None

    def _check_gcs_sysid(self, name: str) -> None:
        # SYSID_MYGCS until ArduPilot 4.6, MAV_GCS_SYSID from 4.7: ask for both, take whichever answers.
        pname, raw = self._read_params(("SYSID_MYGCS", "MAV_GCS_SYSID"), PARAM_TIMEOUT_S * PARAM_ATTEMPTS)
        if raw is None and self._peer_signs and not self.cfg.signing_key_file:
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
        if value != self.cfg.source_system:
            raise UserError(
                f"autopilot {pname}={value} but the companion sends as system {self.cfg.source_system}: ArduPilot would "
                f"silently drop its RC overrides; set link.source_system = {value} in the vehicle config or "
                f"{pname}={self.cfg.source_system} on the autopilot"
            )

    def _read_param_set(self, names: Tuple[str, ...], timeout_s: float) -> Dict[str, float]:
        """Every one of ``names`` the autopilot answers for within ``timeout_s`` (asked together, retried)."""
        since = self._clock()

        def answered() -> Dict[str, float]:
            with self._lock:
                return {p: self._params[p][0] for p in names if p in self._params and self._params[p][1] >= since}

        per_try = timeout_s / PARAM_ATTEMPTS
        for _ in range(PARAM_ATTEMPTS):
            missing = [p for p in names if p not in answered()]
            for pid in missing:
                self._send(mavlink2.MAVLink_param_request_read_message(
                    self._target[0], self._target[1], pid.encode("ascii"), -1))
            if self._wait(lambda: len(answered()) == len(names), per_try):
                break
        return answered()

    def _check_channel_params(self, name: str) -> None:
        """The radio calibration the companion's safety rests on, read back from ArduPilot at connect:
        the autonomy switch threshold must lie well inside the switch's RCn_MIN..RCn_MAX (issue 27: a
        threshold of 800 read a switch at 1000 us, off, as on), and the override channels' RCn_REVERSED must
        match the config's ``reversed`` (a mismatch turns forward throttle into reverse). UserError naming
        the parameter and the fix; a parameter the autopilot does not answer for is logged, not guessed."""
        ch = self.channels
        sw, st, th = ch.autonomy_switch_channel, ch.steering, ch.throttle
        names = ("RC%d_MIN" % sw, "RC%d_MAX" % sw, "RC%d_REVERSED" % st.channel, "RC%d_REVERSED" % th.channel)
        got = self._read_param_set(names, PARAM_TIMEOUT_S * PARAM_ATTEMPTS)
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

    def _on_param_value(self, msg, now: int) -> None:
        pid = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode("ascii", "replace")
        if not math.isfinite(msg.param_value):
            self._implausible("parameter value", now)
            return
        self._params[pid.rstrip("\x00")] = (float(msg.param_value), now)
        if self._echo_cal_pending:
            self._finish_echo_calibration(now)

    # ------------------------------------------------------------------ the actuation echo's calibration

    def _echo_names(self) -> Tuple[str, ...]:
        ch = self.channels
        return calibration_param_names(ch.steering.channel) + calibration_param_names(ch.throttle.channel)

    def _request_echo_calibration(self, now: int) -> None:
        """Ask for SERVOn_FUNCTION/MIN/TRIM/MAX of the steering and throttle outputs (firmware_bridge/echo.py)
        without waiting; ``tick`` asks again for what is missing, ``_on_param_value`` completes it. Called at
        connect and after a reconnect (the autopilot may have rebooted with other values)."""
        with self._lock:
            self._tel.echo_calibration = None
            self._echo_cal_pending = True
            self._echo_cal_since_ns = now
            self._echo_cal_tries = 0
            self._echo_cal_next_ns = now
        self._echo_calibration_tick(now)

    def _echo_calibration_tick(self, now: int) -> None:
        if not self._echo_cal_pending or now < self._echo_cal_next_ns or self._target is None:
            return
        if self._echo_cal_tries >= ECHO_CALIBRATION_ATTEMPTS:
            self._echo_cal_pending = False
            log.warning("autopilot did not answer %s: the actuation echo is not judged (drive --check names it)",
                        ", ".join(self._echo_missing()))
            return
        self._echo_cal_tries += 1
        self._echo_cal_next_ns = now + int(1e9)
        for pid in self._echo_missing():
            self._send(mavlink2.MAVLink_param_request_read_message(
                self._target[0], self._target[1], pid.encode("ascii"), -1))

    def _echo_missing(self) -> Tuple[str, ...]:
        since = self._echo_cal_since_ns
        return tuple(n for n in self._echo_names() if not (n in self._params and self._params[n][1] >= since))

    def _finish_echo_calibration(self, now: int) -> None:
        if self._echo_missing():
            return
        self._echo_cal_pending = False
        params = {n: self._params[n][0] for n in self._echo_names()}
        ch = self.channels
        cal = (output_calibration(params, STEERING, ch.steering), output_calibration(params, THROTTLE, ch.throttle))
        if cal[0] is None or cal[1] is None:
            log.warning("the autopilot's SERVO%d/SERVO%d_FUNCTION are not GroundSteering/Throttle (26/70): the "
                        "actuation echo is not judged (drive --check names it)", ch.steering.channel,
                        ch.throttle.channel)
            return
        self._tel.echo_calibration = (cal[0], cal[1])
        log.info("actuation echo: SERVO%d %g/%g/%g us, SERVO%d %g/%g/%g us", cal[0].channel, cal[0].servo_min,
                 cal[0].servo_trim, cal[0].servo_max, cal[1].channel, cal[1].servo_min, cal[1].servo_trim,
                 cal[1].servo_max)

    def _boot_ms(self) -> int:
        return int((self._clock() - self._boot_ns) / 1e6) & 0xFFFFFFFF

    def send_named_float(self, name: str, value: float) -> None:
        """NAMED_VALUE_FLOAT (ground stations plot it); ``name`` at most 10 characters."""
        self._send_packed(_NAMED_FLOAT, self._boot_ms(), _name10(name), float(value))

    def send_named_int(self, name: str, value: int) -> None:
        self._send(mavlink2.MAVLink_named_value_int_message(self._boot_ms(), _name10(name), int(value)))

    def statustext(self, text: str, severity: int = 6) -> None:
        """STATUSTEXT to the ground station; longer than 50 characters goes out in MAVLink 2 chunks."""
        data = text.encode("utf-8", "replace")
        chunks = [data[i:i + MAVLINK_STATUSTEXT_LEN] for i in range(0, max(1, len(data)), MAVLINK_STATUSTEXT_LEN)]
        if len(chunks) == 1:
            self._send(mavlink2.MAVLink_statustext_message(severity, chunks[0]))
            return
        msg_id = (self._boot_ms() % 65535) + 1  # non-zero id ties the chunks together
        for seq, chunk in enumerate(chunks):
            self._send(mavlink2.MAVLink_statustext_message(severity, chunk, msg_id, seq))
