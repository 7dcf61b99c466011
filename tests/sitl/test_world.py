"""Towns: loading, intersections of each kind, road queries, weathers."""
import math

import numpy as np
import pytest

from firmware_bridge.errors import UserError
from inference.geodesy import distance_m
from sitl.weather import TEST_WEATHERS, TRAIN_WEATHERS, WEATHERS, parse_weathers
from sitl.world import LANE_WIDTH_M, ROAD_WIDTH_M, Town, load_town, town_names


@pytest.mark.parametrize("name", ["town1", "town2"])
def test_town_has_t_and_four_way_intersections_and_curves(name):
    town = load_town(name)
    kinds = sorted(set(town.intersections.values()))
    assert kinds == [3, 4]
    # at least one road bends (a curve or a folded corner): its heading changes by > 30 deg
    bent = 0
    for r in town.roads:
        h = np.unwrap(np.arctan2(*np.diff(r.centre, axis=0).T[::-1]))
        bent += (h.max() - h.min()) > math.radians(30)
    assert bent >= 2
    # dense centrelines have no gaps
    for r in town.roads:
        steps = np.hypot(*np.diff(r.centre, axis=0).T)
        assert steps.max() < 0.15


def test_shipped_towns_and_homes_are_distinct_real_places():
    assert {"town1", "town2"} <= set(town_names())
    t1, t2 = load_town("town1"), load_town("town2")
    assert distance_m(t1.home_lat_deg, t1.home_lon_deg, t2.home_lat_deg, t2.home_lon_deg) > 1e6
    assert t1.role == "training" and "test" in t2.role


def test_on_road_and_lateral_offset():
    town = load_town("town1")
    road = town.roads[town.places["EF_0"].road]
    i = len(road.centre) // 2
    x, y = road.centre[i]
    h = math.atan2(*(road.centre[i + 1] - road.centre[i])[::-1])
    left = np.array([-math.sin(h), math.cos(h)])
    assert town.on_road(x, y)
    px, py = np.array([x, y]) + left * (ROAD_WIDTH_M / 2 - 0.1)
    assert town.on_road(px, py)
    d, ri, lat = town.road_distance(px, py)
    assert ri == road.index and lat == pytest.approx(ROAD_WIDTH_M / 2 - 0.1, abs=0.05)
    gx, gy = np.array([x, y]) - left * (ROAD_WIDTH_M / 2 + 0.4)
    assert not town.on_road(gx, gy)
    assert LANE_WIDTH_M == pytest.approx(1.2)


def test_geodetic_round_trip_through_home_frame():
    town = load_town("town2")
    lat, lon = town.to_geodetic(30.0, 40.0)
    assert town.frame.to_enu(lat, lon) == pytest.approx((30.0, 40.0), abs=1e-4)
    assert distance_m(town.home_lat_deg, town.home_lon_deg, lat, lon) == pytest.approx(50.0, abs=0.05)


def test_bad_towns_are_user_errors(tmp_path):
    with pytest.raises(UserError, match="unknown town"):
        load_town("atlantis")
    spec = {"home": {"lat_deg": 0, "lon_deg": 0}, "nodes": {"a": [0, 0], "b": [10, 0]}, "edges": [["a", "b"]]}
    with pytest.raises(UserError, match="dead end"):
        Town("t", spec)
    with pytest.raises(UserError, match="unknown node"):
        Town("t", dict(spec, edges=[["a", "z"]]))
    with pytest.raises(UserError, match="malformed"):
        Town("t", {"nodes": {}})


def test_weathers_split_like_corl2017():
    assert len(WEATHERS) >= 6 and len(TRAIN_WEATHERS) == 4 and len(TEST_WEATHERS) == 2
    assert not set(TRAIN_WEATHERS) & set(TEST_WEATHERS)
    assert [w.name for w in parse_weathers("train")] == TRAIN_WEATHERS
    assert [w.name for w in parse_weathers("clear_noon, wet_noon")] == ["clear_noon", "wet_noon"]
    with pytest.raises(UserError, match="unknown weather"):
        parse_weathers("snow")
    # the held-out weathers differ from every training one in lighting or colour
    for t in TEST_WEATHERS:
        for s in TRAIN_WEATHERS:
            a, b = WEATHERS[t], WEATHERS[s]
            assert (a.sky_horizon_bgr, a.tint_bgr, a.brightness) != (b.sky_horizon_bgr, b.tint_bgr, b.brightness)


@pytest.mark.parametrize("name", ["town1", "town2"])
def test_named_routes_plan_and_default_exists(name):
    town = load_town(name)
    assert "default" in town.routes
    for start, goal in town.routes.values():
        assert town.route(start, goal).length_m > 10.0
    r = town.route(*town.routes["default"])
    assert {c.name for c in r.commands} == {"LEFT", "RIGHT", "STRAIGHT"}


