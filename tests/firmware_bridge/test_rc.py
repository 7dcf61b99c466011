"""RC plausibility and the autonomy switch filter: range sweeps across each limit, persistence, and the
issue-17 reproduction (a forged ch7 = 60000 or a forged "on" between the receiver's "off" frames)."""
import pytest
from fb_peer import Rig
from pymavlink.dialects.v20 import ardupilotmega as m

from firmware_bridge import mavlink_helpers as mh
from firmware_bridge.rc import (
    RC_PLAUSIBLE_MAX_US,
    RC_PLAUSIBLE_MIN_US,
    SWITCH_CONFIRM_FRAMES,
    SWITCH_CONFIRM_S,
    SWITCH_MAX_GAP_S,
    SwitchFilter,
    implausible_channel,
    plausible_pwm,
)
from firmware_bridge.types import Controls, Telemetry

MS = 1_000_000


def frame(ch7, others=1500, n=16):
    chans = [others] * n
    chans[6] = ch7
    return chans


@pytest.mark.parametrize("pwm, ok", [(0, False), (1, False), (RC_PLAUSIBLE_MIN_US - 1, False),
                                     (RC_PLAUSIBLE_MIN_US, True), (1500, True), (RC_PLAUSIBLE_MAX_US, True),
                                     (RC_PLAUSIBLE_MAX_US + 1, False), (60000, False), (65535, False)])
def test_plausible_pwm_boundaries(pwm, ok):
    assert plausible_pwm(pwm) is ok


def test_implausible_channel_names_the_first_bad_one():
    assert implausible_channel([1500, 0, 65535, 1900]) is None  # 0 / 65535 = no input, not a forgery
    assert implausible_channel([1500, 2201, 60000]) == (2, 2201)
    assert implausible_channel([799]) == (1, 799)


def held(f, pwm_frames, t0_ns=0, period_ms=100):
    for i, chans in enumerate(pwm_frames):
        f.update(chans, t0_ns + i * period_ms * MS)
    return f.state()


def test_switch_on_only_after_it_held():
    f = SwitchFilter(7, 1700)
    assert f.state() == (False, "no RC input on autonomy switch ch7")
    on, why = held(f, [frame(1900)] * SWITCH_CONFIRM_FRAMES)  # 3 frames span 0.2 s < 0.3 s
    assert not on and "confirming" in why
    f.update(frame(1900), int(SWITCH_CONFIRM_S * 1e9))
    assert f.state() == (True, "engaged")
    f.update(frame(1100), int(SWITCH_CONFIRM_S * 1e9) + 100 * MS)  # off is immediate
    assert f.state() == (False, "autonomy switch off (ch7 1100 us)")


def test_confirmation_needs_frames_not_only_time():
    f = SwitchFilter(7, 1700)
    f.update(frame(1900), 0)
    f.update(frame(1900), 900 * MS)  # two frames 0.9 s apart: time is there, the frames are not
    assert not f.state()[0]
    f.update(frame(1900), 1000 * MS)
    assert f.state()[0]


def test_a_gap_in_the_rc_stream_needs_a_new_confirmation():
    f = SwitchFilter(7, 1700)
    assert held(f, [frame(1900)] * 5)[0]
    f.update(frame(1900), 400 * MS + int(SWITCH_MAX_GAP_S * 1e9) + 1)
    assert f.state()[0] is False and "confirming" in f.state()[1]
    g = SwitchFilter(7, 1700)
    assert held(g, [frame(1900)] * 5)[0]
    g.update(frame(1900), 400 * MS + int(SWITCH_MAX_GAP_S * 1e9))  # at the limit: still the same stream
    assert g.state()[0]


@pytest.mark.parametrize("ch7", [RC_PLAUSIBLE_MAX_US + 1, 4000, 60000, RC_PLAUSIBLE_MIN_US - 1])
def test_out_of_range_switch_never_engages(ch7):
    f = SwitchFilter(7, 1700)
    on, why = held(f, [frame(ch7)] * 50)
    assert not on and f"ch7 {ch7} us" in why and "implausible" in why


@pytest.mark.parametrize("ch7", [RC_PLAUSIBLE_MAX_US, 1701])
def test_in_range_on_values_engage(ch7):
    assert held(SwitchFilter(7, 1700), [frame(ch7)] * 10)[0]


