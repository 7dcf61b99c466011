"""SimAutopilot, control (mode -> servo outputs -> vehicle, and the battery it drains) and the navigator of
AUTO, RTL and GUIDED.

``Navigator`` owns the GUIDED destination and steers towards the current target: the mission's current item
(progress kept by ``Missions``), HOME, or the GUIDED destination. ``Control`` owns the outputs (steering and
throttle in [-1, 1], the SERVOn PWM) and the battery's used charge; it reads the pilot's input from
``RcFailsafe`` in the pilot modes and asks the navigator in the navigation modes, once per step.
"""
from typing import List, Optional, Tuple

from firmware_bridge.config import ServoChannel
from firmware_bridge.pwm import pwm_to_value, value_to_pwm
from inference.geodesy import bearing_deg, distance_m
from sitl.autopilot.base import _PILOT_MODES, Core, DerivedParams
from sitl.autopilot.missions import Missions
from sitl.autopilot.rc_failsafe import RcFailsafe
from sitl.autopilot.sensors import Sensors


class Navigator:
    """See the module docstring. ``guided_target`` is GUIDED's (lat, lon), None until one is given."""

    def __init__(self, core: Core, sensors: Sensors, missions: Missions) -> None:
        self._core = core
        self._sensors = sensors
        self._missions = missions
        self.guided_target: Optional[Tuple[float, float]] = None

    def navigate(self, now: int) -> Tuple[float, float]:
        """Drive towards the current target (waypoint, or home in RTL): steering from the bearing error,
        throttle from CRUISE_THROTTLE scaled by the wanted speed, stopping at the end."""
        core = self._core
        est = self._sensors.estimate_enu(now)
        if est is None:
            return 0.0, 0.0
        lat, lon = core.frame.to_geodetic(*est)
        if core.mode_number == 10:
            tgt = self._missions.current_target()
            if tgt is None:
                return 0.0, 0.0
            tlat, tlon = tgt.lat_deg, tgt.lon_deg
        elif core.mode_number == 15:
            if self.guided_target is None:
                return 0.0, 0.0
            tlat, tlon = self.guided_target
        else:
            if core.home is None:
                return 0.0, 0.0
            tlat, tlon = core.home[0], core.home[1]
        p = core.params
        dist = distance_m(lat, lon, tlat, tlon)
        if dist <= max(0.1, p.get("WP_RADIUS", 2.0)):
            if core.mode_number == 10:
                self._missions.reached_item(self._missions.current)
            return 0.0, 0.0
        state = core.vehicle.state
        err = (bearing_deg(lat, lon, tlat, tlon) - state.heading_deg + 540.0) % 360.0 - 180.0  # + = target to the right
        steer = max(-1.0, min(1.0, err / 45.0))
        speed = p.get("WP_SPEED", 0.0) or p.get("CRUISE_SPEED", 2.0)
        speed = min(speed, max(0.5, dist))  # slow for the last metres
        speed *= max(0.3, 1.0 - abs(err) / 120.0)  # and in sharp turns
        cruise_speed = max(0.1, p.get("CRUISE_SPEED", 2.0))
        ff = p.get("CRUISE_THROTTLE", 25.0) / 100.0 * speed / cruise_speed
        throttle = ff + 0.2 * (speed - abs(state.speed_mps))
        return steer, max(0.0, min(1.0, throttle))


class Control:
    """See the module docstring. ``servo_pwm`` is SERVO1..16's output (0 = channel without a function)."""

    def __init__(self, core: Core, rc: RcFailsafe, navigator: Navigator) -> None:
        self._core = core
        self._rc = rc
        self._navigator = navigator
        self._derived = DerivedParams(core.params)
        self.servo_pwm: List[int] = [0] * 16
        self.steer_out = 0.0
        self.throttle_out = 0.0
        self.battery_used_mah = 0.0

    def update(self, now: int, dt_s: float) -> None:
        """The mode's steering and throttle through the SERVOn calibration into the vehicle, for ``dt_s``."""
        core = self._core
        p = core.params
        steer, throttle = 0.0, 0.0
        if core.armed:
            if core.mode_number in _PILOT_MODES:
                steer = self._rc.value(p.int("RCMAP_ROLL", 1))
                throttle = self._rc.value(p.int("RCMAP_THROTTLE", 3))
            elif core.mode_number in (10, 11, 12, 15):
                steer, throttle = self._navigator.navigate(now)
            # HOLD and the rest: stopped, wheels straight.
        thr_max = max(0.0, min(100.0, p.get("MOT_THR_MAX", 100.0))) / 100.0
        throttle = max(-thr_max, min(thr_max, throttle))
        self.steer_out, self.throttle_out = steer, throttle
        # Outputs through the SERVOn calibration, and back into the physical actuators' [-1, 1].
        steer_ch, thr_ch = self._output_channel(26, 1), self._output_channel(70, 3)
        self.servo_pwm = list(self._derived.get("servo_idle", lambda: [
            p.int("SERVO%d_TRIM" % ch, 1500) if p.int("SERVO%d_FUNCTION" % ch, 0) else 0
            for ch in range(1, 17)]))
        self.servo_pwm[steer_ch - 1] = value_to_pwm(steer, self._servo_cal(steer_ch))
        self.servo_pwm[thr_ch - 1] = value_to_pwm(throttle, self._servo_cal(thr_ch))
        steer_cmd = pwm_to_value(self.servo_pwm[steer_ch - 1], self._servo_cal(steer_ch))
        thr_cmd = pwm_to_value(self.servo_pwm[thr_ch - 1], self._servo_cal(thr_ch))
        core.vehicle.step(steer_cmd, thr_cmd, dt_s)
        self.battery_used_mah += self.battery()[1] * 1000.0 * dt_s / 3600.0

    def battery(self) -> Tuple[float, float, float]:
        """(volt, amps, percent left): a 4S LiPo, 16.8 V full, ~3.7 V/cell nominal under load; current grows
        with throttle."""
        cap = max(1.0, self._core.params.get("BATT_CAPACITY", 5000.0))
        pct = max(0.0, 100.0 * (1.0 - self.battery_used_mah / cap))
        volt = 14.0 + 2.8 * pct / 100.0
        amps = 1.0 + 40.0 * abs(self.throttle_out)
        return volt, amps, pct

    def _servo_cal(self, ch: int) -> ServoChannel:
        return self._derived.get(("servo", ch), lambda: self._make_servo_cal(ch))

    def _make_servo_cal(self, ch: int) -> ServoChannel:
        p = self._core.params
        return ServoChannel(channel=ch, pwm_min=p.int("SERVO%d_MIN" % ch, 1100),
                            pwm_trim=p.int("SERVO%d_TRIM" % ch, 1500), pwm_max=p.int("SERVO%d_MAX" % ch, 1900),
                            reversed=bool(p.int("SERVO%d_REVERSED" % ch, 0)))

    def _output_channel(self, function: int, default: int) -> int:
        return self._derived.get(("out", function), lambda: self._find_output(function, default))

    def _find_output(self, function: int, default: int) -> int:
        p = self._core.params
        for ch in range(1, 17):
            if p.int("SERVO%d_FUNCTION" % ch, 0) == function:
                return ch
        return default
