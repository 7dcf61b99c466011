"""The lockstep benchmark harness: task generation, episodes through the real drive stack, the report.

The harness is checked with two drivers: the tiny fixture model (real ONNX Runtime; it drives badly,
which is fine: the episode must end by a rule) and an oracle "policy" that steers by pure pursuit on the
planner's lane path from the true pose, so the success path is exercised through the very same
DriveLoop -> VehicleLink -> MAVLink -> SimAutopilot -> vehicle chain."""
import json
import math
from pathlib import Path

import pytest

from firmware_bridge.errors import UserError
from inference.config import load_vehicle_config
from inference.policy import Policy
from inference.types import Prediction
from sitl.bench import BenchReport, EpisodeResult, LockstepEpisode, make_tasks
from sitl.weather import get_weather
from sitl.world import load_town

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "tests" / "data" / "tiny_cil.onnx"


@pytest.fixture(scope="module")
def town():
    return load_town("town1")


@pytest.fixture(scope="module")
def cfg():
    return load_vehicle_config("sim", ['policy.providers=["CPUExecutionProvider"]'])


@pytest.fixture(scope="module")
def renderer(town, cfg):
    from sitl.render import CameraParams, Renderer

    return Renderer(town, get_weather("clear_noon"), CameraParams.from_config(cfg.camera))


def test_tasks_have_the_right_number_of_turns_and_are_reproducible(town):
    tasks = make_tasks(town, "corl2017", 3, seed=0)
    assert tasks == make_tasks(town, "corl2017", 3, seed=0)
    by = {}
    for t in tasks:
        by.setdefault(t.name, []).append(t)
        turns = sum(1 for c in t.commands if c in ("LEFT", "RIGHT"))
        assert turns == {"straight": 0, "one_turn": 1}.get(t.name, max(turns, 2))
    assert sorted(by) == ["navigation", "navigation_dynamic", "one_turn", "straight"]
    assert all(len(v) == 3 for v in by.values())


class OraclePolicy:
    """Pure pursuit on the planner's lane path from the true pose (a perfect driver for the harness test)."""

    def __init__(self, meta, episode_ref, lookahead_m=1.5, speed_mps=1.5):
        self.meta, self.ref, self.la, self.v = meta, episode_ref, lookahead_m, speed_mps
        self.s = 0.0

    def predict(self, image, speed_mps, command):
        ep = self.ref[0]
        st = ep.vehicle.state
        self.s, _ = ep.route.project(st.x_m, st.y_m, self.s)
        tx, ty, _ = ep.route.pose_at(self.s + self.la)
        a = math.atan2(ty - st.y_m, tx - st.x_m) - st.yaw_rad
        a = math.atan2(math.sin(a), math.cos(a))
        wheel = math.atan2(2 * ep.vehicle.params.wheelbase_m * math.sin(a), self.la)
        steer = max(-1.0, min(1.0, -wheel / ep.vehicle.params.max_steer_rad))  # + = right
        gas = 0.35 if speed_mps < self.v else 0.0
        return Prediction(steer=steer, gas=gas, brake=0.0, speed_pred_mps=self.v, branch=int(command) - 2)


def test_oracle_reaches_the_goal_through_the_real_drive_stack(town, cfg, renderer):
    task = [t for t in make_tasks(town, "corl2017", 1, seed=0) if t.name == "one_turn"][0]
    tiny = Policy(TINY, cfg.policy)
    ref = []
    oracle = OraclePolicy(tiny.meta, ref)
    ep = LockstepEpisode(town, get_weather("clear_noon"), task, oracle, cfg, renderer=renderer)
    ref.append(ep)
    res = ep.run()
    assert res.outcome == "success", res
    # Pace against the expert on the same episode: the oracle cruises at 1.5 m/s, the expert at 2.0.
    assert res.expert_outcome == "success" and res.pace == pytest.approx(res.expert_time_s / res.sim_s, abs=2e-3)
    assert res.pace < 1.0 and res.mean_speed_mps < res.expert_mean_speed_mps
    assert res.mean_speed_mps == pytest.approx(res.progress_m / res.sim_s, abs=2e-3)
    assert res.engaged_steps > 0.8 * res.steps  # the companion drove, through RC override
    assert ep.ap.armed and ep.ap.mode == "MANUAL"
    assert res.progress_m > 0.8 * res.route_length_m
    assert res.sim_s < res.time_limit_s


