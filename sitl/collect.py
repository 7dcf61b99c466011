"""``sitl collect``: expert driving data in the recorded-run format, one run per episode.

  sitl collect --town town1 --weathers train --episodes 20 --out data/sim --seed 1
  sitl collect --town town2 --weathers wet_cloudy_noon,soft_rain_sunset --episodes 4 --out data/test

Each episode draws a route between two places of the town (at least one intersection), a weather
(cycled through ``--weathers``) and a start speed, and lets ``sitl/expert.py`` drive it with noise
injection on ``sitl/vehicle.py``'s bicycle model in-process: no MAVLink, no clock, as fast as the
renderer and the JPEG encoder go. The vehicle is stepped at 100 Hz, the expert decides at the camera
rate (``--fps``, default the vehicle config's), and every frame is rendered, written and labelled with
the expert's action, the ground-truth command and the GPS position of the truck. An episode ends at
the goal, after ``--frames-per-episode`` frames, or when the truck leaves the road (counted).

``--traffic N`` puts N other cars in the town (``sitl.traffic``, as in the benchmark's navigation with
traffic): they are drawn into the frames and the expert slows down and stops behind a car in its lane, so
the data shows braking for traffic; ``--lead-cars 0.5`` starts half the episodes behind a slower car on
the truck's own route, so that following and stopping are common in the data. ``--stopped-cars P`` puts a car
stopped in the truck's lane (it drives off 5-8 s after the truck pulls up) and ``--pedestrians P`` a person
crossing ahead (mid-block or past a junction, stepping out in front of the truck) on the route of a share P
of the episodes (``sitl.traffic.add_stopped_car``, ``add_crossing_person``): the expert stops, waits and goes
on. ``--through F,J`` keeps to routes that turn or cross at those
intersections, ``--through F:RIGHT`` to routes that turn right at F (more data where a model is weak).

Held-out towns (docs/heldout.md: generated seeds from 1000000 on that no decision used, and hand-made towns
whose role is held-out, town2) are refused unless ``--allow-heldout``: data from them is data no model may
train on, so collecting it is a decision to make on purpose (an evaluation set), and a seed whose data
does train a model moves to the training side (``sitl/towns/heldout_spent.json``).
"""
import argparse
import logging
import math
import random
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Set, Tuple

import numpy as np

from firmware_bridge.errors import UserError
from inference.config import load_vehicle_config
from inference.recording import LabelRow, RunWriter
from sitl.expert import Expert, ExpertConfig
from sitl.render import CameraParams, Renderer
from sitl.traffic import Traffic, add_crossing_person, add_lead_car, add_stopped_car
from sitl.vehicle import BicycleModel, VehicleParams
from sitl.weather import parse_weathers
from sitl.world import Route, Town, load_town

log = logging.getLogger(__name__)

PHYSICS_DT_S = 0.01  # 100 Hz, the rate issue 7 asks the vehicle to be stepped at
COLLISION_M = 0.6  # sitl.bench's: centres closer than this touch
MIN_ROUTE_M = 30.0  # shorter routes are mostly start-up; every route also crosses an intersection
# A 1/5 truck at the expert's slowest cruise (1.2 m/s) needs 0.83 s/m; 2x margin before "timeout".
TIMEOUT_S_PER_M = 1.7
ROUTE_CANDIDATES = 6  # random routes drawn per episode to balance the commands (see _pick_route)
LEAD_AHEAD_M = (4.0, 8.0)  # --lead-cars: metres ahead of the start on the truck's route (add_lead_car)
# --stopped-cars / --pedestrians: metres ahead of the start (the truck starts at 0-1.5 m/s and is at its cruise
# by about 5 m); the benchmark's road_users tasks use 10-20 m (sitl.traffic.ROAD_USER_AHEAD_M).
ROAD_USER_AHEAD_M = (5.0, 15.0)


