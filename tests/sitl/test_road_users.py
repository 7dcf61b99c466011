"""Road users the truck must stop for (issue 31): a car stopped in its lane, a person crossing ahead, and the
slower lead car, as ``sitl.traffic`` places them on the truck's route.

Each must be seen by the camera, each must be a collision for a truck that does not react (at cruise and at
the 0.55 m/s of a model without its speed governor), the expert (``drive_reference``) must stop for each,
wait and reach the goal in every kind of town, and the same seed must give the same episode."""
import math
import random

import numpy as np
import pytest

from sitl.bench import make_tasks
from sitl.collect import add_collect_args, main_collect
from sitl.expert import Expert, ExpertConfig, drive_reference
from sitl.render import Renderer, car_prisms, person_prisms
from sitl.traffic import (
    PERSON_JACKETS_BGR,
    ROAD_USER_TASKS,
    STOPPED_WAKE_M,
    Traffic,
    add_crossing_person,
    add_stopped_car,
    road_user_situation,
    truck_touches,
)
from sitl.vehicle import BicycleModel, VehicleParams
from sitl.weather import get_weather
from sitl.world import load_town

TOWNS = ("town1", "town2", "town3", "town4", "gen:7")


@pytest.fixture(scope="module")
def towns():
    return {n: load_town(n) for n in TOWNS}


def _pairs(town, n: int):
    """Routes with a turn: the kind the road_users tasks drive."""
    tasks = [t for t in make_tasks(town, "corl2017", 5, 0, warn=False) if t.name in ("one_turn", "navigation")]
    return [town.route(t.start, t.goal) for t in tasks[:n]]


def _situation(town, kind: str, route, k: int) -> Traffic:
    return road_user_situation(town, kind, route, random.Random("test/%s/%s/%d" % (town.name, kind, k)))


def _blind_drive(town, route, traffic: Traffic, speed_mps: float, limit_s: float = 90.0) -> str:
    """The expert's steering at a fixed speed that ignores every road user: what it runs into (or "goal")."""
    p = VehicleParams()
    vehicle = BicycleModel(p)
    vehicle.reset(*route.pose_at(0.0))
    ex = Expert(route, p, ExpertConfig(noise_fraction=0.0, cruise_min_mps=speed_mps, cruise_max_mps=speed_mps),
                noise=False)
    while vehicle.state.t_s < limit_s:
        st = vehicle.state
        hit = traffic.collision((st.x_m, st.y_m, st.yaw_rad), 0.6)
        if hit or ex.done:
            return hit or "goal"
        act = ex.act(st, 0.05)
        for _ in range(5):
            vehicle.step(act.steer_applied, min(0.5, act.throttle_cmd), 0.01)
            s = vehicle.state
            traffic.step(0.01, ego=(s.x_m, s.y_m, s.yaw_rad), ego_speed_mps=s.speed_mps)
    return "timeout"


# --------------------------------------------------------------------------- seen by the camera


def _jacket_pixels(img: np.ndarray, renderer: Renderer, person) -> int:
    """Pixels of the person's jacket: its faces' shaded colours (the renderer fills faces without blending)."""
    torso = [q for q in person_prisms(*person.pose(), person.height_m, person.bgr) if q.bgr == person.bgr][0]
    colours = np.asarray(renderer._face_colours(torso))
    return int(sum(np.all(img == c, axis=-1).sum() for c in colours))


