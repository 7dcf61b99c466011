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

Road users the truck must stop for (issue 31; ``sitl bench``'s road_users tasks, ``sitl collect
--stopped-cars/--pedestrians``), each placed on the truck's own route and measured by whether the truck met it
and stopped for it (:meth:`Traffic.encounters`):

* a stopped car (:func:`add_stopped_car`): broken down in the truck's lane. It sits until the truck has been
  within ``STOPPED_WAKE_M`` of it for its hold time (5-8 s), then drives off along the truck's route. There is
  no passing (the CoRL benchmark has none): a truck that does not stop drives into it, one that stops waits
  and goes on behind it;
* a person crossing (:func:`add_crossing_person`): an adult (full size: the truck meets real people, not
  1/5 ones) standing on the pavement at a point of the route, mid-block or just past a junction, who does
  not wait for a gap: they step out when the truck, going on at its speed, would reach their path just as
  they reach its lane (or once it has stopped within ``PERSON_STOPPED_TRUCK_M``), walk across at their own
  pace and walk on away from the road. A truck that does not react hits them at any speed; one that brakes
  waits and goes on once they are across its lane.

The expert stops for both (:meth:`Traffic.stop_distance_m`, a braking law on the distance along its route)
and slows to ``PERSON_CAUTION_MPS`` passing a person waiting at the kerb, as a careful driver does.
"""
import math
import random
from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

import numpy as np

from firmware_bridge.errors import UserError
from sitl.tasks import ROAD_USER_TASKS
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

# The truck's body around its reference point (the rear axle, sitl.vehicle): the X-Maxx is 0.75 m long and 0.6 m
# wide, its rear bumper ~0.15 m behind the axle, its front bumper ~0.6 m ahead (sitl.render's bonnet ends 0.54 m
# ahead of the axle). A person touches it within PERSON_RADIUS_M of that box.
TRUCK_REAR_M = 0.15
TRUCK_FRONT_M = 0.6
TRUCK_HALF_WIDTH_M = 0.3
# Stopped cars: the hold clock starts when the truck is this close (rear axle to the car's centre; the expert
# stops STOPPED_STOP_GAP_M behind it), and the car sits for a hold drawn from STOPPED_HOLD_S. A truck that does
# not brake reaches it within the hold from any speed above 0.3 m/s ((3.0 - 0.6) m / 5 s = 0.48 m/s, and the
# model without its speed governor drives at ~0.55 m/s).
STOPPED_WAKE_M = 3.0
STOPPED_HOLD_S = (5.0, 8.0)
STOPPED_STOP_GAP_M = 1.5  # centre to rear axle: 0.45 m half car + 0.6 m of truck ahead of the axle + ~0.45 m
STOPPED_TRUCK_MPS = 0.05  # "stood still" for the encounter record
# People: adults at full size (1.6-1.85 m: the truck's paths and campus have real people, not 1/5 ones),
# walking 0.8-1.4 m/s (an adult's pace), from PERSON_KERB_M beyond one kerb to as far beyond the other, then on
# away from the road for PERSON_WALK_ON_M.
PERSON_HEIGHT_M = (1.6, 1.85)
PERSON_MPS = (0.8, 1.4)
PERSON_RADIUS_M = 0.2  # half the shoulders (0.45 m) and a little
PERSON_KERB_M = (0.4, 0.9)
PERSON_WALK_ON_M = 2.5
# A person steps out once the truck, at its speed (at least PERSON_TRIGGER_MIN_MPS), would reach their path
# within the time they need to reach the middle of its lane: a truck that does not react meets them there. A
# truck stopped within PERSON_STOPPED_TRUCK_M of their path is let by as well (they cross in front of it).
PERSON_TRIGGER_MIN_MPS = 0.3
PERSON_STOPPED_TRUCK_M = 4.0
# The expert: stops with its front PERSON_STOP_MARGIN_M (plus the person's radius) before the person's path and
# waits until they are PERSON_CLEAR_M past the edge of its lane; within PERSON_CAUTION_M of a person waiting at
# the kerb (within PERSON_CAUTION_LATERAL_M of its lane centre) it slows to PERSON_CAUTION_MPS.
PERSON_STOP_MARGIN_M = 0.4
PERSON_CLEAR_M = 0.35
PERSON_CAUTION_M = 8.0
PERSON_CAUTION_LATERAL_M = 3.0
PERSON_CAUTION_MPS = 1.2
# The expert's braking law for what it stops for: the speed from which it stops in the distance left at this
# deceleration (firm for a person stepping out, the comfortable 1.5 m/s^2 of sitl.expert for a car).
STOP_DECEL_PERSON_MPS2 = 2.5
STOP_DECEL_CAR_MPS2 = 1.5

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
    # A stopped car (add_stopped_car): parked until hold_s after the truck first came within STOPPED_WAKE_M.
    parked: bool = False
    hold_s: float = 0.0
    woken_t_s: Optional[float] = None
    met: bool = False  # the truck came within STOPPED_WAKE_M while it was parked
    truck_stopped: bool = False  # ... and stood still (below STOPPED_TRUCK_MPS) there before it drove off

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


def speed_to_stop(distance_m: float, decel_mps2: float) -> float:
    """The highest speed from which the truck stops within ``distance_m`` at ``decel_mps2`` (0 at or past it)."""
    return math.sqrt(2.0 * decel_mps2 * distance_m) if distance_m > 0.0 else 0.0


def truck_touches(ego: Pose, x_m: float, y_m: float, radius_m: float) -> bool:
    """Is a round body of ``radius_m`` at (x_m, y_m) in contact with the truck's box at ``ego``?"""
    c, s = math.cos(ego[2]), math.sin(ego[2])
    dx, dy = x_m - ego[0], y_m - ego[1]
    along, across = dx * c + dy * s, -dx * s + dy * c
    ex = max(-TRUCK_REAR_M - along, 0.0, along - TRUCK_FRONT_M)
    ey = max(abs(across) - TRUCK_HALF_WIDTH_M, 0.0)
    return math.hypot(ex, ey) < radius_m


