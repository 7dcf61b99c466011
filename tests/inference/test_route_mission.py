"""Missions as ArduPilot runs them: the first leg from home (or from where the truck first engages), RTL,
and a mission that changes while driving (replanned, or the truck stops; never the old route).

The drives are the GPS sample generator of test_route (truck along a polyline at 2 m/s, GPS at 10 Hz).
"""
import math

import pytest
from test_route import CFG, PLACES, codes, drive, first_stop, make_route

from firmware_bridge.errors import UserError
from firmware_bridge.mission_file import write_qgc_wpl
from firmware_bridge.types import MissionItem
from inference.route import MissionFollower, RouteFollower, load_route_source, replay
from inference.routefile import Route, read_route, route_from_autopilot, route_to_mission

F, L, R, S = 2, 3, 4, 5
HOME = PLACES["zurich"]


def _mission_items(frame, pts, rtl=False, home=(0.0, 0.0)):
    """ArduPilot's download: home (seq 0) then NAV_WAYPOINTs at ENU points (and RTL)."""
    hl = frame.to_geodetic(*home)
    items = [MissionItem(seq=0, command=16, lat_deg=hl[0], lon_deg=hl[1], alt_m=0.0, frame=0)]
    for e, n in pts:
        lat, lon = frame.to_geodetic(e, n)
        items.append(MissionItem(seq=len(items), command=16, lat_deg=lat, lon_deg=lon, alt_m=0.0))
    if rtl:
        items.append(MissionItem(seq=len(items), command=20, lat_deg=0.0, lon_deg=0.0, alt_m=0.0))
    return items


def _frame():
    return make_route(HOME, [(0.0, 0.0), (0.0, 1.0)])[1]


def _codes_before(cmds, samples, frame, north_m):
    """Commands given while the truck was south of ``north_m`` (ENU metres)."""
    out = []
    for c, (lat, lon, *_rest) in zip(cmds, samples):
        if frame.to_enu(lat, lon)[1] < north_m:
            out.append(c.code)
    return out


def test_the_first_leg_from_home_exists_and_the_turn_at_wp1_gets_its_command(tmp_path):
    """The issue's report: home, WP1 40 m ahead, a right turn there. Before, the route began at WP1: the
    truck at home was 40 m off route and stopped. Now it drives home -> WP1 and is told RIGHT first."""
    frame = _frame()
    path = tmp_path / "m.waypoints"
    items = _mission_items(frame, [(0.0, 40.0), (30.0, 40.0)])
    write_qgc_wpl(path, items[1:], home=items[0])
    src = load_route_source(str(path), None, CFG)
    assert isinstance(src, MissionFollower)
    samples, _, _ = drive(frame, [(0.0, 0.0), (0.0, 40.0), (30.0, 40.0)])
    cmds = replay(src, samples)
    assert src.plan.n_legs == 2 and src.plan.length_m == pytest.approx(70.0, abs=0.1)
    stop = first_stop(cmds)
    assert stop is not None and cmds[stop].goal_reached  # no stop before the goal
    assert codes(cmds) == [F, R, F]
    before_wp1 = _codes_before(cmds, samples, frame, 40.0 - 1.0)
    assert R in before_wp1  # RIGHT before the truck reaches WP1
    first_right = next(i for i, c in enumerate(cmds) if c.code == R)
    e, n = frame.to_enu(*samples[first_right][:2])
    assert n == pytest.approx(40.0 - CFG.turn_lead_m, abs=1.0)


def test_the_old_behaviour_is_what_the_issue_reported():
    """The same mission without its home (as the follower read it before): off route at the start."""
    frame = _frame()
    route = route_from_autopilot(_mission_items(frame, [(0.0, 40.0), (30.0, 40.0)])[1:])
    assert not route.starts_at_home
    samples, _, _ = drive(frame, [(0.0, 0.0), (0.0, 40.0), (30.0, 40.0)])
    cmds = replay(RouteFollower(route, CFG), samples)
    stop = first_stop(cmds)
    assert stop is not None and "off route" in cmds[stop].reason


def test_far_from_home_the_first_leg_starts_where_the_truck_first_engages():
    """Home 200 m west (where the autopilot got its fix); the truck is carried to a start 40 m south of WP1
    and engages there: the first leg runs from that spot, not from home and not from where drive started."""
    frame = _frame()
    route = route_from_autopilot(_mission_items(frame, [(0.0, 40.0), (30.0, 40.0)], home=(-200.0, 0.0)))
    engaged = {"on": False}
    src = MissionFollower(route, CFG, engaged=lambda: engaged["on"])
    # Not engaged: 10 s standing 100 m west of the start (the garage): nothing is settled.
    wait = [(*frame.to_geodetic(-100.0, 0.0), 0.0, float("nan"), t / 10.0) for t in range(100)]
    replay(src, wait)
    assert not src.anchored and src.route.waypoints[0].where.startswith("home")
    assert src.plan.xy[0] == pytest.approx((0.0, 0.0), abs=0.01)  # the ENU origin is home
    engaged["on"] = True
    samples, _, _ = drive(frame, [(0.0, 0.0), (0.0, 40.0), (30.0, 40.0)])
    samples = [(la, lo, v, c, t + 10.0) for la, lo, v, c, t in samples]
    cmds = replay(src, samples, t0_ns=0)
    assert src.anchored and src.route.waypoints[0].where == "start position"
    home_frame_start = src.plan.frame.to_enu(*frame.to_geodetic(0.0, 0.0))
    assert src.plan.xy[0] == pytest.approx(home_frame_start, abs=0.3)
    assert codes(cmds) == [F, R, F] and cmds[first_stop(cmds)].goal_reached