def test_a_person_and_a_stopped_car_are_in_the_camera_frame(towns):
    town = towns["town1"]
    route = _pairs(town, 1)[0]
    renderer = Renderer(town, get_weather("clear_noon"))
    x, y, yaw = route.pose_at(0.0)
    empty = renderer.render(x, y, yaw)
    t = Traffic(town, 0, random.Random(0), (x, y))
    person = add_crossing_person(t, route, random.Random(3), ahead_m=(5.0, 5.0), junction_share=0.0)
    person.state, person.walked_m = "walking", 0.5 * person.length_m  # in the middle of the road
    with_person = renderer.render(x, y, yaw, others=t.prisms())
    changed = np.any(with_person != empty, axis=-1)
    rows, cols = np.nonzero(changed)
    # An adult 5 m ahead: tall (at least a sixth of the frame), narrow (well under a tenth of its width).
    assert rows.max() - rows.min() >= 40 and 3 <= cols.max() - cols.min() <= 40
    jacket = _jacket_pixels(with_person, renderer, person)
    assert jacket >= 30 and jacket > 10 * _jacket_pixels(empty, renderer, person)
    # A stopped car in the lane: a 1/5 car, small at 6 m (~8 x 6 pixels), four times that where the expert
    # starts braking for it (3 m).
    seen = []
    for ahead in (6.0, 3.0):
        t2 = Traffic(town, 0, random.Random(0), (x, y))
        add_stopped_car(t2, route, random.Random(4), ahead_m=(ahead, ahead))
        seen.append(int(np.any(renderer.render(x, y, yaw, others=t2.prisms()) != empty, axis=-1).sum()))
    assert seen[0] >= 40 and seen[1] >= 3 * seen[0]


def test_people_and_cars_are_drawn_apart():
    person = person_prisms(0.0, 0.0, 0.0, 1.75, PERSON_JACKETS_BGR[0])
    car = car_prisms(0.0, 0.0, 0.0)
    top = max(p.z1_m for p in person)
    assert top == pytest.approx(1.75) and top > 4 * max(p.z1_m for p in car)
    assert max(p.half_len_m for p in person) < 0.5 * max(p.half_len_m for p in car)
    car_colours = {p.bgr for p in car}
    assert not car_colours & set(PERSON_JACKETS_BGR)
    # Walking swings the legs: the frames of a walk differ from a standing person.
    assert person_prisms(0, 0, 0, 1.75, PERSON_JACKETS_BGR[0], 0.2) != person


# --------------------------------------------------------------------------- collisions


def test_truck_body_contact():
    ego = (0.0, 0.0, 0.0)  # rear axle at the origin, heading east
    assert truck_touches(ego, 0.7, 0.0, 0.2)  # 0.1 m ahead of the front bumper
    assert not truck_touches(ego, 0.85, 0.0, 0.2)
    assert truck_touches(ego, 0.3, 0.45, 0.2) and not truck_touches(ego, 0.3, 0.55, 0.2)
    assert truck_touches(ego, -0.3, 0.0, 0.2) and not truck_touches(ego, -0.4, 0.0, 0.2)


@pytest.mark.parametrize("kind,what", [("stopped_car", "car"), ("person_crossing", "person")])
@pytest.mark.parametrize("speed_mps", [2.0, 0.55])
def test_a_truck_that_does_not_react_collides(towns, kind, what, speed_mps):
    """Stopping is the only way through: at cruise and at the ungoverned model's 0.55 m/s."""
    hits = 0
    for name in ("town1", "town3"):
        town = towns[name]
        for k, route in enumerate(_pairs(town, 3)):
            hits += _blind_drive(town, route, _situation(town, kind, route, k), speed_mps) == what
    assert hits >= 5  # of 6


# --------------------------------------------------------------------------- the expert


@pytest.mark.parametrize("name", TOWNS)
def test_the_expert_stops_waits_and_reaches_the_goal(towns, name):
    town = towns[name]
    for kind in ROAD_USER_TASKS:
        for k, route in enumerate(_pairs(town, 2)):
            traffic = _situation(town, kind, route, k)
            ref = drive_reference(town, route, VehicleParams(), speed_limit_mps=3.0, throttle_cap=0.5,
                                  traffic=traffic)
            assert ref.outcome == "success", (name, kind, route.start.name, route.goal.name, ref)
            for e in traffic.encounters():
                assert e["met"] and e["truck_stopped"], (name, kind, e)


