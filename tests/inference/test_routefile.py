"""inference.routefile: every route format, files as the planners write them, and one-line errors."""
import json
import math
from pathlib import Path

import pytest

from firmware_bridge.errors import UserError
from firmware_bridge.types import MissionItem
from inference.geodesy import distance_m
from inference.routefile import (
    MAV_CMD_DO_SEND_SCRIPT_MESSAGE,
    SCRIPT_MESSAGE_ID,
    Route,
    Waypoint,
    read_route,
    route_from_mission,
    route_to_mission,
    write_csv,
    write_geojson,
    write_qgc_wpl,
)
from inference.types import CommandCode

DATA = Path(__file__).resolve().parent.parent / "data" / "routes"
F, L, R, S = CommandCode.FOLLOW, CommandCode.LEFT, CommandCode.RIGHT, CommandCode.STRAIGHT


def _latlon(route):
    return [(round(w.lat_deg, 7), round(w.lon_deg, 7)) for w in route.waypoints]


def _cmds(route):
    return [w.command for w in route.waypoints]


def _error(path) -> str:
    with pytest.raises(UserError) as info:
        read_route(path)
    msg = str(info.value)
    assert "\n" not in msg
    return msg


# --------------------------------------------------------------------------- fixtures as written by planners

def test_mission_planner_waypoints_file():
    path = DATA / "zurich_mission_planner.waypoints"
    assert b"\r\n" in path.read_bytes()  # as Mission Planner writes it on Windows
    route = read_route(path)
    assert route.home == (47.408, 8.507, 540.0)
    assert route.origin == route.home
    assert _latlon(route) == [(47.4081, 8.5071), (47.40828, 8.5071), (47.40846, 8.5071), (47.40846, 8.5075)]
    # DO_CHANGE_SPEED (line 4) is ignored; the DO_SEND_SCRIPT_MESSAGE mark (line 6) belongs to line 5.
    assert _cmds(route) == [None, S, None, None]
    assert [w.where for w in route.waypoints] == ["line 3", "line 5", "line 7", "line 8"]


def test_qgc_waypoints_export_with_return_to_launch():
    route = read_route(DATA / "sydney_qgc.waypoints")
    assert route.home == (-33.8688, 151.2093, 25.0)
    # RETURN_TO_LAUNCH (line 6) drives back home: home becomes the last waypoint.
    assert _latlon(route)[-1] == (-33.8688, 151.2093)
    assert len(route.waypoints) == 4


def test_qgc_plan_file():
    route = read_route(DATA / "sydney_qgc.plan")
    assert route.home == (-33.8688, 151.2093, 25.0)
    assert _latlon(route) == [(-33.8689, 151.20931), (-33.86912, 151.20931), (-33.86912, 151.20961),
                              (-33.86935, 151.20961)]
    assert _cmds(route) == [None, L, None, None]  # the mark is items[2], after items[1]


def test_geojson_linestring_with_commands_and_point_marks_across_antimeridian():
    route = read_route(DATA / "fiji_antimeridian.geojson")
    assert route.home is None
    assert route.origin[:2] == (-16.8, 179.9996)
    assert _cmds(route) == [None, S, L, None, None]
    assert route.waypoints[2].lon_deg == pytest.approx(-179.9998)
    # The leg across the meridian is 32 m, not 40,000 km.
    w1, w2 = route.waypoints[1], route.waypoints[2]
    assert distance_m(w1.lat_deg, w1.lon_deg, w2.lat_deg, w2.lon_deg) == pytest.approx(31.98, abs=0.01)


def test_geojson_points_in_file_order():
    route = read_route(DATA / "zurich_points.geojson")
    assert _cmds(route) == [None, R, None, None]
    assert route.waypoints[0].alt_m == 408.0
    assert route.waypoints[1].where == "feature 1"


def test_csv_with_header_comment_and_command_column():
    route = read_route(DATA / "quito_u_route.csv")
    assert _cmds(route) == [None, None, R, None]
    assert route.waypoints[0].where == "line 3"


def test_csv_without_header():
    route = read_route(DATA / "zurich_plain.csv")
    assert _latlon(route)[0] == (47.3769, 8.5417)
    assert _cmds(route) == [None, S, None, None]


def test_every_fixture_reads():
    files = sorted(p for p in DATA.iterdir() if p.is_file())
    assert len(files) >= 7
    for p in files:
        assert len(read_route(p).waypoints) >= 2, p


# --------------------------------------------------------------------------- round trips

def _sample_route() -> Route:
    pts = [(47.3769, 8.5417, None), (47.3773, 8.5417, S), (47.3773, 8.5422, R), (47.3776, 8.5422, None)]
    return Route(tuple(Waypoint(a, b, 0.0, c, f"p{i}") for i, (a, b, c) in enumerate(pts)),
                 home=(47.3768, 8.5416, 410.0), source="sample")


