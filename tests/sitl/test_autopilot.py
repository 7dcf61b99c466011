"""SimAutopilot speaks MAVLink 2 like ArduPilot Rover: a pymavlink "ground station" over memory_pair,
on a simulated clock, checks heartbeat, streams, commands, arming, modes, RC override rules, failsafes,
missions and signing. Every wait is bounded in simulated seconds."""
import hashlib
import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from firmware_bridge.errors import UserError
from firmware_bridge.transport import memory_pair
from sitl.autopilot import MODE_NUMBERS, SimAutopilot, SimClock, load_signing_key, parse_rc_assignments
from sitl.vehicle import BicycleModel

HOME = (47.397742, 8.545594)
DT = 0.01


class _W:
    def __init__(self, t):
        self.t = t

    def write(self, b):
        self.t.write(bytes(b))


class Gcs:
    """A minimal ground station on one link of the autopilot, stepping it on a simulated clock."""

    def __init__(self, ap, clock, sysid=255, compid=190, key=None):
        self.ap, self.clock = ap, clock
        a, b = memory_pair()
        ap.add_link(a)
        self.t = b
        self.mav = mavlink.MAVLink(_W(b), srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = int((1.8e9 - 1420070400) * 1e5)
        self.inbox = []

    def pump(self, seconds=DT):
        for _ in range(max(1, int(round(seconds / DT)))):
            self.clock.advance(DT)
            self.ap.step(DT)
            self.inbox += [m for m in (self.mav.parse_buffer(self.t.read(0)) or []) if m.get_type() != "BAD_DATA"]

    def wait(self, mtype, cond=lambda m: True, max_s=3.0):
        """First received message of ``mtype`` satisfying ``cond`` (removed from the inbox), else None."""
        for _ in range(int(max_s / DT) + 1):
            for i, m in enumerate(self.inbox):
                if m.get_type() == mtype and cond(m):
                    del self.inbox[i]
                    return m
            self.pump()
        return None

    def fresh(self, mtype, max_s=3.0):
        """The next ``mtype`` sent from now on (stale ones dropped)."""
        self.drain()
        return self.wait(mtype, max_s=max_s)

    def drain(self):
        self.t.read(0)
        self.inbox.clear()

    def command(self, cmd, *params, max_s=1.0):
        p = list(params) + [0.0] * (7 - len(params))
        self.inbox.clear()
        self.mav.command_long_send(1, 1, cmd, 0, *p)
        ack = self.wait("COMMAND_ACK", lambda m: m.command == cmd, max_s)
        assert ack is not None, "no COMMAND_ACK for %d" % cmd
        return ack.result

    def count(self, mtype, seconds):
        self.inbox.clear()
        self.pump(seconds)
        return sum(1 for m in self.inbox if m.get_type() == mtype)


@pytest.fixture
def sim():
    clock = SimClock()
    ap = SimAutopilot(BicycleModel(), *HOME, clock=clock)
    return ap, Gcs(ap, clock)


def test_heartbeat_identifies_an_ardupilot_rover_at_1hz(sim):
    ap, g = sim
    hb = g.wait("HEARTBEAT")
    assert hb.type == mavlink.MAV_TYPE_GROUND_ROVER and hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == MODE_NUMBERS["MANUAL"]
    assert hb.get_msgbuf()[0] == 0xFD  # MAVLink 2 framing
    assert g.count("HEARTBEAT", 5.0) in (5, 6)


def test_set_message_interval_changes_only_that_links_rate(sim):
    ap, g = sim
    other = Gcs(ap, g.clock, sysid=254)
    assert g.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 50_000) == 0
    assert g.count("GLOBAL_POSITION_INT", 2.0) in range(38, 42)  # 20 Hz
    other.drain()
    other.pump(2.0)  # the other link keeps the 10 Hz default
    assert sum(1 for m in other.inbox if m.get_type() == "GLOBAL_POSITION_INT") in range(18, 22)
    assert g.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, -1) == 0
    assert g.count("GLOBAL_POSITION_INT", 1.0) == 0
    assert g.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000) == mavlink.MAV_RESULT_DENIED


