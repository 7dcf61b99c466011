"""Simulated towns: two-lane road networks for the 1/5 truck, and the topological route planner.

Role: the ground truth of the simulator's world. A town (``sitl/towns/<name>.json``) is a graph of
intersection nodes joined by roads; a road is a polyline whose interior corners are rounded with
circular arcs (curves). Nodes where only two roads meet are bends, not intersections: they are folded
into the road as a rounded corner at load time, so every remaining node is a T- or 4-way intersection.

Traffic keeps right: a road is two lanes of ``LANE_WIDTH_M``; the lane of a direction of travel is the
centreline offset half a lane to the right. The planner (``Town.route``) finds the shortest lane route
between two places (Dijkstra over directed roads, no U-turns) and returns a ``Route``: the dense lane
centre path the expert follows, the GPS waypoints a route file / mission would carry (via
``inference.geodesy.LocalFrame`` at the town's home) and the ground-truth high-level command for every
position along it: LEFT/RIGHT/STRAIGHT from ``lead_m`` before each intersection's waypoint until
``exit_m`` after it, FOLLOW elsewhere (curves between intersections are FOLLOW, as in CARLA). The
distances are measured along the waypoint polyline, the geometry ``inference/route.py`` follows, so the
two agree; their defaults are ``RouteConfig``'s ``turn_lead_m`` / ``turn_exit_m``.

An edge may carry options (a fourth element, ``{"one_way": true, "places": false}``): a one-way road
is driven only from its first node to its last (a roundabout's ring, counter-clockwise), and a road
without places never starts or ends a route. ``load_town("gen:SEED")`` is a town generated from a seed
(``sitl/towngen.py``).

Frames: ENU metres at the town's home (x east, y north); yaw 0 = east, counter-clockwise, as
``sitl/vehicle.py``. Loading a town is pure geometry (milliseconds); the on-road raster is built on the
first ``on_road`` query, the camera textures in ``sitl/render.py``.
"""
import functools
import heapq
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from firmware_bridge.errors import UserError
from inference.config import RouteConfig
from inference.geodesy import LocalFrame
from inference.types import CommandCode

TOWNS_DIR = Path(__file__).resolve().parent / "towns"

# 1/5 of a 3.5-3.75 m car lane would be 0.7 m; the X-Maxx is 0.6 m wide, so lanes are 2x its width
# (the brief: ~1.2 m), keeping the CARLA ratio of lane to car width (3.5 m / 1.8 m).
LANE_WIDTH_M = 1.2
ROAD_WIDTH_M = 2.0 * LANE_WIDTH_M
KERB_WIDTH_M = 0.15  # a 1/5 of the usual 0.3 m granite kerb... rounded up so it is visible at 320x240
# Radius of the rounded road corners (bends and curves): 1/5 of a 30 m urban curve; the truck turns
# 0.85 m at full lock, so the expert takes it at ~2.5 m/s within 1.5 m/s^2 lateral.
CURVE_RADIUS_M = 6.0
# Where a lane stops being a road lane and becomes an intersection manoeuvre: one road width from the
# node centre, i.e. just past the crossing road's far kerb.
INTERSECTION_TRIM_M = ROAD_WIDTH_M
# The asphalt disc drawn at an intersection rounds the kerb corners so a right turn (radius ~1.8 m)
# stays on the road with the truck's half width (0.3 m) to spare.
INTERSECTION_RADIUS_M = 2.3
SAMPLE_STEP_M = 0.1  # dense path spacing: 1/6 of the truck's width
ROAD_MASK_M = 0.04  # on_road raster cell: the renderer's texel, so "off the road" is what the camera shows
# Waypoint polylines keep curves within this chord error, i.e. ~15 deg bearing steps on a 6 m curve,
# well under RouteConfig.turn_angle_deg (30): a curve is never mistaken for a turn.
WAYPOINT_TOLERANCE_M = 0.05
# A curve's waypoint bending the polyline by at least this is marked FOLLOW (route.py's BEND_MIN_DEG:
# smaller bends are digitising jitter to it).
CURVE_MARK_MIN_DEG = 1.0
# Bearing change above which an intersection traversal is a turn (RouteConfig.turn_angle_deg default).
TURN_ANGLE_DEG = 30.0


# --------------------------------------------------------------------------- geometry helpers

def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    return v / n if n > 0 else v


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def cumulative_length(pts: np.ndarray) -> np.ndarray:
    if len(pts) == 0:
        return np.zeros(0)
    d = np.hypot(*np.diff(pts, axis=0).T)
    return np.concatenate([[0.0], np.cumsum(d)])


def resample(pts: np.ndarray, step_m: float) -> np.ndarray:
    """Points every ``step_m`` along the polyline (first and last kept)."""
    s = cumulative_length(pts)
    if s[-1] <= 0:
        return pts[:1].copy()
    n = max(2, int(math.ceil(s[-1] / step_m)) + 1)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], axis=1)