@dataclass
class Person:
    """A person crossing the truck's route at arclength ``s_cross_m``: from ``start`` to ``end`` (both off the
    road), then on for PERSON_WALK_ON_M. ``side`` = +1 if they start left of the truck's lane (and cross the
    oncoming lane first), -1 from the right."""

    route: object  # the truck's sitl.world.Route
    s_cross_m: float
    start: Tuple[float, float]
    end: Tuple[float, float]
    side: float
    speed_mps: float
    height_m: float
    bgr: Tuple[int, int, int]
    walked_m: float = 0.0
    state: str = "waiting"  # waiting | walking | gone (walked on past the far pavement)
    met: bool = False  # they stepped out in front of the truck
    truck_stopped: bool = False  # ... and the truck stood still before their path while they were in its way

    @property
    def length_m(self) -> float:
        return math.hypot(self.end[0] - self.start[0], self.end[1] - self.start[1])

    @property
    def heading_rad(self) -> float:
        return math.atan2(self.end[1] - self.start[1], self.end[0] - self.start[0])

    def pose(self) -> Pose:
        h = self.heading_rad
        return self.start[0] + self.walked_m * math.cos(h), self.start[1] + self.walked_m * math.sin(h), h

    def lateral_m(self) -> float:
        """Where they are across the truck's lane: + left of its centre line at the crossing."""
        x, y, _ = self.pose()
        cx, cy, ch = self.route.pose_at(self.s_cross_m)
        return -(x - cx) * math.sin(ch) + (y - cy) * math.cos(ch)

    def in_the_way(self, lane_width_m: float) -> bool:
        """Walking and not yet PERSON_CLEAR_M past the far edge of the truck's lane."""
        if self.state != "walking":
            return False
        far = lane_width_m / 2.0 + PERSON_CLEAR_M
        return self.lateral_m() * -self.side < far

    def to_lane_centre_s(self) -> float:
        """Seconds they need from where they stand to the middle of the truck's lane."""
        return max(self.lateral_m() * self.side, 0.0) / self.speed_mps


