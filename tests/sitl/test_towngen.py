"""Generated towns (sitl/towngen.py): the same seed gives the same town in any process, every town is
connected and has the junction and look variety asked for, every benchmark route of 50 seeds is driven to
its goal by the expert, and held-out seeds are kept out of training data."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_expert import drive
from town_checks import leave_angles

from firmware_bridge.errors import UserError
from inference.config import load_vehicle_config
from sitl import towngen
from sitl.bench import SUITES, make_tasks
from sitl.expert import drive_reference
from sitl.towngen import HELDOUT_FIRST_SEED, connectivity_problem, town_digest, town_split
from sitl.vehicle import VehicleParams
from sitl.world import generated_spec, load_town

ROOT = Path(__file__).resolve().parents[2]
SEEDS = range(50)
CFG = load_vehicle_config("sim", [])


def reference(town, route):
    """The benchmark's expert run (sitl bench's reference: no noise, the sim vehicle's limits)."""
    return drive_reference(town, route, VehicleParams(), speed_limit_mps=CFG.limits.speed_limit_mps,
                           throttle_cap=CFG.limits.throttle_cap, control_dt_s=1.0 / CFG.loop_rate_hz, goal_radius_m=2.0)


@pytest.fixture(scope="module")
def towns():
    return {s: load_town("gen:%d" % s) for s in SEEDS}


def test_same_seed_same_town_in_other_processes_whatever_the_hash_seed():
    seeds = [0, 7, HELDOUT_FIRST_SEED + 3]
    code = ("import json; from sitl.towngen import town_digest, spec_digest; "
            "from sitl.world import generated_spec, load_town; "
            "print(json.dumps([[town_digest(load_town('gen:%%d' %% s)), spec_digest(generated_spec(s))] for s in %r]))"
            % seeds)
    outs = []
    for hash_seed in ("1", "4242"):  # set and dict order of strings differ between these two
        env = dict(os.environ, PYTHONHASHSEED=hash_seed)
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, env=env, timeout=120)
        assert r.returncode == 0, r.stderr
        outs.append(json.loads(r.stdout))
    assert outs[0] == outs[1]
    here = [[town_digest(load_town("gen:%d" % s)), towngen.spec_digest(generated_spec(s))] for s in seeds]
    assert here == outs[0]
    assert len({d for d, _ in here}) == 3  # different seeds, different towns


def test_gen_seed_is_a_town_wherever_a_town_is_taken(tmp_path, capsys):
    from sitl.cli import main

    town = load_town("gen:5")
    assert town.name == "gen:5" and town.where == "gen:5" and load_town("gen:5") is town
    assert main(["route", "--town", "gen:5", "--route", "default", "--out", str(tmp_path / "r.waypoints")]) == 0
    assert (tmp_path / "r.waypoints").read_text().startswith("QGC WPL 110")
    assert main(["map", "--town", "gen:5", "--out", str(tmp_path / "map"), "--max-px", "200"]) == 0
    assert (tmp_path / "map" / "map.png").stat().st_size > 1000
    for bad in ("gen:", "gen:x1", "gen:-3", "gen:99999999999999999999"):
        with pytest.raises(UserError, match="gen:SEED with SEED a whole number"):
            load_town(bad)
    capsys.readouterr()


