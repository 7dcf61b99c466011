"""town3, the held-out town that differs from town1 the way CARLA's Town02 differs from Town01: other lane
width, kerbs, markings, surface colours and roadside objects, tighter and wider curves, and junction types
town1 lacks (a Y fork, a staggered crossing). It must load, be connected, be drivable by the expert and
produce CoRL tasks; its frames must not look like town1's."""

import numpy as np
import pytest
from test_expert import drive
from town_checks import assert_every_place_reaches_every_other, leave_angles

from sitl.bench import make_tasks
from sitl.render import KERB, KERB_RED, MARKING, MARKING_YELLOW, Renderer, roadside_objects, town_texture
from sitl.weather import WEATHERS
from sitl.world import load_town


@pytest.fixture(scope="module")
def town3():
    return load_town("town3")


def curve_radii(town):
    """Radius of every curve of the roads (m): 1 / the peak |curvature| of each contiguous curved stretch."""
    out = []
    for r in town.roads:
        h = np.unwrap(np.arctan2(*np.gradient(r.centre, axis=0).T[::-1]))
        k = np.abs(np.gradient(h) / np.maximum(np.gradient(r.s), 1e-9))
        curved = k > 0.03
        edges = np.flatnonzero(np.diff(np.r_[0, curved.astype(int), 0]))
        for a, b in zip(edges[::2], edges[1::2]):
            if b - a >= 5:
                out.append(1.0 / float(np.median(k[a:b])))
    return out


def test_geometry_differs_from_town1(town3):
    town1 = load_town("town1")
    assert town3.lane_width_m == pytest.approx(1.0) and town1.lane_width_m == pytest.approx(1.2)
    assert town3.road_width_m == pytest.approx(2.0) and town3.kerb_width_m < town1.kerb_width_m
    r1, r3 = curve_radii(town1), curve_radii(town3)
    assert min(r1) > 5.0 and max(r1) < 7.0  # town1: every curve 6 m
    assert min(r3) < 4.0 and max(r3) > 12.0  # town3: a 3.5 m chicane and loop, a 16 m sweep
    lane = town3.roads[0].lane(True)
    d = np.hypot(*(lane - town3.roads[0].centre).T)
    assert np.allclose(d[5:-5], 0.5, atol=0.02)  # lanes half a 1.0 m lane off the centreline


def test_junction_types_town1_lacks(town3):
    """A Y fork (both branches leave at ~45 deg: one LEFT, one RIGHT, no straight on) and a staggered
    crossing (two T-junctions 8 m apart with their side roads on opposite sides)."""
    fork = leave_angles(town3, "Y")  # stem south (-90), branches at 135 and 45
    assert fork == pytest.approx([-90.0, 45.0, 135.0], abs=3.0)
    assert town3.route(*town3.routes["fork_left"]).commands[0].name == "LEFT"
    assert town3.route(*town3.routes["default"]).commands[0].name == "RIGHT"
    d, e = town3.nodes["D"], town3.nodes["E"]
    assert float(np.hypot(*(e - d))) == pytest.approx(8.0)
    assert leave_angles(town3, "D") == pytest.approx([-90.0, 0.0, 180.0], abs=3)  # D's side road goes south
    assert leave_angles(town3, "E") == pytest.approx([0.0, 90.0, 180.0], abs=3)  # E's goes north
    staggered = town3.route(*town3.routes["staggered"])
    assert [m.node for m in staggered.manoeuvres] == ["D", "E"]
    assert staggered.manoeuvres[1].s_wp_m - staggered.manoeuvres[0].s_wp_m < 12.0  # within lead + exit


def test_connected_every_place_to_every_other(town3):
    assert_every_place_reaches_every_other(town3)


def test_expert_reaches_goals_on_the_road_with_noise(town3):
    rng = np.random.default_rng(5)
    names = sorted(town3.places)
    pairs = [town3.routes[k] for k in sorted(town3.routes)]
    pairs += [tuple(str(p) for p in rng.choice(names, 2, replace=False)) for _ in range(3)]
    for a, b in pairs:
        route = town3.route(a, b)
        ex, log = drive(town3, route, rng)
        assert ex.done, (a, b)
        for act, st in log[::4]:
            assert town3.on_road(st.x_m, st.y_m), (a, b, st)
            assert abs(act.lateral_m) < 0.4, (a, b, act)  # the 0.6 m truck within its 1.0 m lane +- 0.1 m


def test_corl_tasks_are_generated(town3):
    tasks = make_tasks(town3, "corl2017", 3, 0)
    by = {}
    for t in tasks:
        by.setdefault(t.name, []).append(t)
        assert t.town == "town3"
    assert {k: len(v) for k, v in by.items()} == {"straight": 3, "one_turn": 3, "navigation": 3,
                                                  "navigation_dynamic": 3}


def test_textures_and_objects_differ_from_town1(town3):
    town1 = load_town("town1")
    noon = WEATHERS["clear_noon"]
    t1, o1 = town_texture(town1, noon)
    t3, o3 = town_texture(town3, noon)
    # town1: white dashed centre and edge lines, plain kerbs; town3: double yellow line, red-and-white kerbs.
    assert (t1.labels == MARKING_YELLOW).sum() == 0 and (t1.labels == KERB_RED).sum() == 0
    assert (t3.labels == MARKING_YELLOW).sum() > 1000 and (t3.labels == KERB_RED).sum() > 1000
    assert (t3.labels == MARKING).sum() == 0  # no white edge lines
    # alternating blocks along the roads (the kerbs round the intersections are plain)
    assert 0.2 < (t3.labels == KERB_RED).sum() / max(1, (t3.labels == KERB).sum()) < 3.0
    # Objects: town1's trees are 0.5-0.9 m trunks under crowns up to 2.4 x crown; town3 has none over 1.4 m
    # (hedges 0.35 m, bollards 0.2 m, warehouses 0.6-1.4 m) and far more low objects.
    assert max(o.z1_m for o in o3) <= 1.4 < max(o.z1_m for o in o1)
    assert sum(o.z1_m <= 0.4 for o in o3) > 3 * sum(o.z1_m <= 0.4 for o in o1)
    assert roadside_objects(town3) == o3  # deterministic

    # Rendered: the same pose relative to the lane, in each town: yellow paint only in town3, and the asphalt
    # ahead is another colour.
    def frame(town, start, goal):
        r = town.route(start, goal)
        return Renderer(town, noon).render(*r.pose_at(4.0))

    f1 = frame(town1, *town1.routes["straight"])
    f3 = frame(town3, "DE_0", "DB_0")
    def yellow(img):
        b, g, r = (img[..., i].astype(int) for i in range(3))
        return ((r > 150) & (g > 120) & (b < 90)).mean()

    assert yellow(f1) == 0.0 and yellow(f3) > 0.002
    road1 = f1[150:200, 130:190].reshape(-1, 3).mean(axis=0)  # the lane just ahead of the truck
    road3 = f3[150:200, 130:190].reshape(-1, 3).mean(axis=0)
    assert np.abs(road3 - road1).max() > 15.0