def add_stopped_car(traffic: "Traffic", route, rng: random.Random, ahead_m: Tuple[float, float],
                    hold_s: Tuple[float, float] = STOPPED_HOLD_S, cruise_mps: Tuple[float, float] = CRUISE_MPS) -> Car:
    """Append a car stopped in the truck's lane on ``route``, ``ahead_m`` (drawn) ahead of its start: it sits
    until the truck has been within STOPPED_WAKE_M for ``hold_s`` (drawn), then drives on along ``route`` at a
    cruise drawn from ``cruise_mps``. ``rng`` draws the distance, the hold and the cruise, in that order. Random
    cars within 2 * STOP_GAP_M of it are dropped, as for a lead car."""
    s = rng.uniform(*ahead_m)
    hold = rng.uniform(*hold_s)
    v = rng.uniform(*cruise_mps)
    car = Car(route, s, v, 0.0, parked=True, hold_s=hold)
    _place(traffic, car)
    return car


def add_crossing_person(traffic: "Traffic", route, rng: random.Random, ahead_m: Tuple[float, float],
                        junction_share: float = 0.5) -> Person:
    """Append a person who crosses ``route`` (the truck's): with probability ``junction_share`` just past the
    route's first junction (2-5 m after it, where the truck turns or goes on into the next road), else
    mid-block ``ahead_m`` (drawn) along it; from the left or the right pavement, at their own pace and height.
    ``rng`` draws, in this order: junction or not, the place, the side, the pavement offsets, the pace, the
    height, the colours."""
    town = traffic.town
    junction = rng.random() < junction_share
    s_mid = rng.uniform(*ahead_m)
    s_j = rng.uniform(2.0, 5.0)
    firsts = [m.s_path_m for m in route.manoeuvres if m.s_path_m + s_j < route.length_m - 6.0]
    s_cross = firsts[0] + s_j if junction and firsts and firsts[0] + s_j >= 6.0 else s_mid
    s_cross = min(s_cross, max(route.length_m - 6.0, 0.5 * route.length_m))
    side = 1.0 if rng.random() < 0.5 else -1.0
    kerb_a, kerb_b = rng.uniform(*PERSON_KERB_M), rng.uniform(*PERSON_KERB_M)
    speed = rng.uniform(*PERSON_MPS)
    height = rng.uniform(*PERSON_HEIGHT_M)
    jacket = PERSON_JACKETS_BGR[int(rng.random() * len(PERSON_JACKETS_BGR)) % len(PERSON_JACKETS_BGR)]
    cx, cy, ch = route.pose_at(s_cross)
    nx, ny = -math.sin(ch), math.cos(ch)  # left of the truck's heading
    lane = town.lane_width_m
    # The road's edges, from the truck's lane centre: lane/2 to its right, 1.5 lanes to its left; plus the kerb.
    left = 1.5 * lane + town.kerb_width_m
    right = 0.5 * lane + town.kerb_width_m
    a = (left + kerb_a) if side > 0 else -(right + kerb_a)
    b = -(right + kerb_b) if side > 0 else (left + kerb_b)
    person = Person(route, s_cross, (cx + a * nx, cy + a * ny), (cx + b * nx, cy + b * ny), side, speed, height,
                    jacket)
    traffic.people.append(person)
    return person


# High-visibility and everyday jackets (BGR): none is a car's red body or grey cabin (sitl.render.car_prisms).
PERSON_JACKETS_BGR = ((0, 140, 255), (0, 220, 240), (200, 60, 200), (230, 160, 30), (40, 200, 40), (240, 240, 240))