def test_tiny_model_episode_ends_by_a_rule(town, cfg, renderer):
    task = make_tasks(town, "corl2017", 1, seed=0)[0]
    policy = Policy(TINY, cfg.policy)
    ep = LockstepEpisode(town, get_weather("clear_noon"), task, policy, cfg, renderer=renderer, time_limit_s=4.0)
    res = ep.run()
    assert res.outcome in ("success", "offroad", "timeout", "stopped")
    assert res.steps > 0 and res.sim_s <= 4.0 + 0.1
    assert ep.link.telemetry().link_alive


def test_report_table_markdown_json(tmp_path):
    def ep(task, outcome, weather="clear_noon"):
        return EpisodeResult(task, "town1", weather, "A", "B", outcome, outcome == "success", 10.0, 0.5, 60.0,
                             30.0, 12.0, 200, 190)

    rep = BenchReport(model="m.onnx", suite="corl2017",
                      episodes=[ep("straight", "success"), ep("straight", "offroad"), ep("one_turn", "timeout"),
                                ep("straight", "success", "wet_sunset")])
    rows = rep.table()
    assert rows[0] == {"task": "straight", "town": "town1", "weather": "clear_noon", "episodes": 2, "success": 1,
                       "success_rate": 0.5, "success_ci95": [0.095, 0.905], "offroad": 1, "timeout": 0, "collision": 0,
                       "stopped": 0,
                       "pace": None, "mean_speed_mps": 0.0, "expert_mean_speed_mps": None, "expert_success": 0,
                       "expert_collision": 0}
    assert rows[1]["timeout"] == 1 and rows[2]["weather"] == "wet_sunset"
    assert rep.realtime_factor() == pytest.approx(20.0)
    j, m = rep.write(tmp_path)
    data = json.loads(j.read_text())
    assert data["realtime_factor"] == 20.0 and len(data["episodes"]) == 4
    md = m.read_text()
    assert "| straight | town1 | clear_noon | 2 | 1 | 50% (9-91%) | - | 0.00 | - | 1 | 0 | 0 | 0 | 0 |" in md
    assert "| all | 4 | 2 | 50% (15-85%) | - |" in md  # the summary: every rate with its 95% Wilson interval


def test_cell_pace_is_the_mean_over_successful_episodes():
    from dataclasses import replace

    base = EpisodeResult("navigation", "town1", "clear_noon", "A", "B", "success", True, 40.0, 1.0, 70.0, 60.0,
                         58.0, 800, 790, expert_outcome="success", expert_time_s=30.0, expert_mean_speed_mps=1.95,
                         mean_speed_mps=1.45, pace=0.75)
    eps = [base, replace(base, sim_s=60.0, mean_speed_mps=0.95, pace=0.5),
           replace(base, outcome="timeout", success=False, sim_s=70.0, mean_speed_mps=0.3, pace=None,
                   expert_outcome="collision")]
    rep = BenchReport(model="m.onnx", suite="corl2017", episodes=eps)
    row = rep.table()[0]
    assert row["pace"] == pytest.approx(0.625)  # the timeout does not count
    assert row["mean_speed_mps"] == pytest.approx((1.45 + 0.95 + 0.3) / 3, abs=1e-3)
    assert row["expert_success"] == 2 and row["expert_collision"] == 1
    assert rep.mean_pace() == pytest.approx(0.625)
    assert "| 0.62 | 0.90 | 1.95 |" in rep.to_markdown()


def test_expert_reference_drives_the_episode_without_the_camera_and_sets_the_time_limit(town, cfg, renderer):
    from sitl.bench import GOAL_RADIUS_M, TIMEOUT_EXPERT_FACTOR, TIMEOUT_EXTRA_S, time_limit_for
    from sitl.expert import reference_cruise_mps

    task = [t for t in make_tasks(town, "corl2017", 1, seed=0) if t.name == "one_turn"][0]
    timed = __import__("sitl.bench", fromlist=["_TimedRenderer"])._TimedRenderer(renderer)
    ep = LockstepEpisode(town, get_weather("clear_noon"), task, Policy(TINY, cfg.policy), cfg, renderer=timed)
    ref = ep.reference
    assert timed.frames == 0  # the expert ran, and nothing was rendered for it
    assert ref.outcome == "success"
    # It drove the route at its cruise (less the start from standstill and the curve), to the goal radius.
    cruise = reference_cruise_mps(cfg.limits.speed_limit_mps)
    assert 0.85 * cruise < ref.mean_speed_mps <= cruise
    assert ref.progress_m == pytest.approx(ep.route.length_m - GOAL_RADIUS_M, abs=0.5)
    assert ep.time_limit_s == pytest.approx(TIMEOUT_EXPERT_FACTOR * ref.time_s + TIMEOUT_EXTRA_S)
    assert time_limit_for(100.0, None) > time_limit_for(100.0, ref) or ref.time_s > 95.0
    # An explicit limit wins; expert=False runs no reference (and then the fixed rule applies).
    assert LockstepEpisode(town, get_weather("clear_noon"), task, Policy(TINY, cfg.policy), cfg, renderer=renderer,
                           time_limit_s=5.0).time_limit_s == 5.0
    no = LockstepEpisode(town, get_weather("clear_noon"), task, Policy(TINY, cfg.policy), cfg, renderer=renderer,
                         expert=False)
    assert no.reference is None and no.time_limit_s == pytest.approx(time_limit_for(no.route.length_m, None))


