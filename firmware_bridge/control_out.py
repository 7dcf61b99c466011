"""Controls out: the RC_CHANNELS_OVERRIDE / MANUAL_CONTROL frame that drives the truck or hands its
channels back to the radio (pure packing; ``VehicleLink.send_controls`` decides which, behind the gate).

Each function returns ``(packer, values)`` for ``FramePacker.pack`` (the messages of every drive step:
same bytes as pymavlink, a fifth of the time), or None where nothing is to be sent.
"""
from typing import List, Optional, Tuple

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from firmware_bridge import mavlink_helpers as mh
from firmware_bridge.config import ChannelConfig, ServoChannel
from firmware_bridge.pwm import value_to_pwm

RC_OVERRIDE = mh.FramePacker(mavlink2.MAVLink_rc_channels_override_message)
MANUAL_CONTROL = mh.FramePacker(mavlink2.MAVLink_manual_control_message)

Frame = Tuple[mh.FramePacker, tuple]


def override_ignore() -> List[int]:
    """RC_CHANNELS_OVERRIDE "leave unchanged": UINT16_MAX for channels 1-8, 0 for channels 9-18."""
    return [mh.UINT16_MAX] * 8 + [0] * 10


def ardupilot_axis(value: float, ch: ServoChannel) -> int:
    """MANUAL_CONTROL axis (-1000..1000) that ArduPilot Rover turns into the PWM ``value`` maps to on ``ch``."""
    # ArduPilot maps y/z to RC input pwm = RC_MIN + (RC_MAX - RC_MIN) * (v + 1000) / 2000
    # (GCS_MAVLINK::manual_override); invert that so 0 still lands on the calibrated trim.
    pwm = value_to_pwm(value, ch)
    span = max(1, ch.pwm_max - ch.pwm_min)
    return max(-1000, min(1000, int(round((pwm - ch.pwm_min) * 2000.0 / span - 1000))))


def drive_frame(control_message: str, autopilot: int, channels: ChannelConfig, target: Tuple[int, int],
                steer: float, throttle: float) -> Frame:
    """The frame that commands ``steer``/``throttle`` (each in [-1, 1])."""
    ts, tc = target
    st, th = channels.steering, channels.throttle
    if control_message == "manual_control":
        if autopilot == mavlink2.MAV_AUTOPILOT_PX4:
            # PX4: y = roll stick = steering, z = throttle stick 0..1000 with 500 = stop.
            y, z = int(round(steer * 1000)), int(round(500 + throttle * 500))
        else:
            y, z = ardupilot_axis(steer, st), ardupilot_axis(throttle, th)
        return MANUAL_CONTROL, (ts, mh.INT16_MAX, y, z, mh.INT16_MAX, 0)
    chans = override_ignore()
    chans[st.channel - 1] = value_to_pwm(steer, st)
    chans[th.channel - 1] = value_to_pwm(throttle, th)
    return RC_OVERRIDE, (ts, tc, *chans)


def release_frame(control_message: str, autopilot: int, channels: ChannelConfig,
                  target: Tuple[int, int]) -> Optional[Frame]:
    """The frame that hands steering and throttle back to the radio; None for PX4 MANUAL_CONTROL, which has
    no release message (PX4 returns to RC when MANUAL_CONTROL stops, COM_RC_IN_MODE)."""
    ts, tc = target
    if control_message == "manual_control":
        if autopilot == mavlink2.MAV_AUTOPILOT_PX4:
            return None
        # INT16_MAX on an axis = "invalid": ArduPilot clears that channel's override.
        return MANUAL_CONTROL, (ts, mh.INT16_MAX, mh.INT16_MAX, mh.INT16_MAX, mh.INT16_MAX, 0)
    chans = override_ignore()
    for ch in (channels.steering.channel, channels.throttle.channel):
        # MAVLink: channels 1-8 release with 0; channels 9-18 release with UINT16_MAX - 1.
        chans[ch - 1] = 0 if ch <= 8 else mh.UINT16_MAX - 1
    return RC_OVERRIDE, (ts, tc, *chans)