def test_request_data_stream_sets_group_rates(sim):
    ap, g = sim
    g.mav.request_data_stream_send(1, 1, mavlink.MAV_DATA_STREAM_EXTRA1, 25, 1)  # ATTITUDE
    g.pump(0.05)
    assert g.count("ATTITUDE", 2.0) in range(48, 52)
    g.mav.request_data_stream_send(1, 1, mavlink.MAV_DATA_STREAM_ALL, 0, 0)
    g.pump(0.05)
    assert g.count("ATTITUDE", 1.0) == 0 and g.count("GPS_RAW_INT", 1.0) == 0
    assert g.count("HEARTBEAT", 2.0) >= 1  # the heartbeat is not a stream


def test_request_message_autopilot_version_and_home(sim):
    ap, g = sim
    assert g.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
    msgs = [m for m in g.inbox if m.get_type() == "AUTOPILOT_VERSION"]
    assert msgs and msgs[0].capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert msgs[0].capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    assert g.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION) == 0
    home = g.wait("HOME_POSITION")
    assert home.latitude == pytest.approx(HOME[0] * 1e7, abs=2) and home.longitude == pytest.approx(HOME[1] * 1e7, abs=2)


def test_unknown_command_is_unsupported_and_command_int_works(sim):
    ap, g = sim
    assert g.command(mavlink.MAV_CMD_DO_SET_SERVO, 5, 1500) == mavlink.MAV_RESULT_UNSUPPORTED
    g.inbox.clear()
    g.mav.command_int_send(1, 1, 0, mavlink.MAV_CMD_DO_SET_MODE, 0, 0, 1, MODE_NUMBERS["HOLD"], 0, 0, 0, 0, 0)
    ack = g.wait("COMMAND_ACK", lambda m: m.command == mavlink.MAV_CMD_DO_SET_MODE)
    assert ack.result == 0 and ap.mode == "HOLD"


def test_telemetry_tracks_the_vehicle(sim):
    ap, g = sim
    ap.vehicle.reset(x_m=10.0, y_m=20.0, yaw_rad=math.pi / 2, speed_mps=0.0)  # facing north
    g.pump(0.5)
    pos = g.fresh("GLOBAL_POSITION_INT")
    lat, lon = ap.frame.to_geodetic(10.0, 20.0)
    assert pos.lat == pytest.approx(lat * 1e7, abs=3) and pos.lon == pytest.approx(lon * 1e7, abs=3)
    assert pos.hdg in (0, 35999)
    att = g.fresh("ATTITUDE")
    assert att.yaw == pytest.approx(0.0, abs=1e-6)
    gps = g.fresh("GPS_RAW_INT")
    assert gps.fix_type == 3 and gps.satellites_visible == 10
    st = g.fresh("SYS_STATUS")
    assert st.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_SENSOR_GPS


def test_gps_lag_and_rate_and_ekf_position_has_no_lag():
    clock = SimClock()
    ap = SimAutopilot(BicycleModel(), *HOME, clock=clock)
    g = Gcs(ap, clock)
    ap.params.set("SIM_GPS_LAG_MS", 200)
    ap.vehicle.reset(speed_mps=2.0)  # east at 2 m/s, coasting slowly
    ap.rc.set(3, 1500)
    samples = set()
    for _ in range(100):
        g.pump(DT)
        samples.add(ap.gps.t_ns)
    assert len(samples) in (5, 6)  # 5 Hz over 1 s
    s = ap.vehicle.state
    lagged = ap.sensors.truth_at(ap.gps.measured_t_ns)
    assert ap.gps.east_m == pytest.approx(lagged[1])
    assert (clock() - ap.gps.measured_t_ns) >= 200e6
    est = ap.estimate_enu(clock())
    assert est[0] == pytest.approx(s.x_m, abs=1e-6)


def test_gps_noise_is_configurable():
    clock = SimClock()
    ap = SimAutopilot(BicycleModel(), *HOME, clock=clock, seed=1)
    ap.params.set("SIM_GPS_NOISE", 1.5)
    errs = []
    for _ in range(500):
        clock.advance(DT)
        ap.step(DT)
        errs.append(ap.gps.east_m)
    sd = (sum(e * e for e in errs[::20]) / len(errs[::20])) ** 0.5
    assert 0.8 < sd < 2.5