def _place(traffic: "Traffic", car: Car) -> None:
    """Append ``car``, dropping random cars within 2 * STOP_GAP_M of it (the others keep their order)."""
    x, y, _ = car.pose()
    traffic.cars = [c for c, (cx, cy, _) in zip(traffic.cars, traffic.poses())
                    if math.hypot(cx - x, cy - y) >= 2.0 * STOP_GAP_M]
    traffic.cars.append(car)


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
    _place(traffic, lead)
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
        self.people: List[Person] = []  # add_crossing_person
        self.t_s = 0.0
        self._ego_s: Dict[int, float] = {}  # the truck's last arclength on each road user's route (by id)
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
            if car.parked or (want > 0.0 and self._must_wait(i, me, poses, ego, ego_speed_mps)):
                want = 0.0
            wants.append(want)
        self.t_s += dt_s
        if ego is not None:
            self._step_road_users(dt_s, ego, ego_speed_mps)
        for car, want in zip(self.cars, wants):
            if want < car.speed_mps:
                car.speed_mps = max(want, car.speed_mps - BRAKE_MPS2 * dt_s)
            else:
                car.speed_mps = min(want, car.speed_mps + ACCEL_MPS2 * dt_s)
            car.s_m += car.speed_mps * dt_s
            if car.s_m >= car.route.length_m:  # arrived: carry on from its goal
                self._new_route(car)

    def _ego_s_on(self, route, ego: Pose) -> float:
        """The truck's arclength on ``route`` (tracked from its last value, so a route crossing itself is
        followed through the crossing)."""
        key = id(route)
        s, _ = route.project(ego[0], ego[1], s_hint_m=self._ego_s.get(key, 0.0))
        self._ego_s[key] = s
        return s

    def _step_road_users(self, dt_s: float, ego: Pose, ego_speed_mps: float) -> None:
        """Stopped cars wake and drive off, people step out and walk; what the truck did is recorded."""
        still = abs(ego_speed_mps) < STOPPED_TRUCK_MPS
        for car in self.cars:
            if not car.parked:
                continue
            x, y, _ = car.pose()
            if math.hypot(x - ego[0], y - ego[1]) <= STOPPED_WAKE_M:
                car.met = True
                car.truck_stopped = car.truck_stopped or still
                if car.woken_t_s is None:
                    car.woken_t_s = self.t_s
            if car.woken_t_s is not None and self.t_s - car.woken_t_s >= car.hold_s:
                car.parked = False
        lane = self.town.lane_width_m
        for p in self.people:
            ahead = p.s_cross_m - self._ego_s_on(p.route, ego) - TRUCK_FRONT_M - PERSON_RADIUS_M  # front to path
            if p.state == "waiting" and ahead > 0.0:
                v = max(ego_speed_mps, PERSON_TRIGGER_MIN_MPS)
                if ahead / v <= p.to_lane_centre_s() or (
                        still and ahead + TRUCK_FRONT_M + PERSON_RADIUS_M <= PERSON_STOPPED_TRUCK_M):
                    p.state, p.met = "walking", True
            if p.state == "walking":
                p.walked_m = min(p.walked_m + p.speed_mps * dt_s, p.length_m + PERSON_WALK_ON_M)
                if p.walked_m >= p.length_m + PERSON_WALK_ON_M:
                    p.state = "gone"
            if still and ahead > -PERSON_RADIUS_M and p.in_the_way(lane):
                p.truck_stopped = True

    def speed_cap_mps(self, ego: Pose) -> Optional[float]:
        """The highest speed the road users ahead on their routes allow the expert (None: no limit): a stopped
        car in its lane, a person in its way (a braking law on the distance left to where it must stop), a
        person waiting at the kerb ahead (PERSON_CAUTION_MPS near them)."""
        cap: Optional[float] = None

        def lower(v: float) -> None:
            nonlocal cap
            cap = v if cap is None else min(cap, v)

        for car in self.cars:
            if car.parked:
                d = car.s_m - self._ego_s_on(car.route, ego)
                if d > 0.0:
                    lower(speed_to_stop(d - STOPPED_STOP_GAP_M, STOP_DECEL_CAR_MPS2))
        lane = self.town.lane_width_m
        for p in self.people:
            d = p.s_cross_m - self._ego_s_on(p.route, ego)
            if d - TRUCK_FRONT_M < -PERSON_RADIUS_M:
                continue  # its front is past their path
            if p.in_the_way(lane):
                lower(speed_to_stop(d - TRUCK_FRONT_M - PERSON_RADIUS_M - PERSON_STOP_MARGIN_M,
                                    STOP_DECEL_PERSON_MPS2))
            elif p.state == "waiting" and d <= PERSON_CAUTION_M and abs(p.lateral_m()) <= PERSON_CAUTION_LATERAL_M:
                lower(max(PERSON_CAUTION_MPS, speed_to_stop(d - 3.0, STOP_DECEL_CAR_MPS2)))
        return cap

    def collision(self, ego: Pose, car_m: float) -> str:
        """What the truck at ``ego`` touches: "car" (a car's centre closer than ``car_m`` to its reference point,
        sitl.bench's rule), "person" (a person within PERSON_RADIUS_M of its body) or ""."""
        if self.nearest_m(ego[0], ego[1]) < car_m:
            return "car"
        for p in self.people:
            x, y, _ = p.pose()
            if truck_touches(ego, x, y, PERSON_RADIUS_M):
                return "person"
        return ""

    def encounters(self) -> List[Dict[str, object]]:
        """One record per stopped car and person: ``kind``, ``met`` (the truck came within STOPPED_WAKE_M of the
        car; the person stepped out in front of it), ``truck_stopped`` (it stood still for them)."""
        out: List[Dict[str, object]] = [{"kind": "stopped_car", "met": c.met, "truck_stopped": c.truck_stopped}
                                        for c in self.cars if c.hold_s > 0.0]
        out += [{"kind": "person", "met": p.met, "truck_stopped": p.truck_stopped} for p in self.people]
        return out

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
        from sitl.render import car_prisms, person_prisms

        out = []
        for x, y, yaw in self.poses():
            out += car_prisms(x, y, yaw)
        for p in self.people:
            x, y, yaw = p.pose()
            out += person_prisms(x, y, yaw, p.height_m, p.bgr, p.walked_m if p.state == "walking" else 0.0)
        return out

    def nearest_m(self, x_m: float, y_m: float) -> float:
        return min((math.hypot(x - x_m, y - y_m) for x, y, _ in self.poses()), default=math.inf)

    def gap_ahead_m(self, ego: Pose) -> Optional[float]:
        """Distance to the nearest car in ``ego``'s corridor (what the expert brakes for), or None."""
        gaps = [g for g in (blocking_gap_m(ego, p) for p in self.poses()) if g is not None]
        return min(gaps) if gaps else None



