"""SimAutopilot, Control (mode -> servo outputs -> vehicle) and the navigator of AUTO, RTL and GUIDED.

A mixin of ``SimAutopilot`` (sitl/autopilot/core.py): its methods use the state that ``SimAutopilot.__init__`` sets up.
"""
from typing import Tuple

from firmware_bridge.pwm import pwm_to_value, value_to_pwm
from inference.geodesy import bearing_deg, distance_m
from sitl.autopilot.base import _NAV_WITH_POSITION, _PILOT_MODES


class NavigationSide:
    """See the module docstring."""

    # ------------------------------------------------------------------ control

    def control_update(self, now: int, dt_s: float) -> None:
        steer, throttle = 0.0, 0.0
        if self.armed:
            if self.mode_number in _PILOT_MODES:
                steer = self.rc_value(self.params.int("RCMAP_ROLL", 1))
                throttle = self.rc_value(self.params.int("RCMAP_THROTTLE", 3))
            elif self.mode_number in (10, 11, 12, 15):
                steer, throttle = self._navigate(now)
            # HOLD and the rest: stopped, wheels straight.
        thr_max = max(0.0, min(100.0, self.params.get("MOT_THR_MAX", 100.0))) / 100.0
        throttle = max(-thr_max, min(thr_max, throttle))
        self.steer_out, self.throttle_out = steer, throttle
        # Outputs through the SERVOn calibration, and back into the physical actuators' [-1, 1].
        steer_ch, thr_ch = self._output_channel(26, 1), self._output_channel(70, 3)
        self.servo_pwm = list(self._cached("servo_idle", lambda: [
            self.params.int("SERVO%d_TRIM" % ch, 1500) if self.params.int("SERVO%d_FUNCTION" % ch, 0) else 0
            for ch in range(1, 17)]))
        self.servo_pwm[steer_ch - 1] = value_to_pwm(steer, self._servo_cal(steer_ch))
        self.servo_pwm[thr_ch - 1] = value_to_pwm(throttle, self._servo_cal(thr_ch))
        steer_cmd = pwm_to_value(self.servo_pwm[steer_ch - 1], self._servo_cal(steer_ch))
        thr_cmd = pwm_to_value(self.servo_pwm[thr_ch - 1], self._servo_cal(thr_ch))
        self.vehicle.step(steer_cmd, thr_cmd, dt_s)
        self.battery_used_mah += self._battery()[1] * 1000.0 * dt_s / 3600.0

    def _output_channel(self, function: int, default: int) -> int:
        return self._cached(("out", function), lambda: self._find_output(function, default))

    def _find_output(self, function: int, default: int) -> int:
        for ch in range(1, 17):
            if self.params.int("SERVO%d_FUNCTION" % ch, 0) == function:
                return ch
        return default

    # ------------------------------------------------------------------ navigator (AUTO / RTL)

    def _start_mission(self) -> None:
        if self.mission_current < 1 or self.mission_complete:
            self.mission_current = 1
            self.mission_complete = False
        self._skip_non_nav()

    def _skip_non_nav(self) -> None:
        items = self.missions[0]
        while 0 < self.mission_current < len(items) and items[self.mission_current].command not in _NAV_WITH_POSITION:
            self.mission_current += 1

    def _navigate(self, now: int) -> Tuple[float, float]:
        """Drive towards the current target (waypoint, or home in RTL): steering from the bearing error,
        throttle from CRUISE_THROTTLE scaled by the wanted speed, stopping at the end."""
        est = self.estimate_enu(now)
        if est is None:
            return 0.0, 0.0
        lat, lon = self.frame.to_geodetic(*est)
        if self.mode_number == 10:
            items = self.missions[0]
            if self.mission_complete or not 0 < self.mission_current < len(items):
                return 0.0, 0.0
            tgt = items[self.mission_current]
            tlat, tlon = tgt.lat_deg, tgt.lon_deg
        elif self.mode_number == 15:
            if self.guided_target is None:
                return 0.0, 0.0
            tlat, tlon = self.guided_target
        else:
            if self.home is None:
                return 0.0, 0.0
            tlat, tlon = self.home[0], self.home[1]
        dist = distance_m(lat, lon, tlat, tlon)
        if dist <= max(0.1, self.params.get("WP_RADIUS", 2.0)):
            if self.mode_number == 10:
                self._reached(self.mission_current)
            else:
                return 0.0, 0.0
            return 0.0, 0.0
        heading = self.vehicle.state.heading_deg
        err = (bearing_deg(lat, lon, tlat, tlon) - heading + 540.0) % 360.0 - 180.0  # + = target to the right
        steer = max(-1.0, min(1.0, err / 45.0))
        speed = self.params.get("WP_SPEED", 0.0) or self.params.get("CRUISE_SPEED", 2.0)
        speed = min(speed, max(0.5, dist))  # slow for the last metres
        speed *= max(0.3, 1.0 - abs(err) / 120.0)  # and in sharp turns
        cruise_speed = max(0.1, self.params.get("CRUISE_SPEED", 2.0))
        ff = self.params.get("CRUISE_THROTTLE", 25.0) / 100.0 * speed / cruise_speed
        throttle = ff + 0.2 * (speed - abs(self.vehicle.state.speed_mps))
        return steer, max(0.0, min(1.0, throttle))

    def _reached(self, seq: int) -> None:
        self.reached.append(seq)
        for link in self.links:
            link.mav.mission_item_reached_send(seq)
        self.statustext("Reached waypoint #%d" % seq, 6)
        self.mission_current += 1
        self._skip_non_nav()
        if self.mission_current >= len(self.missions[0]):
            self.mission_current = len(self.missions[0]) - 1
            self.mission_complete = True
            self.statustext("Mission Complete", 6)
