"""The benchmark's follow suite: navigation routes behind a slower lead car on the truck's own route.

The expert of data collection (``sitl.expert.drive_reference``, no camera) is the reference: it must
catch up with the lead car, follow it and reach the goal without touching a car on every follow task,
and it must drive exactly the traffic the policy gets. The corl2017 suite's episodes must not change."""
import math
import random
from dataclasses import replace
from pathlib import Path

import pytest

from inference.config import load_vehicle_config
from inference.policy import Policy
from sitl.bench import (
    COLLISION_M,
    FOLLOW_LEAD_AHEAD_M,
    GOAL_RADIUS_M,
    SUITES,
    TASK_LENGTH_M,
    TRAFFIC_CARS,
    LockstepEpisode,
    episode_traffic,
    make_tasks,
)
from sitl.expert import ReferenceRun, drive_reference, reference_cruise_mps
from sitl.traffic import LEAD_CAR_MPS, LOOK_AHEAD_M, STOP_GAP_M, Car, Traffic, add_lead_car, blocking_gap_m
from sitl.vehicle import VehicleParams
from sitl.weather import get_weather
from sitl.world import load_town

TINY = Path(__file__).resolve().parents[2] / "tests" / "data" / "tiny_cil.onnx"

TOWNS = ("town1", "town2", "town3")


@pytest.fixture(scope="module")
def towns():
    return {n: load_town(n) for n in TOWNS}


@pytest.fixture(scope="module")
def cfg():
    return load_vehicle_config("sim", ['policy.providers=["CPUExecutionProvider"]'])


def _turns(task) -> int:
    return sum(1 for c in task.commands if c in ("LEFT", "RIGHT"))


def test_follow_tasks_are_reproducible_navigation_routes(towns):
    town = towns["town1"]
    tasks = make_tasks(town, "follow", 3, seed=0)
    assert tasks == make_tasks(town, "follow", 3, seed=0)
    assert tasks != make_tasks(town, "follow", 3, seed=1)
    assert len(tasks) == 3 and {t.name for t in tasks} == {"navigation_follow"}
    assert len({(t.start, t.goal) for t in tasks}) == 3
    lo, hi = TASK_LENGTH_M["navigation"]
    for t in tasks:
        assert _turns(t) >= 2 and lo <= t.length_m <= hi
        assert town.route(t.start, t.goal).length_m == pytest.approx(t.length_m, abs=0.01)
    # Its own draw: the corl2017 suite is what it was, and has no follow task.
    assert "navigation_follow" not in {t.name for t in make_tasks(town, "corl2017", 3, seed=0)}
    assert SUITES["corl2017"] == ("straight", "one_turn", "navigation", "navigation_dynamic")


def test_corl2017_episodes_and_their_traffic_are_unchanged(towns):
    """Measured at ddd1864, before the follow suite: town1's corl2017 tasks (3 per task, seed 0) and the
    starting traffic of its first navigation_dynamic episode as run_bench seeds it (seed 0 + index 9)."""
    town = towns["town1"]
    tasks = make_tasks(town, "corl2017", 3, seed=0)
    assert [(t.start, t.goal) for t in tasks] == [
        ("JE_0", "BE_1"), ("GH_1", "FG_0"), ("CG_0", "GK_1"), ("FJ_0", "JK_0"), ("CG_0", "BC_0"), ("CH_0", "GH_1"),
        ("CG_0", "BF_1"), ("CG_1", "BF_1"), ("JK_0", "EF_1"), ("JK_0", "EF_0"), ("GH_1", "JK_1"), ("BE_0", "EF_1")]
    t = tasks[9]
    tr = episode_traffic(town, t, town.route(t.start, t.goal), 9)
    assert not tr.yield_oncoming
    got = [(round(x, 3), round(y, 3), round(c.cruise_mps, 3)) for (x, y, _), c in zip(tr.poses(), tr.cars)]
    assert got == [(10.7, 29.4, 1.185), (42.6, 30.6, 1.905), (83.775, 0.6, 1.089), (53.154, -4.09, 1.314),
                   (32.6, 10.0, 1.861), (32.6, 20.0, 1.388)]
    assert episode_traffic(town, replace(t, name="navigation"), town.route(t.start, t.goal), 9) is None


def _snapshot(traffic):
    return [(c.route.start.name, c.route.goal.name, c.s_m, c.cruise_mps, c.speed_mps) for c in traffic.cars]


def test_follow_episode_has_a_slower_lead_car_ahead_identical_for_the_expert(towns, cfg, monkeypatch):
    import sitl.bench
    from sitl.render import CameraParams, Renderer

    town = towns["town1"]
    seen = []

    def spy(town, route, params, **kw):  # what the episode hands the expert (its drive: the test below)
        seen.append((_snapshot(kw["traffic"]), kw["traffic"].cars[-1].route))
        return ReferenceRun(outcome="success", time_s=50.0, progress_m=route.length_m - GOAL_RADIUS_M,
                            mean_speed_mps=1.0, cruise_mps=cruise)

    monkeypatch.setattr(sitl.bench, "drive_reference", spy)
    renderer = Renderer(town, get_weather("clear_noon"), CameraParams.from_config(cfg.camera))
    cruise = reference_cruise_mps(cfg.limits.speed_limit_mps)
    for i, task in enumerate(make_tasks(town, "follow", 3, seed=0)):
        ep = LockstepEpisode(town, get_weather("clear_noon"), task, Policy(TINY, cfg.policy), cfg, renderer=renderer,
                             seed=i)
        cars = ep.traffic.cars
        lead = cars[-1]
        assert lead.route is ep.route  # on the truck's own route, the last car (it yields to all others)
        assert FOLLOW_LEAD_AHEAD_M[0] <= lead.s_m <= FOLLOW_LEAD_AHEAD_M[1]
        assert LEAD_CAR_MPS[0] <= lead.cruise_mps <= LEAD_CAR_MPS[1] < cruise
        assert lead.speed_mps == lead.cruise_mps  # already moving, like collect's
        x, y, _ = lead.pose()
        assert all(math.hypot(x - cx, y - cy) >= 2.0 * STOP_GAP_M for cx, cy, _ in ep.traffic.poses()[:-1])
        assert TRAFFIC_CARS - 1 <= len(cars) - 1 <= TRAFFIC_CARS
        assert ep.traffic.yield_oncoming
        # The expert drove its own copy, which started exactly as the policy's traffic does.
        snap, lead_route = seen[-1]
        assert len(seen) == i + 1 and snap == _snapshot(ep.traffic) and lead_route is ep.route
        assert snap == _snapshot(ep._traffic(i))  # and every copy is the same


