"""Controls out: PWM per channel, release semantics, engagement gating, MANUAL_CONTROL, arming and modes."""
import pytest
from fb_peer import ARDUPILOT_CONNECT_PARAMS, Rig
from pymavlink.dialects.v20 import ardupilotmega as m

from firmware_bridge import mavlink_helpers as mh
from firmware_bridge.config import ChannelConfig, ServoChannel
from firmware_bridge.errors import UserError
from firmware_bridge.types import Controls


def engaged_rig(**kw):
    r = Rig(**kw)
    r.ap.armed = True
    return r.connect()


def last_override(r):
    return r.ap.messages("RC_CHANNELS_OVERRIDE")[-1]


CALIBRATIONS = [
    # steering, throttle, controls, expected (steer pwm, throttle pwm)
    (ServoChannel(channel=1), ServoChannel(channel=3), (0.0, 0.0), (1500, 1500)),
    (ServoChannel(channel=1), ServoChannel(channel=3), (1.0, 0.5), (1900, 1700)),
    (ServoChannel(channel=1, reversed=True), ServoChannel(channel=3), (1.0, -0.5), (1100, 1300)),
    (ServoChannel(channel=2, pwm_min=1000, pwm_trim=1480, pwm_max=2000), ServoChannel(channel=4, pwm_min=1200,
     pwm_trim=1550, pwm_max=1950), (-0.5, 0.25), (1240, 1650)),
    (ServoChannel(channel=10), ServoChannel(channel=3), (0.5, 0.0), (1700, 1500)),
]


@pytest.mark.parametrize("steer_ch, thr_ch, ctl, want", CALIBRATIONS)
def test_pwm_per_channel_for_calibration(steer_ch, thr_ch, ctl, want):
    # The autopilot's RCn_REVERSED match the config's (connect refuses a mismatch).
    params = dict(ARDUPILOT_CONNECT_PARAMS, **{"RC%d_REVERSED" % c.channel: float(c.reversed) for c in (steer_ch, thr_ch)})
    r = engaged_rig(channels=ChannelConfig(steering=steer_ch, throttle=thr_ch), peer_kw=dict(params=params))
    sent = r.link.send_controls(Controls(steer=ctl[0], throttle=ctl[1], engaged=True))
    assert sent.engaged and (sent.steer, sent.throttle) == ctl
    r.pump(0.02)
    msg = last_override(r)
    assert (msg.get_srcSystem(), msg.get_srcComponent()) == (255, 191)
    assert (msg.target_system, msg.target_component) == (1, 1)
    vals = [getattr(msg, f"chan{i}_raw") for i in range(1, 19)]
    assert vals[steer_ch.channel - 1] == want[0]
    assert vals[thr_ch.channel - 1] == want[1]
    for i, v in enumerate(vals, start=1):
        if i not in (steer_ch.channel, thr_ch.channel):
            assert v == (mh.UINT16_MAX if i <= 8 else 0)  # "leave unchanged"
    assert r.ap.overrides == {steer_ch.channel: want[0], thr_ch.channel: want[1]}


def test_one_frame_per_send_controls_call(rig):
    rig.ap.armed = True
    rig.pump(1.1)
    rig.ap.clear()
    for i in range(30):
        rig.link.send_controls(Controls(steer=0.01 * i, throttle=0.1, engaged=True))
        rig.pump(1 / 30.0, dt_s=1 / 30.0)
    got = rig.ap.messages("RC_CHANNELS_OVERRIDE")
    assert len(got) == 30
    assert [g.chan1_raw for g in got] == [round(1500 + 4 * i) for i in range(30)]


def test_release_on_disengage_hands_channels_back():
    r = engaged_rig()
    r.link.send_controls(Controls(steer=0.3, throttle=0.2, engaged=True))
    r.pump(0.02)
    assert r.ap.overrides == {1: 1620, 3: 1580}
    sent = r.link.send_controls(Controls(steer=0.3, throttle=0.2, engaged=False))
    assert not sent.engaged and sent.steer == 0.0 and sent.throttle == 0.0
    r.pump(0.02)
    rel = last_override(r)
    assert rel.chan1_raw == 0 and rel.chan3_raw == 0 and rel.chan2_raw == mh.UINT16_MAX
    assert r.ap.overrides == {}
    texts = [t.text for t in r.ap.messages("STATUSTEXT")]
    assert "companion ON: engaged" in texts and "companion off: released by the companion" in texts


