"""Mission download/upload over a lossy, reordering link; QGC WPL files; reconnect with mission re-check."""
import pytest
from fb_peer import Rig
from pymavlink.dialects.v20 import ardupilotmega as m

from firmware_bridge.errors import UserError
from firmware_bridge.mission_file import read_qgc_wpl, write_qgc_wpl
from firmware_bridge.types import MissionItem

ROUTE = [
    (m.MAV_CMD_NAV_WAYPOINT, -35.36320, 149.16520),
    (m.MAV_CMD_DO_CHANGE_SPEED, 0.0, 0.0),  # not a navigation item
    (m.MAV_CMD_NAV_WAYPOINT, -35.36330, 149.16540),
    (m.MAV_CMD_NAV_SPLINE_WAYPOINT, -35.36350, 149.16560),
    (m.MAV_CMD_NAV_RETURN_TO_LAUNCH, 0.0, 0.0),  # no position
] + [(m.MAV_CMD_NAV_WAYPOINT, -35.3636 - 1e-5 * i, 149.1657 + 1e-5 * i) for i in range(20)]
NAV = [p for p in ROUTE if p[0] in (m.MAV_CMD_NAV_WAYPOINT, m.MAV_CMD_NAV_SPLINE_WAYPOINT)]


def check(items):
    assert [it.command for it in items] == [p[0] for p in NAV]
    assert [it.lat_deg for it in items] == pytest.approx([p[1] for p in NAV], abs=1e-7)
    assert [it.lon_deg for it in items] == pytest.approx([p[2] for p in NAV], abs=1e-7)
    assert all(it.seq > 0 for it in items)  # home (seq 0) skipped
    assert [it.seq for it in items] == sorted(it.seq for it in items)


def test_download_clean_link(rig):
    rig.ap.set_mission(ROUTE)
    items = rig.link.download_mission(timeout_s=10)
    check(items)
    assert items[0].alt_m == pytest.approx(6.0) and items[0].frame == m.MAV_FRAME_GLOBAL_RELATIVE_ALT
    rig.pump(0.02)
    assert rig.ap.messages("MISSION_ACK")[-1].type == m.MAV_MISSION_ACCEPTED
    assert rig.link.mission == items


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_download_survives_25_percent_loss_and_reordering(seed):
    r = Rig()
    r.connect()
    r.ap.set_mission(ROUTE)
    r.ap.mission_reorder = 0.3
    for end in (r.a, r.b):  # both directions lose a quarter of their packets
        end.drop_rate = 0.25
        end._rng.seed(seed)
    items = r.link.download_mission(timeout_s=60)
    check(items)
    assert len(r.ap.messages("MISSION_REQUEST_INT")) > len(ROUTE)  # retries happened


def test_download_gives_up_with_a_clear_error():
    r = Rig().connect()
    r.ap.set_mission(ROUTE)
    r.b.drop_filter = lambda data: True  # the autopilot goes silent
    with pytest.raises(UserError, match="mission download failed: no MISSION_COUNT after 15 retries"):
        r.link.download_mission(timeout_s=30)


def test_empty_mission(rig):
    rig.ap.mission = []
    assert rig.link.download_mission(timeout_s=5) == []


def test_upload_then_download_round_trip_with_loss():
    r = Rig().connect()
    for end in (r.a, r.b):
        end.drop_rate = 0.2
    items = [MissionItem(seq=i + 1, command=16, lat_deg=-35.1 - 1e-4 * i, lon_deg=149.2 + 1e-4 * i, alt_m=3.0)
             for i in range(8)]
    r.link.upload_mission(items, timeout_s=60)
    assert len(r.ap.mission) == 9 and r.ap.mission[0].frame == m.MAV_FRAME_GLOBAL  # home first for ArduPilot
    back = r.link.download_mission(timeout_s=60)
    assert [b.lat_deg for b in back] == pytest.approx([i.lat_deg for i in items], abs=1e-7)
    assert [b.lon_deg for b in back] == pytest.approx([i.lon_deg for i in items], abs=1e-7)