def add_collect_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--town", default="town1",
                   help="town name (town1 = training, town2 = held out), gen:SEED (below 1000000: training) or a .json")
    p.add_argument("--allow-heldout", action="store_true",
                   help="collect in a held-out town (docs/heldout.md): for an evaluation set; a held-out seed whose "
                        "data trains a model must move to the training side")
    p.add_argument("--weathers", default="train",
                   help="comma list of weathers, or train / test / all (CoRL 2017 split); default %(default)s")
    p.add_argument("--episodes", type=int, default=10, help="number of episodes = runs written")
    p.add_argument("--out", required=True, help="folder the runs are written into (never overwritten)")
    p.add_argument("--seed", type=int, default=0, help="random seed of routes, speeds and noise")
    p.add_argument("--frames-per-episode", type=int, default=0, help="stop an episode after N frames (0 = at the goal)")
    p.add_argument("--fps", type=float, default=0.0, help="frames per second of simulated time (0 = the vehicle config's camera fps)")
    p.add_argument("--vehicle", default="sim", help="vehicle config for camera size, crop and speed limit; default %(default)s")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one value of the vehicle config, e.g. with --policy --set "
                        "governor.enabled=false (repeatable)")
    p.add_argument("--noise-fraction", type=float, default=ExpertConfig.noise_fraction,
                   help="share of time with injected steering noise (0 = none); default %(default)s")
    p.add_argument("--speed-noise-fraction", type=float, default=ExpertConfig.speed_noise_fraction,
                   help="share of time the applied throttle is a random brake the expert's label does not follow "
                        "(speed noise injection; 0 = none); default %(default)s")
    p.add_argument("--end-radius", type=float, default=0.0,
                   help="end each episode this close to the goal (m; sitl bench and drive stop at 2 m), so the "
                        "final slow-down to the goal point is not in the data; default %(default)s = at the goal")
    p.add_argument("--cruise", default="",
                   help="the expert's cruise speed in m/s, one value or LO,HI to draw from per period; default "
                        "%g,%g (capped by the speed limit)" % (ExpertConfig.cruise_min_mps, ExpertConfig.cruise_max_mps))
    p.add_argument("--jpeg-quality", type=int, default=90, help="JPEG quality of the frames; default %(default)s")
    p.add_argument("--traffic", type=int, default=0,
                   help="other cars in the town; the expert brakes for the one ahead (0 = none); default %(default)s")
    p.add_argument("--lead-cars", type=float, default=0.0,
                   help="share of episodes (0..1) that start behind a slower car on the same route; default %(default)s")
    p.add_argument("--stopped-cars", type=float, default=0.0,
                   help="share of episodes (0..1) with a car stopped in the truck's lane ahead (it drives off 5-8 s "
                        "after the truck pulls up behind it); default %(default)s")
    p.add_argument("--pedestrians", type=float, default=0.0,
                   help="share of episodes (0..1) with a person crossing the route ahead (mid-block or past a "
                        "junction; they step out in front of the truck); default %(default)s")
    p.add_argument("--cover", action="store_true",
                   help="balance the town's manoeuvres (intersection, approach, command) rather than only the "
                        "commands: every turn of the town gets driven, the rare ones too")
    p.add_argument("--policy", default="",
                   help="MODEL.onnx: on-policy data (DAgger, sitl/dagger.py): the model drives the benchmark's "
                        "closed loop and every frame it saw is labelled by the expert; no noise injection")
    p.add_argument("--expert-share", type=float, default=0.0,
                   help="with --policy: share of the time (spells of 1-3 s) the expert drives instead (DAgger's "
                        "beta); default %(default)s")
    p.add_argument("--takeover-lateral", type=float, default=0.4,
                   help="with --policy: the expert takes over beyond this many metres off the lane centre and "
                        "hands back within a third of it (0 = never; the episode then ends off the road); "
                        "default %(default)s")
    p.add_argument("--skip-bench-routes", type=int, default=0, metavar="N",
                   help="never drive a start/goal pair of sitl bench's corl2017 suite with --episodes-per-task up "
                        "to N (seed 0), so the benchmark's routes stay out of the data; default 0 = off")
    p.add_argument("--through", default="",
                   help="comma list of intersections NODE or NODE:COMMAND (e.g. F,J or F:RIGHT); every route takes "
                        "one of them; default any")