@pytest.mark.parametrize("bad", [RC_PLAUSIBLE_MAX_US + 1, 60000, RC_PLAUSIBLE_MIN_US - 1, 3])
def test_any_absurd_channel_in_the_frame_counts_as_off(bad):
    f = SwitchFilter(7, 1700)
    assert held(f, [frame(1900)] * 10)[0]
    chans = frame(1900)
    chans[2] = bad  # throttle channel absurd, switch fine: not a receiver's frame
    f.update(chans, 2_000 * MS)
    assert f.state()[0] is False and f.rejected_frames == 1
    # ... and the switch has to be confirmed afresh afterwards
    f.update(frame(1900), 2_100 * MS)
    assert f.state()[0] is False


def test_forged_on_frames_between_the_receivers_off_frames_never_engage():
    f = SwitchFilter(7, 1700)
    t = 0
    for _ in range(100):  # receiver at 10 Hz reads off; a forger sends "on" at 90 Hz in between
        f.update(frame(1000), t)
        for k in range(1, 10):
            f.update(frame(1900), t + k * 10 * MS)
            assert not f.state()[0]
        t += 100 * MS


def test_flip_with_sticks_untouched_engages_and_glitch_resets():
    f = SwitchFilter(7, 1700)
    frames = [frame(1000)] * 5 + [frame(1900)] * 5
    assert held(f, frames)[0]
    g = SwitchFilter(7, 1700)
    assert not held(g, [frame(1900), frame(1900), frame(1000), frame(1900), frame(1900)])[0]


def test_telemetry_rc_pwm_hides_implausible_values():
    t = Telemetry(rc_channels_pwm=(1500, 60000, 0, 799, 800))
    assert [t.rc_pwm(i) for i in range(1, 6)] == [1500, None, None, None, 800]


# ---------------------------------------------------------------- through the link (issue 17 item 1)

def test_forged_ch7_60000_never_engages_the_link():
    r = Rig()
    r.ap.armed = True
    r.ap.rc[6] = 1000  # the real switch is off
    r.connect()
    forger = mh.new_codec(r.b, 1, 1)  # unsigned link, valid CRC, speaks as the autopilot
    engaged = 0
    for _ in range(60):
        chans = list(r.ap.rc)
        chans[6] = 60000
        forger.send(m.MAVLink_rc_channels_message(0, 18, *chans, 200))
        r.pump(0.05)
        engaged += r.link.engagement()[0]
        engaged += r.link.send_controls(Controls(steer=0.1, throttle=0.2, engaged=True)).engaged
    assert engaged == 0
    assert r.ap.overrides == {}


def test_forged_plausible_on_between_real_off_frames_never_engages_the_link():
    r = Rig()
    r.ap.armed = True
    r.ap.rc[6] = 1000
    r.connect()
    forger = mh.new_codec(r.b, 1, 1)
    chans = list(r.ap.rc)
    chans[6] = 1900
    for _ in range(200):
        forger.send(m.MAVLink_rc_channels_message(0, 18, *chans, 200))
        r.pump(0.01)
        assert not r.link.engagement()[0]


def test_real_flip_engages_the_link_within_confirm_time():
    r = Rig()
    r.ap.armed = True
    r.ap.rc[6] = 1000
    r.connect()
    assert not r.link.engagement()[0]
    r.ap.rc[6] = 1900
    waited = 0.0
    while not r.link.engagement()[0] and waited < 2.0:
        r.pump(0.01)
        waited += 0.01
    assert SWITCH_CONFIRM_S <= waited <= SWITCH_CONFIRM_S + 0.25  # + up to two 10 Hz RC frames


def test_sweep_every_channel_value_across_both_limits():
    """Layer-2 style sweep: a steady frame engages iff every channel is a value a receiver reports."""
    for pwm in range(RC_PLAUSIBLE_MIN_US - 50, RC_PLAUSIBLE_MAX_US + 51):
        for ch in (1, 3, 7, 16):
            f = SwitchFilter(7, 1700)
            frames = []
            for _ in range(5):
                chans = frame(1900)
                chans[ch - 1] = pwm
                frames.append(chans)
            on = held(f, frames)[0]
            switch_on = pwm > 1700 if ch == 7 else True
            assert on is (plausible_pwm(pwm) and switch_on), (ch, pwm)


def test_sweep_hold_time_across_the_confirmation():
    for hold_ms in range(0, 601, 10):
        f = SwitchFilter(7, 1700)
        n = hold_ms // 10 + 1
        for i in range(n):  # RC frames every 10 ms for hold_ms
            f.update(frame(1900), i * 10 * MS)
        assert f.state()[0] is (hold_ms >= SWITCH_CONFIRM_S * 1000 and n >= SWITCH_CONFIRM_FRAMES), hold_ms
