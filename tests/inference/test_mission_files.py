"""Mission, fence and rally files as their producers wrote them (tests/data/missions/README.md says where
each came from): the missions their tools accept load as ArduPilot Rover would drive them; fence and rally
files are refused in one line that says what they are and what to give instead."""
import json
import logging
from pathlib import Path

import pytest

from firmware_bridge.errors import UserError
from inference.routefile import read_route

DATA = Path(__file__).resolve().parent.parent / "data" / "missions"


def _latlon(route):
    return [(round(w.lat_deg, 7), round(w.lon_deg, 7)) for w in route.waypoints]


def _error(path) -> str:
    with pytest.raises(UserError) as info:
        read_route(path)
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(str(path)), msg
    return msg


# --------------------------------------------------------------------------- missions that load

def test_ardupilot_mission_with_tabs_and_spaces_loads_as_pymavlink_reads_it():
    path = DATA / "ardupilot_rover_pause_continue.txt"
    assert "\t" in path.read_text() and "  -105" in path.read_text()  # the mixed separators of the issue
    route = read_route(path)
    assert route.home == (40.071375, -105.229789, -0.1) and route.starts_at_home
    assert _latlon(route) == [(40.072423, -105.229806), (40.072485, -105.231624), (40.071353, -105.231628),
                              (40.071375, -105.229789)]
    # pymavlink's mavwp (what MAVProxy's `wp load` uses) reads the same positions.
    from pymavlink import mavwp

    loader = mavwp.MAVWPLoader()
    assert loader.load(str(path)) == 5
    assert [(round(loader.wp(i).x, 7), round(loader.wp(i).y, 7)) for i in range(1, 5)] == _latlon(route)


def test_mission_planner_takeoff_and_land_at_0_0_are_skipped_with_a_note(caplog):
    path = DATA / "ardupilot_cmac_copter_navtest.txt"
    assert b"\r\n" in path.read_bytes()
    with caplog.at_level(logging.WARNING, logger="inference.routefile"):
        route = read_route(path)
    assert route.home == (-35.363264, 149.165235, 584.080017)
    # 17 NAV_WAYPOINTs; TAKEOFF (line 3, at 0,0), SPLINE_WAYPOINT (line 18) and LAND (line 22, at 0,0) are
    # what Rover's ModeAuto::start_command has no case for: it skips them, and so does the route.
    assert len(route.waypoints) == 17
    assert route.waypoints[0].where == "line 4" and route.waypoints[-1].where == "line 21"
    assert "line 18" not in [w.where for w in route.waypoints]
    assert route.notes == ("line 3: NAV_TAKEOFF (22) skipped: ArduPilot Rover does not drive it",
                           "line 18: NAV_SPLINE_WAYPOINT (82) skipped: ArduPilot Rover does not drive it",
                           "line 22: NAV_LAND (21) skipped: ArduPilot Rover does not drive it")
    warned = [r.getMessage() for r in caplog.records if "skipped 3 navigation item(s)" in r.getMessage()]
    assert len(warned) == 1 and "line 3 NAV_TAKEOFF (22)" in warned[0]


def test_a_real_waypoint_at_0_0_is_still_refused(tmp_path):
    lines = (DATA / "ardupilot_cmac_copter_navtest.txt").read_text().splitlines()
    fields = lines[3].split("\t")  # line 4: the first NAV_WAYPOINT
    assert fields[3] == "16"
    fields[8] = fields[9] = "0.00000000"
    lines[3] = "\t".join(fields)
    p = tmp_path / "zero.waypoints"
    p.write_text("\r\n".join(lines) + "\r\n")
    msg = _error(p)
    assert "line 4: waypoint at latitude 0, longitude 0" in msg


def test_qgc_older_plan_item_form_coordinate_and_four_params():
    route = read_route(DATA / "qgc_SectionTest.plan")
    assert route.home == (47.633389756176875, -122.09076300000001, 20.0) and route.starts_at_home
    assert _latlon(route) == [(47.6336911, -122.0892502), (47.6334525, -122.0872547), (47.6326139, -122.0866109)]
    assert [w.where for w in route.waypoints] == ["mission.items[1]", "mission.items[2]", "mission.items[4]"]
    assert route.notes == ("mission.items[0]: NAV_TAKEOFF (22) skipped: ArduPilot Rover does not drive it",
                           "mission.items[3]: DO_MOUNT_CONTROL (205) ignored: not a position to drive to")


def test_qgc_older_plan_item_form_param1_to_param4(tmp_path):
    # QGC's MissionItem JSON V1: param1..param4 keys, type "missionItem" (MissionItem::_convertJsonV1ToV2).
    doc = json.loads((DATA / "qgc_SectionTest.plan").read_text())
    for item in doc["mission"]["items"]:
        for k, v in enumerate(item.pop("params"), 1):
            item["param%d" % k] = v
        item["type"] = "missionItem"
    p = tmp_path / "v1.plan"
    p.write_text(json.dumps(doc))
    assert _latlon(read_route(p)) == _latlon(read_route(DATA / "qgc_SectionTest.plan"))


