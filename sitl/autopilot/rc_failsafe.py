"""SimAutopilot, RC input (transmitter, RC_CHANNELS_OVERRIDE / MANUAL_CONTROL from SYSID_MYGCS, expiry, mode switch) and the GCS and radio failsafes.

Owns the simulated transmitter, the overrides and when each was last refreshed, ``rc_in`` (what the
autopilot reads after overrides), the mode switch's position, when the GCS was last heard and the failsafe
state. Reads parameters, armed, mode and HOME from the core; changes the mode only through the
``set_mode`` it is given (the mode switch and FS_ACTION), as a pilot or a failsafe would.
"""
import logging
from typing import Callable, Dict, List, Optional

from firmware_bridge.config import ServoChannel
from firmware_bridge.pwm import pwm_to_value
from sitl.autopilot.base import MODES, Core, DerivedParams, RcTransmitter, _Link

log = logging.getLogger("sitl.autopilot")

SetMode = Callable[[int, str], bool]  # (mode number, reason) -> entered


class RcFailsafe:
    """See the module docstring. ``transmitter`` is the human's radio (``SimAutopilot.rc``)."""

    def __init__(self, core: Core, set_mode: SetMode) -> None:
        self._core = core
        self._set_mode = set_mode
        self._derived = DerivedParams(core.params)
        self.transmitter = RcTransmitter()
        self._mode_switch_pos: Optional[int] = None  # None = apply the switch at the first RC read
        self.overrides: Dict[int, int] = {}  # channel -> PWM
        self._override_t_ns: Dict[int, int] = {}
        self.rc_in: List[int] = [0] * 16  # what the autopilot reads after overrides (RC_CHANNELS)
        self.failsafe = ""  # active failsafe reason ("" = none)
        self._fs_bits: Dict[str, int] = {}  # failsafe kind -> since ns
        self._fs_acted = False
        self._gcs_last_seen_ns = 0

    def has_signal(self) -> bool:
        """Pulses from the radio, or overrides standing in for them."""
        return bool(self.transmitter.connected or self.overrides)

    # ------------------------------------------------------------------ RC input

    def gcs_heard(self, now: int) -> None:
        """A HEARTBEAT from SYSID_MYGCS (the GCS failsafe's watchdog)."""
        self._gcs_last_seen_ns = now

    def on_rc_channels_override(self, link: _Link, msg, now: int) -> None:
        p = self._core.params
        if msg.get_srcSystem() != p.int("SYSID_MYGCS", 255):
            return  # ArduPilot ignores overrides from anyone but its GCS
        self._gcs_last_seen_ns = now
        if p.get("RC_OVERRIDE_TIME", 3.0) == 0:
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

    def on_manual_control(self, link: _Link, msg, now: int) -> None:
        # ArduPilot Rover (GCS_MAVLINK_Rover::handle_manual_control_axes): y -> steering, z -> throttle,
        # each -1000..1000 mapped onto the channel's RCx_MIN..RCx_MAX; INT16_MAX = axis unused.
        p = self._core.params
        if msg.get_srcSystem() != p.int("SYSID_MYGCS", 255) or msg.target not in (0, self._core.sysid):
            return
        self._gcs_last_seen_ns = now
        if p.get("RC_OVERRIDE_TIME", 3.0) == 0:
            return
        for axis, ch in ((msg.y, p.int("RCMAP_ROLL", 1)), (msg.z, p.int("RCMAP_THROTTLE", 3))):
            if axis == 32767:
                continue
            v = max(-1000, min(1000, int(axis)))
            lo, hi = p.int("RC%d_MIN" % ch, 1100), p.int("RC%d_MAX" % ch, 1900)
            self.overrides[ch] = int(round(lo + (v + 1000) * (hi - lo) / 2000.0))
            self._override_t_ns[ch] = now

    def _rc_cal(self, ch: int) -> ServoChannel:
        return self._derived.get(("rc", ch), lambda: self._make_rc_cal(ch))

    def _make_rc_cal(self, ch: int) -> ServoChannel:
        p = self._core.params
        return ServoChannel(channel=ch, pwm_min=p.int("RC%d_MIN" % ch, 1100), pwm_trim=p.int("RC%d_TRIM" % ch, 1500),
                            pwm_max=p.int("RC%d_MAX" % ch, 1900), reversed=bool(p.int("RC%d_REVERSED" % ch, 0)))

    def value(self, ch: int) -> float:
        """The normalised [-1, 1] input of RC channel ``ch`` (with overrides and dead zone); 0 without signal."""
        pwm = self.rc_in[ch - 1]
        if not pwm:
            return 0.0
        cal = self._rc_cal(ch)
        dz = self._derived.get(("dz", ch), lambda: self._core.params.int("RC%d_DZ" % ch, 0))
        if dz <= 0:
            return pwm_to_value(pwm, cal)
        return dead_zone_value(pwm, cal, dz)

    def update(self, now: int) -> None:
        """Expire overrides, read the channels (overrides over the radio) and the mode switch."""
        timeout = self._core.params.get("RC_OVERRIDE_TIME", 3.0)
        if timeout > 0:
            for ch, t in list(self._override_t_ns.items()):
                if now - t > timeout * 1e9:
                    self._release(ch)
        elif timeout == 0 and self.overrides:
            self.overrides.clear()
            self._override_t_ns.clear()
        tx = self.transmitter
        for i in range(16):
            ch = i + 1
            if ch in self.overrides:
                self.rc_in[i] = self.overrides[ch]
            else:
                self.rc_in[i] = tx.pwm[i] if tx.connected else 0
        self._mode_switch()

    def _mode_switch(self) -> None:
        p = self._core.params
        ch = p.int("MODE_CH", 8)
        if not 1 <= ch <= 16:
            return
        pwm = self.rc_in[ch - 1]
        if not pwm or pwm < 900:
            return  # no valid signal: keep the mode (the radio failsafe handles it)
        # ArduPilot RC_Channel::read_mode_switch position bands.
        pos = 0 if pwm <= 1230 else 1 if pwm <= 1360 else 2 if pwm <= 1490 else 3 if pwm <= 1620 else 4 if pwm <= 1749 else 5
        if pos != self._mode_switch_pos:
            self._mode_switch_pos = pos
            mode = p.int("MODE%d" % (pos + 1), 0)
            if not self._set_mode(mode, "mode switch"):
                log.info("mode switch position %d: cannot enter %s", pos + 1, MODES.get(mode, mode))

    # ------------------------------------------------------------------ failsafes

    def _fs_set(self, kind: str, on: bool, now: int) -> None:
        if on:
            self._fs_bits.setdefault(kind, now)
        else:
            self._fs_bits.pop(kind, None)

    def failsafe_update(self, now: int) -> None:
        core = self._core
        p = core.params
        gcs_enable = p.int("FS_GCS_ENABLE", 0)
        gcs_lost = (gcs_enable != 0 and self._gcs_last_seen_ns != 0
                    and now - self._gcs_last_seen_ns >= p.get("FS_GCS_TIMEOUT", 5.0) * 1e9)
        self._fs_set("GCS", gcs_lost, now)
        thr_ch = p.int("RCMAP_THROTTLE", 3)
        radio_lost = p.int("FS_THR_ENABLE", 1) != 0 and (
            not self.has_signal() or 0 < self.rc_in[thr_ch - 1] < p.int("FS_THR_VALUE", 910)
            or self.rc_in[thr_ch - 1] == 0)
        self._fs_set("RC", radio_lost, now)
        if not self._fs_bits:
            if self.failsafe:
                core.statustext("Failsafe cleared", 6)
            self.failsafe = ""
            self._fs_acted = False
            return
        kinds = ",".join(sorted(self._fs_bits))
        if self.failsafe != kinds:
            self.failsafe = kinds
            core.statustext("Failsafe started: %s" % kinds, 2)
        first = min(self._fs_bits.values())
        if self._fs_acted or now - first < p.get("FS_TIMEOUT", 1.5) * 1e9 or not core.armed:
            return
        self._fs_acted = True
        if set(self._fs_bits) == {"GCS"} and gcs_enable == 2 and core.mode_number == 10:
            return  # FS_GCS_ENABLE 2: continue the mission in AUTO
        action = p.int("FS_ACTION", 2)
        if action == 0:
            return
        target = 11 if action in (1, 3) and core.home is not None else 4
        if core.mode_number != target:
            self._set_mode(target, "failsafe")
            core.statustext("Failsafe: %s -> %s" % (kinds, MODES[core.mode_number]), 2)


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