def parse_cruise(text: str, speed_limit_mps: float) -> Tuple[float, float]:
    """``--cruise``: "" (the ExpertConfig range), "V" (always V) or "LO,HI"; capped by the speed limit."""
    if not text.strip():
        lo, hi = ExpertConfig.cruise_min_mps, ExpertConfig.cruise_max_mps
    else:
        try:
            vals = [float(v) for v in text.split(",")]
        except ValueError:
            vals = []
        if len(vals) not in (1, 2) or not all(0.3 <= v <= 10.0 for v in vals) or vals[0] > vals[-1]:
            raise UserError("--cruise %s: give a speed in m/s (0.3 .. 10) or LO,HI with LO <= HI, e.g. 2.0 or 1.6,2.4"
                            % text)
        lo, hi = vals[0], vals[-1]
    return min(lo, speed_limit_mps), min(hi, speed_limit_mps)


def _wanted(node: str, command: str, through: Sequence[str]) -> bool:
    """Is the manoeuvre (intersection ``node``, ``command``) one of ``--through``'s NODE or NODE:COMMAND?"""
    return node in through or "%s:%s" % (node, command) in through


def _pick_route(town: Town, rng: np.random.Generator, counts: Dict[str, int], through: Sequence[str] = (),
                avoid: Set[Tuple[str, str]] = frozenset()) -> Route:
    """A random route of at least MIN_ROUTE_M through an intersection (one of ``through`` if given); of
    ROUTE_CANDIDATES such routes the one with the most of the manoeuvre collected least so far (shortest
    paths in a grid favour some turns; the branches of the model need each command)."""
    names = sorted(town.places)
    found: List[Route] = []
    for _ in range(2000 if through else 200):
        a, b = rng.choice(names, 2, replace=False)
        if (str(a), str(b)) in avoid:
            continue
        r = town.route(str(a), str(b))
        if through and not any(_wanted(m.node, m.command.name, through) for m in r.manoeuvres):
            continue
        if r.length_m >= MIN_ROUTE_M and r.manoeuvres:
            found.append(r)
            if len(found) >= ROUTE_CANDIDATES:
                break
    if not found:
        raise UserError("%s: no route of %.0f m with an intersection%s between its places: check the town%s"
                        % (town.name, MIN_ROUTE_M, " at %s" % ",".join(through) if through else "",
                           " and --through" if through else ""))
    rarest = min(("LEFT", "RIGHT", "STRAIGHT"), key=lambda c: counts.get(c, 0))
    best = max(found, key=lambda r: sum(m.command.name == rarest for m in r.manoeuvres))
    for m in best.manoeuvres:
        counts[m.command.name] = counts.get(m.command.name, 0) + 1
    return best


def manoeuvre_key(route: Route, m) -> Tuple[str, int, str]:
    """(intersection, approach heading in whole degrees rounded to 10, command): one turn of the town."""
    _, _, yaw = route.pose_at(max(0.0, m.s_path_m - 6.0))
    return m.node, int(round(math.degrees(yaw) / 10.0)) * 10 % 360, m.command.name