def test_arming_needs_a_gps_fix_and_says_why():
    clock = SimClock()
    ap = SimAutopilot(BicycleModel(), *HOME, clock=clock)
    g = Gcs(ap, clock)
    ap.params.set("SIM_GPS_DISABLE", 1)
    g.pump(0.5)
    assert g.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_FAILED
    g.pump(0.05)
    assert not ap.armed
    assert any("PreArm: GPS" in t for _, t in ap.statustexts)
    assert g.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196) == 0  # forced
    assert ap.armed
    assert g.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == 0 and not ap.armed


def test_arm_sets_heartbeat_flag(sim):
    ap, g = sim
    g.pump(0.3)
    assert g.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    hb = g.wait("HEARTBEAT", lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    assert hb is not None and hb.system_status == mavlink.MAV_STATE_ACTIVE


def test_set_mode_message_and_mode_switch(sim):
    ap, g = sim
    g.mav.set_mode_send(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_NUMBERS["HOLD"])
    assert g.wait("COMMAND_ACK", lambda m: m.command == mavlink.MAV_CMD_DO_SET_MODE).result == 0
    assert ap.mode == "HOLD"
    assert g.wait("HEARTBEAT", lambda m: m.custom_mode == 4) is not None
    ap.rc.set(8, 1800)  # mode switch position 6 = MODE6 (RTL by default)
    g.pump(0.1)
    assert ap.mode == "RTL"
    ap.rc.set(8, 1100)  # position 1 = MODE1 = MANUAL
    g.pump(0.1)
    assert ap.mode == "MANUAL"
    assert g.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 77) == mavlink.MAV_RESULT_FAILED


def _armed_manual(ap, g):
    g.pump(0.3)
    assert g.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    assert ap.mode == "MANUAL"


def _override(g, steer=65535, thr=65535, ch7=65535):
    g.mav.rc_channels_override_send(1, 1, steer, 65535, thr, 65535, 65535, 65535, ch7, 65535)


def test_rc_override_from_mygcs_drives_the_truck(sim):
    ap, g = sim
    _armed_manual(ap, g)
    for _ in range(100):  # 1 s of 1900 us throttle (= +1 -> full ESC), straight
        _override(g, 1500, 1700)
        g.pump(DT)
    # RC3_DZ 30 (the sim's default, as ArduPilot's): 1700 is 170 us past the dead zone's edge of 370 -> 0.459.
    assert ap.servo_pwm[2] == 1684 and ap.servo_pwm[0] == 1500
    assert ap.state.speed_mps > 1.0 and ap.state.x_m > 0.3
    rc = g.fresh("RC_CHANNELS")
    assert rc.chan3_raw == 1700
    vfr = g.fresh("VFR_HUD")
    assert vfr.groundspeed == pytest.approx(ap.state.speed_mps, abs=0.3)


def test_rc_override_from_another_sysid_is_ignored():
    clock = SimClock()
    ap = SimAutopilot(BicycleModel(), *HOME, clock=clock)
    g = Gcs(ap, clock, sysid=254)
    _armed_manual(ap, g)
    _override(g, 1900, 1900)
    g.pump(0.2)
    assert not ap.overrides and ap.servo_pwm[2] == 1500


def test_override_expires_after_rc_override_time(sim):
    ap, g = sim
    _armed_manual(ap, g)
    ap.params.set("RC_OVERRIDE_TIME", 0.5)
    _override(g, 1800, 1600)
    g.pump(0.3)
    assert ap.overrides == {1: 1800, 3: 1600}
    g.pump(0.3)  # 0.6 s since the last override
    assert not ap.overrides and ap.rc_in[0] == ap.rc.get(1)


def test_override_release_and_ignore_values(sim):
    ap, g = sim
    _override(g, 1800, 1600, 1900)
    g.pump(0.05)
    assert ap.overrides == {1: 1800, 3: 1600, 7: 1900}
    _override(g, 0)  # 0 releases channel 1; UINT16_MAX leaves the others
    g.pump(0.05)
    assert ap.overrides == {3: 1600, 7: 1900}