def test_reconnect_after_heartbeat_gap_rerequests_rates_and_rechecks_mission(rig):
    rig.ap.set_mission(ROUTE)
    rig.link.download_mission(timeout_s=10)
    assert rig.link.mission_version == 0
    # autopilot reboots: silent for 3 s, rates forgotten, and the mission was edited meanwhile
    rig.ap.heartbeat_enabled = rig.ap.telemetry_enabled = False
    rig.pump(3.0)
    assert not rig.link.telemetry().link_alive
    rig.ap.intervals.clear()
    rig.ap.set_mission(ROUTE[:3])
    rig.ap.heartbeat_enabled = rig.ap.telemetry_enabled = True
    rig.pump(2.0)
    assert rig.link.telemetry().link_alive
    assert rig.link.stats().reconnects == 1
    assert m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT in rig.ap.intervals
    assert rig.link.mission_version == 1 and len(rig.link.mission) == 2


def test_reconnect_with_same_mission_keeps_version(rig):
    rig.ap.set_mission(ROUTE)
    rig.link.download_mission(timeout_s=10)
    rig.ap.heartbeat_enabled = rig.ap.telemetry_enabled = False  # silence, as in a reboot
    rig.pump(2.5)
    rig.ap.heartbeat_enabled = rig.ap.telemetry_enabled = True
    rig.pump(2.0)
    assert rig.link.stats().reconnects == 1 and rig.link.mission_version == 0


# ---------------------------------------------------------------- QGC WPL files

MP_FILE = """QGC WPL 110
0\t1\t0\t16\t0\t0\t0\t0\t-35.363262\t149.165237\t584.090000\t1
1\t0\t3\t16\t0.000000\t0.000000\t0.000000\t0.000000\t-35.36320000\t149.16520000\t10.000000\t1
2\t0\t3\t178\t0\t5\t0\t0\t0\t0\t0\t1
3\t0\t3\t16\t0\t0\t0\t0\t-35.36330000\t149.16540000\t10\t1
"""


def test_read_mission_planner_file(tmp_path):
    p = tmp_path / "route.waypoints"
    p.write_text(MP_FILE)
    items = read_qgc_wpl(p)
    assert [it.seq for it in items] == [1, 2, 3]
    assert items[0].lat_deg == -35.3632 and items[0].alt_m == 10.0 and items[1].command == 178
    assert not items[1].is_navigation
    assert read_qgc_wpl(p, include_home=True)[0].alt_m == pytest.approx(584.09)


def test_write_read_round_trip(tmp_path):
    p = tmp_path / "out.waypoints"
    items = [MissionItem(seq=1, command=16, lat_deg=-35.123456789, lon_deg=149.98765432, alt_m=2.5, param2=1.5),
             MissionItem(seq=2, command=82, lat_deg=-35.2, lon_deg=149.9)]
    write_qgc_wpl(p, items)
    assert p.read_text().splitlines()[0] == "QGC WPL 110"
    back = read_qgc_wpl(p)
    assert [(b.command, b.param2, b.alt_m) for b in back] == [(16, 1.5, 2.5), (82, 0.0, 0.0)]
    assert back[0].lat_deg == pytest.approx(-35.123456789, abs=1e-8)


@pytest.mark.parametrize(
    "body, match",
    [
        ("QGC WPL 120\n", r":1: not a QGC WPL 110 file"),
        ("QGC WPL 110\n0\t1\t0\t16\t0\t0\n", r":2: expected 12 fields separated by tabs or spaces .*, got 6"),
        ("QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\tabc\t149\t0\t1\n", r":2: latitude 'abc' is not a number"),
        ("QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t-95\t149\t0\t1\n", r":2: latitude/longitude -95.0, 149.0 out of range"),
        ("QGC WPL 110\n0\t1\t0\t16.5\t0\t0\t0\t0\t1\t2\t0\t1\n", r":2: command '16.5' must be a non-negative integer"),
        ("QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t1\t2\t0\t1\n\n2\t0\t3\t16\t0\t0\t0\t0\t1\t2\t0\t1\n",
         r"indices must run 0, 1, 2"),
    ],
)
def test_bad_files_name_file_and_line(tmp_path, body, match):
    p = tmp_path / "bad.waypoints"
    p.write_text(body)
    with pytest.raises(UserError, match=match) as e:
        read_qgc_wpl(p)
    assert str(p) in str(e.value)


def test_missing_file(tmp_path):
    with pytest.raises(UserError, match="nope.waypoints: cannot read"):
        read_qgc_wpl(tmp_path / "nope.waypoints")