def test_near_home_the_route_starts_at_home():
    """Within off_route_stop_m of home the first leg is home -> WP1 (ArduPilot's plan), even 6 m beside it."""
    frame = _frame()
    route = route_from_autopilot(_mission_items(frame, [(0.0, 40.0), (30.0, 40.0)]))
    src = MissionFollower(route, CFG, engaged=lambda: True)
    samples, _, _ = drive(frame, [(6.0, 0.0), (0.0, 40.0), (30.0, 40.0)])
    cmds = replay(src, samples)
    assert src.anchored and src.plan.xy[0] == pytest.approx((0.0, 0.0), abs=0.01)
    assert codes(cmds) == [F, R, F] and cmds[first_stop(cmds)].goal_reached


def test_a_truck_standing_on_wp1_adds_no_leg():
    """Home far away and the truck on WP1 (e.g. a route file whose home is an old one): WP1 is the start."""
    frame = _frame()
    route = route_from_autopilot(_mission_items(frame, [(0.0, 40.0), (30.0, 40.0), (30.0, 80.0)],
                                                home=(-300.0, 0.0)))
    src = MissionFollower(route, CFG)
    samples, _, _ = drive(frame, [(0.0, 40.0), (30.0, 40.0), (30.0, 80.0)])
    cmds = replay(src, samples)
    assert src.plan.n_legs == 2 and codes(cmds) == [F, L, F] and cmds[first_stop(cmds)].goal_reached


def test_a_truck_engaging_on_wp1_near_home_gets_no_turn_from_the_home_leg():
    """Home 8 m east of WP1 (within off_route_stop_m), the truck engages on WP1 and drives north: the leg
    home -> WP1 (heading west) would make a RIGHT at WP1; standing on WP1, that leg is not driven."""
    frame = _frame()
    route = route_from_autopilot(_mission_items(frame, [(0.0, 0.0), (0.0, 50.0)], home=(8.0, 0.0)))
    src = MissionFollower(route, CFG, engaged=lambda: True)
    cmds = replay(src, drive(frame, [(0.0, 0.0), (0.0, 50.0)])[0])
    assert src.plan.n_legs == 1 and codes(cmds) == [F] and cmds[first_stop(cmds)].goal_reached


def test_return_to_launch_drives_back_home():
    frame = _frame()
    route = route_from_autopilot(_mission_items(frame, [(0.0, 40.0), (30.0, 40.0)], rtl=True))
    src = MissionFollower(route, CFG, engaged=lambda: True)
    samples, _, _ = drive(frame, [(0.0, 0.0), (0.0, 40.0), (30.0, 40.0), (0.0, 0.0)])
    cmds = replay(src, samples)
    assert [w.where for w in src.route.waypoints][-1] == "mission item 3"
    assert src.plan.xy[-1] == pytest.approx((0.0, 0.0), abs=0.01)
    assert codes(cmds) == [F, R, F, R, F] and cmds[first_stop(cmds)].goal_reached


def test_a_mission_with_home_and_one_waypoint_is_a_route():
    frame = _frame()
    route = route_from_autopilot(_mission_items(frame, [(0.0, 30.0)]))
    assert route.starts_at_home and len(route.waypoints) == 1
    src = MissionFollower(route, CFG)
    cmds = replay(src, drive(frame, [(0.0, 0.0), (0.0, 30.0)])[0])
    assert cmds[first_stop(cmds)].goal_reached
    with pytest.raises(UserError, match="no waypoint after home"):
        route_from_autopilot(_mission_items(frame, []))


def test_plan_file_with_home_starts_at_home(tmp_path):
    import json

    frame = _frame()
    items = _mission_items(frame, [(0.0, 40.0), (30.0, 40.0)])
    plan = {"fileType": "Plan", "mission": {
        "plannedHomePosition": [items[0].lat_deg, items[0].lon_deg, 0.0],
        "items": [{"type": "SimpleItem", "command": 16, "frame": 3, "autoContinue": True,
                   "params": [0, 0, 0, None, it.lat_deg, it.lon_deg, 0.0]} for it in items[1:]]}}
    path = tmp_path / "m.plan"
    path.write_text(json.dumps(plan))
    route = read_route(path)
    assert route.starts_at_home and len(route.waypoints) == 2


# --------------------------------------------------------------------------- a mission that changes

