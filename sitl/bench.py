"""Closed-loop benchmark (CoRL 2017 style): the real drive loop drives the simulated truck, in lockstep.

Role: measure a policy the way Codevilla et al. (2017) / the source thesis (section 9.1) do in CARLA:
episodes from a start to a goal, given turn commands by a topological planner; tasks ``straight``,
``one_turn``, ``navigation`` and ``navigation_dynamic`` (with other cars driving their lanes, which stop behind the truck and
yield to it: ``sitl.traffic``), and in the ``follow`` suite ``navigation_follow`` (navigation_dynamic's traffic plus a
slower lead car on the truck's own route 10-20 m ahead of its start: catch up, then follow it), and in the
``road_users`` suite (``corl2017_road_users`` = corl2017's four tasks, then these) ``follow_car``, ``stopped_car``
and ``person_crossing`` (one road user on the route, ``sitl.traffic.road_user_situation``); success =
the goal reached within the time limit without leaving the road (or hitting a car: without contact
physics a collision ends the episode). Per task / town / weather success table (markdown and JSON) with off-road and timeout counts,
and the real-time factor (simulated seconds per wall second).

Pace: before each episode the expert of data collection (``sitl.expert.drive_reference``: no noise, the
middle of its cruise range, no camera) drives the same route from the same start with the same traffic
seed. Per episode and per table cell the report gives the policy's *pace* = expert time to the goal /
policy time to the goal (successful episodes), the mean route speed of both, and the episode's time
limit is ``TIMEOUT_EXPERT_FACTOR`` x the expert's time + ``TIMEOUT_EXTRA_S`` (docs/sim_world.md, "Time
limit and pace").

Everything is the production code except the world: ``inference.drive.DriveLoop`` with
``inference.policy.Policy`` (ONNX Runtime), ``inference.route.RouteFollower`` (GPS waypoints from the
planner, via the autopilot's telemetry), and ``firmware_bridge.link.VehicleLink`` over
``memory_pair()`` to ``SimAutopilot`` (the deploy .parm loaded, RC autonomy switch on, MANUAL). The camera
is ``sitl.render.Renderer`` in-process through ``sitl.mjpeg.SimCamera`` (renders when a frame is due). One simulated clock drives all of it: per drive step
(1 / camera fps) the autopilot and vehicle advance ``autopilot_dt_s`` (at most ``AUTOPILOT_DT_S``, a whole fraction of the period) at a time, then the link polls and ``DriveLoop.step()`` runs: no sleeps, no threads.

  sitl bench --model M.onnx --suite corl2017 --towns town1,town2 --weathers train --episodes-per-task 5 --out DIR
"""
import json
import logging
import math
import os
import pickle
import random
import selectors
import struct
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

from firmware_bridge.errors import UserError
from firmware_bridge.link import VehicleLink
from firmware_bridge.transport import memory_pair
from inference.config import VehicleConfig, load_vehicle_config
from inference.drive import DriveLoop
from inference.route import RouteFollower
from sitl.autopilot import SimAutopilot, SimClock
from sitl.expert import ReferenceRun, drive_reference
from sitl.params import default_parm_file
from sitl.stats import fmt_rate, wilson

# The tasks live in sitl.tasks (below sitl.world and sitl.towngen); their names stay importable from here.
from sitl.tasks import _PAIR_ATTEMPTS, ROAD_USER_TASKS, SUITES, TASK_LENGTH_M, Task, _turns, make_tasks  # noqa: F401
from sitl.traffic import Traffic, add_lead_car, road_user_situation
from sitl.vehicle import BicycleModel, VehicleParams

log = logging.getLogger(__name__)

# The autopilot step: at most 20 ms (50 Hz, ArduPilot Rover's default main loop rate, SCHED_LOOP_RATE 50), and
# a whole fraction of the drive period (``autopilot_dt_s``: 1/60 s at 20 Hz), so that every drive step lands on
# a camera frame. With 20 ms steps a 50 ms drive period alternated 40 and 60 ms steps, and in about half the
# episodes (by the phase of the first frame) the 20 fps camera had a new frame only every other step: the
# policy drove on 10 frames a second, each up to 100 ms old. The vehicle model sub-steps at 100 Hz inside
# (VehicleParams.max_substep_s).
AUTOPILOT_DT_S = 0.02


def autopilot_dt_s(drive_period_s: float, quantum_s: float = 0.0) -> float:
    """The lockstep autopilot step for a drive period: the longest whole fraction of it of at most
    AUTOPILOT_DT_S that is also a whole number of ``quantum_s`` (the real firmware advances in whole physics
    frames, 5 ms at its 200 Hz: a 1/60 s step would run 4 frames, 20 ms, and its world 1.2x the clock)."""
    n = max(1, math.ceil(drive_period_s / AUTOPILOT_DT_S - 1e-9))
    if quantum_s <= 0.0:
        return drive_period_s / n
    for k in range(n, n + 1000):
        q = drive_period_s / k / quantum_s
        if abs(q - round(q)) < 1e-6 and round(q) >= 1:
            return drive_period_s / k
    return quantum_s
# Time limit: TIMEOUT_EXPERT_FACTOR x the expert's time on the same episode + TIMEOUT_EXTRA_S. A policy
# must keep at least about half the teacher's pace to succeed: CARLA's CoRL 2017 limit (route at 10 km/h
# + 10 s) is likewise 2-3x what its autopilot needs at 20-30 km/h. The 10 s absorb the start (the expert
# starts from standstill too, but a camera policy may wait a frame or two) on short routes.
TIMEOUT_EXPERT_FACTOR = 2.0
TIMEOUT_EXTRA_S = 10.0
# Only where the expert itself fails an episode (it should not): route length / 0.5 m/s + 10 s, the old
# fixed rule (the time the slowest cruise of the expert's range needs, 2.4x over).
TIMEOUT_SPEED_MPS = 0.5
# Goal reached within this distance: RouteConfig.acceptance_radius_m's default (2 m, CARLA uses 2 m too).
GOAL_RADIUS_M = 2.0
# The drive loop's own route also stops the truck at the goal ("goal reached"), judged on its filtered GPS
# position, which runs a few centimetres to decimetres ahead of the truth (it predicts with GPS speed and
# course). Such a stop counts as reaching the goal where the truck really is within GOAL_RADIUS_M + this;
# without it, the real firmware's one_turn FJ_0 -> JK_0 "stopped" 2.01 m from the goal (docs/conformance.md).
GOAL_STOP_SLACK_M = 0.5
# navigation_dynamic (CoRL 2017's "navigation with dynamic obstacles"): other 1/5 cars driving their own
# lanes. How many, and how fast: a light town at the ego's pace (the expert cruises 1.2-2.5 m/s).
TRAFFIC_CARS = 6
# Cars do not spawn nearer than this to the ego's start (they must not start in its way).
TRAFFIC_CLEAR_M = 12.0
# navigation_follow's lead car: this far (drawn uniformly) along the truck's route ahead of its start, at a
# speed drawn from sitl.traffic.LEAD_CAR_MPS: the truck starts at cruise and then has to slow and follow.
FOLLOW_LEAD_AHEAD_M = (10.0, 20.0)
# Two 1/5 cars (0.9 x 0.36 m bodies, sitl.render.car_prisms; the X-Maxx 0.6 m wide) touch when their
# centres are closer than about half a car length plus the other's half width.
COLLISION_M = 0.6


