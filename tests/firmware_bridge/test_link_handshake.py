"""Handshake, identification, SYSID_MYGCS, telemetry rates and telemetry decoding (lockstep, memory_pair)."""
import math

import pytest
from fb_peer import ARDUPILOT_CONNECT_PARAMS, Rig
from pymavlink.dialects.v20 import ardupilotmega as m

from firmware_bridge.errors import UserError


def test_connect_identifies_ardupilot_rover_and_decodes_telemetry(rig):
    tel = rig.link.telemetry()
    assert tel.link_alive
    assert (tel.autopilot, tel.vehicle_type, tel.system_id) == ("ArduPilot", "GROUND_ROVER", 1)
    assert tel.mode == "MANUAL" and not tel.armed
    assert tel.fix_type == 3 and tel.satellites == 12 and tel.has_fix
    assert tel.lat_deg == pytest.approx(-35.3632610, abs=1e-9)
    assert tel.lon_deg == pytest.approx(149.1652300, abs=1e-9)
    assert tel.alt_m == pytest.approx(584.07)
    assert tel.ground_speed_mps == pytest.approx(1.5)  # vy = 150 cm/s east
    assert tel.course_deg == pytest.approx(90.0)
    assert tel.heading_deg == pytest.approx(90.0)
    assert tel.rc_pwm(7) == 1900 and len(tel.rc_channels_pwm) == 18
    assert tel.battery_voltage_v == pytest.approx(16.2) and tel.battery_remaining_pct == 87
    for stamp in (tel.gps_t_ns, tel.position_t_ns, tel.velocity_t_ns, tel.rc_t_ns, tel.battery_t_ns):
        assert 0 < stamp <= tel.t_mono_ns


def test_course_falls_back_to_gps_cog_when_slow():
    r = Rig()
    r.ap.pos.update(vx=0, vy=5)  # 5 cm/s: direction is noise
    r.ap.gps.update(cog=27000)
    r.connect()
    assert r.link.telemetry().course_deg == pytest.approx(270.0)


def test_unknown_values_are_nan_not_zero():
    r = Rig()
    r.ap.pos.update(hdg=65535)
    r.ap.voltage_mv = 65535
    r.ap.battery_pct = -1
    r.connect()
    tel = r.link.telemetry()
    assert math.isnan(tel.heading_deg) and math.isnan(tel.battery_voltage_v) and math.isnan(tel.battery_remaining_pct)


def test_companion_heartbeat_system_id_and_rate(rig):
    rig.ap.clear()
    rig.pump(5.0)
    hbs = rig.ap.messages("HEARTBEAT")
    assert len(hbs) in (5, 6)  # 1 Hz
    hb = hbs[0]
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (255, 191)
    assert hb.type == m.MAV_TYPE_ONBOARD_CONTROLLER and hb.autopilot == m.MAV_AUTOPILOT_INVALID


def test_message_intervals_requested_and_acked(rig):
    rate = rig.link.cfg.telemetry_rate_hz
    assert rig.ap.intervals[m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT] == pytest.approx(1e6 / rate)
    assert rig.ap.intervals[m.MAVLINK_MSG_ID_RC_CHANNELS] == pytest.approx(1e6 / rate)
    assert rig.ap.intervals[m.MAVLINK_MSG_ID_SYS_STATUS] == pytest.approx(1e6)
    assert rig.ap.streams == {}  # no fallback when every request was accepted


@pytest.mark.parametrize("result", [m.MAV_RESULT_UNSUPPORTED, m.MAV_RESULT_DENIED, None])
def test_request_data_stream_fallback_only_when_refused(result):
    r = Rig()
    r.ap.command_results[m.MAV_CMD_SET_MESSAGE_INTERVAL] = (result, "")
    r.connect()
    assert r.ap.intervals == {}
    assert set(r.ap.streams) == {m.MAV_DATA_STREAM_POSITION, m.MAV_DATA_STREAM_EXTENDED_STATUS,
                                 m.MAV_DATA_STREAM_EXTRA2, m.MAV_DATA_STREAM_RC_CHANNELS}
    assert r.ap.streams[m.MAV_DATA_STREAM_POSITION] == 10


def test_no_heartbeat_times_out_listing_nothing():
    r = Rig()
    r.ap.heartbeat_enabled = r.ap.telemetry_enabled = False
    with pytest.raises(UserError, match=r"no autopilot heartbeat on memory:a within 0.5 s; heard: nothing"):
        r.link.connect(timeout_s=0.5)


def test_timeout_lists_what_was_heard_instead():
    r = Rig(peer_kw=dict(vehicle_type=m.MAV_TYPE_GCS, autopilot=m.MAV_AUTOPILOT_INVALID, sysid=254))
    with pytest.raises(UserError) as e:
        r.link.connect(timeout_s=0.5)
    msg = str(e.value)
    assert "HEARTBEAT from 254/1 (GCS, INVALID)" in msg and "GPS_RAW_INT from 254/1" in msg


def test_timeout_with_garbage_suggests_baud():
    r = Rig()
    r.ap.heartbeat_enabled = r.ap.telemetry_enabled = False
    for _ in range(5):
        r.b.write(b"\x00\x11\x22garbage at the wrong baud\xff")
    with pytest.raises(UserError, match="non-MAVLink bytes"):
        r.link.connect(timeout_s=0.3)


@pytest.mark.parametrize("vtype, name", [(m.MAV_TYPE_QUADROTOR, "QUADROTOR"), (m.MAV_TYPE_FIXED_WING, "FIXED_WING"),
                                         (m.MAV_TYPE_SURFACE_BOAT, "SURFACE_BOAT")])