class ManoeuvreCover:
    """All routes between the town's places (of at least MIN_ROUTE_M) by the manoeuvres they hold; each
    ``pick`` takes a route with the manoeuvre driven least so far. Shortest-path routes between random
    places hardly ever take some turns (in town1, 10 of 2,450 place pairs turn right at F from the
    diagonal road), and a model never shown a turn cannot drive it."""

    def __init__(self, town: Town, through: Sequence[str] = (), avoid: Set[Tuple[str, str]] = frozenset()) -> None:
        self.by_key: Dict[Tuple[str, int, str], List[Tuple[str, str]]] = {}
        self.keys_of: Dict[Tuple[str, str], List[Tuple[str, int, str]]] = {}
        names = sorted(town.places)
        for a in names:
            for b in names:
                if a == b or (a, b) in avoid:
                    continue
                try:
                    r = town.route(a, b)
                except UserError:  # Town.route: no U-turn-free route between these two
                    continue
                if r.length_m < MIN_ROUTE_M or not r.manoeuvres:
                    continue
                keys = [manoeuvre_key(r, m) for m in r.manoeuvres]
                if through:  # balance only the manoeuvres asked for
                    keys = [k for k in keys if _wanted(k[0], k[2], through)]
                    if not keys:
                        continue
                self.keys_of[(a, b)] = keys
                for k in keys:
                    self.by_key.setdefault(k, []).append((a, b))
        if not self.by_key:
            raise UserError("%s: no route of %.0f m with an intersection%s: check the town and --through"
                            % (town.name, MIN_ROUTE_M, " at %s" % ",".join(through) if through else ""))
        self.counts: Dict[Tuple[str, int, str], int] = {k: 0 for k in self.by_key}

    def pick(self, town: Town, rng: np.random.Generator) -> Route:
        low = min(self.counts.values())
        rare = sorted(k for k, n in self.counts.items() if n == low)
        key = rare[int(rng.integers(len(rare)))]
        pairs = self.by_key[key]
        a, b = pairs[int(rng.integers(len(pairs)))]
        for k in self.keys_of[(a, b)]:
            self.counts[k] += 1
        return town.route(a, b)


def drive_episode(town: Town, route: Route, renderer: Renderer, writer, rng: np.random.Generator, *,
                  fps: float, speed_limit_mps: float, max_frames: int, expert_cfg: ExpertConfig,
                  params: VehicleParams = None, traffic: Optional[Traffic] = None,
                  end_radius_m: float = 0.0) -> Dict[str, float]:
    """Drive one route with the expert, writing every frame through ``writer``; returns a summary. With
    ``traffic``, the cars move on the same clock, are drawn, and the expert brakes for the one ahead."""
    params = params or VehicleParams()
    vehicle = BicycleModel(params)
    x, y, yaw = route.pose_at(0.0)
    vehicle.reset(x, y, yaw, speed_mps=float(rng.uniform(0.0, 1.5)))
    expert = Expert(route, params, expert_cfg, rng=rng, speed_limit_mps=speed_limit_mps,
                    noise=expert_cfg.noise_fraction > 0 or expert_cfg.speed_noise_fraction > 0)
    dt = 1.0 / fps
    substeps = max(1, int(round(dt / PHYSICS_DT_S)))
    timeout_s = TIMEOUT_S_PER_M * route.length_m + 5.0
    frames = perturbed = 0
    outcome = "goal"
    max_lat = 0.0
    car_ahead = 0
    while True:
        st = vehicle.state
        ego = (st.x_m, st.y_m, st.yaw_rad)
        gap = traffic.gap_ahead_m(ego) if traffic is not None else None
        cap = traffic.speed_cap_mps(ego) if traffic is not None else None
        act = expert.act(st, dt, gap_ahead_m=gap, speed_cap_mps=cap)
        car_ahead += gap is not None
        if traffic is not None:
            image = renderer.render(st.x_m, st.y_m, st.yaw_rad, t_s=st.t_s, others=traffic.prisms())
        else:
            image = renderer.render(st.x_m, st.y_m, st.yaw_rad, t_s=st.t_s)
        lat_deg, lon_deg = town.to_geodetic(st.x_m, st.y_m)
        writer.write(image, LabelRow(t_s=st.t_s, steer=act.steer, throttle=act.throttle, brake=act.brake,
                                     speed_mps=st.speed_mps, command=int(act.command), lat_deg=lat_deg,
                                     lon_deg=lon_deg, course_deg=st.heading_deg, source="expert",
                                     perturbed=act.perturbed))
        frames += 1
        perturbed += act.perturbed
        max_lat = max(max_lat, abs(act.lateral_m))
        if expert.done:
            break
        if end_radius_m > 0.0 and math.hypot(st.x_m - route.path[-1][0], st.y_m - route.path[-1][1]) <= end_radius_m:
            break
        if max_frames and frames >= max_frames:
            outcome = "frames"
            break
        if st.t_s > timeout_s:
            outcome = "timeout"
            break
        if not town.on_road(st.x_m, st.y_m):
            outcome = "off_road"
            break
        for _ in range(substeps):
            vehicle.step(act.steer_applied, act.throttle_applied, dt / substeps)
            if traffic is not None:
                s = vehicle.state
                traffic.step(dt / substeps, ego=(s.x_m, s.y_m, s.yaw_rad), ego_speed_mps=s.speed_mps)
        s = vehicle.state
        if traffic is not None and traffic.collision((s.x_m, s.y_m, s.yaw_rad), COLLISION_M):
            outcome = "collision"
            break
    met = [e for e in traffic.encounters() if e["met"]] if traffic is not None else []
    return {"frames": frames, "perturbed": perturbed, "car_ahead": car_ahead, "outcome": outcome,
            "road_users_met": len(met), "road_users_stopped_for": sum(bool(e["truck_stopped"]) for e in met),
            "route_m": route.length_m,
            "progress_m": expert.s_m, "max_lateral_m": max_lat, "sim_s": vehicle.state.t_s}