@dataclass(frozen=True)
class EpisodeResult:
    task: str
    town: str
    weather: str
    start: str
    goal: str
    outcome: str  # success | offroad | collision | timeout | stopped
    success: bool
    sim_s: float
    wall_s: float
    time_limit_s: float
    route_length_m: float
    progress_m: float
    steps: int
    engaged_steps: int
    stop_reason: str = ""
    cpu_s: float = 0.0  # process CPU seconds of the closed loop
    # mean wall milliseconds per drive step: autopilot, link, drive_step (render included), render, checks
    stage_ms: Dict[str, float] = field(default_factory=dict)
    # The expert on the same episode (sitl.expert.drive_reference) and the pace against it.
    expert_outcome: str = ""  # success | offroad | collision | timeout; "" = not run
    expert_time_s: Optional[float] = None  # expert's simulated seconds to the goal
    expert_mean_speed_mps: Optional[float] = None  # expert's route progress / time
    mean_speed_mps: float = 0.0  # the policy's route progress / sim_s
    pace: Optional[float] = None  # expert_time_s / sim_s, for a successful episode the expert also finished
    # The road_users tasks' stopped car or person (sitl.traffic.Traffic.encounters): "stopped" (the truck met
    # it and stood still for it, no collision), "passed" (met, no collision, never stood still: the person was
    # across before it got there), "collision", "not met" (the episode ended before); "" = no such road user.
    encounter: str = ""


def time_limit_for(route_length_m: float, reference: Optional[ReferenceRun]) -> float:
    """The episode's time limit: TIMEOUT_EXPERT_FACTOR x the expert's time + TIMEOUT_EXTRA_S; the fixed
    length / TIMEOUT_SPEED_MPS + TIMEOUT_EXTRA_S only where the expert did not reach the goal."""
    if reference is not None and reference.outcome == "success":
        return TIMEOUT_EXPERT_FACTOR * reference.time_s + TIMEOUT_EXTRA_S
    return route_length_m / TIMEOUT_SPEED_MPS + TIMEOUT_EXTRA_S


def _mean(xs: Sequence[Optional[float]], nd: int = 3) -> Optional[float]:
    v = [x for x in xs if x is not None]
    return round(sum(v) / len(v), nd) if v else None


def episode_traffic(town, task: Task, route, seed: int, cars: int = TRAFFIC_CARS) -> Optional[Traffic]:
    """The other cars of an episode as they start (None for the tasks without traffic): ``cars`` random ones
    for navigation_dynamic and navigation_follow, and for navigation_follow a lead car on ``route`` (the
    truck's) FOLLOW_LEAD_AHEAD_M ahead of its start (``sitl.traffic.add_lead_car``, from the same seeded
    rng). Every call with the same arguments gives the same cars: the expert's reference run gets its own
    copy of exactly the policy's traffic. In navigation_follow the cars also wait for the truck coming the
    other way across their path (``Traffic(yield_oncoming=True)``: without it the expert, the reference,
    collides where a car goes on through a junction the truck turns left across); navigation_dynamic's
    cars behave as they did for its runs of record. The road_users tasks get their one road user
    (``sitl.traffic.road_user_situation``)."""
    if task.name in ROAD_USER_TASKS:  # one road user on the route and nothing else (sitl.traffic)
        return road_user_situation(town, task.name, route,
                                   random.Random("road_users/%s/%s/%s/%d" % (task.name, task.start, task.goal, seed)))
    if task.name not in ("navigation_dynamic", "navigation_follow"):
        return None
    rng = random.Random("traffic/%s/%s/%d" % (task.start, task.goal, seed))
    follow = task.name == "navigation_follow"
    traffic = Traffic(town, cars, rng, route.pose_at(0.0)[:2], clear_m=TRAFFIC_CLEAR_M, yield_oncoming=follow)
    if follow:
        add_lead_car(traffic, route, rng, ahead_m=FOLLOW_LEAD_AHEAD_M)
    return traffic


def encounter_outcome(traffic: Optional[Traffic], outcome: str) -> str:
    """EpisodeResult.encounter: what became of the episode's stopped car or person ("" if it has none)."""
    users = traffic.encounters() if traffic is not None else []
    if not users:
        return ""
    if outcome == "collision":
        return "collision"
    if not all(u["met"] for u in users):
        return "not met"
    return "stopped" if all(u["truck_stopped"] for u in users) else "passed"


def expert_reference(town, task: Task, route, cfg: VehicleConfig, seed: int,
                     vehicle_params: Optional[VehicleParams] = None,
                     traffic_cars: int = TRAFFIC_CARS) -> ReferenceRun:
    """The expert's drive of an episode (``sitl.expert.drive_reference``) by the benchmark's rules, on its own
    copy of the episode's traffic. No camera: the same run in every weather."""
    return drive_reference(town, route, vehicle_params or VehicleParams(), speed_limit_mps=cfg.limits.speed_limit_mps,
                           throttle_cap=cfg.limits.throttle_cap,
                           traffic=episode_traffic(town, task, route, seed, traffic_cars),
                           control_dt_s=1.0 / cfg.loop_rate_hz, goal_radius_m=GOAL_RADIUS_M, collision_m=COLLISION_M)


