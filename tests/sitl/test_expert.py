"""Expert: stays on the road for whole routes with noise on, varies its speed, injects triangular noise."""
import numpy as np
import pytest

from inference.types import CommandCode
from sitl.expert import Expert, ExpertConfig
from sitl.vehicle import BicycleModel, VehicleParams
from sitl.world import ROAD_WIDTH_M, load_town

DT = 0.05  # 20 Hz control, the sim camera rate


def drive(town, route, rng, cfg=None, noise=True, max_steps=6000, after_done=0):
    p = VehicleParams()
    veh = BicycleModel(p)
    veh.reset(*route.pose_at(0.0), speed_mps=1.0)
    ex = Expert(route, p, cfg, rng=rng, noise=noise)
    log = []
    for _ in range(max_steps):
        act = ex.act(veh.state, DT)
        log.append((act, veh.state))
        if ex.done:
            if after_done <= 0:
                break
            after_done -= 1
        for _ in range(5):
            veh.step(act.steer_applied, act.throttle_cmd, DT / 5)
    return ex, log


@pytest.mark.parametrize("name", ["town1", "town2"])
def test_expert_completes_routes_on_the_road_with_noise(name):
    town = load_town(name)
    rng = np.random.default_rng(11)
    names = sorted(town.places)
    for _ in range(4):
        a, b = rng.choice(names, 2, replace=False)
        route = town.route(str(a), str(b))
        ex, log = drive(town, route, rng)
        assert ex.done, (a, b)
        for act, st in log[::4]:
            assert town.on_road(st.x_m, st.y_m), (a, b, st)
            # the truck (0.6 m wide) keeps its wheels off the kerbs: within its lane +- 0.45 m
            assert abs(act.lateral_m) < 0.45, (a, b, act)
        lateral = np.array([abs(a_.lateral_m) for a_, _ in log])
        assert lateral.max() < ROAD_WIDTH_M / 4


def test_noise_is_triangular_flagged_and_labels_are_the_correction():
    town = load_town("town1")
    route = town.route("EF_0", "GH_1")
    cfg = ExpertConfig(noise_fraction=0.3)
    ex, log = drive(town, route, np.random.default_rng(3), cfg)
    perturbed = np.array([a.perturbed for a, _ in log])
    assert 0.1 < perturbed.mean() < 0.5
    noise = np.array([a.steer_applied - a.steer for a, _ in log])
    assert np.all(noise[~perturbed] == 0.0)
    # one perturbation: rises then falls, never changes sign, peak within the configured range
    start = int(np.flatnonzero(perturbed)[0])
    end = start + int(np.argmin(perturbed[start:]))
    seg = noise[start:end]
    k = int(np.argmax(np.abs(seg)))
    assert np.all(np.sign(seg) == np.sign(seg[k]))
    assert np.all(np.diff(np.abs(seg[:k + 1])) >= -1e-9) and np.all(np.diff(np.abs(seg[k:])) <= 1e-9)
    assert np.abs(seg).max() <= cfg.noise_peak_max + 1e-9
    # the expert reacts: during and after a perturbation its label steers against the drift
    after = [a for a, _ in log[end:end + 20]]
    assert any(np.sign(a.steer) == -np.sign(seg[k]) for a in after)


def test_no_noise_means_no_perturbation_and_smaller_lateral_error():
    town = load_town("town2")
    route = town.route("bd_0", "ef_1")
    _, clean = drive(town, route, np.random.default_rng(5), noise=False)
    _, noisy = drive(town, route, np.random.default_rng(5), ExpertConfig(noise_fraction=0.4))
    assert not any(a.perturbed for a, _ in clean)
    assert max(abs(a.lateral_m) for a, _ in clean) < max(abs(a.lateral_m) for a, _ in noisy)
    assert max(abs(a.lateral_m) for a, _ in clean) < 0.15


def test_speed_varies_slows_for_turns_and_stops_at_the_goal():
    town = load_town("town1")
    route = town.route("GH_0", "JE_0")  # right, left, straight
    fast = ExpertConfig(cruise_min_mps=2.6, cruise_max_mps=2.8)
    ex, log = drive(town, route, np.random.default_rng(2), fast, noise=False, after_done=20)
    speeds = np.array([st.speed_mps for _, st in log])
    cmds = np.array([int(a.command) for a, _ in log])
    turning = (cmds == CommandCode.LEFT) | (cmds == CommandCode.RIGHT)
    assert speeds.max() > 1.2 and speeds.max() <= 3.0 + 0.1
    # turns are taken slower than the cruise, within the lateral acceleration limit
    assert speeds[turning].min() < 0.8 * np.median(speeds[cmds == CommandCode.FOLLOW])
    yaw_rate = np.array([abs(st.yaw_rate_rad_s) for _, st in log])
    # (pure pursuit tightens the Bezier corners a little: within 2x the planned 0.15 g, far below grip)
    assert (speeds * yaw_rate).max() < 2.0 * fast.lateral_accel_mps2
    # and the cruise speed is redrawn: two routes with other seeds drive at other speeds
    other = [np.median([st.speed_mps for _, st in drive(town, route, np.random.default_rng(k), noise=False)[1]])
             for k in (20, 21, 22)]
    assert np.ptp(other) > 0.2
    # creeps onto the goal, then brakes to a stop within a second, a few cm past it
    assert log[-21][1].speed_mps < 0.6 and log[-1][1].speed_mps < 0.01
    assert route.project(log[-1][1].x_m, log[-1][1].y_m)[0] == pytest.approx(route.length_m, abs=0.4)


def test_speed_noise_brakes_the_truck_while_the_label_says_go():
    """Issue 18: speed noise puts slow-truck frames with the expert's 'speed up' label into the data."""
    town = load_town("town1")
    route = town.route("EF_0", "GH_1")
    p = VehicleParams()
    veh = BicycleModel(p)
    veh.reset(*route.pose_at(0.0), speed_mps=1.0)
    cfg = ExpertConfig(noise_fraction=0.0, speed_noise_fraction=0.2, cruise_min_mps=2.0, cruise_max_mps=2.0)
    ex = Expert(route, p, cfg, rng=np.random.default_rng(5), noise=True)
    log = []
    for _ in range(4000):
        act = ex.act(veh.state, DT)
        log.append((act, veh.state.speed_mps))
        if ex.done:
            break
        for _ in range(5):
            veh.step(act.steer_applied, act.throttle_applied, DT / 5)
    assert ex.done
    slowed = [(a, v) for a, v in log if a.perturbed]
    assert 0.05 < len(slowed) / len(log) < 0.4
    assert all(a.throttle_applied < 0.0 < a.throttle for a, _ in slowed)  # braked, labelled gas
    assert all(a.steer_applied == a.steer for a, _ in log)  # no steering noise asked for
    clean = [a for a, _ in log if not a.perturbed]
    assert all(a.throttle_applied == a.throttle_cmd for a in clean)
    # The slow frames' label is more gas than holding the cruise takes: the restoring action.
    slow = [a.throttle for a, v in slowed if v < 1.2]
    assert slow and min(slow) > 2.0 / p.max_speed_mps


def test_without_speed_noise_the_applied_throttle_is_the_label():
    town = load_town("town1")
    route = town.route("EF_0", "GH_1")
    ex, log = drive(town, route, np.random.default_rng(3), ExpertConfig(noise_fraction=0.3))
    assert all(a.throttle_applied == a.throttle_cmd for a, _ in log)