def test_mission_round_trip_keeps_commands():
    route = _sample_route()
    items = route_to_mission(route)
    marks = [i for i in items if i.command == MAV_CMD_DO_SEND_SCRIPT_MESSAGE]
    assert [(m.param1, m.param2) for m in marks] == [(SCRIPT_MESSAGE_ID, 5.0), (SCRIPT_MESSAGE_ID, 4.0)]
    back = route_from_mission(items)
    assert _latlon(back) == _latlon(route)
    assert _cmds(back) == _cmds(route)


@pytest.mark.parametrize("writer,suffix", [(write_qgc_wpl, ".waypoints"), (write_csv, ".csv"),
                                           (write_geojson, ".geojson")])
def test_file_round_trip(tmp_path, writer, suffix):
    route = _sample_route()
    path = tmp_path / ("route" + suffix)
    writer(path, route)
    back = read_route(path)
    assert _latlon(back) == _latlon(route)
    assert _cmds(back) == _cmds(route)


def test_format_sniffed_from_content(tmp_path):
    route = _sample_route()
    write_qgc_wpl(tmp_path / "a.txt", route)
    write_geojson(tmp_path / "b.json", route)
    write_csv(tmp_path / "c.txt", route)
    for name in ("a.txt", "b.json", "c.txt"):
        assert _latlon(read_route(tmp_path / name)) == _latlon(route)


def test_plan_complex_item_and_null_params(tmp_path):
    def wp(lat, lon):
        return {"type": "SimpleItem", "command": 16, "frame": 3, "autoContinue": True,
                "params": [0, 0, 0, None, lat, lon, 0]}

    doc = {"fileType": "Plan", "version": 1, "mission": {
        "plannedHomePosition": [47.3769, 8.5417, 400], "items": [
            wp(47.3769, 8.5417),
            {"type": "ComplexItem", "complexItemType": "CorridorScan",
             "TransectStyleComplexItem": {"Items": [wp(47.3772, 8.5417), wp(47.3772, 8.5420)]}},
            wp(47.3775, 8.5420)]}}
    path = tmp_path / "survey.plan"
    path.write_text(json.dumps(doc))
    assert _latlon(read_route(path)) == [(47.3769, 8.5417), (47.3772, 8.5417), (47.3772, 8.542), (47.3775, 8.542)]


def test_duplicates_merged_and_bom_accepted(tmp_path):
    path = tmp_path / "r.csv"
    path.write_bytes("\ufefflat,lon,command\n47.3769,8.5417,\n47.3773,8.5417,\n47.3773,8.5417,RIGHT\n"
                     "47.3773,8.5422,\n".encode("utf-8"))
    route = read_route(path)
    assert _cmds(route) == [None, R, None]
    assert route.waypoints[1].where == "line 3"


def test_geojson_bare_linestring(tmp_path):
    path = tmp_path / "r.geojson"
    path.write_text(json.dumps({"type": "LineString", "coordinates": [[8.5417, 47.3769], [8.5417, 47.3773]]}))
    assert len(read_route(path).waypoints) == 2


# --------------------------------------------------------------------------- malformed files: one line each