def test_qgc_mission_json_of_before_the_plan():
    route = read_route(DATA / "qgc_OldFileFormat.mission")
    assert route.home == (47.660137763851573, -122.29411931627152, 0.0)
    # TAKEOFF and LAND skipped; the two LOITER_TURNS and two WAYPOINTs are driven.
    assert [w.where for w in route.waypoints] == ["items[1]", "items[2]", "items[3]", "items[4]"]
    assert _latlon(route)[0] == (47.6603166, -122.2942387)


def test_qgc_current_rover_plan_with_loiter_and_return_to_launch():
    route = read_route(DATA / "qgc_ArduPilotSITL-ArduRover.plan")
    assert route.home == (-35.363261, 149.16523, 584.0)
    assert len(route.waypoints) == 7
    assert route.waypoints[2].where == "mission.items[3]"  # LOITER_TIME: Rover drives to it and waits
    assert _latlon(route)[-1] == (-35.363261, 149.16523)  # RETURN_TO_LAUNCH drives home
    assert route.notes == ("mission.items[2]: DO_CHANGE_SPEED (178) ignored: not a position to drive to",)


# --------------------------------------------------------------------------- fence and rally files: refused, named

_GIVE = "give the mission to drive instead"


@pytest.mark.parametrize("name, expect", [
    ("ardupilot_rover_path_planning_fence.txt",
     ["line 2: NAV_FENCE_POLYGON_VERTEX_INCLUSION (5001) is a geofence item", "a geofence file", _GIVE]),
    ("mavproxy_fence_save.txt", ["line 2: NAV_FENCE_RETURN_POINT (5000) is a geofence item", _GIVE]),
    ("mavproxy_rally_save.txt", ["line 2: NAV_RALLY_POINT (5100) is a rally point", "a rally point file", _GIVE]),
    ("ardupilot_cmac_fence.txt", ["a geofence file ('lat lon' per line", _GIVE, "CSV of lat,lon"]),
    ("ardupilot_rover_test_rally.txt", ["a rally point file ('RALLY lat lon", _GIVE]),
])
def test_fence_and_rally_files_are_refused_saying_what_they_are(name, expect):
    msg = _error(DATA / name)
    for part in expect:
        assert part in msg, (part, msg)


def test_mission_planner_fen_and_ral_by_extension(tmp_path):
    fen = tmp_path / "field.fen"
    fen.write_bytes((DATA / "ardupilot_cmac_fence.txt").read_bytes())
    assert "a Mission Planner geofence file (.fen), not a route: " + _GIVE in _error(fen)
    ral = tmp_path / "field.ral"
    ral.write_bytes((DATA / "ardupilot_rover_test_rally.txt").read_bytes())
    assert "a Mission Planner rally point file (.ral)" in _error(ral)
    assert "no such route file" in _error(tmp_path / "missing.fen")


def _plan_with(geofence, rally):
    # QGC's save layout (the "geoFence" and "rallyPoints" of the plans in tests/data/missions), no mission items;
    # built here: no QGC-written fence-only plan was found in a public repository.
    doc = json.loads((DATA / "qgc_ArduPilotSITL-ArduRover.plan").read_text())
    doc["mission"]["items"] = []
    doc["geoFence"] = geofence
    doc["rallyPoints"] = rally
    return doc


@pytest.mark.parametrize("geofence, rally, expect", [
    ({"circles": [{"circle": {"center": [-35.36, 149.16], "radius": 30}, "inclusion": True, "version": 1}],
      "polygons": [{"inclusion": True, "polygon": [[-35.36, 149.16], [-35.37, 149.16], [-35.37, 149.17]],
                    "version": 1}], "version": 2},
     {"points": [], "version": 2}, "only 1 geofence polygon(s) and 1 geofence circle(s)"),
    ({"circles": [], "polygons": [], "version": 2}, {"points": [[-35.36, 149.16, 30]], "version": 2},
     "only 1 rally point(s)"),
])
def test_qgc_plan_with_only_a_geofence_or_rally_points(tmp_path, geofence, rally, expect):
    p = tmp_path / "fence.plan"
    p.write_text(json.dumps(_plan_with(geofence, rally)))
    msg = _error(p)
    assert "a QGroundControl plan with no mission items, " + expect in msg and _GIVE in msg


def test_qgc_plan_with_nothing_at_all(tmp_path):
    p = tmp_path / "empty.plan"
    p.write_text(json.dumps(_plan_with({"circles": [], "polygons": [], "version": 2}, {"points": [], "version": 2})))
    assert "mission.items: no mission items: add the waypoints" in _error(p)


@pytest.mark.parametrize("file_type, what", [("GeoFence", "geofence"), ("RallyPoints", "rally point")])
def test_qgc_3_fence_and_rally_json_files(tmp_path, file_type, what):
    p = tmp_path / "old.json"
    p.write_text(json.dumps({"fileType": file_type, "groundStation": "QGroundControl", "version": 1}))
    assert "a QGroundControl %s file" % what in _error(p)