def test_fifty_seeds_are_connected_and_varied(towns):
    kinds = {"T": 0, "X": 0, "Y fork": 0, "roundabout": 0}
    lanes, looks = set(), set()
    for seed, town in towns.items():
        assert connectivity_problem(town) == "", seed
        rng = np.random.default_rng(seed)  # and the planner agrees: routes between random places
        names = sorted(town.places)
        for _ in range(5):
            a, b = rng.choice(names, 2, replace=False)
            r = town.route(str(a), str(b))
            assert r.length_m > 0 and town.on_road(*r.path[len(r.path) // 2]), (seed, a, b)
        degrees = set(town.intersections.values())
        kinds["T"] += 3 in degrees
        kinds["X"] += 4 in degrees
        g = generated_spec(seed)["generated"]
        kinds["Y fork"] += bool(g["forks"])
        kinds["roundabout"] += g["roundabout"]
        lanes.add(town.lane_width_m)
        st = town.style
        looks.add((st["centre_line"], st["centre_colour"], st["edge_lines"], st["kerb"], st["objects"]))
        for node in town.nodes:  # no junction sharper than the generator allows
            a = leave_angles(town, node)
            gaps = np.diff(a + [a[0] + 360.0])
            assert gaps.min() >= towngen.MIN_LEAVE_ANGLE_DEG - 1.0, (seed, node, a)
    assert all(n >= 10 for n in kinds.values()), kinds  # every junction kind in at least a fifth of the towns
    assert min(lanes) <= 1.05 and max(lanes) >= 1.35, lanes
    assert len(looks) >= 20


def test_roundabout_is_one_way_counter_clockwise_right_in_straight_past_right_out(towns):
    seed = next(s for s in SEEDS if generated_spec(s)["generated"]["roundabout"])
    town = towns[seed]
    ring = [r for r in town.roads if r.one_way]
    assert len(ring) >= 3 and all(r.a.islower() and r.b.islower() for r in ring)
    assert not any(p.road in {r.index for r in ring} for p in town.places.values())  # no start or goal on it
    centre = np.mean([town.nodes[r.a] for r in ring], axis=0)
    for r in ring:  # driven a -> b, and a -> b goes counter-clockwise round the centre
        v0, v1 = r.centre[len(r.centre) // 3] - centre, r.centre[2 * len(r.centre) // 3] - centre
        assert v0[0] * v1[1] - v0[1] * v1[0] > 0, (r.a, r.b)
    ring_ids = {r.index for r in ring}
    through = 0
    names = sorted(town.places)
    arms = [n for n in names if town.roads[town.places[n].road].a.islower() or town.roads[town.places[n].road].b.islower()]
    for a in arms:
        for b in names:
            if a == b:
                continue
            route = town.route(a, b)
            on_ring = [leg for leg in route.legs if leg[0] in ring_ids]
            assert all(fwd for _, fwd, _, _ in on_ring)  # never clockwise
            cmds = [m for m in route.manoeuvres if m.node.islower()]
            if on_ring:
                through += 1
                assert cmds[0].command.name == "RIGHT" and cmds[-1].command.name == "RIGHT", (a, b, cmds)
                assert all(m.command.name == "STRAIGHT" for m in cmds[1:-1]), (a, b, cmds)
    assert through >= 5


def test_the_full_protocol_has_25_pairs_of_every_task_in_every_town(towns):
    for seed, town in list(towns.items())[:10]:  # the generator checks this for every town it returns
        tasks = make_tasks(town, "corl2017", 25, 0)
        counts = {t: sum(x.name == t for x in tasks) for t in SUITES["corl2017"]}
        assert counts == {t: 25 for t in SUITES["corl2017"]}, (seed, counts)


def test_the_expert_reaches_the_goal_of_every_benchmark_route_of_50_seeds_one_pair_a_task(towns):
    """The fast version of the slow test below: every town, the first pair of each task."""
    for seed, town in towns.items():
        for t in make_tasks(town, "corl2017", 1, 0):
            ref = reference(town, town.route(t.start, t.goal))
            assert ref.outcome == "success", (seed, t)


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_the_expert_reaches_the_goal_of_every_benchmark_route_of_50_seeds(towns):
    """Every start/goal pair of the full protocol (25 a task) and of the default 5 a task: ~2,600 routes,
    ~8 min here (measured on 20 seeds: 1,989 routes, 0 failures, 215 s)."""
    for seed, town in towns.items():
        pairs = {(t.start, t.goal) for n in (5, 25) for t in make_tasks(town, "corl2017", n, 0)}
        for a, b in sorted(pairs):
            assert reference(town, town.route(a, b)).outcome == "success", (seed, a, b)


def junction_routes(town, nodes):
    """One route per manoeuvre (junction of ``nodes``, approach, command), from the places within two roads
    of them (sitl.collect.ManoeuvreCover's keys; it would plan every pair of the town's places)."""
    from sitl.collect import manoeuvre_key

    near = set(nodes)
    for _ in range(2):
        near |= {n for r in town.roads if r.a in near or r.b in near for n in (r.a, r.b)}
    starts = [p for p, pl in sorted(town.places.items()) if {town.roads[pl.road].a, town.roads[pl.road].b} & near]
    found = {}
    for a in starts:
        for b in starts:
            if a != b:
                route = town.route(a, b)
                for m in route.manoeuvres:
                    key = manoeuvre_key(route, m)
                    if m.node in nodes and key not in found:
                        found[key] = route
    return found


def test_expert_with_noise_drives_every_roundabout_and_fork_manoeuvre_on_the_road(towns):
    """As test_town4 does for its forks: every (junction, approach, command) of a roundabout and of a Y fork,
    with noise injection, stays on the road and in its lane."""
    with_ring = next(s for s in SEEDS if generated_spec(s)["generated"]["roundabout"])
    with_fork = next(s for s in SEEDS if generated_spec(s)["generated"]["forks"])
    rng = np.random.default_rng(29)
    for seed, nodes in ((with_ring, [n for n in towns[with_ring].nodes if n.islower()]),
                        (with_fork, generated_spec(with_fork)["generated"]["forks"][:1])):
        town = towns[seed]
        routes = junction_routes(town, nodes)
        # a roundabout node: in (RIGHT) and on or out from the ring (STRAIGHT, RIGHT); a fork: LEFT and RIGHT
        assert {k[2] for k in routes} == ({"RIGHT", "STRAIGHT"} if seed == with_ring else {"LEFT", "RIGHT"})
        for key, route in sorted(routes.items()):
            ex, log = drive(town, route, rng)
            assert ex.done, (seed, key)
            for act, st in log[::4]:
                assert town.on_road(st.x_m, st.y_m), (seed, key, st)
                assert abs(act.lateral_m) < town.lane_width_m / 2.0 + 0.1, (seed, key, act)


def test_generated_looks_render(towns):
    from sitl.render import MARKING, MARKING_YELLOW, TEXEL_M, GroundTexture, Renderer, roadside_objects
    from sitl.weather import get_weather

    seed = next(s for s in SEEDS if generated_spec(s)["style"]["centre_line"] == "none"
                and generated_spec(s)["generated"]["roundabout"])
    town = towns[seed]
    tex = GroundTexture(town, get_weather("clear_noon"), [])

    def marked(road) -> float:
        """Share of the middle half of the road's centreline painted as a marking."""
        c = road.centre[len(road.centre) // 4: 3 * len(road.centre) // 4]
        lab = tex.labels[((tex.y1 - c[:, 1]) / TEXEL_M).astype(int), ((c[:, 0] - tex.x0) / TEXEL_M).astype(int)]
        return float(np.isin(lab, (MARKING, MARKING_YELLOW)).mean())

    assert all(marked(r) == 0.0 for r in town.roads if not r.one_way)  # no centre line in this town...
    assert all(marked(r) > 0.2 for r in town.roads if r.one_way)  # ...but the roundabout's lanes are divided
    mixed = towns[next(s for s in SEEDS if generated_spec(s)["style"]["objects"] == "mixed")]
    heights = {round(o.z1_m, 2) for o in roadside_objects(mixed)}
    assert 1.4 in heights and 0.35 in heights  # street lamps (avenue) and hedges (industrial) in one town
    task = make_tasks(mixed, "corl2017", 1, 0)[2]
    img = Renderer(mixed, get_weather("wet_noon")).render(*mixed.route(task.start, task.goal).pose_at(3.0))
    assert img.shape == (240, 320, 3) and img.std() > 5


# --------------------------------------------------------------------------- the held-out rule

def test_seed_split_and_spent_seeds(tmp_path, monkeypatch):
    assert town_split(load_town("gen:%d" % (HELDOUT_FIRST_SEED - 1))) == "training"
    assert town_split(load_town("gen:%d" % HELDOUT_FIRST_SEED)) == "held-out"
    assert town_split(load_town("town1")) == "training" and town_split(load_town("town2")) == "held-out"
    assert town_split(load_town("town3")) == "spent" and town_split(load_town("town4")) == "training"
    spent = tmp_path / "spent.json"
    spent.write_text(json.dumps({"spent": [{"seed": HELDOUT_FIRST_SEED + 7, "reason": "looked into its fork failure",
                                            "date": "2026-12-25"}]}))
    monkeypatch.setattr(towngen, "SPENT_FILE", spent)
    assert towngen.is_heldout_seed(HELDOUT_FIRST_SEED + 6) and not towngen.is_heldout_seed(HELDOUT_FIRST_SEED + 7)
    assert town_split(load_town("gen:%d" % (HELDOUT_FIRST_SEED + 7))) == "spent"
    spent.write_text("{\"spent\": [{\"seed\": 3}]}")
    with pytest.raises(UserError, match="each entry"):
        towngen.spent_seeds()
    shipped = json.loads(towngen.SPENT_FILE.read_text() if towngen.SPENT_FILE != spent else
                         (ROOT / "sitl" / "towns" / "heldout_spent.json").read_text())
    assert isinstance(shipped["spent"], list)


def test_collect_refuses_a_heldout_town_unless_allowed(tmp_path, capsys):
    from sitl.cli import main

    heldout = "gen:%d" % (HELDOUT_FIRST_SEED + 1)
    for town in (heldout, "town2"):
        rc = main(["collect", "--town", town, "--episodes", "1", "--out", str(tmp_path / "no")])
        err = capsys.readouterr().err
        assert rc == 2 and "held out" in err and "--allow-heldout" in err and len(err.strip().splitlines()) == 1
        assert not (tmp_path / "no").exists()
    rc = main(["collect", "--town", heldout, "--allow-heldout", "--episodes", "1", "--frames-per-episode", "3",
               "--out", str(tmp_path / "eval")])
    assert rc == 0 and len(list((tmp_path / "eval").iterdir())) == 1
    assert main(["collect", "--town", "gen:12", "--episodes", "1", "--frames-per-episode", "3",
                 "--out", str(tmp_path / "train")]) == 0
    capsys.readouterr()