def test_bad_named_route_is_a_user_error():
    import json

    from sitl.world import TOWNS_DIR

    spec = json.loads((TOWNS_DIR / "town1.json").read_text())
    spec["routes"] = {"default": ["EF_0", "nowhere"]}
    with pytest.raises(UserError, match="route 'default'"):
        Town("t", spec)


def test_fast_on_road_agrees_with_the_exact_test():
    town = load_town("town2")
    rng = np.random.default_rng(0)
    x0, y0, x1, y1 = town.bounds_m
    pts = rng.uniform((x0, y0), (x1, y1), size=(3000, 2))
    fast = np.array([town.on_road(x, y) for x, y in pts])
    exact = np.array([town.on_road_exact(x, y) for x, y in pts])
    assert fast.mean() > 0.05
    # raster cells of 4 cm: disagreement only within a cell of the kerb line
    diff = np.flatnonzero(fast != exact)
    for i in diff:
        d = town.road_distance(*pts[i])[0]
        near_disc = min(np.hypot(*(pts[i] - p)) for p in town.nodes.values()) - 2.3
        assert min(abs(d - ROAD_WIDTH_M / 2), abs(near_disc)) < 0.06
    assert not town.on_road(x1 + 50, y1 + 50) and not town.on_road(float("nan"), 0.0)


def test_lane_offset_in_own_and_opposite_lane():
    town = load_town("town1")
    route = town.route("EF_0", "GH_1")  # eastbound: its lane is the southern half
    x, y, yaw = route.pose_at(5.0)
    off, opposite, junction = town.lane_offset(x, y, yaw)
    assert off == pytest.approx(0.0, abs=0.03) and not opposite and not junction
    # 1.0 m to the left: across the centre line, in the oncoming lane
    lx, ly = x - 1.0 * math.sin(yaw), y + 1.0 * math.cos(yaw)
    off, opposite, _ = town.lane_offset(lx, ly, yaw)
    assert off == pytest.approx(1.0, abs=0.03) and opposite
    # the same spot driven westbound is in that direction's own lane, 0.2 m left of its centre
    off, opposite, _ = town.lane_offset(lx, ly, yaw + math.pi)
    assert off == pytest.approx(0.2, abs=0.03) and not opposite
    node = town.nodes["F"]
    assert town.lane_offset(node[0] + 0.5, node[1], 0.0)[2]


def test_one_way_roads_places_and_spare_places():
    """Edge options: a one-way road is planned only from its first node to its last (a roundabout's ring);
    a road without places starts and ends no route; spare places (half way) resolve by name; two roads
    between the same nodes keep apart names."""
    spec = {"home": {"lat_deg": 0, "lon_deg": 0},
            "nodes": {"A": [0, 0], "B": [40, 0], "C": [80, 0], "D": [0, 30], "E": [40, 30], "F": [80, 30]},
            "edges": [["A", "B"], ["B", "C"], ["D", "E"], ["E", "F"], ["A", "D"], ["C", "F"],
                      ["B", "E", [], {"one_way": True, "places": False}]]}
    town = Town("t", spec)  # A, C, D, F fold into corners: three roads between B and E
    assert sorted((r.a, r.b, r.one_way) for r in town.roads) == [("B", "E", True), ("E", "B", False), ("E", "B", False)]
    mid = next(r for r in town.roads if r.one_way)
    assert sorted(town.places) == ["EB2_0", "EB2_1", "EB_0", "EB_1"]  # none on the one-way road
    assert sorted(town.spare_places) == ["EB2_h", "EB_h"]
    assert town.place("EB_h").s_m == pytest.approx(town.roads[town.place("EB_h").road].length_m / 2)
    assert (mid.index, True) in town.exits("B") and (mid.index, False) not in town.exits("E")
    used = 0
    for a in sorted(town.places):
        for b in sorted(town.places):
            if a != b:
                legs = town.route(a, b).legs
                assert all(fwd for road, fwd, _, _ in legs if road == mid.index), (a, b)
                used += any(road == mid.index for road, _, _, _ in legs)
    assert used > 0  # it is used, the right way only
    with pytest.raises(UserError, match="options"):
        Town("t", dict(spec, edges=spec["edges"][:6] + [["B", "E", [], {"oneway": True}]]))
    # a corner joining a one-way road and a two-way one cannot fold into one road
    bad = dict(spec, edges=[["A", "B", [], {"one_way": True}]] + spec["edges"][1:6] + [["B", "E"]])
    with pytest.raises(UserError, match="joins two roads of different kinds"):
        Town("t", bad)
