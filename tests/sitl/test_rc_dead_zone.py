"""Our autopilot reads an RC dead zone as ArduPilot does (docs/conformance.md): subtract, then rescale."""
import pytest

from firmware_bridge.config import ServoChannel
from firmware_bridge.pwm import pwm_to_value
from sitl.autopilot.rc_failsafe import dead_zone_value

CAL = ServoChannel(channel=1, pwm_min=1100, pwm_trim=1500, pwm_max=1900, reversed=False)


def test_measured_firmware_figures():
    # The real firmware with RC1_DZ 30 turned a 0.3 override into 0.242 and a 0.1 into 0.027 (docs/ardupilot.md).
    assert dead_zone_value(1500 + 120, CAL, 30) == pytest.approx(0.242, abs=0.002)
    assert dead_zone_value(1500 + 40, CAL, 30) == pytest.approx(0.027, abs=0.002)


@pytest.mark.parametrize("dz", [10, 30, 50])
def test_zero_inside_full_travel_at_the_ends_and_continuous_at_the_edge(dz):
    for pwm in range(1500 - dz, 1500 + dz + 1):
        assert dead_zone_value(pwm, CAL, dz) == 0.0
    assert dead_zone_value(1900, CAL, dz) == 1.0 and dead_zone_value(1100, CAL, dz) == -1.0
    assert 0 < dead_zone_value(1500 + dz + 1, CAL, dz) < 0.01
    assert -0.01 < dead_zone_value(1500 - dz - 1, CAL, dz) < 0
    assert dead_zone_value(2100, CAL, dz) == 1.0  # clamped past the end


def test_reversed_channel_and_no_dead_zone_matches_the_plain_mapping():
    rev = ServoChannel(channel=1, pwm_min=1100, pwm_trim=1500, pwm_max=1900, reversed=True)
    assert dead_zone_value(1700, rev, 30) == -dead_zone_value(1700, CAL, 30)
    for pwm in (1100, 1300, 1500, 1620, 1900):
        assert dead_zone_value(pwm, CAL, 0) == pytest.approx(pwm_to_value(pwm, CAL), abs=1e-9)