def test_release_of_channels_above_8_uses_uint16_max_minus_1():
    r = engaged_rig(channels=ChannelConfig(steering=ServoChannel(channel=9), throttle=ServoChannel(channel=12)))
    r.link.send_controls(Controls(steer=0.5, throttle=0.5, engaged=True))
    r.pump(0.02)
    assert r.ap.overrides == {9: 1700, 12: 1700}
    r.link.release()
    r.pump(0.02)
    rel = last_override(r)
    assert rel.chan9_raw == mh.UINT16_MAX - 1 and rel.chan12_raw == mh.UINT16_MAX - 1 and rel.chan10_raw == 0
    assert r.ap.overrides == {}


@pytest.mark.parametrize(
    "setup, reason",
    [
        (lambda ap: setattr(ap, "armed", False), "not armed"),
        (lambda ap: setattr(ap, "custom_mode", 4), "mode HOLD, not MANUAL"),
        (lambda ap: ap.rc.__setitem__(6, 1100), "autonomy switch off (ch7 1100 us)"),
        (lambda ap: ap.rc.__setitem__(6, 1700), "autonomy switch off (ch7 1700 us)"),  # threshold is exclusive
        (lambda ap: ap.rc.__setitem__(6, 0), "no RC input on autonomy switch ch7"),
        (lambda ap: (setattr(ap, "heartbeat_enabled", False), setattr(ap, "telemetry_enabled", False)), "link lost"),
    ],
)
def test_engagement_gates_release_and_announce(setup, reason):
    r = engaged_rig()
    assert r.link.engagement() == (True, "engaged")
    assert r.link.send_controls(Controls(steer=0.2, throttle=0.2, engaged=True)).engaged
    setup(r.ap)
    r.pump(1.7)
    assert r.link.engagement() == (False, reason)
    r.ap.clear()
    sent = r.link.send_controls(Controls(steer=0.2, throttle=0.2, engaged=True))
    assert not sent.engaged
    r.pump(0.02)
    assert last_override(r).chan1_raw == 0
    texts = [t.text for t in r.ap.messages("STATUSTEXT")]
    assert texts == [f"companion off: {reason}"]
    assert r.ap.messages("STATUSTEXT")[0].severity == m.MAV_SEVERITY_WARNING


def test_switch_just_above_threshold_engages():
    r = Rig()
    r.ap.armed = True
    r.ap.rc[6] = 1701
    r.connect()
    assert r.link.engagement() == (True, "engaged")


def test_allowed_modes_configurable():
    r = Rig(link_kw=dict(allowed_modes=("MANUAL", "ACRO")))
    r.ap.armed, r.ap.custom_mode = True, 1
    r.connect()
    assert r.link.engagement()[0]


def test_nonfinite_controls_release():
    r = engaged_rig()
    assert not r.link.send_controls(Controls(steer=float("nan"), throttle=0.1, engaged=True)).engaged
    r.pump(0.02)
    assert last_override(r).chan1_raw == 0


@pytest.mark.parametrize("steer, throttle", [(1.2, 0.1), (0.0, -1.01), (-7.0, 0.0)])
def test_out_of_range_controls_release_not_clamp(steer, throttle):
    """The safety layer owns the range and clamps; the link only checks it: out of range is a release."""
    r = engaged_rig()
    assert r.link.send_controls(Controls(steer=0.5, throttle=0.1, engaged=True)).engaged
    r.pump(0.02)
    assert last_override(r).chan1_raw != 0
    sent = r.link.send_controls(Controls(steer=steer, throttle=throttle, engaged=True))
    assert not sent.engaged
    r.pump(0.02)
    assert last_override(r).chan1_raw == 0
    assert r.link.send_controls(Controls(steer=1.0, throttle=-1.0, engaged=True)).engaged  # the ends are in range


def test_manual_control_ardupilot_maps_onto_rc_calibration():
    ch = ChannelConfig(steering=ServoChannel(channel=1, pwm_min=1000, pwm_trim=1500, pwm_max=2000),
                       throttle=ServoChannel(channel=3, pwm_min=1100, pwm_trim=1520, pwm_max=1900))
    r = engaged_rig(link_kw=dict(control_message="manual_control"), channels=ch)
    r.link.send_controls(Controls(steer=0.5, throttle=0.0, engaged=True))
    r.pump(0.02)
    mc = r.ap.messages("MANUAL_CONTROL")[-1]
    # ArduPilot: pwm = min + (max - min) * (v + 1000) / 2000 must give the calibrated PWM back
    assert mc.target == 1 and mc.y == 500
    assert 1100 + (1900 - 1100) * (mc.z + 1000) / 2000 == pytest.approx(1520, abs=1)
    assert r.ap.messages("RC_CHANNELS_OVERRIDE") == []
    r.link.release()
    r.pump(0.02)
    rel = r.ap.messages("MANUAL_CONTROL")[-1]
    assert (rel.x, rel.y, rel.z, rel.r) == (mh.INT16_MAX,) * 4