def test_override_time_zero_disables_overrides(sim):
    ap, g = sim
    ap.params.set("RC_OVERRIDE_TIME", 0)
    _override(g, 1800)
    g.pump(0.05)
    assert not ap.overrides


def test_manual_control_maps_y_steering_z_throttle(sim):
    ap, g = sim
    g.mav.manual_control_send(1, 32767, 1000, 0, 0, 0)  # x unused, y full right, z neutral
    g.pump(0.05)
    assert ap.overrides[1] == 1900 and ap.overrides[3] == 1500


def test_disarmed_or_hold_outputs_trim(sim):
    ap, g = sim
    _override(g, 1900, 1900)
    g.pump(0.1)
    assert ap.servo_pwm[0] == 1500 and ap.servo_pwm[2] == 1500 and ap.state.speed_mps == 0.0


def test_gcs_failsafe_puts_the_truck_in_hold(sim):
    ap, g = sim
    ap.params.set("FS_GCS_ENABLE", 1)
    ap.params.set("FS_GCS_TIMEOUT", 1.0)
    ap.params.set("FS_TIMEOUT", 0.5)
    _armed_manual(ap, g)
    for _ in range(10):
        g.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        g.pump(0.1)
    assert ap.mode == "MANUAL" and not ap.failsafe
    g.pump(1.2)  # heartbeats stopped: GCS lost after 1 s
    assert ap.failsafe == "GCS" and ap.mode == "MANUAL"
    g.pump(0.5)
    assert ap.mode == "HOLD"
    assert any("Failsafe" in t for _, t in ap.statustexts)
    g.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    g.pump(0.05)
    assert ap.failsafe == ""


def test_radio_failsafe_when_transmitter_lost(sim):
    ap, g = sim
    _armed_manual(ap, g)
    ap.rc.connected = False
    g.pump(2.0)
    assert ap.failsafe == "RC" and ap.mode == "HOLD"


def test_rc_assignments_parse():
    assert parse_rc_assignments(["7=1900", "8=1100"]) == [(7, 1900), (8, 1100)]
    for bad in ("7:1900", "0=1500", "7=3000", "x=1"):
        with pytest.raises(UserError, match="--rc"):
            parse_rc_assignments([bad])


# ----------------------------------------------------------------------------- missions

def _upload(g, items, mission_type=0, skip_first_reply=False):
    """GCS side of the upload: answer MISSION_REQUEST_INT until MISSION_ACK; returns the ACK."""
    g.inbox.clear()
    g.mav.mission_count_send(1, 1, len(items), mission_type)
    skipped = False
    for _ in range(300):
        g.pump(DT)
        for m in list(g.inbox):
            g.inbox.remove(m)
            if m.get_type() == "MISSION_ACK":
                return m
            if m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and m.mission_type == mission_type:
                if skip_first_reply and not skipped:
                    skipped = True
                    continue  # lose this reply: the autopilot must ask again
                lat, lon = items[m.seq]
                g.mav.mission_item_int_send(1, 1, m.seq, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                            mavlink.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0,
                                            int(lat * 1e7), int(lon * 1e7), 0, mission_type)
    return None


def _download(g, mission_type=0, use_int=True):
    g.inbox.clear()
    g.mav.mission_request_list_send(1, 1, mission_type)
    cnt = g.wait("MISSION_COUNT")
    out = []
    for seq in range(cnt.count):
        if use_int:
            g.mav.mission_request_int_send(1, 1, seq, mission_type)
            it = g.wait("MISSION_ITEM_INT", lambda m, s=seq: m.seq == s)
            out.append((it.x / 1e7, it.y / 1e7))
        else:
            g.mav.mission_request_send(1, 1, seq, mission_type)
            it = g.wait("MISSION_ITEM", lambda m, s=seq: m.seq == s)
            out.append((it.x, it.y))
    g.mav.mission_ack_send(1, 1, 0, mission_type)
    return out


def _route(ap, pts):
    return [ap.frame.to_geodetic(e, n) for e, n in pts]


