"""town4, a town for training data: town1's looks and lane geometry with the junction angles town1 lacks
(two Y forks, 35 and 60 deg off the stem, whose arms curve into the fork and into T-junctions). It must
load, be connected, produce a LEFT and a RIGHT at each fork from every approach, and be drivable by the
expert through every fork manoeuvre; town3 stays held out (nothing of its looks or lane width here)."""
import numpy as np
import pytest
from test_expert import drive
from town_checks import assert_every_place_reaches_every_other, leave_angles

from sitl.collect import ManoeuvreCover
from sitl.world import load_town


@pytest.fixture(scope="module")
def town4():
    return load_town("town4")


def test_forks_at_35_and_60_degrees_with_town1_looks(town4):
    town1, town3 = load_town("town1"), load_town("town3")
    assert leave_angles(town4, "P") == pytest.approx([-90.0, 55.0, 125.0], abs=3.0)  # stem south, arms 35 deg off north
    assert leave_angles(town4, "Q") == pytest.approx([-150.0, -30.0, 90.0], abs=3.0)  # stem north, arms 60 deg off south
    assert town4.lane_width_m == pytest.approx(town1.lane_width_m) != pytest.approx(town3.lane_width_m)
    fork_angles = {round(abs(a - b)) for a in leave_angles(town3, "Y") for b in leave_angles(town3, "Y")}
    assert 90 in fork_angles  # town3's fork: arms 45 deg off the stem (90 between them); town4 has 70 and 120
    assert {round(abs(a - b)) for a in leave_angles(town4, "P") for b in leave_angles(town4, "P")} >= {70}


def test_each_fork_gives_left_and_right_from_every_approach(town4):
    cover = ManoeuvreCover(town4, ("P", "Q"))
    keys = set(cover.by_key)  # (node, approach, command)
    for node in ("P", "Q"):
        mine = {k for k in keys if k[0] == node}
        assert len(mine) == 6, mine  # three approaches x two ways on
        assert {k[2] for k in mine} == {"LEFT", "RIGHT"}
    routes = {k: [(m.node, m.command.name) for m in town4.route(*town4.routes[k]).manoeuvres] for k in town4.routes}
    assert routes["fork35"][0] == ("P", "RIGHT") and routes["fork60"][0] == ("Q", "RIGHT")
    assert ("P", "LEFT") in routes["default"]


def test_connected_every_place_to_every_other(town4):
    assert_every_place_reaches_every_other(town4)


def test_expert_drives_every_fork_manoeuvre_on_the_road_with_noise(town4):
    rng = np.random.default_rng(4)
    cover = ManoeuvreCover(town4, ("P", "Q"))
    for key in sorted(cover.by_key):
        a, b = cover.by_key[key][0]
        route = town4.route(a, b)
        ex, log = drive(town4, route, rng)
        assert ex.done, (key, a, b)
        for act, st in log[::4]:
            assert town4.on_road(st.x_m, st.y_m), (key, a, b, st)
            assert abs(act.lateral_m) < 0.45, (key, a, b, act)
