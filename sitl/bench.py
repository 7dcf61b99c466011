"""Closed-loop benchmark (CoRL 2017 style): the real drive loop drives the simulated truck, in lockstep.

Role: measure a policy the way Codevilla et al. (2017) / the source thesis (section 9.1) do in CARLA:
episodes from a start to a goal, given turn commands by a topological planner; tasks ``straight``,
``one_turn``, ``navigation`` and ``navigation_dynamic`` (with other cars driving their lanes, which stop behind the truck and
yield to it: ``sitl.traffic``), and in the ``follow`` suite ``navigation_follow`` (navigation_dynamic's traffic plus a
slower lead car on the truck's own route 10-20 m ahead of its start: catch up, then follow it); success =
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
import random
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
from inference.types import CommandCode
from sitl.autopilot import SimAutopilot, SimClock
from sitl.expert import ReferenceRun, drive_reference
from sitl.params import default_parm_file
from sitl.traffic import Traffic, add_lead_car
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
# follow: navigation routes with the traffic of navigation_dynamic plus a slower car on the truck's own route
# just ahead of its start (FOLLOW_LEAD_AHEAD_M): what the random traffic of navigation_dynamic almost never
# makes, a car to catch up with and follow (brake, keep the gap, stop when it stops) for the whole route.
SUITES: Dict[str, Tuple[str, ...]] = {"corl2017": ("straight", "one_turn", "navigation", "navigation_dynamic"),
                                      "follow": ("navigation_follow",)}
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
# Task shapes (route length between, in metres): a straight is a stretch of road without a turn, the CoRL
# "one turn" has exactly one, navigation two or more.
TASK_LENGTH_M = {"straight": (12.0, 80.0), "one_turn": (15.0, 120.0), "navigation": (30.0, 400.0),
                 "navigation_dynamic": (30.0, 400.0), "navigation_follow": (30.0, 400.0)}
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
# Attempts at random start/goal pairs per wanted task before giving up (a town may have few of a kind).
_PAIR_ATTEMPTS = 400


@dataclass(frozen=True)
class Task:
    name: str  # straight | one_turn | navigation | navigation_dynamic | navigation_follow
    town: str
    start: str
    goal: str
    length_m: float
    commands: Tuple[str, ...]  # intersection commands in order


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


def time_limit_for(route_length_m: float, reference: Optional[ReferenceRun]) -> float:
    """The episode's time limit: TIMEOUT_EXPERT_FACTOR x the expert's time + TIMEOUT_EXTRA_S; the fixed
    length / TIMEOUT_SPEED_MPS + TIMEOUT_EXTRA_S only where the expert did not reach the goal."""
    if reference is not None and reference.outcome == "success":
        return TIMEOUT_EXPERT_FACTOR * reference.time_s + TIMEOUT_EXTRA_S
    return route_length_m / TIMEOUT_SPEED_MPS + TIMEOUT_EXTRA_S


def _mean(xs: Sequence[Optional[float]], nd: int = 3) -> Optional[float]:
    v = [x for x in xs if x is not None]
    return round(sum(v) / len(v), nd) if v else None


def _turns(route) -> int:
    return sum(1 for c in route.commands if c in (CommandCode.LEFT, CommandCode.RIGHT))


def episode_traffic(town, task: Task, route, seed: int, cars: int = TRAFFIC_CARS) -> Optional[Traffic]:
    """The other cars of an episode as they start (None for the tasks without traffic): ``cars`` random ones
    for navigation_dynamic and navigation_follow, and for navigation_follow a lead car on ``route`` (the
    truck's) FOLLOW_LEAD_AHEAD_M ahead of its start (``sitl.traffic.add_lead_car``, from the same seeded
    rng). Every call with the same arguments gives the same cars: the expert's reference run gets its own
    copy of exactly the policy's traffic. In navigation_follow the cars also wait for the truck coming the
    other way across their path (``Traffic(yield_oncoming=True)``: without it the expert, the reference,
    collides where a car goes on through a junction the truck turns left across); navigation_dynamic's
    cars behave as they did for its runs of record."""
    if task.name not in ("navigation_dynamic", "navigation_follow"):
        return None
    rng = random.Random("traffic/%s/%s/%d" % (task.start, task.goal, seed))
    follow = task.name == "navigation_follow"
    traffic = Traffic(town, cars, rng, route.pose_at(0.0)[:2], clear_m=TRAFFIC_CLEAR_M, yield_oncoming=follow)
    if follow:
        add_lead_car(traffic, route, rng, ahead_m=FOLLOW_LEAD_AHEAD_M)
    return traffic


def make_tasks(town, suite: str = "corl2017", per_task: int = 5, seed: int = 0, warn: bool = True) -> List[Task]:
    """``per_task`` start/goal pairs of each task of ``suite`` in ``town``, chosen reproducibly from the
    planner's routes between the town's places (fewer, with a warning unless ``warn`` is off, where the town
    has too few)."""
    if suite not in SUITES:
        raise UserError("unknown suite %r: use one of %s" % (suite, ", ".join(SUITES)))
    rng = random.Random("%s/%s/%d" % (town.name, suite, seed))
    names = sorted(town.places)
    # Where the places (a third and two thirds along each road) give too few pairs of a task (town2 has 14
    # navigation_dynamic pairs that differ from its navigation ones, the full protocol asks for 25), the
    # search goes on over those and the town's spare places (half way along each road): a town's pairs for
    # fewer episodes are the ones they always were.
    wider = sorted(set(names) | set(getattr(town, "spare_places", {})))
    out: List[Task] = []
    for task in SUITES[suite]:
        lo, hi = TASK_LENGTH_M[task]
        found: List[Task] = []
        seen = set()
        for attempt in range(2 * _PAIR_ATTEMPTS if len(wider) > len(names) else _PAIR_ATTEMPTS):
            if len(found) >= per_task:
                break
            a, b = rng.sample(names if attempt < _PAIR_ATTEMPTS else wider, 2)
            if (a, b) in seen:
                continue
            seen.add((a, b))
            try:
                r = town.route(a, b)
            except UserError:  # Town.route: no U-turn-free route between these two: try another pair
                continue
            n = _turns(r)
            ok = (n == 0) if task == "straight" else (n == 1) if task == "one_turn" else (n >= 2)
            if task == "navigation_dynamic" and any(f.start == a and f.goal == b for f in out):
                ok = False  # differ from the static navigation pairs
            if ok and lo <= r.length_m <= hi:
                found.append(Task(task, town.name, a, b, round(r.length_m, 2), tuple(c.name for c in r.commands)))
        if len(found) < per_task and warn:
            log.warning("%s: only %d of %d %s tasks found", town.name, len(found), per_task, task)
        out += found
    return out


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
                 expert: bool = True, traffic_cars: Optional[int] = None) -> None:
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
        # The expert first, on its own copy of the traffic (same seed: the same cars in the same places).
        self.reference = (drive_reference(town, self.route, self.vehicle.params,
                                          speed_limit_mps=cfg.limits.speed_limit_mps,
                                          throttle_cap=cfg.limits.throttle_cap, traffic=self._traffic(seed),
                                          control_dt_s=1.0 / cfg.loop_rate_hz, goal_radius_m=GOAL_RADIUS_M,
                                          collision_m=COLLISION_M) if expert else None)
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
        t_cpu = time.process_time()  # this process's CPU time (all threads): fair on a shared, loaded machine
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
            if self.traffic is not None and self.traffic.nearest_m(st.x_m, st.y_m) < COLLISION_M:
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
                             cpu_s=round(time.process_time() - t_cpu, 3), time_limit_s=round(self.time_limit_s, 2),
                             route_length_m=round(self.route.length_m, 2), progress_m=round(s_hint, 2),
                             steps=self.loop.steps, engaged_steps=engaged, stop_reason=self.loop.stop_reason,
                             stage_ms=self._stage_ms(), expert_outcome=ref.outcome if ref else "",
                             expert_time_s=ref.time_s if ref else None,
                             expert_mean_speed_mps=ref.mean_speed_mps if ref else None,
                             mean_speed_mps=round(s_hint / sim_s, 3) if sim_s > 0 else 0.0,
                             pace=round(ref.time_s / sim_s, 3) if ref_ok and outcome == "success" and sim_s > 0
                             else None)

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
                         "offroad": sum(e.outcome == "offroad" for e in eps),
                         "timeout": sum(e.outcome == "timeout" for e in eps),
                         "collision": sum(e.outcome == "collision" for e in eps),
                         "stopped": sum(e.outcome == "stopped" for e in eps),
                         "pace": _mean([e.pace for e in eps]),
                         "mean_speed_mps": _mean([e.mean_speed_mps for e in eps]),
                         "expert_mean_speed_mps": _mean([e.expert_mean_speed_mps for e in eps]),
                         "expert_success": sum(e.expert_outcome == "success" for e in eps),
                         "expert_collision": sum(e.expert_outcome == "collision" for e in eps)})
        return rows

    def realtime_factor(self) -> float:
        """Simulated seconds per wall second."""
        wall = sum(e.wall_s for e in self.episodes)
        return sum(e.sim_s for e in self.episodes) / wall if wall > 0 else 0.0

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
                "realtime_factor": round(self.realtime_factor(), 2),
                "cpu_realtime_factor": round(self.cpu_realtime_factor(), 2), "stage_ms_per_step": self.stage_ms(),
                "mean_pace": self.mean_pace(),
                "time_limit_rule": "%g x expert time + %g s" % (TIMEOUT_EXPERT_FACTOR, TIMEOUT_EXTRA_S),
                "table": self.table(),
                "episodes": [asdict(e) for e in self.episodes]}

    def to_markdown(self) -> str:
        lines = ["# Closed-loop benchmark: %s" % self.suite, "",
                 "model `%s`, autopilot `%s`, %s, %d episodes, real-time factor %.1fx (simulated s per wall s; "
                 "%.1fx per CPU s)"
                 % (self.model, self.autopilot, self.created, len(self.episodes), self.realtime_factor(),
                    self.cpu_realtime_factor()), "",
                 "wall ms per drive step: " + ", ".join("%s %.2f" % kv for kv in self.stage_ms().items()), "",
                 "pace = expert time to goal / policy time to goal (successful episodes); speeds are route "
                 "progress / time; time limit %g x the expert's time + %g s; mean pace %s"
                 % (TIMEOUT_EXPERT_FACTOR, TIMEOUT_EXTRA_S, _fmt(self.mean_pace(), "%.2f")), "",
                 "| task | town | weather | episodes | success | rate | pace | speed m/s | expert m/s | off-road "
                 "| collision | timeout | stopped | expert collision |",
                 "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in self.table():
            lines.append("| %s | %s | %s | %d | %d | %.0f%% | %s | %s | %s | %d | %d | %d | %d | %d |" % (
                r["task"], r["town"], r["weather"], r["episodes"], r["success"], 100 * r["success_rate"],
                _fmt(r["pace"], "%.2f"), _fmt(r["mean_speed_mps"], "%.2f"), _fmt(r["expert_mean_speed_mps"], "%.2f"),
                r["offroad"], r["collision"], r["timeout"], r["stopped"], r["expert_collision"]))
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


def run_bench(model_path: str, *, suite: str = "corl2017", towns: Sequence[str] = ("town1",),
              weathers: Sequence[str] = ("clear_noon",), episodes_per_task: int = 5, vehicle: str = "sim",
              tasks: Sequence[str] = (),
              overrides: Sequence[str] = (), time_limit_s: Optional[float] = None, seed: int = 0,
              progress: Callable[[EpisodeResult], None] = lambda e: None,
              ardupilot: Optional[str] = None) -> BenchReport:
    """Run the suite (only ``tasks`` of it, if given); the policy session and each (town, weather)
    renderer are built once. The episodes of a task are the same whichever other tasks run. ``ardupilot``:
    the real firmware's SITL binary as the autopilot (one fresh process per episode, in lockstep)."""
    from inference.policy import Policy
    from sitl.render import CameraParams, Renderer
    from sitl.weather import get_weather
    from sitl.world import load_town

    # The benchmark runs on this machine's CPU whatever the vehicle config asks for (TensorRT on the TX2).
    if suite in SUITES and any(t not in SUITES[suite] for t in tasks):
        raise UserError("--tasks %s: the %s suite has %s" % (",".join(tasks), suite, ",".join(SUITES[suite])))
    cfg = load_vehicle_config(vehicle, ["policy.providers=[\"CPUExecutionProvider\"]"] + list(overrides))
    policy = Policy(model_path, cfg.policy)
    policy.warmup()
    report = BenchReport(model=str(model_path), suite=suite,
                         autopilot="ardupilot:%s" % ardupilot if ardupilot else "sitl.autopilot")
    for town_name in towns:
        town = load_town(town_name)
        chosen = make_tasks(town, suite, episodes_per_task, seed)
        for weather_name in weathers:
            weather = get_weather(weather_name)
            renderer = Renderer(town, weather, CameraParams.from_config(cfg.camera))
            for i, task in enumerate(chosen):
                if tasks and task.name not in tasks:
                    continue
                ep = LockstepEpisode(town, weather, task, policy, cfg, renderer=renderer, time_limit_s=time_limit_s,
                                     seed=seed + i, ardupilot=ardupilot)
                res = ep.run()
                report.episodes.append(res)
                report.traces.append(ep.report_trace())
                progress(res)
    return report