def test_expert_reference_sees_the_same_traffic_as_the_policy(town, cfg, renderer):
    task = [t for t in make_tasks(town, "corl2017", 1, seed=0) if t.name == "navigation_dynamic"][0]
    ep = LockstepEpisode(town, get_weather("clear_noon"), task, Policy(TINY, cfg.policy), cfg, renderer=renderer)
    again = ep._traffic(0)
    assert again.poses() == ep.traffic.poses()  # the expert's copy starts exactly as the policy's cars do
    assert ep.reference.outcome in ("success", "collision")


def test_traffic_waits_for_the_first_drive_step(town, cfg, renderer):
    """The real firmware's prepare() spends ~40 s of simulated time before it arms (its EKF waits for the
    GPS): the cars must still be where the expert's copy starts them when the drive begins."""
    from sitl.bench import AUTOPILOT_DT_S

    task = [t for t in make_tasks(town, "corl2017", 1, seed=0) if t.name == "navigation_dynamic"][0]
    ep = LockstepEpisode(town, get_weather("clear_noon"), task, Policy(TINY, cfg.policy), cfg, renderer=renderer)
    start = ep.traffic.poses()
    ep.prepare()
    for _ in range(int(40.0 / AUTOPILOT_DT_S)):  # what arm_when_ready does while the firmware's EKF settles
        ep._advance_one()
    assert ep.traffic.poses() == start == ep._traffic(0).poses()
    for _ in range(20):  # 1 s of driving
        ep.drive_step()
    moved = [math.hypot(a[0] - b[0], a[1] - b[1]) for a, b in zip(start, ep.traffic.poses())]
    assert max(moved) > 0.5 and max(moved) < 1.05 * max(c.cruise_mps for c in ep.traffic.cars)


def test_takeover_with_the_simulated_transmitter(town, cfg, renderer):
    """The human flips the autonomy switch off mid-run: the companion releases, the overrides lapse,
    and the truck coasts to a stop on the radio's neutral sticks."""
    task = [t for t in make_tasks(town, "corl2017", 1, seed=0) if t.name == "navigation"][0]
    tiny = Policy(TINY, cfg.policy)
    ref = []
    ep = LockstepEpisode(town, get_weather("clear_noon"), task, OraclePolicy(tiny.meta, ref), cfg, renderer=renderer)
    ref.append(ep)
    ep.prepare()
    for _ in range(60):  # 3 s of autonomy
        r = ep.drive_step()
    assert r.sent.engaged and ep.ap.overrides and ep.vehicle.state.speed_mps > 0.5
    ep.ap.rc.set(cfg.channels.autonomy_switch_channel, 1100)
    released_at = None
    for i in range(100):  # 5 s
        r = ep.drive_step()
        if not r.sent.engaged and released_at is None:
            released_at = i
    assert released_at is not None and released_at <= 10  # within half a second of telemetry
    assert not ep.ap.overrides  # released (and RC_OVERRIDE_TIME would have lapsed them anyway)
    assert ep.vehicle.state.speed_mps == 0.0 and ep.ap.servo_pwm[2] == 1500