def test_download_all_items_keeps_do_commands_but_not_home(rig):
    rig.ap.set_mission(ROUTE)
    items = rig.link.download_mission(timeout_s=10, navigation_only=False)
    assert [it.command for it in items] == [p[0] for p in ROUTE]
    assert [it.seq for it in items] == list(range(1, len(ROUTE) + 1))


# ---------------------------------------------------------------- a mission that changes while driving (issues #16, #17)

def test_recheck_is_pending_from_the_first_heartbeat_back_until_the_new_mission_is_in(rig):
    """Nobody may drive the old mission between the reconnect and the end of the re-check."""
    rig.ap.set_mission(ROUTE)
    rig.link.download_mission(timeout_s=10)
    assert not rig.link.mission_recheck_pending
    rig.ap.heartbeat_enabled = rig.ap.telemetry_enabled = False
    rig.pump(3.0)
    rig.ap.set_mission(ROUTE[:3], home=(-35.1, 149.1))
    rig.ap.heartbeat_enabled = rig.ap.telemetry_enabled = True
    pending = []
    for _ in range(300):
        rig.pump(0.01)
        pending.append((rig.link.telemetry().link_alive, rig.link.mission_recheck_pending, rig.link.mission_version))
    alive_at = next(i for i, p in enumerate(pending) if p[0])
    assert pending[alive_at][1] and pending[alive_at][2] == 0  # alive again: old mission already distrusted
    assert not pending[-1][1] and pending[-1][2] == 1
    items = rig.link.mission_items()
    assert items[0].seq == 0 and items[0].lat_deg == pytest.approx(-35.1, abs=1e-7) and len(items) == 4


def test_a_failed_recheck_is_tried_again_and_stays_pending(rig):
    rig.ap.set_mission(ROUTE)
    rig.link.download_mission(timeout_s=10)
    rig.ap.heartbeat_enabled = rig.ap.telemetry_enabled = False
    rig.pump(3.0)
    rig.ap.mission_enabled = False  # heartbeats back, but mission requests go unanswered
    rig.ap.heartbeat_enabled = rig.ap.telemetry_enabled = True
    rig.pump(20.0, dt_s=0.02)
    assert rig.link.mission_recheck_pending and rig.link.mission_version == 0
    rig.ap.mission_enabled = True
    rig.pump(5.0, dt_s=0.02)
    assert not rig.link.mission_recheck_pending


def test_mission_current_with_another_item_count_triggers_a_recheck(rig):
    """A ground station uploads another mission while the link stays up: MISSION_CURRENT.total changes."""
    rig.ap.set_mission(ROUTE)
    rig.link.download_mission(timeout_s=10)
    rig.ap.send(m.MAVLink_mission_current_message(0, len(ROUTE)))
    rig.pump(0.2)
    assert not rig.link.mission_recheck_pending and rig.link.mission_version == 0
    rig.ap.set_mission(ROUTE[:3])
    rig.ap.send(m.MAVLink_mission_current_message(0, 3))
    rig.pump(0.02)
    assert rig.link.mission_recheck_pending
    rig.pump(2.0)
    assert not rig.link.mission_recheck_pending and rig.link.mission_version == 1


def test_download_with_home(rig):
    rig.ap.set_mission(ROUTE, home=(-35.2, 149.2))
    items = rig.link.download_mission(timeout_s=10, navigation_only=False, include_home=True)
    assert items[0].seq == 0 and items[0].lat_deg == pytest.approx(-35.2, abs=1e-7)
    assert len(items) == len(ROUTE) + 1 and rig.link.mission_items() == items


def test_a_recheck_that_differs_only_in_the_current_flag_is_the_same_mission(rig):
    rig.ap.set_mission(ROUTE)
    rig.link.download_mission(timeout_s=10)
    for msg in rig.ap.mission:
        msg.current = 1 if msg.seq == 3 else 0  # the autopilot moved on to item 3: progress, not another plan
    rig.ap.heartbeat_enabled = rig.ap.telemetry_enabled = False  # silence: any message keeps the link alive
    rig.pump(2.5)
    rig.ap.heartbeat_enabled = rig.ap.telemetry_enabled = True
    rig.pump(2.0)
    assert rig.link.stats().reconnects == 1 and rig.link.mission_version == 0