def fillet_polyline(corners: np.ndarray, radius_m, step_m: float = SAMPLE_STEP_M,
                    keep_straight_m: float = 0.0) -> np.ndarray:
    """Dense polyline through ``corners`` with each interior corner replaced by a circular arc.

    ``radius_m``: one radius, or one per corner (``radius_m[i]`` for ``corners[i]``). The radius shrinks where the segments are too short for it; the first and last
    ``keep_straight_m`` of the polyline stay straight (the approach to an intersection).
    """
    out = [corners[0]]
    n = len(corners)
    radii = [float(radius_m)] * n if np.isscalar(radius_m) else [float(r) for r in radius_m]
    for i in range(1, n - 1):
        radius_i = radii[i]
        p0, p1, p2 = corners[i - 1], corners[i], corners[i + 1]
        d_in, d_out = _unit(p1 - p0), _unit(p2 - p1)
        turn = math.atan2(d_in[0] * d_out[1] - d_in[1] * d_out[0], float(np.dot(d_in, d_out)))
        if abs(turn) < 1e-6:
            out.append(p1)
            continue
        len_in = np.linalg.norm(p1 - p0) - (keep_straight_m if i == 1 else 0.0)
        len_out = np.linalg.norm(p2 - p1) - (keep_straight_m if i == n - 2 else 0.0)
        avail_in = len_in if i == 1 else 0.5 * np.linalg.norm(p1 - p0)
        avail_out = len_out if i == n - 2 else 0.5 * np.linalg.norm(p2 - p1)
        t = min(radius_i * math.tan(abs(turn) / 2.0), max(0.0, avail_in), max(0.0, avail_out))
        r = t / math.tan(abs(turn) / 2.0)
        a = p1 - d_in * t
        left = np.array([-d_in[1], d_in[0]])
        centre = a + left * (r if turn > 0 else -r)
        start = math.atan2(a[1] - centre[1], a[0] - centre[0])
        k = max(2, int(math.ceil(abs(turn) * r / step_m)))
        ang = start + np.linspace(0.0, turn, k + 1)
        out.extend(np.stack([centre[0] + r * np.cos(ang), centre[1] + r * np.sin(ang)], axis=1))
    out.append(corners[-1])
    return resample(np.asarray(out, dtype=float), step_m)