def test_stopped_car_waits_for_the_truck_then_drives_off(towns):
    town = towns["town1"]
    route = _pairs(town, 1)[0]
    t = Traffic(town, 0, random.Random(0), route.pose_at(0.0)[:2])
    car = add_stopped_car(t, route, random.Random(1), ahead_m=(10.0, 10.0))
    s0 = car.s_m
    for _ in range(1000):  # 10 s with the truck standing at its start: the car stays
        t.step(0.01, ego=route.pose_at(0.0), ego_speed_mps=0.0)
    assert car.s_m == s0 and car.parked and not car.met
    near = route.pose_at(s0 - STOPPED_WAKE_M + 0.5)
    for _ in range(int(car.hold_s * 100) - 5):
        t.step(0.01, ego=near, ego_speed_mps=0.0)
    assert car.parked and car.met and car.truck_stopped
    for _ in range(300):
        t.step(0.01, ego=near, ego_speed_mps=0.0)
    assert not car.parked and car.s_m > s0 + 1.0


def test_a_person_crosses_in_front_of_a_stopped_truck(towns):
    town = towns["town1"]
    route = _pairs(town, 1)[0]
    t = Traffic(town, 0, random.Random(0), route.pose_at(0.0)[:2])
    p = add_crossing_person(t, route, random.Random(5), ahead_m=(8.0, 8.0), junction_share=0.0)
    far = route.pose_at(0.0)
    for _ in range(500):
        t.step(0.01, ego=far, ego_speed_mps=0.0)  # 8 m away and standing: they wait
    assert p.state == "waiting"
    stopped = route.pose_at(p.s_cross_m - 2.0)
    for _ in range(int(100 * (p.length_m + 3.0) / p.speed_mps)):
        t.step(0.01, ego=stopped, ego_speed_mps=0.0)
    assert p.met and p.truck_stopped and p.state == "gone"
    assert abs(p.lateral_m()) > 1.5 * town.lane_width_m  # off the road on the far side
    assert t.speed_cap_mps(stopped) is None  # the way is clear


# --------------------------------------------------------------------------- determinism, collection


def test_same_seed_same_episode(towns):
    town = towns["town2"]
    route = _pairs(town, 1)[0]
    for kind in ROAD_USER_TASKS:
        runs = []
        for _ in range(2):
            traffic = _situation(town, kind, route, 0)
            ref = drive_reference(town, route, VehicleParams(), speed_limit_mps=3.0, throttle_cap=0.5,
                                  traffic=traffic)
            runs.append((ref, [c.pose() for c in traffic.cars], [p.pose() for p in traffic.people]))
        assert runs[0] == runs[1]
    a = _situation(town, "person_crossing", route, 0).people[0]
    b = _situation(town, "person_crossing", route, 1).people[0]
    assert (a.s_cross_m, a.side, a.speed_mps) != (b.s_cross_m, b.side, b.speed_mps)


def test_collect_with_stopped_cars_and_people(tmp_path, capsys):
    import argparse
    import json

    ap = argparse.ArgumentParser()
    add_collect_args(ap)
    args = ap.parse_args(["--town", "town1", "--weathers", "clear_noon", "--episodes", "4", "--fps", "10",
                          "--stopped-cars", "0.5", "--pedestrians", "0.5", "--frames-per-episode", "150",
                          "--out", str(tmp_path), "--seed", "3"])
    assert main_collect(args) == 0
    out = capsys.readouterr().out
    assert "0 collisions" in out and "stopped cars and people met" in out
    metas = [json.loads(p.read_text()) for p in sorted(tmp_path.glob("*/meta.json"))]
    assert len(metas) == 4
    assert any(m["stopped_car"] for m in metas) and any(m["person_crossing"] for m in metas)
    # Where the truck stood for someone, the labels brake at standstill and then give gas from standstill.
    rows = []
    for run in sorted(tmp_path.iterdir()):
        lines = (run / "labels.csv").read_text().splitlines()
        head = lines[0].split(",")
        rows += [dict(zip(head, ln.split(","))) for ln in lines[1:]]
    still = [r for r in rows if float(r["speed_mps"]) < 0.05 and float(r["t_s"]) > 1.0]
    assert still and all(float(r["brake"]) > 0.0 or float(r["throttle"]) > 0.0 for r in still)
    assert any(float(r["throttle"]) > 0.0 for r in still)