def test_refuses_non_ground_vehicles(vtype, name):
    r = Rig(peer_kw=dict(vehicle_type=vtype))
    with pytest.raises(UserError, match=f"is a {name} .*not a ground rover"):
        r.link.connect(timeout_s=1.0)


def test_sysid_mygcs_mismatch_is_a_clear_error():
    r = Rig(peer_kw=dict(params={"SYSID_MYGCS": 254.0}))
    with pytest.raises(UserError, match="SYSID_MYGCS=254 but the companion sends as system 255"):
        r.link.connect(timeout_s=3.0)


def test_mav_gcs_sysid_on_ardupilot_47():
    params = dict(ARDUPILOT_CONNECT_PARAMS, MAV_GCS_SYSID=200.0)
    del params["SYSID_MYGCS"]
    r = Rig(link_kw=dict(source_system=200), peer_kw=dict(params=params))
    r.connect()
    assert r.link.telemetry().link_alive


def test_no_param_answer_is_an_error():
    r = Rig(peer_kw=dict(params={}))
    with pytest.raises(UserError, match="did not answer a read of SYSID_MYGCS"):
        r.link.connect(timeout_s=3.0)


def test_px4_rover_skips_sysid_check_and_decodes_px4_modes():
    from firmware_bridge import mavlink_helpers as mh

    r = Rig(peer_kw=dict(autopilot=m.MAV_AUTOPILOT_PX4, params={}))
    r.ap.custom_mode = mh.px4_custom_mode(4, 4)
    r.connect()
    tel = r.link.telemetry()
    assert tel.autopilot == "PX4" and tel.mode == "MISSION"


def test_link_alive_follows_heartbeat_timeout(rig):
    # heartbeat_timeout_s bounds the silence: the last message of any kind from the autopilot counts
    rig.ap.heartbeat_enabled = rig.ap.telemetry_enabled = False
    t = rig.link.telemetry()
    last = max(t.heartbeat_t_ns, t.velocity_t_ns, t.rc_t_ns, t.gps_t_ns, t.battery_t_ns)
    rig.clock.now_ns = last + 1_450_000_000  # heartbeat_timeout_s = 1.5
    assert rig.link.telemetry().link_alive
    rig.clock.now_ns = last + 1_550_000_000
    assert not rig.link.telemetry().link_alive


def test_latest_keeps_newest_message_with_age(rig):
    msg, age = rig.link.latest("GPS_RAW_INT")
    assert msg.satellites_visible == 12 and 0 <= age <= 0.11
    assert rig.link.latest("ATTITUDE") is None


def test_read_param(rig):
    rig.ap.params["RC_OVERRIDE_TIME"] = 0.5
    assert rig.link.read_param("RC_OVERRIDE_TIME") == 0.5
    assert rig.link.read_param("NO_SUCH_PARAM", timeout_s=0.3) is None


# ------------------------------------------------------------------ issue 27: the radio calibration at connect

def test_switch_threshold_outside_the_switch_travel_is_refused_at_connect():
    # A switch calibrated 1000..1800 (its on position at 1800): the default threshold 1700 sits within 100 us
    # of "on", where a worn switch or a trim change reads on or off at random.
    params = dict(ARDUPILOT_CONNECT_PARAMS, RC7_MIN=1000.0, RC7_MAX=1800.0)
    r = Rig(peer_kw=dict(params=params))
    with pytest.raises(UserError, match=r"autonomy_switch_threshold_pwm 1700 is not well inside .*RC7_MIN..RC7_MAX "
                                        r"= 1000..1800 us \(it must lie in 1160..1640\)"):
        r.link.connect(timeout_s=3.0)


def test_switch_threshold_inside_the_travel_connects():
    r = Rig(peer_kw=dict(params=dict(ARDUPILOT_CONNECT_PARAMS, RC7_MIN=982.0, RC7_MAX=2006.0)))
    r.connect()
    assert r.link.telemetry().link_alive


@pytest.mark.parametrize("param, key", [("RC3_REVERSED", "throttle"), ("RC1_REVERSED", "steering")])
def test_reversed_flag_against_rcn_reversed_is_refused_at_connect(param, key):
    # issue 27 item 3: channels.throttle.reversed = true against RC3_REVERSED=0 sent +0.5 as 1300 us and the
    # truck reversed 12.8 m. The link reads RCn_REVERSED at connect and refuses the mismatch.
    import dataclasses

    from firmware_bridge.config import ChannelConfig

    ch = ChannelConfig()
    r = Rig(channels=dataclasses.replace(ch, **{key: dataclasses.replace(getattr(ch, key), reversed=True)}))
    with pytest.raises(UserError, match=f"{param}=0 but channels.{key}.reversed = true"):
        r.link.connect(timeout_s=3.0)
    r2 = Rig(peer_kw=dict(params=dict(ARDUPILOT_CONNECT_PARAMS, **{param: 1.0})))
    with pytest.raises(UserError, match=f"{param}=1 but channels.{key}.reversed = false"):
        r2.link.connect(timeout_s=3.0)


def test_unanswered_calibration_params_are_logged_not_fatal(caplog):
    r = Rig(peer_kw=dict(params={"SYSID_MYGCS": 255.0}))
    r.connect()
    assert "did not answer RC7_MIN, RC7_MAX, RC1_REVERSED, RC3_REVERSED" in caplog.text