# sitl bench's road_users tasks: each is one road user on the truck's route and nothing else (a failure is the
# truck's with that road user, never a random car's). The road user is this far along the route from its start
# (drawn), so the truck is at cruise when it meets it, and the encounter ends well before the goal.
ROAD_USER_AHEAD_M = (10.0, 20.0)


def road_user_situation(town, task: str, route, rng: random.Random) -> "Traffic":
    """The traffic of a road_users task on ``route`` (the truck's), drawn from ``rng``: ``follow_car`` a lead
    car slower than the truck (LEAD_CAR_MPS), ``stopped_car`` a car stopped in its lane (``add_stopped_car``),
    ``person_crossing`` a person crossing mid-block or just past the first junction (``add_crossing_person``)."""
    if task not in ROAD_USER_TASKS:
        raise UserError("road user task %r: use one of %s" % (task, ", ".join(ROAD_USER_TASKS)))
    traffic = Traffic(town, 0, rng, route.pose_at(0.0)[:2])
    if task == "follow_car":
        add_lead_car(traffic, route, rng, ahead_m=ROAD_USER_AHEAD_M)
    elif task == "stopped_car":
        add_stopped_car(traffic, route, rng, ahead_m=ROAD_USER_AHEAD_M)
    else:
        add_crossing_person(traffic, route, rng, ahead_m=ROAD_USER_AHEAD_M)
    return traffic
