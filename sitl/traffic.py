"""Other cars for ``navigation_dynamic`` and for data collection with traffic.

Each car drives a planner route on its lane centre at its own cruise speed, and a new route from where the
last one ended. Cars react the way CARLA's autopilot cars do in the CoRL 2017 benchmark, simply:

* following: a car slows down and stops behind whatever is in its lane ahead of it, the truck or another
  car going its way (:func:`blocking_gap_m`, a corridor along its heading);
* crossing: where its path and a crossing agent's path would come within ``CONFLICT_M`` in the next
  ``HORIZON_S`` (both moving on as they are: cars along their routes, the truck straight on), it waits.
  The truck always has the right of way (it is the truck's job not to drive into cars); of two cars, the
  one with the higher index waits, so they never deadlock.

The same corridor test (:func:`blocking_gap_m`) is what ``sitl collect``'s expert uses to brake for the car
ahead of it, so the recorded data shows the behaviour the benchmark asks for.

A lead car (:func:`add_lead_car`: ``sitl collect --lead-cars``, DAgger's, ``sitl bench``'s follow suite) is
one more car on the truck's own route, a little ahead of its start and slower than the truck's cruise.
"""
import math
import random
from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np

from firmware_bridge.errors import UserError
from sitl.world import LANE_WIDTH_M

# Cruise speeds: a light town at the ego's pace (the expert cruises 1.2-2.5 m/s).
CRUISE_MPS = (1.0, 2.0)
# A lead car (sitl collect --lead-cars): slower than the truck's cruise (1.2-2.8 m/s), so it catches up and follows.
LEAD_CAR_MPS = (0.5, 1.2)
# What a car (or the expert) looks at: agents whose centre is ahead within LOOK_AHEAD_M and within a
# corridor of half-width CORRIDOR_HALF_M (+ CORRIDOR_GROWTH per metre ahead, for curves) of its heading.
# The opposite lane's centre is LANE_WIDTH_M to the left, outside the corridor at every distance looked at.
LOOK_AHEAD_M = 3.0
CORRIDOR_HALF_M = 0.5
CORRIDOR_GROWTH = 0.12
# Stop with this much between centres (a 0.9 m car, a 0.75 m truck, plus a margin), and from there
# speed up in proportion to the gap until LOOK_AHEAD_M.
STOP_GAP_M = 1.3
ACCEL_MPS2 = 1.5
BRAKE_MPS2 = 4.0
# Crossing conflicts: predicted paths sampled every HORIZON_STEP_S for HORIZON_S, closer than CONFLICT_M;
# only agents within CONFLICT_RANGE_M are checked (the cost stays ~ the number of cars).
HORIZON_S = 2.0
HORIZON_STEP_S = 0.25
CONFLICT_M = 0.9
CONFLICT_RANGE_M = 4.0
Pose = Tuple[float, float, float]
_TS = np.arange(0.0, HORIZON_S + 1e-9, HORIZON_STEP_S)

assert CORRIDOR_HALF_M + CORRIDOR_GROWTH * LOOK_AHEAD_M < LANE_WIDTH_M - 0.1


def blocking_gap_m(me: Pose, other: Pose, *, ignore_oncoming: bool = True) -> Optional[float]:
    """Distance ahead (m, along ``me``'s heading) of ``other`` if it is in ``me``'s corridor, else None.
    With ``ignore_oncoming``, an agent heading the other way is ignored (it is in its own lane)."""
    x, y, yaw = me
    c, s = math.cos(yaw), math.sin(yaw)
    ox, oy = other[0] - x, other[1] - y
    ahead = ox * c + oy * s
    if ahead <= 0.0 or ahead > LOOK_AHEAD_M:
        return None
    if abs(-ox * s + oy * c) > CORRIDOR_HALF_M + CORRIDOR_GROWTH * ahead:
        return None
    if ignore_oncoming and math.cos(other[2] - yaw) < -0.7:
        return None
    return ahead


def speed_for_gap(cruise_mps: float, gap_m: Optional[float]) -> float:
    """The speed to hold with an agent ``gap_m`` ahead in the corridor (None: nothing ahead)."""
    if gap_m is None:
        return cruise_mps
    if gap_m <= STOP_GAP_M:
        return 0.0
    return cruise_mps * min(1.0, (gap_m - STOP_GAP_M) / (LOOK_AHEAD_M - STOP_GAP_M))