def test_mission_upload_download_with_home_at_seq0(sim):
    ap, g = sim
    g.pump(0.3)
    items = [(0.0, 0.0)] + _route(ap, [(10, 0), (20, 5)])
    ack = _upload(g, items, skip_first_reply=True)
    assert ack is not None and ack.type == mavlink.MAV_MISSION_ACCEPTED
    down = _download(g)
    assert len(down) == 3
    assert down[0] == pytest.approx(ap.home[:2], abs=1e-7)  # seq 0 is home, whatever was uploaded
    for got, want in zip(down[1:], items[1:]):
        assert got == pytest.approx(want, abs=1e-7)
    assert _download(g, use_int=False)[2] == pytest.approx(items[2], abs=1e-5)  # float32 MISSION_ITEM
    cur = g.wait("MISSION_CURRENT")
    assert cur.total == 2


def test_fence_and_rally_are_separate_lists(sim):
    ap, g = sim
    fence = _route(ap, [(-50, -50), (50, -50), (50, 50)])
    assert _upload(g, fence, mission_type=1).type == 0
    assert _upload(g, _route(ap, [(5, 5)]), mission_type=2).type == 0
    assert len(_download(g, 1)) == 3 and len(_download(g, 2)) == 1
    assert len(ap.mission_items(0)) <= 1
    g.mav.mission_clear_all_send(1, 1, 1)
    assert g.wait("MISSION_ACK").type == 0
    assert _download(g, 1) == [] and len(_download(g, 2)) == 1


def test_upload_times_out_without_items(sim):
    ap, g = sim
    g.inbox.clear()
    g.mav.mission_count_send(1, 1, 3, 0)
    g.pump(2.0)
    requests = [m for m in g.inbox if m.get_type() == "MISSION_REQUEST_INT"]
    assert len(requests) >= 3 and all(m.seq == 0 for m in requests)  # re-requested
    ack = g.wait("MISSION_ACK", max_s=8.0)
    assert ack.type == mavlink.MAV_MISSION_OPERATION_CANCELLED


def test_auto_drives_the_mission_and_reports_reached(sim):
    ap, g = sim
    g.pump(0.3)
    ap.params.set("WP_SPEED", 2.0)
    items = [(0.0, 0.0)] + _route(ap, [(15, 0), (15, 12)])
    assert _upload(g, items).type == 0
    assert g.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    assert g.command(mavlink.MAV_CMD_DO_SET_MODE, 1, MODE_NUMBERS["AUTO"]) == 0
    reached = []
    for _ in range(40):
        g.inbox.clear()
        g.pump(1.0)
        reached += [m.seq for m in g.inbox if m.get_type() == "MISSION_ITEM_REACHED"]
        if ap.mission_complete:
            break
    assert reached == [1, 2] and ap.mission_complete
    s = ap.state
    assert math.hypot(s.x_m - 15, s.y_m - 12) < 3.0
    g.pump(3.0)
    assert ap.state.speed_mps == 0.0


def test_fence_and_rally_uploads_at_once_on_one_link(sim):
    """ArduPilot keeps one MissionItemProtocol per mission type: MAVProxy's `fence load; rally load` sends both
    MISSION_COUNTs before answering either."""
    ap, g = sim
    fence, rally = _route(ap, [(-50, -50), (50, -50), (50, 50)]), _route(ap, [(5, 5)])
    g.inbox.clear()
    g.mav.mission_count_send(1, 1, len(fence), 1)
    g.mav.mission_count_send(1, 1, len(rally), 2)
    acks = {}
    for _ in range(300):
        g.pump(DT)
        for m in list(g.inbox):
            g.inbox.remove(m)
            if m.get_type() == "MISSION_ACK":
                acks[m.mission_type] = m.type
            elif m.get_type() == "MISSION_REQUEST_INT":
                lat, lon = (fence, rally)[m.mission_type - 1][m.seq]
                g.mav.mission_item_int_send(1, 1, m.seq, 0, 5001 if m.mission_type == 1 else 5100, 0, 1,
                                            3, 0, 0, 0, int(lat * 1e7), int(lon * 1e7), 0, m.mission_type)
        if len(acks) == 2:
            break
    assert acks == {1: mavlink.MAV_MISSION_ACCEPTED, 2: mavlink.MAV_MISSION_ACCEPTED}
    assert len(ap.mission_items(1)) == 3 and len(ap.mission_items(2)) == 1