def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("name,text,expect", [
    ("r.csv", "lat,lon\n47.3769,8.5417\n147.3773,8.5417\n", ["r.csv", "line 3", "latitude", "147.3773"]),
    ("r.csv", "lat,lon\n47.3769,8.5417\n47.3773,abc\n", ["line 3", "longitude", "not a number"]),
    ("r.csv", "47.3769,8.5417\n47.3773,8.5417,LEFTISH\n", ["line 2", "unknown command", "LEFTISH"]),
    ("r.csv", "name,x\n1,2\n", ["line 1", "lat and a lon column"]),
    ("r.csv", "47.3769,8.5417\n", ["at least 2", "found 1"]),
    ("r.csv", "47.3769,8.5417\n0,0\n", ["line 2", "latitude 0, longitude 0"]),
    ("r.csv", "47.3769\n47.3773,8.5417\n", ["line 1", "expected lat,lon"]),
    ("r.csv", "lat;lon\n47,3769;8,5417\n", ["line 1", "semicolons"]),
    ("r.waypoints", "QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t47.3\t8.5\t400\n",
     [":2:", "expected 12 fields separated by tabs or spaces", "got 11"]),
    ("r.waypoints", "QGC WPL 120\n", [":1:", "not a QGC WPL 110 file"]),
    ("r.waypoints", "hello\n", [":1:", "not a QGC WPL 110 file"]),
    ("r.waypoints", "QGC WPL 110\n1\t0\t3\t16\t0\t0\t0\t0\t47.3\t8.5\t0\t1\n", ["item indices must run 0, 1, 2"]),
    ("r.waypoints", "QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t47.29\t8.5\t400\t1\n1\t0\t3\t16\t0\t0\t0\t0\t47.3\t8.5\t0\t1\n2\t0\t3\t177\t1\t3\t0\t0\t0\t0\t0\t1\n"
                    "3\t0\t3\t16\t0\t0\t0\t0\t47.31\t8.5\t0\t1\n", ["line 4", "DO_JUMP", "unroll"]),
    ("r.waypoints", "QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t47.29\t8.5\t400\t1\n1\t0\t3\t217\t16976\t4\t0\t0\t0\t0\t0\t1\n", ["line 3", "before any waypoint"]),
    ("r.waypoints", "QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t47.29\t8.5\t400\t1\n1\t0\t3\t16\t0\t0\t0\t0\t47.3\t8.5\t0\t1\n2\t0\t3\t217\t16976\t9\t0\t0\t0\t0\t0\t1\n",
     ["line 4", "unknown command 9"]),
    ("r.waypoints", "QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t0\t0\t0\t1\n1\t0\t3\t16\t0\t0\t0\t0\t47.3\t8.5\t0\t1\n"
                    "2\t0\t3\t20\t0\t0\t0\t0\t0\t0\t0\t1\n", ["line 4", "RETURN_TO_LAUNCH", "no home"]),
    ("r.plan", '{"fileType": "Plan", "mission": {"items": [{"type": "SimpleItem", "command": 16, '
               '"params": [0, 0, 0, null, null, null, 0]}]}}', ["mission.items[0]", "without a position"]),
    ("r.plan", '{"fileType": "Plan", "mission": {"items": [{"type": "Fancy"}]}}',
     ["mission.items[0]", "unknown item type"]),
    ("r.plan", '{"fileType": "Plan", "mission": {"items": [{"type": "ComplexItem", "complexItemType": "survey"}]}}',
     ["mission.items[0]", "convert it to waypoints"]),
    ("r.plan", '{"fileType": "Plan",\n "mission": {"items": [}\n}', ["r.plan", "line 2", "invalid JSON"]),
    ("r.geojson", '{"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {}, '
                  '"geometry": {"type": "Point", "coordinates": [8.5]}}]}', ["feature 0", "expected a position"]),
    ("r.geojson", '{"type": "FeatureCollection", "features": ['
                  '{"type": "Feature", "geometry": {"type": "LineString", "coordinates": [[8.5, 47.3], [8.5, 47.31]]}},'
                  '{"type": "Feature", "geometry": {"type": "LineString", "coordinates": [[8.5, 47.3], [8.5, 47.31]]}}'
                  ']}', ["feature 1", "more than one LineString"]),
    ("r.geojson", '{"type": "FeatureCollection", "features": ['
                  '{"type": "Feature", "geometry": {"type": "LineString", "coordinates": [[8.5, 47.3], [8.5, 47.31]]}},'
                  '{"type": "Feature", "properties": {"command": "LEFT"}, '
                  '"geometry": {"type": "Point", "coordinates": [8.501, 47.305]}}'
                  ']}', ["feature 1", "m from the nearest LineString vertex"]),
    ("r.geojson", '{"type": "Feature", "properties": {"commands": ["LEFT"]}, '
                  '"geometry": {"type": "LineString", "coordinates": [[8.5, 47.3], [8.5, 47.31]]}}',
     ["feature 0", "one entry per vertex (2)"]),
    ("r.geojson", '{"type": "Feature", "geometry": {"type": "MultiPoint", "coordinates": []}}',
     ["feature 0", "'MultiPoint' is not a route"]),
    ("r.geojson", '{"type": "Feature", "geometry": {"type": "LineString", "coordinates": [[200, 47.3], [8.5, 47.31]]}}',
     ["feature 0 vertex 0", "longitude 200"]),
])
def test_malformed_files_name_file_place_and_problem(tmp_path, name, text, expect):
    msg = _error(_write(tmp_path, name, text))
    assert msg.startswith(str(tmp_path / name) + ":"), msg
    for part in expect:
        assert part in msg, (part, msg)


def test_missing_file_and_unknown_extension(tmp_path):
    assert "no such route file" in _error(tmp_path / "nope.csv")
    assert "is a folder" in _error(tmp_path)
    assert "unknown route format '.kml'" in _error(_write(tmp_path, "r.kml", "<kml/>"))
    bin_path = tmp_path / "r.csv"
    bin_path.write_bytes(b"\xff\xfe\x00\x00\x81")
    assert "not a text file" in _error(bin_path)


def test_autopilot_mission_items_errors():
    items = [MissionItem(seq=1, command=16, lat_deg=47.3, lon_deg=8.5),
             MissionItem(seq=2, command=16, lat_deg=math.nan, lon_deg=8.5)]
    with pytest.raises(UserError, match="autopilot mission: mission item 2: latitude nan"):
        route_from_mission(items)
    # Non-branchpilot script messages and other DO items are ignored.
    items = [MissionItem(seq=1, command=16, lat_deg=47.3, lon_deg=8.5),
             MissionItem(seq=2, command=MAV_CMD_DO_SEND_SCRIPT_MESSAGE, lat_deg=0, lon_deg=0, param1=7, param2=3),
             MissionItem(seq=3, command=183, lat_deg=0, lon_deg=0, param1=9, param2=1500),
             MissionItem(seq=3, command=MAV_CMD_DO_SEND_SCRIPT_MESSAGE, lat_deg=0, lon_deg=0, param1=math.nan),
             MissionItem(seq=4, command=16, lat_deg=47.301, lon_deg=8.5)]
    assert _cmds(route_from_mission(items)) == [None, None]
