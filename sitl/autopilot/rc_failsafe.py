"""SimAutopilot, RC input (transmitter, RC_CHANNELS_OVERRIDE / MANUAL_CONTROL from SYSID_MYGCS, expiry, mode switch) and the GCS and radio failsafes.

A mixin of ``SimAutopilot`` (sitl/autopilot/core.py): its methods use the state that ``SimAutopilot.__init__`` sets up.
"""
import logging

from firmware_bridge.config import ServoChannel
from firmware_bridge.pwm import pwm_to_value
from sitl.autopilot.base import MODES, _Link

log = logging.getLogger("sitl.autopilot")


class RcFailsafeSide:
    """See the module docstring."""

    # ------------------------------------------------------------------ RC input

    def _on_rc_channels_override(self, link: _Link, msg, now: int) -> None:
        if msg.get_srcSystem() != self.params.int("SYSID_MYGCS", 255):
            return  # ArduPilot ignores overrides from anyone but its GCS
        self._gcs_last_seen_ns = now
        if self.params.get("RC_OVERRIDE_TIME", 3.0) == 0:
            return  # 0 = overrides disabled
        for ch in range(1, 19):
            v = getattr(msg, "chan%d_raw" % ch, 0)
            if ch <= 8:
                if v == 65535:
                    continue  # UINT16_MAX: leave the channel as it is
                if v == 0:
                    self._release(ch)
                    continue
            else:
                if v in (0, 65535):
                    continue
                if v == 65534:  # UINT16_MAX - 1: release
                    self._release(ch)
                    continue
            if ch <= 16:
                self.overrides[ch] = int(v)
                self._override_t_ns[ch] = now

    def _release(self, ch: int) -> None:
        self.overrides.pop(ch, None)
        self._override_t_ns.pop(ch, None)

    def _on_manual_control(self, link: _Link, msg, now: int) -> None:
        # ArduPilot Rover (GCS_MAVLINK_Rover::handle_manual_control_axes): y -> steering, z -> throttle,
        # each -1000..1000 mapped onto the channel's RCx_MIN..RCx_MAX; INT16_MAX = axis unused.
        if msg.get_srcSystem() != self.params.int("SYSID_MYGCS", 255) or msg.target not in (0, self.sysid):
            return
        self._gcs_last_seen_ns = now
        if self.params.get("RC_OVERRIDE_TIME", 3.0) == 0:
            return
        for axis, ch in ((msg.y, self.params.int("RCMAP_ROLL", 1)), (msg.z, self.params.int("RCMAP_THROTTLE", 3))):
            if axis == 32767:
                continue
            v = max(-1000, min(1000, int(axis)))
            lo, hi = self.params.int("RC%d_MIN" % ch, 1100), self.params.int("RC%d_MAX" % ch, 1900)
            self.overrides[ch] = int(round(lo + (v + 1000) * (hi - lo) / 2000.0))
            self._override_t_ns[ch] = now

    def _cached(self, key, make):
        """A value derived from parameters, recomputed only after a parameter changed (the 100 Hz loop
        would otherwise format and look up dozens of names every step)."""
        if self._cache_version != self.params.version:
            self._cache.clear()
            self._cache_version = self.params.version
        if key not in self._cache:
            self._cache[key] = make()
        return self._cache[key]

    def _rc_cal(self, ch: int) -> ServoChannel:
        return self._cached(("rc", ch), lambda: self._make_rc_cal(ch))

    def _servo_cal(self, ch: int) -> ServoChannel:
        return self._cached(("servo", ch), lambda: self._make_servo_cal(ch))

    def _make_rc_cal(self, ch: int) -> ServoChannel:
        p = self.params
        return ServoChannel(channel=ch, pwm_min=p.int("RC%d_MIN" % ch, 1100), pwm_trim=p.int("RC%d_TRIM" % ch, 1500),
                            pwm_max=p.int("RC%d_MAX" % ch, 1900), reversed=bool(p.int("RC%d_REVERSED" % ch, 0)))

    def _make_servo_cal(self, ch: int) -> ServoChannel:
        p = self.params
        return ServoChannel(channel=ch, pwm_min=p.int("SERVO%d_MIN" % ch, 1100),
                            pwm_trim=p.int("SERVO%d_TRIM" % ch, 1500), pwm_max=p.int("SERVO%d_MAX" % ch, 1900),
                            reversed=bool(p.int("SERVO%d_REVERSED" % ch, 0)))

    def rc_value(self, ch: int) -> float:
        """The normalised [-1, 1] input of RC channel ``ch`` (with overrides and dead zone); 0 without signal."""
        pwm = self.rc_in[ch - 1]
        if not pwm:
            return 0.0
        cal = self._rc_cal(ch)
        dz = self._cached(("dz", ch), lambda: self.params.int("RC%d_DZ" % ch, 0))
        if dz <= 0:
            return pwm_to_value(pwm, cal)
        return dead_zone_value(pwm, cal, dz)

    def rc_update(self, now: int) -> None:
        timeout = self.params.get("RC_OVERRIDE_TIME", 3.0)
        if timeout > 0:
            for ch, t in list(self._override_t_ns.items()):
                if now - t > timeout * 1e9:
                    self._release(ch)
        elif timeout == 0 and self.overrides:
            self.overrides.clear()
            self._override_t_ns.clear()
        for i in range(16):
            ch = i + 1
            if ch in self.overrides:
                self.rc_in[i] = self.overrides[ch]
            else:
                self.rc_in[i] = self.rc.pwm[i] if self.rc.connected else 0
        self._mode_switch()

    def _mode_switch(self) -> None:
        ch = self.params.int("MODE_CH", 8)
        if not 1 <= ch <= 16:
            return
        pwm = self.rc_in[ch - 1]
        if not pwm or pwm < 900:
            return  # no valid signal: keep the mode (the radio failsafe handles it)
        # ArduPilot RC_Channel::read_mode_switch position bands.
        pos = 0 if pwm <= 1230 else 1 if pwm <= 1360 else 2 if pwm <= 1490 else 3 if pwm <= 1620 else 4 if pwm <= 1749 else 5
        if pos != self._mode_switch_pos:
            self._mode_switch_pos = pos
            mode = self.params.int("MODE%d" % (pos + 1), 0)
            if not self.set_mode(mode, reason="mode switch"):
                log.info("mode switch position %d: cannot enter %s", pos + 1, MODES.get(mode, mode))

    # ------------------------------------------------------------------ failsafes

    def _fs_set(self, kind: str, on: bool, now: int) -> None:
        if on:
            self._fs_bits.setdefault(kind, now)
        else:
            self._fs_bits.pop(kind, None)

    def failsafe_update(self, now: int) -> None:
        p = self.params
        gcs_enable = p.int("FS_GCS_ENABLE", 0)
        gcs_lost = (gcs_enable != 0 and self._gcs_last_seen_ns != 0
                    and now - self._gcs_last_seen_ns >= p.get("FS_GCS_TIMEOUT", 5.0) * 1e9)
        self._fs_set("GCS", gcs_lost, now)
        thr_ch = p.int("RCMAP_THROTTLE", 3)
        radio_lost = p.int("FS_THR_ENABLE", 1) != 0 and (
            not (self.rc.connected or self.overrides) or 0 < self.rc_in[thr_ch - 1] < p.int("FS_THR_VALUE", 910)
            or self.rc_in[thr_ch - 1] == 0)
        self._fs_set("RC", radio_lost, now)
        if not self._fs_bits:
            if self.failsafe:
                self.statustext("Failsafe cleared", 6)
            self.failsafe = ""
            self._fs_acted = False
            return
        kinds = ",".join(sorted(self._fs_bits))
        if self.failsafe != kinds:
            self.failsafe = kinds
            self.statustext("Failsafe started: %s" % kinds, 2)
        first = min(self._fs_bits.values())
        if self._fs_acted or now - first < p.get("FS_TIMEOUT", 1.5) * 1e9 or not self.armed:
            return
        self._fs_acted = True
        if set(self._fs_bits) == {"GCS"} and gcs_enable == 2 and self.mode_number == 10:
            return  # FS_GCS_ENABLE 2: continue the mission in AUTO
        action = p.int("FS_ACTION", 2)
        if action == 0:
            return
        target = 11 if action in (1, 3) and self.home is not None else 4
        if self.mode_number != target:
            self.set_mode(target, reason="failsafe")
            self.statustext("Failsafe: %s -> %s" % (kinds, MODES[self.mode_number]), 2)


def dead_zone_value(pwm: int, cal: ServoChannel, dz: int) -> float:
    """RC input with a dead zone as ArduPilot reads it (RC_Channel::pwm_to_angle_dz_trim): zero within
    trim +- dz, and outside it the distance from the dead zone's edge scaled to the rest of the travel, so
    full stick is still 1 and a small input past the edge is small (not cut to trim +- dz's value)."""
    hi, lo = cal.pwm_trim + dz, cal.pwm_trim - dz
    if pwm > hi and cal.pwm_max > hi:
        v = (pwm - hi) / float(cal.pwm_max - hi)
    elif pwm < lo and lo > cal.pwm_min:
        v = (pwm - lo) / float(lo - cal.pwm_min)
    else:
        return 0.0
    v = max(-1.0, min(1.0, v))
    return -v if cal.reversed else v