def test_auto_skips_what_rover_does_not_drive(sim):
    """A Mission Planner mission: TAKEOFF and LAND at 0,0 around the waypoint. Rover's ModeAuto::start_command
    has no case for them and skips them; driving to 0,0 would head for the Gulf of Guinea."""
    from firmware_bridge.types import MissionItem

    ap, g = sim
    g.pump(0.3)
    ap.params.set("WP_SPEED", 2.0)
    (lat, lon), = _route(ap, [(12, 0)])
    ap.missions[0] = [ap.mission_items(0)[0],
                      MissionItem(seq=1, command=mavlink.MAV_CMD_NAV_TAKEOFF, lat_deg=0.0, lon_deg=0.0, alt_m=30),
                      MissionItem(seq=2, command=mavlink.MAV_CMD_NAV_WAYPOINT, lat_deg=lat, lon_deg=lon),
                      MissionItem(seq=3, command=mavlink.MAV_CMD_NAV_LAND, lat_deg=0.0, lon_deg=0.0)]
    assert g.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    assert g.command(mavlink.MAV_CMD_DO_SET_MODE, 1, MODE_NUMBERS["AUTO"]) == 0
    reached = []
    for _ in range(30):
        g.inbox.clear()
        g.pump(1.0)
        reached += [m.seq for m in g.inbox if m.get_type() == "MISSION_ITEM_REACHED"]
        if ap.mission_complete:
            break
    assert reached == [2] and ap.mission_complete
    assert math.hypot(ap.state.x_m - 12, ap.state.y_m) < 3.0


def test_set_current_and_clear(sim):
    ap, g = sim
    g.pump(0.3)
    assert _upload(g, [(0, 0)] + _route(ap, [(10, 0), (20, 0)])).type == 0
    g.mav.mission_set_current_send(1, 1, 2)
    assert g.wait("MISSION_CURRENT", lambda m: m.seq == 2) is not None
    g.mav.mission_clear_all_send(1, 1, 0)
    assert g.wait("MISSION_ACK").type == 0
    assert len(_download(g)) == 1 and ap.mission_current == 0


# ----------------------------------------------------------------------------- signing

def test_signing_rejects_unsigned_control_and_accepts_signed(tmp_path):
    key = hashlib.sha256(b"branchpilot").digest()
    clock = SimClock()
    ap = SimAutopilot(BicycleModel(), *HOME, clock=clock, signing_key=key)
    unsigned = Gcs(ap, clock)
    signed = Gcs(ap, clock, key=key)
    _override(unsigned, 1900)
    unsigned.pump(0.05)
    assert not ap.overrides
    _override(signed, 1900)
    signed.pump(0.05)
    assert ap.overrides == {1: 1900}
    hb = signed.wait("HEARTBEAT")
    assert hb is not None and hb.get_signed()
    p = tmp_path / "key.txt"
    p.write_text("branchpilot\n")
    assert load_signing_key(str(p)) == key


def test_messages_are_routed_between_links_like_ardupilot(sim):
    ap, companion = sim
    gcs = Gcs(ap, companion.clock, sysid=254)
    companion.pump(0.1)
    gcs.pump(0.1)
    companion.mav.statustext_send(6, b"companion says hi")  # broadcast (no target)
    gcs.drain()
    companion.pump(0.05)
    got = gcs.wait("STATUSTEXT", lambda m: m.text == "companion says hi", max_s=0.2)
    assert got is not None and got.get_srcSystem() == 255
    # A message targeted at the autopilot is not forwarded.
    gcs.drain()
    companion.mav.param_request_read_send(1, 1, b"WP_SPEED", -1)
    companion.pump(0.05)
    gcs.pump(0.05)
    assert not [m for m in gcs.inbox if m.get_type() == "PARAM_REQUEST_READ"]