def test_collect_refuses_bad_shares(tmp_path):
    import argparse

    from firmware_bridge.errors import UserError

    ap = argparse.ArgumentParser()
    add_collect_args(ap)
    args = ap.parse_args(["--town", "town1", "--episodes", "1", "--out", str(tmp_path), "--pedestrians", "1.5"])
    with pytest.raises(UserError, match="--pedestrians 1.5"):
        main_collect(args)
    assert not any(tmp_path.iterdir())


def test_heading_of_a_crossing_is_across_the_route(towns):
    town = towns["town4"]
    for k, route in enumerate(_pairs(town, 3)):
        p = _situation(town, "person_crossing", route, k).people[0]
        _, _, h = route.pose_at(p.s_cross_m)
        assert abs(math.cos(p.heading_rad - h)) < 1e-6
        assert 6.0 <= p.s_cross_m <= route.length_m - 6.0 or p.s_cross_m == pytest.approx(0.5 * route.length_m)


# --------------------------------------------------------------------------- the benchmark's tasks


def test_corl2017_road_users_is_corl2017_then_the_road_users(towns):
    from sitl.bench import SUITES, TASK_LENGTH_M, plan_episodes

    for name in ("town1", "gen:7"):
        town = towns[name]
        plain = make_tasks(town, "corl2017", 3, 0)
        both = make_tasks(town, "corl2017_road_users", 3, 0)
        assert both[:len(plain)] == plain  # the plain suite's episodes, unchanged
        assert both[len(plain):] == make_tasks(town, "road_users", 3, 0)
        users = both[len(plain):]
        assert [t.name for t in users] == [n for n in SUITES["road_users"] for _ in range(3)]
        for t in users:
            lo, hi = TASK_LENGTH_M[t.name]
            assert lo <= t.length_m <= hi and any(c in ("LEFT", "RIGHT") for c in t.commands)
    plan = plan_episodes(["town1"], ["clear_noon"], "corl2017_road_users", 2, 0)
    assert [e.seed for e in plan[:8]] == [e.seed for e in plan_episodes(["town1"], ["clear_noon"], "corl2017", 2, 0)]


def test_bench_episodes_of_the_road_users_tasks(towns):
    from inference.config import load_vehicle_config
    from sitl.bench import encounter_outcome, episode_traffic, expert_reference

    cfg = load_vehicle_config("sim", ['policy.providers=["CPUExecutionProvider"]'])
    town = towns["town1"]
    for task in make_tasks(town, "road_users", 1, 0):
        route = town.route(task.start, task.goal, cfg.route)
        a, b = episode_traffic(town, task, route, 3), episode_traffic(town, task, route, 3)
        assert a is not None and [c.pose() for c in a.cars] == [c.pose() for c in b.cars]
        assert [p.pose() for p in a.people] == [p.pose() for p in b.people]
        assert len(a.cars) + len(a.people) == 1  # the one road user and nothing else
        ref = expert_reference(town, task, route, cfg, 3)
        assert ref.outcome == "success", (task, ref)
        assert encounter_outcome(a, "timeout") == ("" if task.name == "follow_car" else "not met")
    assert encounter_outcome(None, "success") == ""


def test_bench_report_has_a_road_users_table():
    from sitl.bench import BenchReport, EpisodeResult

    def ep(task, outcome, encounter):
        return EpisodeResult(task=task, town="town1", weather="clear_noon", start="A", goal="B", outcome=outcome,
                             success=outcome == "success", sim_s=10.0, wall_s=1.0, time_limit_s=30.0,
                             route_length_m=20.0, progress_m=20.0, steps=200, engaged_steps=200, encounter=encounter)

    rep = BenchReport(model="m.onnx", suite="road_users",
                      episodes=[ep("stopped_car", "success", "stopped"), ep("stopped_car", "collision", "collision"),
                                ep("stopped_car", "timeout", "not met"), ep("follow_car", "success", "")])
    rows = {r["task"]: r for r in rep.table()}
    assert (rows["stopped_car"]["road_user_met"], rows["stopped_car"]["road_user_stopped_for"],
            rows["stopped_car"]["road_user_collision"]) == (2, 1, 1)
    assert "road_user_met" not in rows["follow_car"]
    md = rep.to_markdown()
    assert "| stopped_car | town1 | clear_noon | 3 | 2 | 1 | 1 | 1 |" in md