def test_dead_companion_is_caught_by_the_autopilot_backstops(town, cfg, renderer):
    """The deploy .parm's backstops on the simulated Pixhawk: when the companion hangs mid-drive, its
    overrides lapse after RC_OVERRIDE_TIME (the radio's neutral sticks take over) and the GCS failsafe
    puts the truck in HOLD after FS_GCS_TIMEOUT + FS_TIMEOUT."""
    from sitl.params import default_parm_file

    if default_parm_file() is None:
        pytest.skip("deploy/ardupilot/rover-companion.parm not in this checkout")
    task = [t for t in make_tasks(town, "corl2017", 1, seed=0) if t.name == "navigation"][0]
    tiny = Policy(TINY, cfg.policy)
    ref = []
    ep = LockstepEpisode(town, get_weather("clear_noon"), task, OraclePolicy(tiny.meta, ref), cfg, renderer=renderer)
    ref.append(ep)
    p = ep.ap.params
    assert p["FS_GCS_ENABLE"] == 1 and p["RC_OVERRIDE_TIME"] > 0
    ep.prepare()
    for _ in range(40):
        r = ep.drive_step()
    assert r.sent.engaged and ep.ap.overrides
    hang_t = ep.sim_s
    lapse_s = hold_s = None
    while ep.sim_s - hang_t < p["FS_GCS_TIMEOUT"] + p["FS_TIMEOUT"] + 1.0:
        ep._advance_one()  # the companion is silent: no overrides, no heartbeats
        if lapse_s is None and not ep.ap.overrides:
            lapse_s = ep.sim_s - hang_t
        if hold_s is None and ep.ap.mode == "HOLD":
            hold_s = ep.sim_s - hang_t
    assert lapse_s is not None and lapse_s == pytest.approx(p["RC_OVERRIDE_TIME"], abs=0.05)
    assert hold_s is not None and hold_s == pytest.approx(p["FS_GCS_TIMEOUT"] + p["FS_TIMEOUT"], abs=0.1)
    assert ep.vehicle.state.speed_mps == 0.0 and ep.ap.armed


def test_dynamic_navigation_has_moving_cars_in_view_and_collisions_end_it(town, cfg, renderer):
    import random

    import numpy as np

    from sitl.bench import COLLISION_M
    from sitl.traffic import Car, Traffic

    tr = Traffic(town, 4, random.Random(1), avoid_xy=(1e6, 1e6))
    assert len(tr.cars) == 4
    before = tr.poses()
    tr.step(1.0)
    after = tr.poses()
    for (x0, y0, _), (x1, y1, _), car in zip(before, after, tr.cars):
        assert math.hypot(x1 - x0, y1 - y0) == pytest.approx(car.cruise_mps, rel=0.05)  # its own speed, its lane
        assert town.on_road(x1, y1)
    # A car right ahead of the camera is drawn.
    x, y, yaw = tr.cars[0].pose()
    cx, cy = x - 2.0 * math.cos(yaw), y - 2.0 * math.sin(yaw)
    plain = renderer.render(cx, cy, yaw)
    with_car = renderer.render(cx, cy, yaw, others=tr.prisms())
    assert np.abs(with_car.astype(int) - plain.astype(int)).sum() > 0

    task = [t for t in make_tasks(town, "corl2017", 1, seed=0) if t.name == "navigation_dynamic"][0]
    tiny = Policy(TINY, cfg.policy)
    ref = []
    ep = LockstepEpisode(town, get_weather("clear_noon"), task, OraclePolicy(tiny.meta, ref), cfg, renderer=renderer)
    ref.append(ep)
    assert ep.traffic is not None and ep.traffic.nearest_m(*ep.route.pose_at(0.0)[:2]) >= 12.0
    # Park a car on the truck's lane a few metres ahead: the oracle does not avoid it.
    ep.traffic.cars.append(Car(ep.route, 4.0, 0.0))
    res = ep.run()
    assert res.outcome == "collision" and res.progress_m < 4.0 + COLLISION_M + 1.0