def _bridge(ap, clock, key_file=""):
    from firmware_bridge.config import ChannelConfig, LinkConfig
    from firmware_bridge.link import VehicleLink

    a, b = memory_pair()
    ap.add_link(a)

    def on_wait():
        clock.advance(0.02)
        ap.step(0.02)

    return VehicleLink(LinkConfig(connection="memory", signing_key_file=key_file), ChannelConfig(), transport=b,
                       clock=clock, on_wait=on_wait)


def test_the_bridge_connects_signed_and_is_refused_unsigned(tmp_path):
    key_file = tmp_path / "key"
    key_file.write_text("correct horse battery staple\n")
    clock = SimClock()
    ap = SimAutopilot(BicycleModel(), *HOME, clock=clock, signing_key=load_signing_key(str(key_file)))
    link = _bridge(ap, clock, str(key_file))
    link.connect(timeout_s=5.0)
    link.arm(True, timeout_s=3.0)
    assert ap.armed
    ap2 = SimAutopilot(BicycleModel(), *HOME, clock=clock, signing_key=load_signing_key(str(key_file)))
    unsigned = _bridge(ap2, clock)
    with pytest.raises(UserError):
        unsigned.connect(timeout_s=3.0)  # heartbeats arrive, but every request of ours is dropped
    assert not ap2.armed


def test_commands_for_another_component_are_not_answered(sim):
    ap, g = sim
    g.drain()
    g.mav.command_long_send(1, 100, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)  # a camera's id
    g.pump(0.3)
    assert not ap.armed and not [m for m in g.inbox if m.get_type() == "COMMAND_ACK"]


def test_guided_reposition_and_position_target(sim):
    ap, g = sim
    g.pump(0.3)
    assert g.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    lat, lon = ap.frame.to_geodetic(12.0, 0.0)
    g.inbox.clear()
    g.mav.command_int_send(1, 1, 0, mavlink.MAV_CMD_DO_REPOSITION, 0, 0, -1, 1, 0, 0,
                           int(lat * 1e7), int(lon * 1e7), 0)
    assert g.wait("COMMAND_ACK", lambda m: m.command == mavlink.MAV_CMD_DO_REPOSITION).result == 0
    assert ap.mode == "GUIDED"
    g.pump(15.0)
    assert math.hypot(ap.state.x_m - 12.0, ap.state.y_m) < 2.5 and ap.state.speed_mps < 0.5
    lat2, lon2 = ap.frame.to_geodetic(12.0, 10.0)
    g.mav.set_position_target_global_int_send(0, 1, 1, mavlink.MAV_FRAME_GLOBAL_INT, 0b110111111000,
                                              int(lat2 * 1e7), int(lon2 * 1e7), 0, 0, 0, 0, 0, 0, 0, 0, 0)
    g.pump(15.0)
    assert math.hypot(ap.state.x_m - 12.0, ap.state.y_m - 10.0) < 2.5


def test_gps_lock_time_delays_the_first_fix_and_home():
    clock = SimClock()
    ap = SimAutopilot(BicycleModel(), *HOME, clock=clock)
    ap.params.set("SIM_GPS_LOCKTIME", 2)
    g = Gcs(ap, clock)
    g.pump(1.5)
    assert ap.gps.fix_type == 1 and ap.home is None
    assert g.fresh("GPS_RAW_INT").fix_type == 1
    g.pump(1.0)
    assert ap.gps.fix_type == 3 and ap.home is not None


def test_a_servo_trim_set_out_of_range_does_not_stop_the_simulator():
    """A ground station's PARAM_SET of SERVO1_TRIM = -1 made SERVO_OUTPUT_RAW unpackable (struct.error from
    step()); the output is clamped to what the message can carry."""
    from firmware_bridge.transport import memory_pair
    from sitl.autopilot import SimAutopilot
    from sitl.vehicle import BicycleModel

    t = [1_000_000_000]
    ap = SimAutopilot(BicycleModel(), 47.0, 8.0, clock=lambda: t[0], use_default_parm=True)
    a, b = memory_pair()
    ap.add_link(a)
    ap.params.set("SERVO1_TRIM", -1)
    ap.params.set("SERVO1_MIN", -1)
    for _ in range(300):
        t[0] += 10_000_000
        ap.step(0.01)
    assert b.read(0.0)  # it kept talking