def test_manual_control_px4_throttle_500_is_stop():
    r = Rig(link_kw=dict(control_message="manual_control"), peer_kw=dict(autopilot=m.MAV_AUTOPILOT_PX4, params={}))
    r.ap.armed = True
    r.ap.custom_mode = mh.px4_custom_mode(1)  # PX4 MANUAL
    r.connect()
    for thr, z in ((0.0, 500), (1.0, 1000), (-1.0, 0), (0.5, 750)):
        r.link.send_controls(Controls(steer=-1.0, throttle=thr, engaged=True))
        r.pump(0.02)
        mc = r.ap.messages("MANUAL_CONTROL")[-1]
        assert (mc.y, mc.z) == (-1000, z)
    n = len(r.ap.messages("MANUAL_CONTROL"))
    r.link.release()  # PX4: release = stop sending
    r.pump(0.02)
    assert len(r.ap.messages("MANUAL_CONTROL")) == n


def test_arm_disarm_with_ack(rig):
    rig.link.arm(True)
    assert rig.ap.armed
    rig.pump(1.1)
    assert rig.link.telemetry().armed
    rig.link.arm(False)
    assert not rig.ap.armed
    cmd = rig.ap.messages("COMMAND_LONG")[-1]
    assert cmd.command == m.MAV_CMD_COMPONENT_ARM_DISARM and cmd.param1 == 0.0


def test_arm_refusal_carries_statustext_reason(rig):
    rig.ap.command_results[m.MAV_CMD_COMPONENT_ARM_DISARM] = (m.MAV_RESULT_FAILED, "PreArm: GPS 1: Bad fix")
    with pytest.raises(UserError, match=r"arm refused by the autopilot \(FAILED\): PreArm: GPS 1: Bad fix"):
        rig.link.arm(True)


def test_arm_without_ack_times_out_after_retries(rig):
    rig.ap.command_results[m.MAV_CMD_COMPONENT_ARM_DISARM] = (None, "")
    with pytest.raises(UserError, match="no COMMAND_ACK"):
        rig.link.arm(True, timeout_s=1.5)
    tries = [c for c in rig.ap.messages("COMMAND_LONG") if c.command == m.MAV_CMD_COMPONENT_ARM_DISARM]
    assert [c.confirmation for c in tries] == [0, 1, 2]


def test_set_mode_by_name(rig):
    rig.link.set_mode("hold")
    assert rig.ap.custom_mode == 4
    rig.link.set_mode("GUIDED")
    assert rig.ap.custom_mode == 15
    rig.pump(1.1)
    assert rig.link.telemetry().mode == "GUIDED"
    with pytest.raises(UserError, match="mode 'LOITERING' unknown for this autopilot: use one of MANUAL, ACRO"):
        rig.link.set_mode("LOITERING")


def test_set_mode_refused(rig):
    rig.ap.command_results[m.MAV_CMD_DO_SET_MODE] = (m.MAV_RESULT_DENIED, "")
    with pytest.raises(UserError, match=r"set mode AUTO refused by the autopilot \(DENIED\): no reason given"):
        rig.link.set_mode("AUTO")


def test_px4_set_mode_sends_main_and_sub_mode():
    r = Rig(peer_kw=dict(autopilot=m.MAV_AUTOPILOT_PX4, params={})).connect()
    r.link.set_mode("MISSION")
    assert r.ap.custom_mode == mh.px4_custom_mode(4, 4)


def test_named_values_and_chunked_statustext(rig):
    rig.link.send_named_float("steer", 0.25)
    rig.link.send_named_int("command", 3)
    rig.link.statustext("x" * 120, severity=4)
    rig.pump(0.02)
    nf = rig.ap.messages("NAMED_VALUE_FLOAT")[-1]
    ni = rig.ap.messages("NAMED_VALUE_INT")[-1]
    assert (nf.name, nf.value) == ("steer", 0.25) and (ni.name, ni.value) == ("command", 3)
    chunks = [t for t in rig.ap.messages("STATUSTEXT") if t.text.startswith("x")]
    assert [len(c.text) for c in chunks] == [50, 50, 20]
    assert len({c.id for c in chunks}) == 1 and chunks[0].id != 0 and [c.chunk_seq for c in chunks] == [0, 1, 2]
    with pytest.raises(ValueError):
        rig.link.send_named_float("much_too_long", 1.0)