def bench_pairs(town: Town, per_task: int) -> Set[Tuple[str, str]]:
    """The start/goal pairs ``sitl bench`` drives in ``town`` (corl2017 suite, seed 0) with
    --episodes-per-task 1 .. ``per_task``: ``--skip-bench-routes`` keeps them out of the data."""
    if per_task <= 0:
        return set()
    from sitl.bench import make_tasks

    return {(t.start, t.goal) for n in range(1, per_task + 1) for t in make_tasks(town, "corl2017", n, 0)}


def _check_policy_args(args: argparse.Namespace) -> None:
    """``--policy``: the model exists; the expert-only options are not given with it."""
    path = Path(args.policy).expanduser()
    if not path.is_file():
        raise UserError("--policy %s: no such model file: give an exported .onnx model" % args.policy)
    if not (0.0 <= args.expert_share < 1.0):
        raise UserError("--expert-share %g: give 0 (the policy always drives) .. below 1" % args.expert_share)
    if not (0.0 <= args.takeover_lateral <= 1.0):
        raise UserError("--takeover-lateral %g: give 0 (never) .. 1 m" % args.takeover_lateral)
    if args.fps or args.end_radius or args.speed_noise_fraction:
        raise UserError("--policy: the closed loop runs at the vehicle config's camera rate to the goal, without "
                        "speed noise: drop --fps, --end-radius and --speed-noise-fraction")


def refuse_heldout(town: Town, allow: bool) -> None:
    """One line, unless ``allow``, when ``town`` is held out (``sitl.towngen.town_split``)."""
    from sitl.towngen import HELDOUT_FIRST_SEED, town_split

    if town_split(town) == "held-out" and not allow:
        raise UserError("sitl collect: %s is held out (docs/heldout.md: generated seeds >= %d and town2 are for "
                        "testing only): collect in a training town (town1, town4, gen:SEED with SEED < %d) or pass "
                        "--allow-heldout for an evaluation set" % (town.name, HELDOUT_FIRST_SEED, HELDOUT_FIRST_SEED))


def _run_name(out: Path, town: str, weather: str, seed: int, episode: int) -> Path:
    base = "%s_%s_s%d_e%03d" % (town, weather, seed, episode)
    p = out / base
    k = 1
    while p.exists():
        p = out / ("%s_%d" % (base, k))
        k += 1
    return p