class _TimedRenderer:
    """Counts the wall time spent rendering (part of the drive step: the camera renders on demand), and
    draws the traffic into every frame."""

    def __init__(self, renderer) -> None:
        self.inner = renderer.inner if isinstance(renderer, _TimedRenderer) else renderer
        self.render_s = 0.0
        self.frames = 0
        self.traffic: Optional[Traffic] = None

    def render(self, x_m: float, y_m: float, yaw_rad: float, t_s: float = 0.0):
        t = time.perf_counter()
        if self.traffic is not None:
            img = self.inner.render(x_m, y_m, yaw_rad, t_s=t_s, others=self.traffic.prisms())
        else:
            img = self.inner.render(x_m, y_m, yaw_rad, t_s=t_s)
        self.render_s += time.perf_counter() - t
        self.frames += 1
        return img


class LockstepEpisode:
    """One episode: autopilot + vehicle + renderer + the real drive stack on one simulated clock."""

    def __init__(self, town, weather, task: Task, policy, cfg: VehicleConfig, *, renderer=None,
                 vehicle_params: Optional[VehicleParams] = None, time_limit_s: Optional[float] = None,
                 params_file: Optional[str] = None, seed: int = 0, ardupilot: Optional[str] = None,
                 expert: bool = True, traffic_cars: Optional[int] = None,
                 reference: Optional[ReferenceRun] = None) -> None:
        from sitl.mjpeg import SimCamera
        from sitl.render import CameraParams, Renderer  # heavy (texture build): only when an episode is made
        from sitl.world import to_inference_route

        self.town, self.weather, self.task, self.cfg = town, weather, task, cfg
        self.traffic_cars = TRAFFIC_CARS if traffic_cars is None else traffic_cars  # random cars, with traffic
        self.route = town.route(task.start, task.goal, cfg.route)
        self.clock = SimClock()
        self.vehicle = BicycleModel(vehicle_params or VehicleParams())
        x, y, yaw = self.route.pose_at(0.0)
        self.vehicle.reset(x, y, yaw)
        parm = params_file if params_file is not None else (str(default_parm_file()) if default_parm_file() else None)
        self.firmware = None  # --ardupilot: the real firmware (sitl.ardupilot) in the autopilot's place
        frame_s = 0.0  # the autopilot's own time step, if it has one (the firmware's physics frame)
        if ardupilot:
            from sitl.ardupilot import PHYSICS_RATE_HZ, FirmwareAutopilot

            frame_s = 1.0 / PHYSICS_RATE_HZ

            self.ap = self.firmware = FirmwareAutopilot(Path(ardupilot), self.vehicle, town,
                                                        Path(parm) if parm else None, channels=cfg.channels,
                                                        speedup=1000.0)
        else:
            self.ap = SimAutopilot(self.vehicle, town.home_lat_deg, town.home_lon_deg, params_file=parm,
                                   clock=self.clock, seed=seed)
        ch = cfg.channels
        self.ap.rc.set(ch.autonomy_switch_channel, max(1900, ch.autonomy_switch_threshold_pwm + 100))
        self.ap.rc.set(ch.mode_channel, 1100)  # mode switch position 1
        if self.firmware is not None:
            self.firmware.start()  # killed in run()'s finally, or by sitl.ardupilot's atexit
            companion_end = self.firmware.companion_transport()
        else:
            ap_end, companion_end = memory_pair(seed=seed)
            self.ap.add_link(ap_end, "memory:companion")
        self.renderer = _TimedRenderer(renderer or Renderer(town, weather, CameraParams.from_config(cfg.camera)))
        st = lambda: self.vehicle.state  # noqa: E731
        self.camera = SimCamera(self.renderer, lambda: (st().x_m, st().y_m, st().yaw_rad), self.clock,
                                fps=cfg.camera.fps, sim_time_s=lambda: st().t_s)
        self.camera.start()
        self.link = VehicleLink(cfg.link, cfg.channels, transport=companion_end, clock=self.clock,
                                on_wait=self._advance_one)
        self.follower = RouteFollower(to_inference_route(self.route), cfg.route)
        self.loop = DriveLoop(self.camera, policy, self.follower, self.link, clock=self.clock, config=cfg,
                              status=lambda line: log.debug("%s", line))
        self.traffic = self._traffic(seed)
        # The cars move from the first drive step on, as the expert's copy does from its start: the real
        # firmware's prepare() (its EKF takes ~40 s of simulated time to use the GPS) must not let them drive
        # on meanwhile, or its episode would not be the one the expert and our autopilot drove.
        self._traffic_moving = False
        # The expert first, on its own copy of the traffic (same seed: the same cars in the same places);
        # ``reference``: that run already made (it needs no camera, so it is the same in every weather).
        self.cpu_time: Callable[[], float] = time.process_time  # sitl.batch: the episode thread's share
        if reference is None and expert:
            reference = expert_reference(town, task, self.route, cfg, seed, self.vehicle.params, self.traffic_cars)
        self.reference = reference if expert else None
        self.time_limit_s = time_limit_s if time_limit_s is not None else time_limit_for(self.route.length_m,
                                                                                         self.reference)
        self.renderer.traffic = self.traffic
        self.sim_s = 0.0
        # One drive step is 1 / loop rate of simulated time (50 ms at 20 Hz = 2.5 autopilot steps): the
        # autopilot advances whole AUTOPILOT_DT_S steps while the drive loop's clock is ahead of it.
        self.drive_period_s = 1.0 / cfg.loop_rate_hz
        self.autopilot_dt_s = autopilot_dt_s(self.drive_period_s, frame_s)
        self._sim_due_s = 0.0
        # Wall time per stage of the closed loop (the drive step includes the camera's render).
        self.stage_s: Dict[str, float] = {"autopilot": 0.0, "link": 0.0, "drive_step": 0.0, "checks": 0.0}
        # The episode's trajectory for the report page (inference.report): one row per drive step.
        self.trace: Dict[str, List] = {"path": [], "codes": [], "engaged": [], "speed": [], "steer": []}

    def _traffic(self, seed: int) -> Optional[Traffic]:
        """The episode's traffic as it starts (``episode_traffic`` on this episode's route): a fresh copy on
        every call."""
        return episode_traffic(self.town, self.task, self.route, seed, self.traffic_cars)

    def _advance_one(self) -> None:
        """One autopilot step of simulated time (also what the link's blocking calls wait on)."""
        dt = self.autopilot_dt_s
        if self.firmware is not None:  # it runs whole physics frames: count the time it really advanced
            before = self.firmware.sim_s
            self.ap.step(dt)
            dt = max(self.firmware.sim_s - before, 0.0)
            self.clock.advance(dt)
        else:
            self.clock.advance(dt)
            self.ap.step(dt)
        if self.traffic is not None and self._traffic_moving:
            st = self.vehicle.state
            self.traffic.step(dt, ego=(st.x_m, st.y_m, st.yaw_rad), ego_speed_mps=st.speed_mps)
        self.sim_s += dt

    def drive_step(self):
        """One drive period: the autopilot and vehicle advance, the link polls, ``DriveLoop.step()`` runs."""
        pc = time.perf_counter
        tm = self.stage_s
        t0 = pc()
        self._traffic_moving = True
        if self._sim_due_s < self.sim_s - self.drive_period_s:  # time went on outside (connect, arm): resync
            self._sim_due_s = self.sim_s
        self._sim_due_s += self.drive_period_s
        while self.sim_s < self._sim_due_s - 1e-9:
            self._advance_one()
        t1 = pc()
        self.link.poll()
        self.link.tick()
        t2 = pc()
        r = self.loop.step()
        t3 = pc()
        tm["autopilot"] += t1 - t0
        tm["link"] += t2 - t1
        tm["drive_step"] += t3 - t2
        return r

    def prepare(self) -> None:
        """Connect like ``drive`` does on the truck (heartbeat, SYSID_MYGCS, rates), then arm."""
        self.link.connect(timeout_s=10.0)
        if self.firmware is not None:
            from sitl.ardupilot import arm_when_ready, position_settled

            # Like a driver: wait for the EKF to use GPS, then arm (its pre-arm checks apply).
            arm_when_ready(self.link, self._advance_one, self.clock,
                           ready=lambda: position_settled(self.link, self.firmware))
        else:
            self.link.arm(True, timeout_s=3.0)
        if self.ap.mode not in self.cfg.link.allowed_modes:
            self.link.set_mode(self.cfg.link.allowed_modes[0], timeout_s=3.0)

    def run(self) -> EpisodeResult:
        if self.firmware is None:
            return self._run()
        try:
            return self._run()
        finally:
            self.link.close()
            self.firmware.stop()

    def _run(self) -> EpisodeResult:
        self.prepare()
        t_wall = time.perf_counter()  # the driving only: the real-time factor is about the closed loop
        t_cpu = self.cpu_time()  # this process's CPU time (all threads): fair on a shared, loaded machine
        sim_start = self.sim_s
        goal = self.route.path[-1]
        s_hint = 0.0
        outcome, engaged = "timeout", 0
        pc = time.perf_counter
        tm = self.stage_s
        while self.sim_s - sim_start < self.time_limit_s:
            r = self.drive_step()
            t3 = pc()
            engaged += 1 if r.sent.engaged else 0
            st = self.vehicle.state
            self._trace(r, st)
            s_hint, lateral = self.route.project(st.x_m, st.y_m, s_hint)
            to_goal_m = math.hypot(st.x_m - goal[0], st.y_m - goal[1])
            if to_goal_m <= GOAL_RADIUS_M:
                outcome = "success"
                break
            # Within half a lane of the lane centre is on the asphalt for sure; only then is the town's
            # (all-roads) test needed.
            if abs(lateral) > self.town.lane_width_m / 2.0 and not self.town.on_road(st.x_m, st.y_m):
                outcome = "offroad"
                break
            if self.traffic is not None and self.traffic.collision((st.x_m, st.y_m, st.yaw_rad), COLLISION_M):
                outcome = "collision"  # no contact physics here: a collision ends the episode as a failure
                break
            if self.loop.stop_reason:
                at_goal = self.follower.status.state == "goal" and to_goal_m <= GOAL_RADIUS_M + GOAL_STOP_SLACK_M
                outcome = "success" if at_goal else "stopped"
                break
            tm["checks"] += pc() - t3
        self.loop.finish()
        t = self.task
        sim_s = self.sim_s - sim_start
        ref = self.reference
        ref_ok = ref is not None and ref.outcome == "success"
        return EpisodeResult(task=t.name, town=t.town, weather=self.weather.name, start=t.start, goal=t.goal,
                             outcome=outcome, success=outcome == "success", sim_s=round(self.sim_s - sim_start, 3),
                             wall_s=round(time.perf_counter() - t_wall, 3),
                             cpu_s=round(self.cpu_time() - t_cpu, 3), time_limit_s=round(self.time_limit_s, 2),
                             route_length_m=round(self.route.length_m, 2), progress_m=round(s_hint, 2),
                             steps=self.loop.steps, engaged_steps=engaged, stop_reason=self.loop.stop_reason,
                             stage_ms=self._stage_ms(), expert_outcome=ref.outcome if ref else "",
                             expert_time_s=ref.time_s if ref else None,
                             expert_mean_speed_mps=ref.mean_speed_mps if ref else None,
                             mean_speed_mps=round(s_hint / sim_s, 3) if sim_s > 0 else 0.0,
                             pace=round(ref.time_s / sim_s, 3) if ref_ok and outcome == "success" and sim_s > 0
                             else None, encounter=encounter_outcome(self.traffic, outcome))

    def _trace(self, r, st) -> None:
        tr = self.trace
        tr["path"].append((round(st.x_m, 2), round(st.y_m, 2)))
        tr["codes"].append(int(r.command.code) if r.command is not None and r.command.valid else None)
        tr["engaged"].append(bool(r.sent.engaged))
        tr["speed"].append(round(st.speed_mps, 3))
        tr["steer"].append(round(r.sent.steer, 4))

    def report_trace(self) -> Dict[str, object]:
        """The trace plus the route and step period, as ``inference.report.write_bench_report`` takes it."""
        path = self.route.path
        route = [(round(float(p[0]), 2), round(float(p[1]), 2)) for p in list(path[::4]) + [path[-1]]]
        return dict(self.trace, route=route, period_s=self.drive_period_s)

    def _stage_ms(self) -> Dict[str, float]:
        n = max(1, self.loop.steps)
        out = {k: round(1e3 * v / n, 3) for k, v in self.stage_s.items()}
        out["render"] = round(1e3 * self.renderer.render_s / n, 3)
        return out