@dataclass
class Car:
    route: object  # sitl.world.Route
    s_m: float
    cruise_mps: float
    speed_mps: float = 0.0

    def pose(self) -> Pose:
        return self.route.pose_at(self.s_m)

    def path_ahead(self, speed_mps: float) -> np.ndarray:
        """(len(_TS), 2) positions along its route at ``speed_mps`` over the prediction horizon."""
        return route_points(self.route, self.s_m + speed_mps * _TS)


def route_points(route, s_m: np.ndarray) -> np.ndarray:
    """Lane-centre points of a ``sitl.world.Route`` at arclengths ``s_m`` (vectorised ``pose_at``)."""
    if hasattr(route, "path") and hasattr(route, "s"):
        i = np.clip(np.searchsorted(route.s, s_m), 0, len(route.s) - 1)
        return route.path[i, :2]
    return np.array([route.pose_at(float(v))[:2] for v in s_m])


def straight_ahead(pose: Pose, speed_mps: float) -> np.ndarray:
    x, y, yaw = pose
    d = speed_mps * _TS
    return np.stack([x + d * math.cos(yaw), y + d * math.sin(yaw)], axis=1)


def crossing(me: Pose, other: Pose, oncoming: bool = False) -> bool:
    """``other`` is ahead of ``me`` and crosses its way (neither following nor oncoming); with ``oncoming``,
    or comes the other way."""
    x, y, yaw = me
    ahead = (other[0] - x) * math.cos(yaw) + (other[1] - y) * math.sin(yaw)
    c = math.cos(other[2] - yaw)
    return ahead > 0.0 and (c < 0.7 if oncoming else abs(c) < 0.7)


def add_lead_car(traffic: "Traffic", route, rng: random.Random, ahead_m: Tuple[float, float],
                 speed_mps: Tuple[float, float] = LEAD_CAR_MPS) -> Car:
    """Append a lead car to ``traffic``: on ``route`` (the truck's own), ``ahead_m`` (drawn uniformly) ahead of
    its start, cruising at a speed drawn from ``speed_mps`` (slower than the truck's), so the truck catches
    up and has to follow it. ``rng`` draws the speed, then the distance (in that order: ``sitl collect``'s
    data for a seed depends on it). Cars keep 2 * STOP_GAP_M between them at placement (``Traffic``): a
    random car that close to the lead car is dropped (the list order of the others is kept). With the
    default 12 m clearance from the truck's start and a lead car at most 9 m ahead (collect, DAgger) none
    ever is; ``sitl bench``'s follow suite places it 10-20 m ahead, where one can be."""
    v = rng.uniform(*speed_mps)
    lead = Car(route, rng.uniform(*ahead_m), v, v)
    x, y, _ = lead.pose()
    traffic.cars = [c for c, (cx, cy, _) in zip(traffic.cars, traffic.poses())
                    if math.hypot(cx - x, cy - y) >= 2.0 * STOP_GAP_M]
    traffic.cars.append(lead)
    return lead