def test_traffic_stops_behind_the_truck_and_yields_at_crossings(town):
    import random

    from sitl.traffic import STOP_GAP_M, Car, Traffic, blocking_gap_m

    # Corridor geometry: ahead in the lane counts, the oncoming lane and what is behind do not.
    assert blocking_gap_m((0, 0, 0), (2.0, 0.1, 0.0)) == pytest.approx(2.0)
    assert blocking_gap_m((0, 0, 0), (2.0, 1.2, math.pi)) is None  # oncoming car in its own lane
    assert blocking_gap_m((0, 0, 0), (-1.0, 0.0, 0.0)) is None
    assert blocking_gap_m((0, 0, 0), (1.5, 0.0, math.pi / 2)) == pytest.approx(1.5)  # crossing in front

    tr = Traffic(town, 0, random.Random(1), avoid_xy=(1e6, 1e6))
    task_route = None
    for a in sorted(town.places):
        for b in sorted(town.places):
            if a != b:
                try:
                    r = town.route(a, b)
                except UserError:  # Town.route: no U-turn-free route between them
                    continue
                if r.length_m > 20:
                    task_route = r
                    break
        if task_route is not None:
            break
    tr.cars.append(Car(task_route, 0.0, 2.0, 2.0))
    ego = task_route.pose_at(6.0)  # the truck stands in the car's lane 6 m ahead
    for _ in range(500):  # 10 s
        tr.step(0.02, ego=ego)
    car = tr.cars[0]
    assert car.speed_mps == pytest.approx(0.0, abs=1e-6)
    assert 6.0 - car.s_m == pytest.approx(STOP_GAP_M, abs=0.25)  # it waits behind, never touches
    for _ in range(200):  # the truck drives off: the car follows again
        tr.step(0.02, ego=(1e6, 1e6, 0.0))
    assert car.speed_mps == pytest.approx(2.0)

    # Two cars crossing each other's path at right angles: one waits, the other goes, no deadlock.
    tr2 = Traffic(town, 0, random.Random(1), avoid_xy=(1e6, 1e6))

    class _Fixed:  # a straight route along a line, for a hand-built crossing
        def __init__(self, x0, y0, yaw):
            self.x0, self.y0, self.yaw, self.length_m = x0, y0, yaw, 100.0

        def pose_at(self, s):
            return (self.x0 + s * math.cos(self.yaw), self.y0 + s * math.sin(self.yaw), self.yaw)

    tr2.cars += [Car(_Fixed(-2.0, 0.0, 0.0), 0.0, 1.0, 1.0), Car(_Fixed(0.0, -2.0, math.pi / 2), 0.0, 1.0, 1.0)]
    closest = math.inf
    for _ in range(600):
        tr2.step(0.02)
        (x0, y0, _), (x1, y1, _) = tr2.poses()
        closest = min(closest, math.hypot(x1 - x0, y1 - y0))
    assert tr2.cars[0].s_m > 8.0 and tr2.cars[1].s_m > 8.0  # both got through
    assert closest > 0.6


def test_run_bench_tasks_filter_keeps_the_same_episodes():
    from sitl.bench import run_bench

    rep = run_bench(str(TINY), towns=["town1"], weathers=["clear_noon"], episodes_per_task=1, time_limit_s=1.0,
                    tasks=["one_turn"])
    assert [e.task for e in rep.episodes] == ["one_turn"]
    t = [t for t in make_tasks(load_town("town1"), "corl2017", 1, seed=0) if t.name == "one_turn"][0]
    assert (rep.episodes[0].start, rep.episodes[0].goal) == (t.start, t.goal)
    with pytest.raises(UserError, match="--tasks"):
        run_bench(str(TINY), tasks=["parking"])


def test_a_drive_step_is_one_loop_period_of_simulated_time(town, cfg, renderer):
    # 20 Hz = 3 autopilot steps of 1/60 s (sitl.bench.autopilot_dt_s): the loop is never rounded to 25 Hz.
    task = make_tasks(town, "corl2017", 1, seed=0)[0]
    ep = LockstepEpisode(town, get_weather("clear_noon"), task, Policy(TINY, cfg.policy), cfg, renderer=renderer)
    ep.prepare()
    t0 = ep.sim_s
    for _ in range(40):
        ep.drive_step()
    assert ep.sim_s - t0 == pytest.approx(40 / cfg.loop_rate_hz, abs=0.021)


def test_autopilot_step_is_a_whole_fraction_of_the_drive_period():
    from sitl.bench import AUTOPILOT_DT_S, autopilot_dt_s

    assert autopilot_dt_s(0.05) == pytest.approx(1 / 60)
    assert autopilot_dt_s(0.04) == pytest.approx(0.02) and autopilot_dt_s(0.1) == pytest.approx(0.02)
    assert autopilot_dt_s(1 / 30) == pytest.approx(1 / 60) and autopilot_dt_s(0.01) == pytest.approx(0.01)
    for p in (0.05, 1 / 30, 0.07, 0.1):
        n = p / autopilot_dt_s(p)
        assert autopilot_dt_s(p) <= AUTOPILOT_DT_S + 1e-12 and abs(n - round(n)) < 1e-9
    # The real firmware advances in whole 5 ms physics frames: the step must be a whole number of them too
    # (1/60 s would run 4 frames = 20 ms, and the firmware's world would run 1.2x the lockstep clock).
    assert autopilot_dt_s(0.05, 0.005) == pytest.approx(0.01)
    assert autopilot_dt_s(0.04, 0.005) == pytest.approx(0.02)
    assert autopilot_dt_s(1 / 30, 0.005) == pytest.approx(0.005)  # 33.3 ms holds no whole number of frames