def _fmt(x: Optional[float], f: str) -> str:
    return "-" if x is None else f % x


@dataclass
class BenchReport:
    model: str
    suite: str
    episodes: List[EpisodeResult] = field(default_factory=list)
    # Per episode, its trajectory for the report page (not in bench.json).
    traces: List[Dict[str, object]] = field(default_factory=list, repr=False)
    autopilot: str = "sitl.autopilot"  # or "ardupilot:BIN", the real firmware (sitl bench --ardupilot)
    created: str = field(default_factory=lambda: time.strftime("%Y-%m-%dT%H:%M:%S%z"))
    # How it ran (run_bench): jobs, batch, batch_rows_exact, episodes_per_task, seed, weathers, vehicle,
    # overrides (--set), tasks, time_limit_s.
    run: Dict[str, object] = field(default_factory=dict)
    # Per town: its split (training / held-out / spent, sitl.towngen.town_split) and geometry digest.
    towns: Dict[str, Dict[str, str]] = field(default_factory=dict)
    elapsed_s: Optional[float] = None  # the whole run's wall time (setup and every process included)
    # Wall seconds the driving took, episodes side by side (--batch) counted once; None: sum of wall_s.
    drive_wall_s: Optional[float] = None

    def table(self) -> List[Dict[str, object]]:
        """One row per (task, town, weather): episodes, successes, rate, off-road and timeout counts; the
        pace: ``pace`` = mean of the successful episodes' paces (None if none), ``mean_speed_mps`` and
        ``expert_mean_speed_mps`` = mean route speeds over all episodes, ``expert_success`` /
        ``expert_collision`` = the expert's own outcomes on the same episodes."""
        keys: List[Tuple[str, str, str]] = []
        for e in self.episodes:
            k = (e.task, e.town, e.weather)
            if k not in keys:
                keys.append(k)
        rows = []
        for task, town, weather in keys:
            eps = [e for e in self.episodes if (e.task, e.town, e.weather) == (task, town, weather)]
            n = len(eps)
            ok = sum(e.success for e in eps)
            rows.append({"task": task, "town": town, "weather": weather, "episodes": n, "success": ok,
                         "success_rate": round(ok / n, 3) if n else 0.0,
                         "success_ci95": [round(v, 3) for v in wilson(ok, n)],
                         "offroad": sum(e.outcome == "offroad" for e in eps),
                         "timeout": sum(e.outcome == "timeout" for e in eps),
                         "collision": sum(e.outcome == "collision" for e in eps),
                         "stopped": sum(e.outcome == "stopped" for e in eps),
                         "pace": _mean([e.pace for e in eps]),
                         "mean_speed_mps": _mean([e.mean_speed_mps for e in eps]),
                         "expert_mean_speed_mps": _mean([e.expert_mean_speed_mps for e in eps]),
                         "expert_success": sum(e.expert_outcome == "success" for e in eps),
                         "expert_collision": sum(e.expert_outcome == "collision" for e in eps)})
            if any(e.encounter for e in eps):  # a stopped car or a person: was it met, and stopped for?
                rows[-1].update({"road_user_met": sum(e.encounter not in ("", "not met") for e in eps),
                                 "road_user_stopped_for": sum(e.encounter == "stopped" for e in eps),
                                 "road_user_collision": sum(e.encounter == "collision" for e in eps)})
        return rows

    def realtime_factor(self) -> float:
        """Simulated seconds per wall second of driving (episodes side by side in a batch counted once)."""
        wall = self.drive_wall_s if self.drive_wall_s is not None else sum(e.wall_s for e in self.episodes)
        return sum(e.sim_s for e in self.episodes) / wall if wall > 0 else 0.0

    def summary(self) -> List[Dict[str, object]]:
        """Success per task over all towns and weathers, and per town and weather split, with the 95% Wilson
        interval: the rows of the markdown's summary table."""
        from sitl.weather import TEST_WEATHERS, TRAIN_WEATHERS

        def split(w: str) -> str:
            return "training weathers" if w in TRAIN_WEATHERS else "new weathers" if w in TEST_WEATHERS else w

        groups: List[Tuple[str, List[EpisodeResult]]] = [("all", list(self.episodes))]
        for label, key in (("task %s", lambda e: e.task), ("town %s", lambda e: e.town),
                           ("%s", lambda e: split(e.weather)), ("%s", lambda e: "%s, %s" % (e.town, split(e.weather)))):
            values: List[str] = []
            for e in self.episodes:
                if key(e) not in values:
                    values.append(key(e))
            if len(values) > 1:
                groups += [(label % v, [e for e in self.episodes if key(e) == v]) for v in values]
        out = []
        for scope, eps in groups:
            ok = sum(e.success for e in eps)
            out.append({"scope": scope, "episodes": len(eps), "success": ok,
                        "success_rate": round(ok / len(eps), 3) if eps else 0.0,
                        "success_ci95": [round(v, 3) for v in wilson(ok, len(eps))],
                        "pace": _mean([e.pace for e in eps])})
        return out

    def cpu_realtime_factor(self) -> float:
        """Simulated seconds per CPU second of this process (what the run costs, whatever else runs)."""
        cpu = sum(e.cpu_s for e in self.episodes)
        return sum(e.sim_s for e in self.episodes) / cpu if cpu > 0 else 0.0

    def mean_pace(self) -> Optional[float]:
        """Mean pace over all successful episodes (None if there is none)."""
        return _mean([e.pace for e in self.episodes])

    def stage_ms(self) -> Dict[str, float]:
        """Mean wall ms per drive step of each stage, weighted by steps, over all episodes."""
        total = sum(e.steps for e in self.episodes)
        keys = sorted({k for e in self.episodes for k in e.stage_ms})
        return {k: round(sum(e.stage_ms.get(k, 0.0) * e.steps for e in self.episodes) / max(1, total), 3)
                for k in keys}

    def to_json(self) -> Dict[str, object]:
        return {"model": self.model, "suite": self.suite, "autopilot": self.autopilot, "created": self.created,
                "run": self.run, "towns": self.towns, "elapsed_s": self.elapsed_s, "drive_wall_s": self.drive_wall_s,
                "realtime_factor": round(self.realtime_factor(), 2),
                "cpu_realtime_factor": round(self.cpu_realtime_factor(), 2), "stage_ms_per_step": self.stage_ms(),
                "mean_pace": self.mean_pace(),
                "time_limit_rule": "%g x expert time + %g s" % (TIMEOUT_EXPERT_FACTOR, TIMEOUT_EXTRA_S),
                "table": self.table(), "summary": self.summary(),
                "episodes": [asdict(e) for e in self.episodes]}

    def to_markdown(self) -> str:
        lines = ["# Closed-loop benchmark: %s" % self.suite, "",
                 "model `%s`, autopilot `%s`, %s, %d episodes, real-time factor %.1fx (simulated s per wall s; "
                 "%.1fx per CPU s)"
                 % (self.model, self.autopilot, self.created, len(self.episodes), self.realtime_factor(),
                    self.cpu_realtime_factor()), "",
                 "wall ms per drive step: " + ", ".join("%s %.2f" % kv for kv in self.stage_ms().items())
                 + (" (with --batch %s these include the other episodes' turns)" % self.run["batch"]
                    if int(self.run.get("batch", 1) or 1) > 1 else ""), "",
                 "pace = expert time to goal / policy time to goal (successful episodes); speeds are route "
                 "progress / time; time limit %g x the expert's time + %g s; mean pace %s"
                 % (TIMEOUT_EXPERT_FACTOR, TIMEOUT_EXTRA_S, _fmt(self.mean_pace(), "%.2f")), ""]
        if self.elapsed_s is not None:
            lines += ["%d episodes in %.0f s wall (%.1f s an episode; --jobs %s, --batch %s)" % (
                len(self.episodes), self.elapsed_s, self.elapsed_s / max(1, len(self.episodes)),
                self.run.get("jobs", 1), self.run.get("batch", 1)), ""]
        if self.run.get("vehicle") is not None:
            lines += ["vehicle `%s`%s" % (self.run["vehicle"], "; --set " + " ".join(
                "`%s`" % o for o in self.run["overrides"]) if self.run.get("overrides") else ""), ""]
        if self.towns:
            lines += ["towns: " + ", ".join("%s (%s)" % (k, v.get("split", "?")) for k, v in self.towns.items()), ""]
        lines += ["rate = successes / episodes with its 95% Wilson interval (how sure the rate is: 3 of 3 is "
                  "44-100%)", "",
                  "| scope | episodes | success | rate | pace |", "|---|---|---|---|---|"]
        for r in self.summary():
            lines.append("| %s | %d | %d | %s | %s |" % (r["scope"], r["episodes"], r["success"],
                                                       fmt_rate(r["success"], r["episodes"]), _fmt(r["pace"], "%.2f")))
        lines += ["", "| task | town | weather | episodes | success | rate | pace | speed m/s | expert m/s | off-road "
                  "| collision | timeout | stopped | expert collision |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in self.table():
            lines.append("| %s | %s | %s | %d | %d | %s | %s | %s | %s | %d | %d | %d | %d | %d |" % (
                r["task"], r["town"], r["weather"], r["episodes"], r["success"], fmt_rate(r["success"], r["episodes"]),
                _fmt(r["pace"], "%.2f"), _fmt(r["mean_speed_mps"], "%.2f"), _fmt(r["expert_mean_speed_mps"], "%.2f"),
                r["offroad"], r["collision"], r["timeout"], r["stopped"], r["expert_collision"]))
        users = [r for r in self.table() if "road_user_met" in r]
        if users:
            lines += ["", "Road users (stopped car, person crossing): met = the truck came within 3 m of the stopped "
                      "car / the person stepped out in front of it; stopped for = it then stood still and touched "
                      "nothing; a success needs the goal too, within the time limit", "",
                      "| task | town | weather | episodes | met | stopped for | collision | success |",
                      "|---|---|---|---|---|---|---|---|"]
            for r in users:
                lines.append("| %s | %s | %s | %d | %d | %d | %d | %d |" % (
                    r["task"], r["town"], r["weather"], r["episodes"], r["road_user_met"], r["road_user_stopped_for"],
                    r["road_user_collision"], r["success"]))
        return "\n".join(lines) + "\n"

    def write(self, out_dir: Path) -> Tuple[Path, Path]:
        out_dir.mkdir(parents=True, exist_ok=True)
        j, m = out_dir / "bench.json", out_dir / "bench.md"
        j.write_text(json.dumps(self.to_json(), indent=2) + "\n", encoding="utf-8")
        m.write_text(self.to_markdown(), encoding="utf-8")
        self.write_html(out_dir)
        return j, m

    def write_html(self, out_dir: Path) -> Path:
        """index.html (the table, each episode linked to its trajectory page), no server needed."""
        from inference.report import encode_map, write_bench_report
        from sitl.render import TEXEL_M, town_texture
        from sitl.weather import get_weather
        from sitl.world import load_town

        maps = {}
        for name in sorted({e.town for e in self.episodes}):
            tex, _ = town_texture(load_town(name), get_weather("clear_noon"))
            img = tex.levels[0]
            maps[name] = encode_map(img, tex.x0, tex.y1 - img.shape[0] * TEXEL_M, TEXEL_M)
        return write_bench_report(out_dir, self.to_json(), self.traces, maps)


@dataclass(frozen=True)
class EpisodeSpec:
    """One planned episode: ``index`` is its place in the report (town, weather, task order)."""

    index: int
    town: str
    weather: str
    task: Task
    seed: int


def plan_episodes(towns: Sequence[str], weathers: Sequence[str], suite: str = "corl2017", episodes_per_task: int = 5,
                  seed: int = 0, tasks: Sequence[str] = ()) -> List[EpisodeSpec]:
    """Every episode of a run, in report order: per town its tasks (``make_tasks``; only ``tasks`` of them
    if given) in each weather, the k-th task's episodes seeded ``seed + k`` in every weather. The same
    episodes whatever ``--jobs`` and ``--batch`` are."""
    from sitl.world import load_town

    out: List[EpisodeSpec] = []
    for town_name in towns:
        town = load_town(town_name)
        chosen = make_tasks(town, suite, episodes_per_task, seed)
        for weather_name in weathers:
            for i, task in enumerate(chosen):
                if tasks and task.name not in tasks:
                    continue
                out.append(EpisodeSpec(len(out), town.name, weather_name, task, seed + i))
    return out


def episode_groups(plan: Sequence[EpisodeSpec], batch: int) -> List[List[EpisodeSpec]]:
    """The plan in groups run together: task by task, all weathers of a task next to each other (their expert
    reference is the same run), cut into groups of ``batch`` episodes (``batch`` 1: one task's weathers per
    group, run one after the other). Depends only on the plan and ``batch``, never on ``--jobs``."""
    order = sorted(plan, key=lambda e: (e.town, e.seed, e.index))
    size = batch if batch > 1 else max(1, len({e.weather for e in plan}))
    return [order[i:i + size] for i in range(0, len(order), size)]


class EpisodeRunner:
    """What one process needs to run episodes: the policy session (built once), a renderer per (town,
    weather) (the last ``keep_renderers``), and the expert's reference run per (town, task, seed), which
    needs no camera and so serves every weather."""

    def __init__(self, model_path: str, vehicle: str = "sim", overrides: Sequence[str] = (),
                 time_limit_s: Optional[float] = None, ardupilot: Optional[str] = None, keep_renderers: int = 6,
                 single_thread: bool = False) -> None:
        from inference.policy import Policy

        # The benchmark runs on this machine's CPU whatever the vehicle config asks for (TensorRT on the TX2);
        # with --jobs or --batch each process keeps to one core's thread (--set policy.intra_op_threads=N wins).
        base = ['policy.providers=["CPUExecutionProvider"]'] + (["policy.intra_op_threads=1"] if single_thread else [])
        self.cfg = load_vehicle_config(vehicle, base + list(overrides))
        if single_thread:  # OpenCV's own pool too (its per-pixel results do not depend on it)
            import cv2

            cv2.setNumThreads(1)
        self.policy = Policy(model_path, self.cfg.policy)
        self.policy.warmup()
        self.time_limit_s, self.ardupilot = time_limit_s, ardupilot
        self.keep_renderers = max(1, keep_renderers)
        self._renderers: Dict[Tuple[str, str], object] = {}
        self._references: Dict[Tuple[str, Task, int], ReferenceRun] = {}

    def renderer(self, town, weather):
        from sitl.render import CameraParams, Renderer

        key = (town.name, weather.name)
        got = self._renderers.pop(key, None)
        if got is None:
            got = Renderer(town, weather, CameraParams.from_config(self.cfg.camera))
        self._renderers[key] = got  # most recently used last
        while len(self._renderers) > self.keep_renderers:
            self._renderers.pop(next(iter(self._renderers)))
        return got

    def reference(self, town, spec: EpisodeSpec) -> ReferenceRun:
        key = (town.name, spec.task, spec.seed)
        if key not in self._references:
            route = town.route(spec.task.start, spec.task.goal, self.cfg.route)
            self._references[key] = expert_reference(town, spec.task, route, self.cfg, spec.seed)
        return self._references[key]

    def _episode(self, spec: EpisodeSpec, policy) -> "LockstepEpisode":
        from sitl.weather import get_weather
        from sitl.world import load_town

        town, weather = load_town(spec.town), get_weather(spec.weather)
        return LockstepEpisode(town, weather, spec.task, policy, self.cfg, renderer=self.renderer(town, weather),
                               time_limit_s=self.time_limit_s, seed=spec.seed, ardupilot=self.ardupilot,
                               reference=self.reference(town, spec))

    def run_group(self, group: Sequence[EpisodeSpec], batch: int,
                  each: Optional[Callable[[int, EpisodeResult, Dict, float], None]] = None,
                  ) -> List[Tuple[int, EpisodeResult, Dict, float]]:
        """Run a group, one after the other or (``batch`` > 1) side by side on one batched policy: per
        episode (index, result, trace, wall seconds of driving it accounts for: its own one after the
        other, the group's in the first of a batch), also handed to ``each`` as soon as it is done."""
        from sitl.weather import get_weather
        from sitl.world import load_town

        for spec in group:  # the references and renderers first: a batch's threads only drive
            town = load_town(spec.town)
            self.reference(town, spec)
        out: List[Tuple[int, EpisodeResult, Dict, float]] = []
        if batch <= 1:
            for spec in group:
                ep = self._episode(spec, self.policy)
                res = ep.run()
                out.append((spec.index, res, ep.report_trace(), res.wall_s))
                if each is not None:
                    each(*out[-1])
            return out
        from sitl.batch import run_batched

        for spec in group:
            self.renderer(load_town(spec.town), get_weather(spec.weather))
        t0 = time.perf_counter()
        done = run_batched(lambda client, k: self._episode(group[k], client), len(group), self.policy)
        wall = time.perf_counter() - t0
        for k, (spec, (ep, res)) in enumerate(zip(group, done)):
            out.append((spec.index, res, ep.report_trace(), wall if k == 0 else 0.0))
            if each is not None:
                each(*out[-1])
        return out


@dataclass(frozen=True)
class Progress:
    """Where a run stands: episodes done of total, wall seconds so far, and the estimated seconds left (by
    route length: long navigation episodes weigh more than short straights)."""

    done: int
    total: int
    elapsed_s: float
    eta_s: Optional[float]


# Per-episode fixed cost in metres of route for the ETA (connect, arm, expert, texture): a 0 m episode
# still takes about what 10 m of driving does.
_ETA_FIXED_M = 10.0


# --------------------------------------------------------------------------- --jobs: worker processes

_FRAME_LEN = struct.Struct(">Q")


def write_frame(stream, obj) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(_FRAME_LEN.pack(len(data)) + data)
    stream.flush()


def read_frame(stream):
    head = stream.read(_FRAME_LEN.size)
    if len(head) < _FRAME_LEN.size:
        raise EOFError
    n = _FRAME_LEN.unpack(head)[0]
    data = stream.read(n)
    if len(data) < n:
        raise EOFError
    return pickle.loads(data)


def run_groups(groups: Sequence, batch: int, jobs: int, runner_kwargs: Dict,
               on_result: Callable[[int, object, Dict, float], None]) -> None:
    """Run ``groups`` on ``jobs`` worker processes; ``on_result(index, result, trace, wall_s)`` per episode
    as each group comes back (in the order groups finish)."""
    env = dict(os.environ)
    # One core each: ONNX Runtime's session and OpenCV get one thread (EpisodeRunner single_thread), and so
    # does any OpenMP runtime a library brings.
    env.setdefault("OMP_NUM_THREADS", "1")
    workers: List[subprocess.Popen] = []
    pending = list(reversed(list(groups)))
    sel = selectors.DefaultSelector()
    try:
        for k in range(min(jobs, len(pending))):
            w = subprocess.Popen([sys.executable, "-m", "sitl.bench_worker"], stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE, env=env)
            workers.append(w)
            write_frame(w.stdin, dict(runner_kwargs))
            sel.register(w.stdout, selectors.EVENT_READ, k)
        busy = 0
        while busy or pending:
            for key, _ in sel.select():
                k = key.data
                w = workers[k]
                try:
                    msg = read_frame(w.stdout)
                except EOFError:
                    code = w.wait(timeout=10)
                    raise UserError("sitl bench: worker %d of %d exited (code %s) mid-run: see its messages above; "
                                    "rerun with --jobs 1 to see the failure in this process" % (k + 1, jobs, code)
                                    ) from None
                if msg[0] == "user_error":
                    raise UserError(msg[1])
                if msg[0] == "error":
                    raise RuntimeError("sitl bench worker %d failed:\n%s" % (k + 1, msg[1]))
                if msg[0] == "done":
                    busy -= 1
                    for item in msg[1]:
                        on_result(*item)
                if pending:
                    write_frame(w.stdin, ("group", pending.pop(), batch))
                    busy += 1
        for w in workers:
            write_frame(w.stdin, ("stop",))
    finally:
        sel.close()
        for w in workers:
            try:
                w.stdin.close()
            except OSError:
                pass
        for w in workers:
            try:
                w.wait(timeout=30)
            except subprocess.TimeoutExpired:
                w.kill()
                w.wait()


def run_bench(model_path: str, *, suite: str = "corl2017", towns: Sequence[str] = ("town1",),
              weathers: Sequence[str] = ("clear_noon",), episodes_per_task: int = 5, vehicle: str = "sim",
              tasks: Sequence[str] = (),
              overrides: Sequence[str] = (), time_limit_s: Optional[float] = None, seed: int = 0,
              progress: Callable[[EpisodeResult], None] = lambda e: None,
              ardupilot: Optional[str] = None, jobs: int = 1, batch: int = 1,
              status: Optional[Callable[[Progress], None]] = None) -> BenchReport:
    """Run the suite (only ``tasks`` of it, if given); the policy session and each (town, weather)
    renderer are built once per process. The episodes of a task are the same whichever other tasks run.
    ``ardupilot``: the real firmware's SITL binary as the autopilot (one fresh process per episode, in
    lockstep). ``jobs``: processes side by side (``sitl.bench_worker``), each taking the next group of
    ``episode_groups``; ``batch``: episodes of a group driven side by side on one batched policy
    (``sitl.batch``). The report is the same for every ``jobs`` (its episodes in plan order), and for every
    ``batch`` where the model's batch rows are exact (``sitl.batch.rows_exact``, in the report)."""
    if suite in SUITES and any(t not in SUITES[suite] for t in tasks):
        raise UserError("--tasks %s: the %s suite has %s" % (",".join(tasks), suite, ",".join(SUITES[suite])))
    if jobs < 1 or batch < 1:
        raise UserError("--jobs %d --batch %d: give 1 or more of each" % (jobs, batch))
    if ardupilot and (jobs > 1 or batch > 1):
        raise UserError("--ardupilot: one firmware runs at a time here: drop --jobs and --batch")
    t_start = time.perf_counter()
    plan = plan_episodes(towns, weathers, suite, episodes_per_task, seed, tasks)
    groups = episode_groups(plan, batch)
    runner = EpisodeRunner(model_path, vehicle, overrides, time_limit_s, ardupilot, keep_renderers=len(weathers),
                           single_thread=jobs > 1 or batch > 1)
    exact: Optional[bool] = None
    if batch > 1:
        from sitl.batch import rows_exact

        exact = rows_exact(runner.policy)
        if not exact:
            log.warning("%s: its batch rows differ from single-frame runs in the last bits: --batch %d gives "
                        "outcomes of its own (the same for every --jobs), not those of --batch 1", model_path, batch)
    report = BenchReport(model=str(model_path), suite=suite,
                         autopilot="ardupilot:%s" % ardupilot if ardupilot else "sitl.autopilot")
    report.run = {"jobs": jobs, "batch": batch, "batch_rows_exact": exact, "episodes_per_task": episodes_per_task,
                  "seed": seed, "weathers": list(weathers), "vehicle": vehicle, "overrides": list(overrides),
                  "tasks": list(tasks), "time_limit_s": time_limit_s}
    from sitl.towngen import town_digest, town_split
    from sitl.world import load_town

    for name in towns:
        t = load_town(name)
        report.towns[t.name] = {"split": town_split(t), "digest": town_digest(t)}
    weight = {e.index: e.task.length_m + _ETA_FIXED_M for e in plan}
    total_w = sum(weight.values())
    results: Dict[int, Tuple[EpisodeResult, Dict]] = {}
    done_w = 0.0
    drive_wall = 0.0

    def collect(index: int, res: EpisodeResult, trace: Dict, wall: float) -> None:
        nonlocal done_w, drive_wall
        drive_wall += wall
        results[index] = (res, trace)
        done_w += weight[index]
        progress(res)
        if status is not None:
            elapsed = time.perf_counter() - t_start
            eta = elapsed * (total_w - done_w) / done_w if done_w > 0 else None
            status(Progress(len(results), len(plan), elapsed, eta))

    if jobs <= 1:
        for group in groups:
            runner.run_group(group, batch, collect)
    else:
        kwargs = dict(model_path=str(model_path), vehicle=vehicle, overrides=list(overrides),
                      time_limit_s=time_limit_s, ardupilot=ardupilot, keep_renderers=len(weathers),
                      single_thread=True, link_log_level=logging.getLogger("firmware_bridge.link").level)
        run_groups(groups, batch, jobs, kwargs, collect)
    for index in sorted(results):
        res, trace = results[index]
        report.episodes.append(res)
        report.traces.append(trace)
    report.elapsed_s = round(time.perf_counter() - t_start, 2)
    report.drive_wall_s = round(drive_wall, 3)
    return report
