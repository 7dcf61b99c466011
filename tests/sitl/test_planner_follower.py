"""Route following against ground truth: inference/route.py's follower, fed the planner's GPS waypoints and the GPS of
expert drives, agrees with the planner's ground-truth command on >= 99% of frames."""
import numpy as np
import pytest

from inference.config import RouteConfig
from inference.route import RouteFollower, telemetry_from_sample
from sitl.expert import Expert
from sitl.vehicle import BicycleModel, VehicleParams
from sitl.world import load_town, to_inference_route

FPS = 20.0  # the sim camera / drive loop rate (deploy/vehicles/sim.toml)
GPS_EVERY = 2  # 10 Hz GPS, the simulated autopilot's default


def drive_and_compare(town, route, rng, gps_noise_m=0.0, gps_every=GPS_EVERY):
    p = VehicleParams()
    veh = BicycleModel(p)
    x, y, yaw = route.pose_at(0.0)
    veh.reset(x, y, yaw, speed_mps=1.0)
    expert = Expert(route, p, rng=rng)
    follower = RouteFollower(to_inference_route(route), RouteConfig())
    agree = total = 0
    pos_t_ns = 0
    lat = lon = float("nan")
    mismatches = []
    for k in range(int(FPS * 200)):
        st = veh.state
        act = expert.act(st, 1.0 / FPS)
        t_ns = 1_000_000_000 + int(round(st.t_s * 1e9))
        if k % gps_every == 0:
            ex, ny = rng.normal(0.0, gps_noise_m, 2) if gps_noise_m > 0 else (0.0, 0.0)
            lat, lon = town.to_geodetic(st.x_m + ex, st.y_m + ny)
            pos_t_ns = t_ns
        tel = telemetry_from_sample(lat, lon, st.speed_mps, st.heading_deg, t_ns, position_t_ns=pos_t_ns)
        got = follower.command(tel, t_ns)
        total += 1
        if got.code == act.command:
            agree += 1
        else:
            mismatches.append((round(act.s_m, 1), act.command.name, got.code.name))
        if expert.done:
            break
        for _ in range(5):
            veh.step(act.steer_applied, act.throttle_cmd, 1.0 / FPS / 5)
    assert expert.done
    return agree, total, mismatches


def agreement(name, gps_noise_m=0.0):
    town = load_town(name)
    rng = np.random.default_rng(7)
    names = sorted(town.places)
    agree = total = 0
    worst = []
    routes = 0
    while routes < 6:
        a, b = rng.choice(names, 2, replace=False)
        route = town.route(str(a), str(b))
        if not route.manoeuvres:
            continue
        routes += 1
        ag, n, mism = drive_and_compare(town, route, rng, gps_noise_m)
        agree += ag
        total += n
        worst.append((1 - ag / n, str(a), str(b), mism[:6]))
    return agree / total, sorted(worst, reverse=True)[:3]


@pytest.mark.parametrize("name", ["town1", "town2"])
def test_follower_agrees_with_ground_truth_on_99_percent_of_frames(name):
    rate, worst = agreement(name)
    assert rate >= 0.99, (rate, worst)


@pytest.mark.parametrize("name", ["town1", "town2"])
def test_agreement_degrades_gracefully_with_gps_noise(name):
    # 1 m standard deviation (a consumer GNSS receiver without RTK); measured 97.6% (town1), 98.5% (town2)
    # with route.py's defaults: a regression guard, the 99% requirement is for the noise-free GPS above.
    rate, worst = agreement(name, gps_noise_m=1.0)
    assert rate >= 0.97, (rate, worst)


@pytest.mark.parametrize("name", ["town1", "town2"])
def test_route_plan_recovers_every_intersection_and_no_curve_as_a_turn(name):
    from inference.route import RoutePlan

    town = load_town(name)
    rng = np.random.default_rng(3)
    names = sorted(town.places)
    for _ in range(30):
        a, b = rng.choice(names, 2, replace=False)
        route = town.route(str(a), str(b))
        plan = RoutePlan(to_inference_route(route), RouteConfig())
        assert [m.code for m in plan.manoeuvres] == route.commands, (a, b)
        # the plan's noise-free windows are the planner's ground truth, sample by sample
        got = np.array([int(plan.command_at(s)[0]) for s in route.s_on_wp])
        edges = np.array([e for m in plan.manoeuvres for e in (m.start_m, m.end_m)] or [np.inf])
        for i in np.flatnonzero(got != route.command):  # only where a sample sits on a window's edge
            assert np.abs(edges - route.s_on_wp[i]).min() < 0.01, (a, b, route.s_on_wp[i])