def headings(pts: np.ndarray) -> np.ndarray:
    """Tangent direction (rad, ENU) at each point of a dense polyline."""
    d = np.gradient(pts, axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


def offset_right(pts: np.ndarray, dist_m: float) -> np.ndarray:
    h = headings(pts)
    return pts + dist_m * np.stack([np.sin(h), -np.cos(h)], axis=1)


def cubic_bezier(p0, p1, p2, p3, step_m: float = SAMPLE_STEP_M) -> np.ndarray:
    approx = np.linalg.norm(p1 - p0) + np.linalg.norm(p2 - p1) + np.linalg.norm(p3 - p2)
    n = max(4, int(math.ceil(approx / step_m)) + 1)
    t = np.linspace(0.0, 1.0, n)[:, None]
    return ((1 - t) ** 3) * p0 + 3 * ((1 - t) ** 2) * t * p1 + 3 * (1 - t) * t * t * p2 + t ** 3 * p3


def douglas_peucker(pts: np.ndarray, tol_m: float) -> List[int]:
    """Indices of the points kept by Ramer-Douglas-Peucker simplification (iterative)."""
    keep = {0, len(pts) - 1}
    stack = [(0, len(pts) - 1)]
    while stack:
        i, j = stack.pop()
        if j <= i + 1:
            continue
        a, b = pts[i], pts[j]
        ab = b - a
        n = np.hypot(*ab)
        seg = pts[i + 1:j] - a
        if n < 1e-9:
            dist = np.hypot(seg[:, 0], seg[:, 1])
        else:
            dist = np.abs(ab[0] * seg[:, 1] - ab[1] * seg[:, 0]) / n
        k = int(np.argmax(dist))
        if dist[k] > tol_m:
            m = i + 1 + k
            keep.add(m)
            stack.append((i, m))
            stack.append((m, j))
    return sorted(keep)


def line_intersection(p: np.ndarray, d: np.ndarray, q: np.ndarray, e: np.ndarray) -> Optional[np.ndarray]:
    cross = d[0] * e[1] - d[1] * e[0]
    if abs(cross) < 1e-6:
        return None
    t = ((q[0] - p[0]) * e[1] - (q[1] - p[1]) * e[0]) / cross
    return p + t * d


# --------------------------------------------------------------------------- the town

EDGE_OPTIONS = {"one_way": False, "places": True}


def _edge_options(raw, edge, where: str) -> Dict[str, bool]:
    """An edge's options (its fourth element): ``one_way`` (driven only from its first node to its last) and
    ``places`` (False: no start/goal places on it); a wrong key or value fails naming the edge."""
    if not isinstance(raw, dict) or any(k not in EDGE_OPTIONS or not isinstance(v, bool) for k, v in raw.items()):
        raise UserError("%s: edge %s options %r: give a JSON object of %s with true/false"
                        % (where, "-".join(str(x) for x in edge[:2]), raw, ", ".join(EDGE_OPTIONS)))
    return dict(EDGE_OPTIONS, **raw)


@dataclass(frozen=True)
class Road:
    """One road between two intersection nodes: a dense centreline from ``a`` to ``b``."""

    index: int
    a: str
    b: str
    centre: np.ndarray = field(repr=False)  # (N, 2) dense centreline, a -> b
    s: np.ndarray = field(repr=False)  # (N,) arclength
    lane_width_m: float = LANE_WIDTH_M  # the town's (``Town.lane_width_m``)
    one_way: bool = False  # driven only a -> b (a roundabout's ring)

    @property
    def length_m(self) -> float:
        return float(self.s[-1])

    def lane(self, forward: bool) -> np.ndarray:
        """Centre of the lane driven in this direction (forward = a -> b), ordered along travel."""
        pts = self.centre if forward else self.centre[::-1]
        return offset_right(pts, self.lane_width_m / 2.0)


@dataclass(frozen=True)
class Place:
    """A named spot on a road (a start or goal): ``s_m`` along the road from its node ``a``."""

    name: str
    road: int
    s_m: float


@dataclass(frozen=True)
class Waypoint:
    east_m: float
    north_m: float
    lat_deg: float
    lon_deg: float
    # Explicit command for this waypoint (the route file's optional column): set at intersections,
    # where STRAIGHT cannot be told from geometry; None = let geometry decide (curves, start, goal).
    command: Optional[CommandCode] = None


@dataclass(frozen=True)
class Manoeuvre:
    """One intersection traversal on a route."""

    node: str
    command: CommandCode
    s_wp_m: float  # arclength of its waypoint along the waypoint polyline
    s_path_m: float  # arclength of the point nearest to it along the dense lane path


class Town:
    """A road network with a home position; see the module docstring."""

    def __init__(self, name: str, spec: Dict, where: str = "") -> None:
        self.name = name
        self.where = where or name
        self.description = str(spec.get("description", ""))
        self.role = str(spec.get("role", ""))
        try:
            home = spec["home"]
            self.home_lat_deg = float(home["lat_deg"])
            self.home_lon_deg = float(home["lon_deg"])
            raw_nodes = {str(k): np.asarray(v, dtype=float) for k, v in spec["nodes"].items()}
            raw_edges = [(str(e[0]), str(e[1]), [np.asarray(p, dtype=float) for p in (e[2] if len(e) > 2 else [])],
                          _edge_options(e[3] if len(e) > 3 else {}, e, self.where))
                         for e in spec["edges"]]
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise UserError("%s: malformed town file (%s): see sitl/towns/town1.json for the format"
                            % (self.where, exc)) from None
        # Road geometry (town1/town2 use the module defaults; town3 its own): lane width, kerb, curve radius.
        geo = dict(spec.get("geometry", {}))
        try:
            self.lane_width_m = float(geo.get("lane_width_m", LANE_WIDTH_M))
            self.kerb_width_m = float(geo.get("kerb_width_m", KERB_WIDTH_M))
            self.curve_radius_m = float(geo.get("curve_radius_m", CURVE_RADIUS_M))
        except (TypeError, ValueError) as exc:
            raise UserError("%s: geometry %r (%s): give numbers in metres" % (self.where, geo, exc)) from None
        if not (0.8 <= self.lane_width_m <= 2.0 and 0.0 < self.kerb_width_m <= 0.5 and self.curve_radius_m >= 2.0):
            raise UserError("%s: geometry lane_width_m %g (0.8..2), kerb_width_m %g (0..0.5), curve_radius_m %g "
                            "(>= 2): the truck is 0.6 m wide and turns 0.85 m at full lock"
                            % (self.where, self.lane_width_m, self.kerb_width_m, self.curve_radius_m))
        self.road_width_m = 2.0 * self.lane_width_m
        # Scaled from town1's: the lane starts one road width from the node; the asphalt disc keeps the same
        # margin around a right turn.
        self.intersection_trim_m = self.road_width_m
        self.intersection_radius_m = INTERSECTION_RADIUS_M * self.road_width_m / ROAD_WIDTH_M
        # Looks (sitl/render.py): markings, kerb, surface colours, roadside objects; {} = town1's.
        self.style: Dict = dict(spec.get("style", {}))
        self.frame = LocalFrame(self.home_lat_deg, self.home_lon_deg)
        self._no_places: set = set()  # indices of the roads without places (_build fills it)
        self.nodes, self.roads = self._build(raw_nodes, raw_edges)
        self._adj: Dict[str, List[Tuple[int, bool]]] = {n: [] for n in self.nodes}
        # The ways a vehicle may leave each node (road, forward): a one-way road only from its node a.
        self._leave: Dict[str, List[Tuple[int, bool]]] = {n: [] for n in self.nodes}
        for r in self.roads:
            self._adj[r.a].append((r.index, True))
            self._adj[r.b].append((r.index, False))
            self._leave[r.a].append((r.index, True))
            if not r.one_way:
                self._leave[r.b].append((r.index, False))
        self.places = self._make_places()
        # Half way along every road: drawn from only where the places above give too few start/goal pairs
        # for a task (sitl.bench.make_tasks), so the towns' benchmark pairs stay what they were.
        self.spare_places = self._make_places(((0.5, "h"),))
        # Named routes (start, goal): ``default`` is where ``sitl`` and ``drive --sim`` start the truck.
        self.routes: Dict[str, Tuple[str, str]] = {}
        for rname, pair in dict(spec.get("routes", {})).items():
            if not (isinstance(pair, list) and len(pair) == 2 and all(p in self.places for p in pair)):
                raise UserError("%s: route %r: expected [START, GOAL] place names (e.g. %s)"
                                % (self.where, rname, ", ".join(sorted(self.places)[:2])))
            self.routes[str(rname)] = (str(pair[0]), str(pair[1]))
        self._mask: Optional[np.ndarray] = None
        all_pts = np.concatenate([r.centre for r in self.roads])
        margin = 12.0  # grass and roadside objects beyond the outermost road
        self.bounds_m = (float(all_pts[:, 0].min() - margin), float(all_pts[:, 1].min() - margin),
                         float(all_pts[:, 0].max() + margin), float(all_pts[:, 1].max() + margin))

    # ------------------------------------------------------------------ construction

    def _build(self, nodes: Dict[str, np.ndarray], edges) -> Tuple[Dict[str, np.ndarray], List[Road]]:
        for a, b, _, _ in edges:
            for n in (a, b):
                if n not in nodes:
                    raise UserError("%s: edge %s-%s names unknown node %s: add it to nodes" % (self.where, a, b, n))
        # Fold bends (degree-2 nodes) into their roads as rounded corners.
        # A via point is [x, y] or [x, y, radius_m] (that curve's own radius, tighter or wider than the town's).
        for a, b, via, _ in edges:
            for p in via:
                if p.shape not in ((2,), (3,)) or (p.shape == (3,) and not p[2] >= 1.0):
                    raise UserError("%s: edge %s-%s via point %s: use [x, y] or [x, y, radius_m >= 1]"
                                    % (self.where, a, b, p.tolist()))
        chains = [[a] + [("via", p[:2], float(p[2]) if len(p) == 3 else self.curve_radius_m) for p in via] + [b]
                  for a, b, via, _ in edges]
        # Per chain: (direction of travel along the list: 0 both ways, +1 first -> last, -1 last -> first; places).
        kinds = [(1 if o["one_way"] else 0, o["places"]) for _, _, _, o in edges]
        while True:
            degree: Dict[str, int] = {}
            for c in chains:
                for end in (c[0], c[-1]):
                    degree[end] = degree.get(end, 0) + 1
            bend = next((n for n, d in degree.items() if d == 2 and not all(
                c[0] == n and c[-1] == n for c in chains)), None)
            if bend is None:
                break
            pair = [i for i, c in enumerate(chains) if c[0] == bend or c[-1] == bend]
            if len(pair) != 2:  # a loop road starting and ending at the same bend
                break
            c1, c2 = chains[pair[0]], chains[pair[1]]
            (d1, p1), (d2, p2) = kinds[pair[0]], kinds[pair[1]]
            if c1[-1] != bend:
                c1, d1 = c1[::-1], -d1
            if c2[0] != bend:
                c2, d2 = c2[::-1], -d2
            if d1 != d2 or p1 != p2:
                raise UserError("%s: node %s joins two roads of different kinds (one-way, places): make it an "
                                "intersection or give both roads the same options" % (self.where, bend))
            merged = c1[:-1] + [("via", nodes[bend], self.curve_radius_m)] + c2[1:]
            chains = [c for i, c in enumerate(chains) if i not in pair] + [merged]
            kinds = [k for i, k in enumerate(kinds) if i not in pair] + [(d1, p1)]
        degree = {}
        for c in chains:
            for end in (c[0], c[-1]):
                degree[end] = degree.get(end, 0) + 1
        for n, d in degree.items():
            if d < 3:
                raise UserError("%s: node %s is a dead end (%d road): towns must be closed networks"
                                % (self.where, n, d))
        keep = {n: p for n, p in nodes.items() if n in degree}
        # A one-way road runs a -> b: its chain in the direction of travel.
        chains = [c[::-1] if d < 0 else c for c, (d, _) in zip(chains, kinds)]
        roads = []
        for i in sorted(range(len(chains)), key=lambda i: (chains[i][0], chains[i][-1])):
            c = chains[i]
            corners = np.array([keep[c[0]]] + [v[1] for v in c[1:-1]] + [keep[c[-1]]])
            radii = [self.curve_radius_m] + [v[2] for v in c[1:-1]] + [self.curve_radius_m]
            centre = fillet_polyline(corners, radii, keep_straight_m=self.intersection_trim_m + 0.5)
            if not kinds[i][1]:
                self._no_places.add(len(roads))
            roads.append(Road(len(roads), c[0], c[-1], centre, cumulative_length(centre), self.lane_width_m,
                              one_way=kinds[i][0] != 0))
        return keep, roads

    def _make_places(self, spots: Sequence[Tuple[float, object]] = ((1.0 / 3.0, 0), (2.0 / 3.0, 1)),
                     ) -> Dict[str, Place]:
        """Start/goal spots: one third and two thirds along every road (both lanes usable) that has places;
        ``spots`` (fraction along the road, name suffix) for others. A second road between the same two nodes
        (a block's two sides folded into roads) names its places ``AB2_0``..."""
        out = {}
        seen: Dict[str, int] = {}
        for r in self.roads:
            if r.index in self._no_places:
                continue
            base = r.a + r.b
            seen[base] = seen.get(base, 0) + 1
            if seen[base] > 1:
                base += str(seen[base])
            for frac, k in spots:
                name = "%s_%s" % (base, k)
                out[name] = Place(name, r.index, frac * r.length_m)
        return out

    # ------------------------------------------------------------------ queries

    def exits(self, node: str) -> List[Tuple[int, bool]]:
        """The ways to leave ``node``: (road index, forward = towards its node b); a one-way road only one way."""
        return list(self._leave[node])

    @property
    def intersections(self) -> Dict[str, int]:
        """Node name -> number of roads (3 = T, 4 = 4-way)."""
        return {n: len(v) for n, v in self._adj.items()}

    def to_geodetic(self, x_m: float, y_m: float) -> Tuple[float, float]:
        return self.frame.to_geodetic(x_m, y_m)

    def road_distance(self, x_m: float, y_m: float) -> Tuple[float, int, float]:
        """(distance to the nearest road centreline, that road, signed lateral: + = left of a->b)."""
        best = (math.inf, -1, 0.0)
        p = np.array([x_m, y_m])
        for r in self.roads:
            d = np.hypot(r.centre[:, 0] - x_m, r.centre[:, 1] - y_m)
            i = int(np.argmin(d))
            if d[i] < best[0]:
                j = min(i, len(r.centre) - 2)
                t = r.centre[j + 1] - r.centre[j]
                v = p - r.centre[j]
                side = t[0] * v[1] - t[1] * v[0]
                best = (float(d[i]), r.index, float(math.copysign(d[i], side)))
        return best

    def lane_offset(self, x_m: float, y_m: float, yaw_rad: float) -> Tuple[float, bool, bool]:
        """Where a vehicle at this pose is across the road it is on, for lane-keeping metrics:
        (offset from the centre of the lane of its direction of travel, + = left; in the opposite lane;
        inside an intersection, where lanes are not defined and the offset is NaN)."""
        for p in self.nodes.values():
            if math.hypot(x_m - p[0], y_m - p[1]) <= self.intersection_radius_m:
                return float("nan"), False, True
        _, ri, lateral = self.road_distance(x_m, y_m)
        road = self.roads[ri]
        i = int(np.argmin(np.hypot(road.centre[:, 0] - x_m, road.centre[:, 1] - y_m)))
        j = min(i, len(road.centre) - 2)
        t = road.centre[j + 1] - road.centre[j]
        forward = math.cos(yaw_rad) * t[0] + math.sin(yaw_rad) * t[1] >= 0.0  # driving a -> b
        # lateral is + left of a -> b; the lane of a -> b is centred half a lane to its right.
        across = lateral if forward else -lateral
        offset = across + self.lane_width_m / 2.0
        return float(offset), bool(across > 0.0), False

    def on_road(self, x_m: float, y_m: float) -> bool:
        """Inside the asphalt (between the kerbs, or inside an intersection): a lookup in a raster of
        ``ROAD_MASK_M`` cells, built on first use (the exact test, ``on_road_exact``, costs ~0.5 ms)."""
        if self._mask is None:
            self._mask = self._rasterise()
        if not (math.isfinite(x_m) and math.isfinite(y_m)):
            return False
        x0, y1 = self.bounds_m[0], self.bounds_m[3]
        col = int((x_m - x0) / ROAD_MASK_M)
        row = int((y1 - y_m) / ROAD_MASK_M)
        h, w = self._mask.shape
        if not (0 <= row < h and 0 <= col < w):
            return False
        return bool(self._mask[row, col])

    def on_road_exact(self, x_m: float, y_m: float) -> bool:
        for p in self.nodes.values():
            if math.hypot(x_m - p[0], y_m - p[1]) <= self.intersection_radius_m:
                return True
        return self.road_distance(x_m, y_m)[0] <= self.road_width_m / 2.0

    def _rasterise(self) -> np.ndarray:
        import cv2

        x0, y0, x1, y1 = self.bounds_m
        w = int(math.ceil((x1 - x0) / ROAD_MASK_M))
        h = int(math.ceil((y1 - y0) / ROAD_MASK_M))
        mask = np.zeros((h, w), np.uint8)
        shift = 4

        def px(pts: np.ndarray) -> np.ndarray:
            uv = np.stack([(pts[:, 0] - x0) / ROAD_MASK_M, (y1 - pts[:, 1]) / ROAD_MASK_M], axis=1)
            return np.round((uv - 0.5) * (1 << shift)).astype(np.int32)  # cell centres

        for r in self.roads:
            cv2.polylines(mask, [px(r.centre)], False, 1, max(1, int(round(self.road_width_m / ROAD_MASK_M))),
                          cv2.LINE_8, shift)
        for p in self.nodes.values():
            c = px(np.asarray([p]))[0]
            cv2.circle(mask, (int(c[0]), int(c[1])), int(self.intersection_radius_m / ROAD_MASK_M * (1 << shift)), 1, -1,
                       cv2.LINE_8, shift)
        return mask

    def place(self, name_or_place: Union[str, Place]) -> Place:
        if isinstance(name_or_place, Place):
            return name_or_place
        got = self.places.get(name_or_place) or self.spare_places.get(name_or_place)
        if got is None:
            raise UserError("%s: no place %r: use one of %s" % (self.name, name_or_place,
                                                                ", ".join(sorted(self.places))))
        return got

    # ------------------------------------------------------------------ planner

    def route(self, start: Union[str, Place], goal: Union[str, Place], cfg: Optional[RouteConfig] = None,
              ) -> "Route":
        """Shortest lane route from ``start`` to ``goal`` (no U-turns), with waypoints and commands."""
        cfg = cfg or RouteConfig()
        a, b = self.place(start), self.place(goal)
        legs = self._plan(a, b)
        if legs is None:
            raise UserError("%s: no route from %s to %s without a U-turn: pick other places"
                            % (self.name, a.name, b.name))
        return Route(self, a, b, legs, lead_m=cfg.turn_lead_m, exit_m=cfg.turn_exit_m)

    def _plan(self, a: Place, b: Place) -> Optional[List[Tuple[int, bool, float, float]]]:
        """Legs ``(road, forward, s_from, s_to)`` (s along the road from its node a)."""
        best: Optional[Tuple[float, List]] = None
        ra = self.roads[a.road]
        ways = (True,) if ra.one_way else (True, False)
        for fwd in ways:
            if a.road == b.road and ((fwd and b.s_m > a.s_m) or (not fwd and b.s_m < a.s_m)):
                cost = abs(b.s_m - a.s_m)
                if best is None or cost < best[0]:
                    best = (cost, [(a.road, fwd, a.s_m, b.s_m)])
        # Dijkstra over (node, arrived-by road) states; leaving by the arrival road would be a U-turn.
        for fwd in ways:
            exit_node = ra.b if fwd else ra.a
            first_cost = (ra.length_m - a.s_m) if fwd else a.s_m
            first = (a.road, fwd, a.s_m, ra.length_m if fwd else 0.0)
            heap = [(first_cost, 0, exit_node, a.road, [first])]
            seen = set()
            tie = 1
            while heap:
                cost, _, node, via, legs = heapq.heappop(heap)
                if (node, via) in seen:
                    continue
                seen.add((node, via))
                if best is not None and cost >= best[0]:
                    break
                for road, forward in self._leave[node]:
                    if road == via:
                        continue
                    r = self.roads[road]
                    if road == b.road:
                        # The goal road entered from this node: forward if entered at its node a.
                        s0 = 0.0 if forward else r.length_m
                        total = cost + abs(b.s_m - s0)
                        if best is None or total < best[0]:
                            best = (total, legs + [(road, forward, s0, b.s_m)])
                        continue
                    nxt = r.b if forward else r.a
                    heapq.heappush(heap, (cost + r.length_m, tie, nxt, road,
                                          legs + [(road, forward, 0.0 if forward else r.length_m,
                                                   r.length_m if forward else 0.0)]))
                    tie += 1
        return None if best is None else best[1]


# --------------------------------------------------------------------------- routes

class Route:
    """A planned lane route: dense lane-centre path, GPS waypoints and ground-truth commands."""

    def __init__(self, town: Town, start: Place, goal: Place, legs: Sequence[Tuple[int, bool, float, float]],
                 lead_m: float, exit_m: float) -> None:
        self.town, self.start, self.goal = town, start, goal
        self.legs = list(legs)
        self.lead_m, self.exit_m = float(lead_m), float(exit_m)
        self._build()

    def _lane_piece(self, road: Road, forward: bool, s_from: float, s_to: float) -> np.ndarray:
        lane = road.lane(forward)
        s = road.s if forward else road.length_m - road.s[::-1]
        u0 = s_from if forward else road.length_m - s_from
        u1 = s_to if forward else road.length_m - s_to
        m = (s >= min(u0, u1) - 1e-9) & (s <= max(u0, u1) + 1e-9)
        return lane[m]

    def _build(self) -> None:
        town = self.town
        pieces: List[np.ndarray] = []
        wp_pieces: List[np.ndarray] = []
        corners: List[Tuple[np.ndarray, str, CommandCode]] = []
        for i, (ri, fwd, s0, s1) in enumerate(self.legs):
            road = town.roads[ri]
            lane = self._lane_piece(road, fwd, s0, s1)
            su = cumulative_length(lane)
            lo = town.intersection_trim_m if i > 0 else 0.0
            hi = su[-1] - (town.intersection_trim_m if i < len(self.legs) - 1 else 0.0)
            pieces.append(lane[(su >= lo) & (su <= hi)])
            wp_pieces.append(lane)
        path = [pieces[0]]
        for i in range(1, len(self.legs)):
            e, s = pieces[i - 1], pieces[i]
            tin = _unit(e[-1] - e[-2])
            tout = _unit(s[1] - s[0])
            k = 0.39 * np.linalg.norm(s[0] - e[-1])  # quarter-circle Bezier handle for a 90 deg turn
            path.append(cubic_bezier(e[-1], e[-1] + tin * k, s[0] - tout * k, s[0])[1:-1])
            path.append(s)
            # The waypoint at the intersection: where the incoming and outgoing lane lines cross.
            win, wout = wp_pieces[i - 1], wp_pieces[i]
            din, dout = _unit(win[-1] - win[-5]), _unit(wout[4] - wout[0])
            turn = math.degrees(math.atan2(din[0] * dout[1] - din[1] * dout[0], float(np.dot(din, dout))))
            cmd = (CommandCode.LEFT if turn > TURN_ANGLE_DEG else CommandCode.RIGHT if turn < -TURN_ANGLE_DEG
                   else CommandCode.STRAIGHT)
            corner = line_intersection(win[-1], din, wout[0], dout)
            if corner is None:
                corner = 0.5 * (win[-1] + wout[0])
            node = town.roads[self.legs[i][0]].a if self.legs[i][1] else town.roads[self.legs[i][0]].b
            corners.append((corner, node, cmd))
        self.path = resample(np.concatenate(path), SAMPLE_STEP_M)  # (N, 2) dense lane centre
        self.s = cumulative_length(self.path)
        self.heading = headings(self.path)
        dh = np.gradient(np.unwrap(self.heading))
        self.curvature = dh / np.maximum(np.gradient(self.s), 1e-9)  # 1/m, + = left
        self._wp_pieces, self._corner_pts = wp_pieces, corners
        self._wp: Optional[Tuple[np.ndarray, np.ndarray, List[Waypoint], List[Tuple[str, CommandCode, int]]]] = None
        self._s_on_wp: Optional[np.ndarray] = None  # _project: on first use of what depends on it

    def _waypoints(self) -> Tuple[np.ndarray, np.ndarray, List[Waypoint], List[Tuple[str, CommandCode, int]]]:
        """(waypoint polyline, its arclength, the waypoints, (node, command, waypoint index) per corner),
        built on first use like ``_project``."""
        if self._wp is not None:
            return self._wp
        town, wp_pieces, corners = self.town, self._wp_pieces, self._corner_pts
        # Waypoint polyline: each leg's lane simplified, joined through the intersection corners.
        wp_pts: List[np.ndarray] = []
        is_corner: List[Optional[CommandCode]] = []
        for i, lane in enumerate(wp_pieces):
            su = cumulative_length(lane)
            lo = town.intersection_trim_m if i > 0 else 0.0
            hi = su[-1] - (town.intersection_trim_m if i < len(self.legs) - 1 else 0.0)
            part = lane[(su >= lo) & (su <= hi)]
            if len(part) < 2:
                part = lane[[0, -1]]
            for j in douglas_peucker(part, WAYPOINT_TOLERANCE_M):
                if not wp_pts or np.hypot(*(part[j] - wp_pts[-1])) > 0.01:
                    wp_pts.append(part[j])
                    is_corner.append(None)
            if i < len(corners):
                wp_pts.append(corners[i][0])
                is_corner.append(corners[i][2])
        wp = np.asarray(wp_pts)
        s_wp = cumulative_length(wp)
        # Explicit commands: each intersection's at its corner; FOLLOW on the interior waypoints of a
        # curve (they bend the polyline, but a curve is no turn: route.py honours an explicit FOLLOW).
        seg = np.arctan2(*np.diff(wp, axis=0).T[::-1])
        bend = np.zeros(len(wp))
        bend[1:-1] = np.degrees(np.abs((np.diff(seg) + math.pi) % (2 * math.pi) - math.pi))
        waypoints = []
        for k, ((x, y), c) in enumerate(zip(wp, is_corner)):
            if c is None and 0 < k < len(wp) - 1 and bend[k] >= CURVE_MARK_MIN_DEG:
                c = CommandCode.FOLLOW
            lat, lon = town.to_geodetic(float(x), float(y))
            waypoints.append(Waypoint(float(x), float(y), lat, lon, c))
        at = [(node, cmd, wi) for (_, node, cmd), wi in zip(corners, [i for i, c in enumerate(is_corner) if c is not None])]
        self._wp = (wp, s_wp, waypoints, at)
        return self._wp

    @property
    def waypoints_enu(self) -> np.ndarray:
        """(M, 2) the waypoint polyline (ENU m)."""
        return self._waypoints()[0]

    @property
    def s_wp(self) -> np.ndarray:
        """(M,) arclength along the waypoint polyline."""
        return self._waypoints()[1]

    @property
    def waypoints(self) -> List[Waypoint]:
        """The GPS waypoints a route file or mission carries, with their explicit commands."""
        return self._waypoints()[2]

    def _project(self) -> None:
        """Project every dense path sample onto the waypoint polyline, in order, and place the manoeuvres
        and the command windows on it. Done on first use: the benchmark's task search and the traffic's
        cars need only the path and the commands (``commands``), and this is 90% of a route's cost."""
        if self._s_on_wp is not None:
            return
        s_on_wp = self._project_monotone(self.path, self.waypoints_enu, self.s_wp)
        manoeuvres: List[Manoeuvre] = []
        command = np.full(len(self.path), int(CommandCode.FOLLOW), dtype=np.int8)
        prev_corner = -math.inf
        for node, cmd, wi in self._waypoints()[3]:
            s_corner = float(self.s_wp[wi])
            k = int(np.argmin(np.abs(s_on_wp - s_corner)))
            manoeuvres.append(Manoeuvre(node, cmd, s_corner, float(self.s[k])))
            # Intersections closer than lead + exit: the later command takes over, but not before the
            # earlier intersection's corner (the truck must still finish that manoeuvre).
            start = max(s_corner - self.lead_m, prev_corner)
            m = (s_on_wp >= start) & (s_on_wp < s_corner + self.exit_m)
            command[m] = int(cmd)
            prev_corner = s_corner
        self._manoeuvres, self._command = manoeuvres, command
        self._s_on_wp = s_on_wp  # last: another thread sees it only when the rest is there

    @property
    def s_on_wp(self) -> np.ndarray:
        """Arclength along the waypoint polyline of every dense path sample."""
        self._project()
        return self._s_on_wp

    @property
    def manoeuvres(self) -> List[Manoeuvre]:
        """The intersection traversals, in route order."""
        self._project()
        return self._manoeuvres

    @property
    def command(self) -> np.ndarray:
        """(N,) int8: the ground-truth command code at every dense path sample."""
        self._project()
        return self._command

    @staticmethod
    def _project_monotone(pts: np.ndarray, poly: np.ndarray, s_poly: np.ndarray, window: int = 6) -> np.ndarray:
        out = np.empty(len(pts))
        j = 0
        nseg = len(poly) - 1
        for i, p in enumerate(pts):
            best_d, best_s, best_j = math.inf, 0.0, j
            for k in range(j, min(nseg, j + window)):
                a, b = poly[k], poly[k + 1]
                ab = b - a
                L2 = float(ab @ ab)
                t = 0.0 if L2 <= 0 else min(1.0, max(0.0, float((p - a) @ ab) / L2))
                q = a + t * ab
                d = math.hypot(p[0] - q[0], p[1] - q[1])
                if d < best_d:
                    best_d, best_s, best_j = d, s_poly[k] + t * math.sqrt(L2), k
            out[i] = best_s
            j = best_j
        return out

    # ------------------------------------------------------------------ queries

    @property
    def length_m(self) -> float:
        return float(self.s[-1])

    @property
    def commands(self) -> List[CommandCode]:
        """The intersection commands in route order."""
        return [cmd for _, _, cmd in self._corner_pts]

    def command_at(self, s_m: float) -> CommandCode:
        """Ground-truth command at arclength ``s_m`` along the lane path."""
        i = int(np.clip(np.searchsorted(self.s, s_m), 0, len(self.s) - 1))
        return CommandCode(int(self.command[i]))

    def pose_at(self, s_m: float) -> Tuple[float, float, float]:
        """(x_m, y_m, yaw_rad) on the lane centre at arclength ``s_m``."""
        i = int(np.clip(np.searchsorted(self.s, s_m), 0, len(self.s) - 1))
        return float(self.path[i, 0]), float(self.path[i, 1]), float(self.heading[i])

    def project(self, x_m: float, y_m: float, s_hint_m: Optional[float] = None,
                window_m: float = 6.0) -> Tuple[float, float]:
        """(s_m along the path, signed lateral offset from the lane centre, + = left).

        With ``s_hint_m`` (the previous projection) only ``window_m`` around it is searched, so a route
        that crosses itself is tracked through the crossing.
        """
        if s_hint_m is None:
            lo, hi = 0, len(self.path)
        else:
            lo = int(np.searchsorted(self.s, s_hint_m - window_m))
            hi = int(np.searchsorted(self.s, s_hint_m + window_m)) + 1
        seg = self.path[lo:hi]
        d = np.hypot(seg[:, 0] - x_m, seg[:, 1] - y_m)
        i = lo + int(np.argmin(d))
        h = self.heading[i]
        dx, dy = x_m - self.path[i, 0], y_m - self.path[i, 1]
        along = dx * math.cos(h) + dy * math.sin(h)
        lateral = -dx * math.sin(h) + dy * math.cos(h)
        return float(np.clip(self.s[i] + along, 0.0, self.s[-1])), float(lateral)


# --------------------------------------------------------------------------- loading

def town_names() -> List[str]:
    return sorted(p.stem for p in TOWNS_DIR.glob("*.json"))


_CACHE: Dict[str, Town] = {}


@functools.lru_cache(maxsize=256)
def _generated_spec_json(seed: int) -> str:
    from sitl.towngen import generate_spec

    return json.dumps(generate_spec(seed, lambda name, spec: Town(name, spec, where=name)))


def generated_spec(seed: int) -> Dict:
    """The town file of ``gen:SEED`` (``sitl.towngen``; a fresh copy each call, drawn once per process)."""
    return json.loads(_generated_spec_json(seed))


def load_town(name: str) -> Town:
    """A shipped town by name (``town1``, ``town2``), ``gen:SEED`` (a generated town, ``sitl/towngen.py``)
    or a path to a town JSON file."""
    if name in _CACHE:
        return _CACHE[name]
    if name.startswith("gen:"):
        from sitl.towngen import parse_seed

        spec = generated_spec(parse_seed(name))
        town = _CACHE[name] = Town(spec["name"], spec, where=spec["name"])
        return town
    p = Path(name).expanduser()
    if not (p.suffix == ".json" and p.is_file()):
        p = TOWNS_DIR / (name + ".json")
    if not p.is_file():
        raise UserError("unknown town %r: use one of %s, gen:SEED (a generated town) or a town .json path"
                        % (name, ", ".join(town_names())))
    try:
        spec = json.loads(p.read_text(encoding="utf-8"))
    except ValueError as exc:
        raise UserError("%s: not valid JSON (%s): fix the town file" % (p, exc)) from None
    town = Town(str(spec.get("name", p.stem)), spec, where=str(p))
    _CACHE[name] = town
    return town


def to_inference_route(route: Route, source: str = ""):
    """The route as ``inference.routefile.Route`` (what a route file or mission gives ``RouteFollower``),
    with the town's home as the ENU origin and each waypoint's explicit command."""
    from inference.routefile import Route as FileRoute
    from inference.routefile import Waypoint as FileWaypoint

    town = route.town
    name = source or "%s:%s->%s" % (town.name, route.start.name, route.goal.name)
    wps = tuple(FileWaypoint(w.lat_deg, w.lon_deg, 0.0, w.command, "waypoint %d" % i)
                for i, w in enumerate(route.waypoints))
    return FileRoute(wps, (town.home_lat_deg, town.home_lon_deg, 0.0), name)