class Traffic:
    """``n`` cars on random planner routes of ``town``, none starting within ``clear_m`` of ``avoid_xy``.

    ``yield_oncoming``: a car also waits for the truck coming the other way where their paths would meet
    (the same CONFLICT_M test as for crossing agents). Without it (navigation_dynamic, collect: their runs
    of record were made so) a truck turning left across the oncoming lane at a junction, where the car
    goes on towards the road the truck leaves, is taken for one in its own lane until they nearly touch:
    neither waits (the expert does not brake for oncoming cars), and they collide. ``sitl bench``'s follow
    suite turns it on."""

    def __init__(self, town, n: int, rng: random.Random, avoid_xy: Tuple[float, float], clear_m: float = 12.0,
                 attempts: int = 400, yield_oncoming: bool = False) -> None:
        self.town, self.rng = town, rng
        self.yield_oncoming = yield_oncoming
        self.cars: List[Car] = []
        names = sorted(town.places)
        for _ in range(attempts):
            if len(self.cars) >= n:
                break
            a, b = rng.sample(names, 2)
            try:
                r = town.route(a, b)
            except UserError:  # Town.route: no U-turn-free route between them: try another pair
                continue
            x, y, _ = r.pose_at(0.0)
            if math.hypot(x - avoid_xy[0], y - avoid_xy[1]) >= clear_m and all(
                    math.hypot(x - cx, y - cy) >= 2.0 * STOP_GAP_M for cx, cy, _ in self.poses()):
                v = rng.uniform(*CRUISE_MPS)
                self.cars.append(Car(r, 0.0, v, v))

    def step(self, dt_s: float, ego: Optional[Pose] = None, ego_speed_mps: float = 0.0) -> None:
        """Advance every car ``dt_s``: each keeps its distance to what is ahead of it and waits for agents
        crossing its way (the truck at ``ego`` moving at ``ego_speed_mps`` included)."""
        poses = self.poses()
        wants = []
        for i, car in enumerate(self.cars):
            me = poses[i]
            gap = blocking_gap_m(me, ego, ignore_oncoming=False) if ego is not None else None
            for j, other in enumerate(poses):
                if j != i and math.cos(other[2] - me[2]) > 0.7:  # following a car going its way
                    g = blocking_gap_m(me, other)
                    if g is not None:
                        gap = g if gap is None else min(gap, g)
            want = speed_for_gap(car.cruise_mps, gap)
            if want > 0.0 and self._must_wait(i, me, poses, ego, ego_speed_mps):
                want = 0.0
            wants.append(want)
        for car, want in zip(self.cars, wants):
            if want < car.speed_mps:
                car.speed_mps = max(want, car.speed_mps - BRAKE_MPS2 * dt_s)
            else:
                car.speed_mps = min(want, car.speed_mps + ACCEL_MPS2 * dt_s)
            car.s_m += car.speed_mps * dt_s
            if car.s_m >= car.route.length_m:  # arrived: carry on from its goal
                self._new_route(car)

    def _must_wait(self, i: int, me: Pose, poses: List[Pose], ego: Optional[Pose], ego_speed_mps: float) -> bool:
        """Would car ``i``, going on, come within CONFLICT_M of an agent crossing its way that has the right
        of way (the truck, or a car with a lower index)?"""
        others = []
        if ego is not None:
            others.append((ego, None))
        others += [(poses[j], j) for j in range(i)]
        mine = None
        for pose, j in others:
            if math.hypot(pose[0] - me[0], pose[1] - me[1]) > CONFLICT_RANGE_M or \
                    not crossing(me, pose, oncoming=j is None and self.yield_oncoming):
                continue
            if mine is None:  # as if it went on at (at least half) its cruise speed
                car = self.cars[i]
                mine = car.path_ahead(max(car.speed_mps, 0.5 * car.cruise_mps))
            theirs = straight_ahead(pose, ego_speed_mps) if j is None else \
                self.cars[j].path_ahead(self.cars[j].speed_mps)
            if float(np.min(np.hypot(*(mine - theirs).T))) < CONFLICT_M:
                return True
        return False

    def _new_route(self, car: Car) -> None:
        goal = car.route.goal.name
        names = [p for p in sorted(self.town.places) if p != goal]
        for _ in range(20):
            try:
                car.route, car.s_m = self.town.route(goal, self.rng.choice(names)), 0.0
                return
            except UserError:  # Town.route: no U-turn-free route there: try another destination
                continue
        car.s_m = car.route.length_m  # nowhere to go from here: park at the goal

    def poses(self) -> List[Pose]:
        return [c.pose() for c in self.cars]

    def prisms(self) -> list:
        from sitl.render import car_prisms

        out = []
        for x, y, yaw in self.poses():
            out += car_prisms(x, y, yaw)
        return out

    def nearest_m(self, x_m: float, y_m: float) -> float:
        return min((math.hypot(x - x_m, y - y_m) for x, y, _ in self.poses()), default=math.inf)

    def gap_ahead_m(self, ego: Pose) -> Optional[float]:
        """Distance to the nearest car in ``ego``'s corridor (what the expert brakes for), or None."""
        gaps = [g for g in (blocking_gap_m(ego, p) for p in self.poses()) if g is not None]
        return min(gaps) if gaps else None