class _Watch:
    """The expert's traffic, noting the closest the lead car came ahead of it in its corridor."""

    def __init__(self, traffic: Traffic) -> None:
        self.inner, self.lead = traffic, traffic.cars[-1]
        self.closest_m = math.inf

    def gap_ahead_m(self, ego):
        g = blocking_gap_m(ego, self.lead.pose())
        if g is not None:
            self.closest_m = min(self.closest_m, g)
        return self.inner.gap_ahead_m(ego)

    def __getattr__(self, name):
        return getattr(self.inner, name)


@pytest.mark.parametrize("town_name", TOWNS)
def test_expert_catches_up_follows_and_reaches_the_goal_on_every_follow_task(towns, cfg, town_name):
    town = towns[town_name]
    tasks = make_tasks(town, "follow", 3, seed=0)
    assert len(tasks) == 3
    for i, task in enumerate(tasks):  # run_bench's seeds: seed 0 + the task's index
        route = town.route(task.start, task.goal, cfg.route)
        traffic = _Watch(episode_traffic(town, task, route, i))
        ref = drive_reference(town, route, VehicleParams(), speed_limit_mps=cfg.limits.speed_limit_mps,
                              throttle_cap=cfg.limits.throttle_cap, traffic=traffic,
                              control_dt_s=1.0 / cfg.loop_rate_hz, goal_radius_m=GOAL_RADIUS_M, collision_m=COLLISION_M)
        assert ref.outcome == "success", (task, ref)
        # It caught up with the lead car and braked for it (speed_for_gap slows it within LOOK_AHEAD_M),
        # without touching it, and could not drive the route at its cruise.
        assert COLLISION_M < traffic.closest_m < LOOK_AHEAD_M, task
        assert ref.mean_speed_mps < 0.9 * ref.cruise_mps, (task, ref)


def test_add_lead_car_draws_speed_then_distance_and_drops_cars_too_close(towns):
    town = towns["town1"]
    route = town.route("BC_0", "FG_0")
    check = random.Random(7)  # what sitl collect's data relies on: the speed is drawn first, then the distance
    v = check.uniform(*LEAD_CAR_MPS)
    s = check.uniform(10.0, 20.0)
    traffic = Traffic(town, 0, random.Random(0), (0.0, 0.0))
    near = Car(route, s + 1.0, 1.0, 1.0)
    far = [Car(town.route("GK_1", "CH_1"), 0.0, 1.5, 1.5), Car(route, s + 6.0, 1.2, 1.2)]
    traffic.cars = [far[0], near, far[1]]
    x, y, _ = route.pose_at(s)
    dist = [math.hypot(cx - x, cy - y) for cx, cy, _ in traffic.poses()]
    assert dist[1] < 2.0 * STOP_GAP_M < min(dist[0], dist[2])
    lead = add_lead_car(traffic, route, random.Random(7), ahead_m=(10.0, 20.0))
    assert (lead.route, lead.s_m, lead.cruise_mps, lead.speed_mps) == (route, s, v, v)
    assert traffic.cars == far + [lead]  # the one too close is dropped, the others keep their order


def test_yield_oncoming_cars_wait_for_the_truck_turning_across_their_way(towns, cfg):
    """The cause of the expert's only collision on a follow task before yield_oncoming (town1 FJ_0 -> CG_1,
    seed 1): the truck turns left at F across the lane of a car going on from BF into FJ, which took it
    for oncoming (heading more than ~134 degrees away) until they touched. The same draw as a
    navigation_dynamic episode (no lead car, the cars as its runs of record were made)."""
    town = towns["town1"]
    task = next(t for t in make_tasks(town, "follow", 3, seed=0) if (t.start, t.goal) == ("FJ_0", "CG_1"))
    route = town.route(task.start, task.goal, cfg.route)
    kw = dict(speed_limit_mps=cfg.limits.speed_limit_mps, throttle_cap=cfg.limits.throttle_cap,
              control_dt_s=1.0 / cfg.loop_rate_hz, goal_radius_m=GOAL_RADIUS_M, collision_m=COLLISION_M)
    dynamic = replace(task, name="navigation_dynamic")
    before = drive_reference(town, route, VehicleParams(), traffic=episode_traffic(town, dynamic, route, 1), **kw)
    assert before.outcome == "collision"
    yielding = episode_traffic(town, dynamic, route, 1)
    yielding.yield_oncoming = True
    assert drive_reference(town, route, VehicleParams(), traffic=yielding, **kw).outcome == "success"
