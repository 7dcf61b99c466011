"""Issue 17 item 2: calibrations that cannot be driven safely are refused, and whatever calibration a
ServoChannel holds, a forward (>= 0) throttle never reaches the autopilot on the reverse side of trim."""
import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_bridge.config import MIN_HALF_SPAN_US, ChannelConfig, LinkConfig, ServoChannel, channel_problem
from firmware_bridge.errors import UserError
from firmware_bridge.link import VehicleLink
from firmware_bridge.pwm import value_to_pwm

pwm_values = st.integers(min_value=800, max_value=2200)


@given(lo=pwm_values, trim=pwm_values, hi=pwm_values, rev=st.booleans(),
       v=st.floats(min_value=0.0, max_value=1.0, allow_nan=False))
def test_forward_never_maps_to_the_reverse_side_whatever_the_calibration(lo, trim, hi, rev, v):
    ch = ServoChannel(channel=3, pwm_min=lo, pwm_trim=trim, pwm_max=hi, reversed=rev)
    pwm = value_to_pwm(v, ch)
    assert (pwm <= trim) if rev else (pwm >= trim)
    back = value_to_pwm(-v, ch)
    assert (back >= trim) if rev else (back <= trim)


def test_swapped_end_points_send_trim_not_reverse():
    # issue 17: min/max swapped sent +0.4 throttle as 1340 us and the truck reversed
    swapped = ServoChannel(channel=3, pwm_min=1900, pwm_trim=1500, pwm_max=1100)
    assert value_to_pwm(0.4, swapped) == 1500


def ch(**kw):
    return ServoChannel(**kw)


@pytest.mark.parametrize("channels, key", [
    (ChannelConfig(throttle=ch(channel=3, pwm_min=1900, pwm_max=1100)), "channels.throttle.pwm_min"),
    (ChannelConfig(steering=ch(channel=1, pwm_min=1500, pwm_max=1500)), "channels.steering.pwm_min"),
    (ChannelConfig(throttle=ch(channel=3, pwm_trim=1950)), "channels.throttle.pwm_trim"),
    (ChannelConfig(throttle=ch(channel=3, pwm_trim=1100)), "channels.throttle.pwm_trim"),
    (ChannelConfig(steering=ch(channel=1, pwm_trim=1100 + MIN_HALF_SPAN_US - 1)), "channels.steering.pwm_trim"),
    (ChannelConfig(steering=ch(channel=3)), "channels.throttle.channel"),
    (ChannelConfig(autonomy_switch_channel=3), "channels.autonomy_switch_channel"),
    (ChannelConfig(autonomy_switch_channel=1), "channels.autonomy_switch_channel"),
    (ChannelConfig(mode_channel=1), "channels.mode_channel"),
    (ChannelConfig(autonomy_switch_channel=8, mode_channel=8), "channels.autonomy_switch_channel"),
])
def test_channel_problems_name_the_key(channels, key):
    problem = channel_problem(channels)
    assert problem is not None and problem[0] == key
    with pytest.raises(UserError, match=key):
        VehicleLink(LinkConfig(connection="memory"), channels)


@pytest.mark.parametrize("channels", [
    ChannelConfig(),
    ChannelConfig(steering=ch(channel=1, pwm_min=1000, pwm_trim=1100 + MIN_HALF_SPAN_US - 100 + 100, pwm_max=2000)),
    ChannelConfig(steering=ch(channel=9), throttle=ch(channel=12)),
    ChannelConfig(steering=ch(channel=1, reversed=True), throttle=ch(channel=3, pwm_min=1200, pwm_trim=1550,
                                                                     pwm_max=1950)),
])
def test_sane_calibrations_pass(channels):
    assert channel_problem(channels) is None
