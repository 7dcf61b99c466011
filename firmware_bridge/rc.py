"""RC input plausibility and the autonomy switch filter (pure logic, no I/O; fed from RC_CHANNELS).

The autonomy switch is the human's permission, so a reading that no receiver could produce, or one
that does not persist, must never grant it. Three rules, each a safe direction:

* Range: a receiver reports 800-2200 us (RC_MIN/RC_MAX bounds ArduPilot accepts for RCn_MIN/MAX; SBUS,
  CRSF/ELRS with extended limits and PPM at 150 % end points all stay inside). A frame with any channel
  outside that range (0 and 65535 mean "no input on this channel" in MAVLink) is not a receiver's frame:
  the switch counts as off for it.
* Off is immediate: one plausible frame reading at or below the threshold turns the switch off.
* On must persist: the switch counts as on only after it read on in every frame for ``confirm_s`` and
  ``confirm_frames`` frames (again after a gap in the RC stream longer than ``max_gap_s``). A real switch is flipped and held; a glitch, a stray bit or a forged frame
  interleaved with the receiver's own stream (which keeps reading off) never is. A real flip with the
  sticks untouched changes that one channel only, so "only one channel moved" alone cannot tell
  a forgery from a flip: persistence can. (Against a sender that controls the whole stream only
  MAVLink signing helps.)
"""
from typing import Optional, Sequence, Tuple

# What a receiver can report, in microseconds (see the module docstring).
RC_PLAUSIBLE_MIN_US = 800
RC_PLAUSIBLE_MAX_US = 2200
# MAVLink RC_CHANNELS: UINT16_MAX = channel unused; ArduPilot reports 0 for a channel with no input.
RC_NO_INPUT = (0, 65535)
# A flip must hold this long: 3 frames of the 10 Hz RC_CHANNELS stream; the human notices no delay
# (it is shorter than the time to take a hand off the switch), and each interleaved genuine "off"
# frame restarts it.
SWITCH_CONFIRM_S = 0.3
SWITCH_CONFIRM_FRAMES = 3
# RC frames further apart than this are a new stream (link or receiver was lost): confirm the switch again.
# 10 lost frames in a row of the 10 Hz stream; at 30 % loss that is ~6e-6 per frame.
SWITCH_MAX_GAP_S = 1.0


def plausible_pwm(pwm: int) -> bool:
    """A value a receiver can report for a live channel."""
    return RC_PLAUSIBLE_MIN_US <= pwm <= RC_PLAUSIBLE_MAX_US


def implausible_channel(channels: Sequence[int]) -> Optional[Tuple[int, int]]:
    """(1-based channel, value) of the first channel no receiver could report, or None."""
    for i, pwm in enumerate(channels, start=1):
        if pwm not in RC_NO_INPUT and not plausible_pwm(pwm):
            return i, pwm
    return None


class SwitchFilter:
    """State of the autonomy switch from successive RC_CHANNELS frames (see the module docstring).

    ``update(channels, t_ns)`` per frame; ``state()`` -> (on, reason). Not thread-safe: the link calls it
    under its own lock.
    """

    def __init__(self, channel: int, threshold_pwm: int, confirm_s: float = SWITCH_CONFIRM_S,
                 confirm_frames: int = SWITCH_CONFIRM_FRAMES, max_gap_s: float = SWITCH_MAX_GAP_S) -> None:
        self.channel = channel
        self.threshold_pwm = threshold_pwm
        self.confirm_ns = int(confirm_s * 1e9)
        self.confirm_frames = confirm_frames
        self.max_gap_ns = int(max_gap_s * 1e9)
        self._last_ns = 0
        self._on = False
        self._on_since_ns = 0
        self._on_frames = 0
        self._reason = f"no RC input on autonomy switch ch{channel}"
        self.rejected_frames = 0

    def update(self, channels: Sequence[int], t_ns: int) -> None:
        if self._last_ns and t_ns - self._last_ns > self.max_gap_ns:
            self._on, self._on_frames = False, 0
        self._last_ns = t_ns
        bad = implausible_channel(channels)
        ch = self.channel
        pwm = channels[ch - 1] if 1 <= ch <= len(channels) else None
        if bad is not None:
            self.rejected_frames += 1
            self._off(f"implausible RC ch{bad[0]} {bad[1]} us (a receiver reports "
                      f"{RC_PLAUSIBLE_MIN_US}-{RC_PLAUSIBLE_MAX_US})")
        elif pwm is None or pwm in RC_NO_INPUT:
            self._off(f"no RC input on autonomy switch ch{ch}")
        elif pwm <= self.threshold_pwm:
            self._off(f"autonomy switch off (ch{ch} {pwm} us)")
        else:
            if self._on_frames == 0:
                self._on_since_ns = t_ns
            self._on_frames += 1
            held_ns = t_ns - self._on_since_ns
            if self._on or (self._on_frames >= self.confirm_frames and held_ns >= self.confirm_ns):
                self._on = True
                self._reason = "engaged"
            else:
                self._reason = f"autonomy switch ch{ch} on for {held_ns / 1e9:.2f} s, confirming"

    def _off(self, reason: str) -> None:
        self._on = False
        self._on_frames = 0
        self._reason = reason

    def state(self) -> Tuple[bool, str]:
        return self._on, self._reason