def main_collect(args: argparse.Namespace) -> int:
    if args.episodes < 1:
        raise UserError("--episodes %d: give at least 1" % args.episodes)
    if args.frames_per_episode < 0:
        raise UserError("--frames-per-episode %d: give 0 (until the goal) or more" % args.frames_per_episode)
    if not (0.0 <= args.noise_fraction <= 0.5):
        raise UserError("--noise-fraction %g: give 0 (no noise) .. 0.5 (more leaves too little clean driving)"
                        % args.noise_fraction)
    if not (0 <= args.traffic <= 30):
        raise UserError("--traffic %d: give 0 (no other cars) .. 30" % args.traffic)
    if not (0.0 <= args.lead_cars <= 1.0) or (args.lead_cars and not args.traffic):
        raise UserError("--lead-cars %g: give a share 0 .. 1, with --traffic N" % args.lead_cars)
    stopped_share = float(getattr(args, "stopped_cars", 0.0) or 0.0)
    people_share = float(getattr(args, "pedestrians", 0.0) or 0.0)
    for flag, v in (("--stopped-cars", stopped_share), ("--pedestrians", people_share)):
        if not (0.0 <= v <= 1.0):
            raise UserError("%s %g: give a share of the episodes, 0 .. 1" % (flag, v))
    if (stopped_share or people_share) and getattr(args, "policy", ""):
        raise UserError("--stopped-cars/--pedestrians: expert collection only: drop them with --policy")
    if not (1 <= args.jpeg_quality <= 100):
        raise UserError("--jpeg-quality %d: give 1 .. 100" % args.jpeg_quality)
    town = load_town(args.town)
    refuse_heldout(town, bool(getattr(args, "allow_heldout", False)))
    through = [n.strip().upper() for n in args.through.split(",") if n.strip()]
    unknown = [n for n in through if n.split(":")[0] not in town.intersections or
               (":" in n and n.split(":", 1)[1] not in ("LEFT", "RIGHT", "STRAIGHT"))]
    if unknown:
        raise UserError("--through %s: give intersections of %s (%s), each optionally :LEFT, :RIGHT or :STRAIGHT"
                        % (",".join(unknown), town.name, ",".join(sorted(town.intersections))))
    weathers = parse_weathers(args.weathers)
    policy = str(getattr(args, "policy", "") or "")
    overrides = list(getattr(args, "overrides", []) or [])
    if policy:
        _check_policy_args(args)
        overrides = ['policy.providers=["CPUExecutionProvider"]'] + overrides  # as sitl bench runs it here
    cfg = load_vehicle_config(args.vehicle, overrides)
    fps = args.fps or cfg.camera.fps
    if not (0.5 <= fps <= 100.0):
        raise UserError("--fps %g: give 0.5 .. 100 frames per second" % fps)
    cam = CameraParams.from_config(cfg.camera)
    lo, hi = parse_cruise(getattr(args, "cruise", ""), cfg.limits.speed_limit_mps)
    snf = float(getattr(args, "speed_noise_fraction", 0.0))
    if not (0.0 <= snf <= 0.5):
        raise UserError("--speed-noise-fraction %g: give 0 (none) .. 0.5" % snf)
    end_radius = float(getattr(args, "end_radius", 0.0))
    if not (0.0 <= end_radius <= 10.0):
        raise UserError("--end-radius %g: give 0 (drive to the goal) .. 10 m" % end_radius)
    expert_cfg = ExpertConfig(noise_fraction=float(args.noise_fraction), cruise_min_mps=lo, cruise_max_mps=hi,
                              speed_noise_fraction=snf)
    out = Path(args.out).expanduser()
    if out.exists() and not out.is_dir():
        raise UserError("%s: exists and is not a folder: give --out a folder" % out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    avoid = bench_pairs(town, int(getattr(args, "skip_bench_routes", 0) or 0))
    cover = ManoeuvreCover(town, through, avoid) if args.cover else None
    renderers: Dict[str, Renderer] = {}
    camera_meta = dict(cam.as_dict(), crop_top=cfg.camera.crop_top, crop_bottom=cfg.camera.crop_bottom, fps=fps,
                       source="sitl")
    totals: List[Tuple[str, Dict]] = []
    manoeuvres: Dict[str, int] = {}
    t0 = time.perf_counter()

    def pick() -> Route:
        if cover is not None:
            r = cover.pick(town, rng)
            for m in r.manoeuvres:
                manoeuvres[m.command.name] = manoeuvres.get(m.command.name, 0) + 1
            return r
        return _pick_route(town, rng, manoeuvres, through, avoid)

    if policy:
        from sitl.dagger import collect_on_policy, summary_line

        totals = collect_on_policy(args, town, weathers, cfg, expert_cfg, out, pick, camera_meta, _run_name)
        print(summary_line(totals, time.perf_counter() - t0, out))
        return 0
    for ep in range(args.episodes):
        weather = weathers[ep % len(weathers)]
        if weather.name not in renderers:
            renderers[weather.name] = Renderer(town, weather, cam)
        route = pick()
        traffic = None
        lead = stopped = person = False
        if args.traffic or stopped_share or people_share:
            x0, y0, _ = route.pose_at(0.0)
            trng = random.Random("collect/%d/%d" % (args.seed, ep))
            traffic = Traffic(town, args.traffic, trng, (x0, y0))
            if args.traffic and trng.random() < args.lead_cars:  # a slower car 4-8 m ahead on the truck's route
                add_lead_car(traffic, route, trng, ahead_m=LEAD_AHEAD_M)
                lead = True
            # Drawn only when asked for, after the lead car: the data of the older options stays as it was.
            if stopped_share and trng.random() < stopped_share:
                add_stopped_car(traffic, route, trng, ahead_m=ROAD_USER_AHEAD_M)
                stopped = True
            if people_share and trng.random() < people_share:
                add_crossing_person(traffic, route, trng, ahead_m=ROAD_USER_AHEAD_M)
                person = True
        meta = {"town": town.name, "weather": weather.name, "episode": ep, "seed": args.seed,
                "route": {"start": route.start.name, "goal": route.goal.name, "length_m": round(route.length_m, 2),
                          "commands": [m.command.name for m in route.manoeuvres]},
                "expert": {"noise_fraction": expert_cfg.noise_fraction, "fps": fps,
                           "speed_noise_fraction": expert_cfg.speed_noise_fraction, "end_radius_m": end_radius,
                           "cruise_mps": [expert_cfg.cruise_min_mps, expert_cfg.cruise_max_mps]}, "traffic": args.traffic,
                "lead_car": lead, "stopped_car": stopped, "person_crossing": person}
        with RunWriter(_run_name(out, town.name, weather.name, args.seed, ep), camera=camera_meta,
                       vehicle=cfg.name, extra_meta=meta, jpeg_quality=args.jpeg_quality) as writer:
            summary = drive_episode(town, route, renderers[weather.name], writer, rng, fps=fps,
                                    speed_limit_mps=cfg.limits.speed_limit_mps, max_frames=args.frames_per_episode,
                                    expert_cfg=expert_cfg, traffic=traffic, end_radius_m=end_radius)
            path = writer.path
        totals.append((str(path), summary))
        log.info("episode %d %s %s -> %s: %s", ep, weather.name, route.start.name, route.goal.name, summary)
    wall = time.perf_counter() - t0
    frames = sum(s["frames"] for _, s in totals)
    off = sum(s["outcome"] == "off_road" for _, s in totals)
    hit = sum(s["outcome"] == "collision" for _, s in totals)
    met = sum(s["road_users_met"] for _, s in totals)
    if cover is not None:
        driven = sum(n > 0 for n in cover.counts.values())
        print("sitl collect: --cover drove %d of the town's %d manoeuvres (intersection, approach, command)"
              % (driven, len(cover.counts)))
    print("sitl collect: %d episodes, %d frames (%.0f%% perturbed, %d with a car ahead), intersections %s, "
          "%s%d off-road, %d collisions, %.1f s (%.0f frames/s) -> %s"
          % (len(totals), frames, 100.0 * sum(s["perturbed"] for _, s in totals) / max(frames, 1),
             sum(s["car_ahead"] for _, s in totals),
             " ".join("%s=%d" % kv for kv in sorted(manoeuvres.items())),
             "%d stopped cars and people met (stopped for %d), " % (met, sum(s["road_users_stopped_for"] for _, s in totals))
             if stopped_share or people_share else "", off, hit, wall, frames / max(wall, 1e-9),
             out))
    return 0