@pytest.mark.parametrize("shift", [0, 1, 2])
def test_every_drive_step_sees_a_new_frame_whatever_the_start_phase(town, cfg, renderer, shift):
    # The 20 fps camera and the 20 Hz loop: each step must get a frame of its own, whatever the phase of
    # the first frame against the autopilot steps. With 20 ms autopilot steps (40/60 ms drive steps) the
    # camera was due only every other step in some phases: the policy drove on 10 frames a second.
    task = make_tasks(town, "corl2017", 1, seed=0)[0]
    ep = LockstepEpisode(town, get_weather("clear_noon"), task, Policy(TINY, cfg.policy), cfg, renderer=renderer)
    ep.prepare()
    for _ in range(shift):
        ep._advance_one()
    ep.drive_step()
    ids, ages = [], []
    for _ in range(30):
        ep.drive_step()
        f = ep.camera.latest()
        ids.append(f.frame_id)
        ages.append((ep.clock() - f.t_mono_ns) / 1e9)
    assert len(set(ids)) == 30
    assert max(ages) < ep.autopilot_dt_s + 1e-6


def test_lockstep_feeds_a_sequence_model_its_history_at_the_trained_spacing(town, cfg, renderer):
    """tiny_lstm.onnx was exported with frame_spacing_s 0.1 (T=4); the sim camera runs at 20 fps, so in the
    lockstep bench each step's input is every second camera frame: 0.1 s of simulated time apart."""
    import numpy as np

    task = make_tasks(town, "corl2017", 1, seed=0)[0]
    policy = Policy(ROOT / "tests" / "data" / "tiny_lstm.onnx", cfg.policy)
    assert policy.meta.frame_spacing_s == pytest.approx(0.1) and cfg.camera.fps == pytest.approx(20.0)
    seen = []
    predict = policy.predict

    def spy(x, speed, code):
        buf = ep.loop._seq
        newest = buf._timed[-1][0]
        picked = [next(t for t, f in buf._timed if f is a) for a in buf._pick()]
        seen.append(np.round(np.array(picked) - newest, 3).tolist())
        return predict(x, speed, code)

    policy.predict = spy
    ep = LockstepEpisode(town, get_weather("clear_noon"), task, policy, cfg, renderer=renderer, time_limit_s=2.0)
    ep.run()
    assert len(seen) > 20
    assert seen[-1] == [-0.3, -0.2, -0.1, 0.0]  # not the last four frames (-0.15, -0.1, -0.05, 0)


@pytest.mark.parametrize("acceptance_m, outcome", [(2.3, "success"), (3.5, "stopped")])
def test_the_drive_loops_own_goal_stop_counts_only_near_the_goal(town, renderer, acceptance_m, outcome):
    """The drive loop stops the truck at the goal on its GPS estimate (route.acceptance_radius_m); the bench
    counts such a stop as success within GOAL_RADIUS_M + GOAL_STOP_SLACK_M of the true goal, else "stopped"."""
    from sitl.bench import GOAL_RADIUS_M, GOAL_STOP_SLACK_M

    assert GOAL_RADIUS_M < acceptance_m <= GOAL_RADIUS_M + GOAL_STOP_SLACK_M or acceptance_m > GOAL_RADIUS_M + 1.0
    cfg = load_vehicle_config("sim", ['policy.providers=["CPUExecutionProvider"]',
                                      "route.acceptance_radius_m=%g" % acceptance_m])
    task = [t for t in make_tasks(town, "corl2017", 1, seed=0) if t.name == "one_turn"][0]
    ref = []
    oracle = OraclePolicy(Policy(TINY, cfg.policy).meta, ref)
    ep = LockstepEpisode(town, get_weather("clear_noon"), task, oracle, cfg, renderer=renderer)
    ref.append(ep)
    res = ep.run()
    assert ep.loop.stop_reason == "goal reached"  # the loop's route stopped it before the bench's 2 m
    assert res.outcome == outcome, res
    assert res.route_length_m - res.progress_m > GOAL_RADIUS_M  # stopped outside the bench's own radius