class FakeMissionLink:
    """A MissionSource (inference/interfaces.py) in full, as firmware_bridge.link.VehicleLink is one."""

    def __init__(self, items):
        self.items = list(items)
        self.mission_version = 0
        self.mission_recheck_pending = False

    def mission_items(self):
        return list(self.items)

    def download_mission(self, timeout_s=30.0, navigation_only=True, include_home=False):
        assert include_home and not navigation_only  # the route asks for the whole mission
        return list(self.items)

    def engagement(self):
        return True, "engaged"


def test_a_mission_changed_while_the_link_was_down_is_replanned_never_the_old_route():
    """Issue #17 item 3: the autopilot restarts with a mission 500 m away. While the link re-reads it the
    truck is stopped; then it follows the new mission (from where it stands), never the old route."""
    frame = _frame()
    old = _mission_items(frame, [(0.0, 40.0), (30.0, 40.0)])
    link = FakeMissionLink(old)
    src = MissionFollower(route_from_autopilot(old), CFG, engaged=lambda: True, mission=link)
    samples, _, _ = drive(frame, [(0.0, 0.0), (0.0, 40.0), (30.0, 40.0)])
    first = replay(src, samples[:100])  # 20 m up the first leg
    assert all(not c.stop for c in first) and src.status.leg == 0
    # The reboot: heartbeats come back and the link is re-reading the mission.
    link.mission_recheck_pending = True
    held = replay(src, samples[100:110], t0_ns=int(11e9))
    assert all(c.stop and not c.valid and "re-reading" in c.reason for c in held)
    # The new mission: WP1 500 m east of home, a left turn there.
    link.items = _mission_items(frame, [(500.0, 0.0), (500.0, 60.0)])
    link.mission_version = 1
    link.mission_recheck_pending = False
    after = replay(src, samples[110:111], t0_ns=int(12e9))
    assert [w.lat_deg for w in src.route.waypoints[-2:]] == [it.lat_deg for it in link.items[1:]]
    e, n = frame.to_enu(*samples[110][:2])
    assert src.plan.xy[0] == pytest.approx(src.plan.frame.to_enu(*frame.to_geodetic(e, n)), abs=0.5)
    assert src.plan.manoeuvres and src.plan.manoeuvres[0].code == L  # east, then north: left
    assert not after[0].stop or "off route" not in after[0].reason


def test_a_mission_that_cannot_be_driven_stops_the_truck_for_good():
    frame = _frame()
    old = _mission_items(frame, [(0.0, 40.0), (30.0, 40.0)])
    link = FakeMissionLink(old)
    src = MissionFollower(route_from_autopilot(old), CFG, engaged=lambda: True, mission=link)
    samples, _, _ = drive(frame, [(0.0, 0.0), (0.0, 40.0)])
    replay(src, samples[:20])
    link.items = old[:1]  # cleared: only home
    link.mission_version = 3
    cmds = replay(src, samples[20:60], t0_ns=int(5e9))
    assert all(c.stop and not c.valid for c in cmds) and "cannot be driven" in cmds[-1].reason
    link.items = old
    link.mission_version = 4  # even a good one later does not revive a run that was stopped
    assert replay(src, samples[60:61], t0_ns=int(9e9))[0].stop


def test_load_route_source_autopilot_watches_the_link():
    frame = _frame()

    link = FakeMissionLink(_mission_items(frame, [(0.0, 40.0), (30.0, 40.0)]))
    src = load_route_source("autopilot", link, CFG)
    assert isinstance(src, MissionFollower) and src.route.home is not None
    link.mission_recheck_pending = True
    assert src.command(replay_tel(frame), 1_000_000_000).stop


def replay_tel(frame):
    from inference.route import telemetry_from_sample

    lat, lon = frame.to_geodetic(0.0, 0.0)
    return telemetry_from_sample(lat, lon, 0.0, math.nan, 1_000_000_000)


def test_route_to_mission_round_trip_keeps_home(tmp_path):
    frame = _frame()
    route = route_from_autopilot(_mission_items(frame, [(0.0, 40.0), (30.0, 40.0)]))
    items = route_to_mission(route)
    again = route_from_autopilot([MissionItem(seq=0, command=16, lat_deg=route.home[0], lon_deg=route.home[1])]
                                 + items)
    assert isinstance(again, Route) and again.starts_at_home
    assert [(w.lat_deg, w.lon_deg) for w in again.waypoints] == [(w.lat_deg, w.lon_deg) for w in route.waypoints]


def test_preview_of_a_mission_file_shows_the_leg_from_home(tmp_path, capsys):
    from inference.route import main

    frame = _frame()
    path = tmp_path / "m.waypoints"
    items = _mission_items(frame, [(0.0, 40.0), (30.0, 40.0)])
    write_qgc_wpl(path, items[1:], home=items[0])
    assert main([str(path)]) == 0
    out = capsys.readouterr().out
    assert "home (mission item 0)" in out and "RIGHT" in out and "first engages" in out
