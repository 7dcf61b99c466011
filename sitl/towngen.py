"""Generated towns: a new town from a seed (``--town gen:SEED``), and which seeds are held out.

Role: an unlimited supply of towns no decision has looked at. ``generate_spec(seed, build)`` draws a town file
(the format of ``sitl/towns/*.json``, so everything that takes a town takes it) from a jittered grid of
intersections:

* junctions: T and X from the grid, roads removed at random (the nodes left with two roads become
  rounded corners), Y forks (a T whose through road leaves the node 35-60 deg off the stem's axis on
  both sides and bends back), oblique junctions (node jitter) and at most one roundabout (a one-way
  ring, counter-clockwise as right-hand traffic drives it, 7.5-9.5 m radius, its arms T-junctions on it;
  a route gives RIGHT into it, STRAIGHT past each exit and RIGHT out);
* geometry: lanes 1.0-1.4 m, kerbs 8-20 cm, corners of 4-9 m radius, curved roads of 5-14 m radius;
* looks (``sitl/render.py`` styles): dashed, double solid or no centre line, white or yellow, edge lines
  or none, plain or striped kerbs, the tarmac's and the ground's colour and grain, avenue (trees, lamps,
  houses), industrial (hedges, bollards, warehouses) or mixed roadside objects; traffic as in every town.

A draw is kept only if it passes ``check_spec``: it loads as a ``Town``, every node's roads leave at least
60 deg apart (sharper junction turns are beyond the truck's lane), roads are long enough to hold a lane
between junctions, no road comes near another or near a node it does not join, no curve is tighter than
3 m, every road direction reaches every other without U-turns (so every place reaches every other), and
``sitl bench`` finds the full protocol's PROTOCOL_PAIRS start/goal pairs of every CoRL 2017 task in it.
Otherwise the same random stream draws again: the result is still a function of the seed.

Same seed, same town, on any machine: one ``random.Random(seed)`` stream, used only through its
``random()`` (53-bit floats, the same on every platform and Python 3 version), no set or hash order, and
every coordinate rounded to 1 cm before the town is built. ``town_digest`` hashes the spec and the built
geometry (rounded to 1 mm) so two machines can compare.

Held out (docs/heldout.md): seeds below HELDOUT_FIRST_SEED are for training and collection; seeds from it
on are held out, except those listed in ``sitl/towns/heldout_spent.json`` (held-out seeds that informed a
decision, moved to the training side). ``sitl collect`` refuses a held-out town unless ``--allow-heldout``.
"""
import hashlib
import json
import math
import random
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from firmware_bridge.errors import UserError

PREFIX = "gen:"
HELDOUT_FIRST_SEED = 1_000_000
MAX_SEED = 2 ** 63 - 1
SPENT_FILE = Path(__file__).resolve().parent / "towns" / "heldout_spent.json"
GENERATOR_VERSION = 1  # bump when a seed's town changes; the digest and the report carry it
MAX_DRAWS = 60  # redraws of a rejected town (measured: seeds 0-499 need at most a few)

# Checks (check_spec). Between two roads leaving a node: town4's 35 deg fork has 70 deg between its arms,
# and the expert drives its 110 deg arm-to-arm turn; 60 deg (a 120 deg turn) is the sharpest kept.
MIN_LEAVE_ANGLE_DEG = 60.0
MIN_CURVE_RADIUS_M = 3.0  # town3's 3.5 m chicane is the tightest hand-made curve
ROAD_CLEARANCE_M = 1.5  # grass between the kerbs of two roads that do not meet
NEAR_NODE_M = 4.0  # a road's ends within this of the road width from a node are the junction's
PROTOCOL_PAIRS = 25  # start/goal pairs per task of the thesis's full protocol (sitl bench --episodes-per-task)


def _r2(v: float) -> float:
    """A coordinate rounded to 1 cm: what the town file holds (no last-bit platform differences)."""
    return round(float(v), 2) + 0.0


class _Draw:
    """The seed's random stream, used only through ``random()``."""

    def __init__(self, seed: int) -> None:
        self._rng = random.Random(seed)

    def random(self) -> float:
        return self._rng.random()

    def uniform(self, lo: float, hi: float) -> float:
        return lo + (hi - lo) * self._rng.random()

    def integer(self, lo: int, hi: int) -> int:
        """lo .. hi inclusive."""
        return lo + min(hi - lo, int(self._rng.random() * (hi - lo + 1)))

    def chance(self, p: float) -> bool:
        return self._rng.random() < p

    def pick(self, seq: Sequence):
        return seq[self.integer(0, len(seq) - 1)]

    def shuffled(self, seq: Sequence) -> list:
        out = list(seq)
        for i in range(len(out) - 1, 0, -1):
            j = self.integer(0, i)
            out[i], out[j] = out[j], out[i]
        return out


# --------------------------------------------------------------------------- seeds and the held-out rule

def parse_seed(name: str) -> int:
    """The seed of ``gen:SEED`` (a whole number 0 .. 2^63-1); one line naming the fix otherwise."""
    text = name[len(PREFIX):] if name.startswith(PREFIX) else name
    if not (text.isdigit() and text.isascii()) or int(text) > MAX_SEED:
        raise UserError("town %r: a generated town is gen:SEED with SEED a whole number 0 .. %d (e.g. gen:42)"
                        % (name, MAX_SEED))
    return int(text)


def town_name(seed: int) -> str:
    return "%s%d" % (PREFIX, seed)


def spent_seeds() -> Dict[int, str]:
    """Held-out seeds that informed a decision (moved to the training side), with why and when."""
    if not SPENT_FILE.is_file():
        return {}
    try:
        doc = json.loads(SPENT_FILE.read_text(encoding="utf-8"))
        return {int(e["seed"]): "%s (%s)" % (e["reason"], e["date"]) for e in doc["spent"]}
    except (ValueError, KeyError, TypeError) as exc:
        raise UserError("%s: malformed (%s): each entry of \"spent\" needs seed, reason, date"
                        % (SPENT_FILE, exc)) from None


def is_heldout_seed(seed: int) -> bool:
    return seed >= HELDOUT_FIRST_SEED and seed not in spent_seeds()


def town_split(town) -> str:
    """``training``, ``held-out`` or ``spent`` (held out until it informed a decision) for a town: a generated
    one by its seed, a hand-made one by its file's ``role``."""
    name = getattr(town, "name", str(town))
    if name.startswith(PREFIX):
        seed = parse_seed(name)
        if seed < HELDOUT_FIRST_SEED:
            return "training"
        return "spent" if seed in spent_seeds() else "held-out"
    role = str(getattr(town, "role", "")).lower()
    if role.startswith("spent"):
        return "spent"
    return "held-out" if role.startswith("held-out") or role.startswith("held out") else "training"


# --------------------------------------------------------------------------- drawing a town

_GRID_NAMES = "ABCDEFGHIJKLMNOPQRST"  # grid nodes: one upper-case letter each (at most 5 x 4)
_RING_NAMES = "abcdefgh"  # a roundabout's ring nodes: lower case, so place names never collide


def _unit(v: Tuple[float, float]) -> Tuple[float, float]:
    n = math.hypot(v[0], v[1])
    return (v[0] / n, v[1] / n)


def _draw_style(d: _Draw) -> Dict:
    grey = d.uniform(0.85, 1.3)
    ground = (d.uniform(0.7, 1.25), d.uniform(0.8, 1.25), d.uniform(0.75, 1.4))  # B, G, R: green to dry
    centre = d.pick(("dashed", "dashed", "double_solid", "none"))
    return {"centre_line": centre,
            "centre_colour": "yellow" if centre == "double_solid" and d.chance(0.7) else d.pick(("white", "yellow")),
            "edge_lines": d.chance(0.55),
            "kerb": d.pick(("plain", "plain", "striped")),
            "asphalt_scale": [_r2(grey * d.uniform(0.95, 1.05)) for _ in range(3)],
            "asphalt_noise_scale": _r2(d.uniform(0.5, 1.6)),
            "grass_scale": [_r2(g) for g in ground],
            "objects": d.pick(("avenue", "industrial", "mixed")),
            "dash_m": _r2(d.uniform(0.4, 0.9)), "gap_m": _r2(d.uniform(0.6, 1.3))}


def _draw_grid(d: _Draw):
    nx = d.integer(3, 5)
    ny = d.integer(3, 3 if nx == 5 else 4)
    xs = [0.0]
    for _ in range(nx - 1):
        xs.append(xs[-1] + d.uniform(28.0, 40.0))
    ys = [0.0]
    for _ in range(ny - 1):
        ys.append(ys[-1] + d.uniform(26.0, 36.0))
    nodes: Dict[str, Tuple[float, float]] = {}
    grid: Dict[Tuple[int, int], str] = {}
    for j in range(ny):
        for i in range(nx):
            n = _GRID_NAMES[j * nx + i]
            grid[(i, j)] = n
            nodes[n] = (_r2(xs[i] + d.uniform(-2.5, 2.5)), _r2(ys[j] + d.uniform(-2.5, 2.5)))
    edges: List[List] = []
    for j in range(ny):
        for i in range(nx):
            if i + 1 < nx:
                edges.append([grid[(i, j)], grid[(i + 1, j)], [], {}])
            if j + 1 < ny:
                edges.append([grid[(i, j)], grid[(i, j + 1)], [], {}])
    return nodes, edges


def _degrees(nodes, edges) -> Dict[str, int]:
    deg = {n: 0 for n in nodes}
    for e in edges:
        deg[e[0]] += 1
        deg[e[1]] += 1
    return deg


def _connected(nodes, edges) -> bool:
    adj: Dict[str, List[str]] = {n: [] for n in nodes}
    for e in edges:
        adj[e[0]].append(e[1])
        adj[e[1]].append(e[0])
    start = sorted(nodes)[0]
    seen, stack = {start}, [start]
    while stack:
        for m in adj[stack.pop()]:
            if m not in seen:
                seen.add(m)
                stack.append(m)
    return len(seen) == len(nodes)


def _remove_roads(d: _Draw, nodes, edges) -> List[List]:
    """Drop some grid roads: blocks merge, corners appear; no node keeps fewer than two roads."""
    p = d.uniform(0.1, 0.3)
    for e in d.shuffled(list(edges)):
        if not d.chance(p):
            continue
        rest = [x for x in edges if x is not e]
        deg = _degrees(nodes, rest)
        if deg[e[0]] >= 2 and deg[e[1]] >= 2 and _connected(nodes, rest):
            edges = rest
    return edges


def _first_point(e, node: str, nodes) -> Tuple[float, float]:
    """The point the road of edge ``e`` heads for when it leaves ``node``: its first via or far node."""
    if e[0] == node:
        return tuple(e[2][0][:2]) if e[2] else nodes[e[1]]
    return tuple(e[2][-1][:2]) if e[2] else nodes[e[0]]


def _leave_dirs(node: str, nodes, edges) -> List[Tuple[float, object]]:
    """(direction in rad, edge) of every road leaving ``node``, sorted by direction."""
    p = nodes[node]
    out = []
    for e in edges:
        if node in (e[0], e[1]):
            q = _first_point(e, node, nodes)
            out.append((math.atan2(q[1] - p[1], q[0] - p[0]), e))
    return sorted(out, key=lambda t: t[0])


def _add_forks(d: _Draw, nodes, edges, budget: int) -> Tuple[List[str], List[List]]:
    """Turn T-junctions (a straight through road and a stem) into Y forks: both arms leave the node
    35-60 deg off the direction away from the stem, then bend back to their far nodes."""
    forks: List[str] = []
    deg = _degrees(nodes, edges)
    for n in sorted(nodes):
        if len(forks) >= budget or deg[n] != 3 or not d.chance(0.45):
            continue
        mine = [e for e in edges if n in (e[0], e[1])]
        if any(e[2] for e in mine) or any(m in forks for e in mine for m in (e[0], e[1])):
            continue
        far_of = [nodes[e[1] if e[0] == n else e[0]] for e in mine]
        dirs = [_unit((f[0] - nodes[n][0], f[1] - nodes[n][1])) for f in far_of]
        stem = None
        for k in range(3):  # the stem: the road whose two others are one straight road through the node
            a, b = [i for i in range(3) if i != k]
            if dirs[a][0] * dirs[b][0] + dirs[a][1] * dirs[b][1] < -0.95:
                stem = k
        if stem is None:
            continue
        away = (-dirs[stem][0], -dirs[stem][1])
        alpha = math.radians(d.uniform(35.0, 60.0))
        reach = d.uniform(9.0, 12.0)
        back = d.uniform(7.0, 9.0)
        radius = _r2(d.uniform(4.5, 7.0))
        for k in range(3):
            if k == stem:
                continue
            e, u, far, p = mine[k], dirs[k], far_of[k], nodes[n]
            # ``away`` turned by alpha towards this arm's side (counter-clockwise where the arm is to its left)
            c = math.cos(alpha)
            s = math.sin(alpha) if away[0] * u[1] - away[1] * u[0] > 0.0 else -math.sin(alpha)
            arm = (away[0] * c - away[1] * s, away[0] * s + away[1] * c)
            v1 = [_r2(p[0] + reach * arm[0]), _r2(p[1] + reach * arm[1]), radius]
            v2 = [_r2(far[0] - back * u[0]), _r2(far[1] - back * u[1]), radius]
            e[2] = [v1, v2] if e[0] == n else [v2, v1]
        forks.append(n)
    return forks, edges


def _add_curves(d: _Draw, nodes, edges) -> None:
    """Bend some straight roads into a curve: a via point off the middle, 4-8 m to one side."""
    p = d.uniform(0.15, 0.35)
    for e in edges:
        # A roundabout's arms stay straight: a curve there would meet the ring at a slant.
        if e[2] or e[0] in _RING_NAMES or e[1] in _RING_NAMES or not d.chance(p):
            continue
        a, b = nodes[e[0]], nodes[e[1]]
        u = _unit((b[0] - a[0], b[1] - a[1]))
        off = d.uniform(4.0, 8.0) * (1.0 if d.chance(0.5) else -1.0)
        at = d.uniform(0.35, 0.65)
        e[2] = [[_r2(a[0] + at * (b[0] - a[0]) - off * u[1]), _r2(a[1] + at * (b[1] - a[1]) + off * u[0]),
                 _r2(d.uniform(5.0, 14.0))]]


def _add_roundabout(d: _Draw, nodes, edges, avoid: Sequence[str]) -> Tuple[Optional[str], List[List]]:
    """Replace one intersection by a roundabout: a ring of one-way roads (counter-clockwise) around its
    place, one ring node where each of its roads arrives."""
    deg = _degrees(nodes, edges)
    cands = [n for n in sorted(nodes) if deg[n] >= 3 and n not in avoid and
             not any(e[2] for e in edges if n in (e[0], e[1]))]
    if not cands or not d.chance(0.65):
        return None, edges
    n = d.pick(cands)
    radius = d.uniform(7.5, 9.5)
    dirs = _leave_dirs(n, nodes, edges)
    gaps = [(dirs[(k + 1) % len(dirs)][0] - dirs[k][0]) % (2 * math.pi) for k in range(len(dirs))]
    if min(gaps) < math.radians(70.0):
        return None, edges
    c = nodes[n]
    ring = []
    for k, (theta, e) in enumerate(dirs):
        name = _RING_NAMES[k]
        nodes[name] = (_r2(c[0] + radius * math.cos(theta)), _r2(c[1] + radius * math.sin(theta)))
        if e[0] == n:
            e[0] = name
        else:
            e[1] = name
        ring.append((theta, name))
    del nodes[n]
    for k, (theta, name) in enumerate(ring):
        nxt = ring[(k + 1) % len(ring)][1]
        gap = gaps[k]
        m = max(1, int(math.ceil(gap / math.radians(100.0))))
        step = gap / m
        vias = []
        for i in range(m):  # the corners of the polygon round the ring, each rounded with the ring's radius
            phi = theta + (i + 0.5) * step
            r = radius / math.cos(step / 2.0)
            vias.append([_r2(c[0] + r * math.cos(phi)), _r2(c[1] + r * math.sin(phi)), _r2(radius)])
        edges.append([name, nxt, vias, {"one_way": True, "places": False}])
    return n, edges


def _draw_spec(d: _Draw, seed: int) -> Dict:
    nodes, edges = _draw_grid(d)
    edges = _remove_roads(d, nodes, edges)
    forks, edges = _add_forks(d, nodes, edges, budget=d.integer(0, 2))
    roundabout, edges = _add_roundabout(d, nodes, edges, forks)
    _add_curves(d, nodes, edges)
    lane = _r2(round(d.uniform(1.0, 1.4) * 20.0) / 20.0)
    geometry = {"lane_width_m": lane, "kerb_width_m": _r2(d.uniform(0.08, 0.2)),
                "curve_radius_m": _r2(round(d.uniform(4.0, 9.0) * 2.0) / 2.0)}
    style = _draw_style(d)
    home = {"lat_deg": round(d.uniform(-45.0, 60.0), 6), "lon_deg": round(d.uniform(-170.0, 170.0), 6),
            "where": "generated (an arbitrary place from the seed)"}
    kinds = ["X and T junctions"] + (["%d Y fork%s" % (len(forks), "s" if len(forks) > 1 else "")] if forks else []) \
        + (["a roundabout"] if roundabout else [])
    return {"name": town_name(seed), "role": ("held-out test (generated)" if seed >= HELDOUT_FIRST_SEED else
                                              "training (generated)"),
            "description": "Generated from seed %d (sitl/towngen.py v%d): %s; %.2f m lanes, %s centre line, %s "
                           "objects." % (seed, GENERATOR_VERSION, ", ".join(kinds), lane, style["centre_line"],
                                         style["objects"]),
            "home": home, "geometry": geometry, "style": style,
            "nodes": {k: [v[0], v[1]] for k, v in sorted(nodes.items())},
            "edges": [e[:3] + ([e[3]] if e[3] else []) for e in edges],
            "generated": {"seed": seed, "version": GENERATOR_VERSION, "forks": forks,
                          "roundabout": bool(roundabout)}}


# --------------------------------------------------------------------------- checks

def _leave_angle_problem(town) -> str:
    for node, p in sorted(town.nodes.items()):
        angles = []
        for r in town.roads:
            for end, pts in ((r.a, r.centre), (r.b, r.centre[::-1])):
                if end == node:
                    v = pts[min(40, len(pts) - 1)] - p  # 4 m out, past the junction's straight stub
                    angles.append(math.atan2(v[1], v[0]))
        angles.sort()
        gaps = [(angles[(k + 1) % len(angles)] - angles[k]) % (2 * math.pi) for k in range(len(angles))]
        if math.degrees(min(gaps)) < MIN_LEAVE_ANGLE_DEG:
            return "roads leave node %s %.0f deg apart (< %.0f)" % (node, math.degrees(min(gaps)),
                                                                    MIN_LEAVE_ANGLE_DEG)
    return ""


def _curvature_problem(town) -> str:
    for r in town.roads:
        h = np.unwrap(np.arctan2(*np.gradient(r.centre, axis=0).T[::-1]))
        k = np.abs(np.gradient(h) / np.maximum(np.gradient(r.s), 1e-9))
        k = np.convolve(k, np.ones(5) / 5.0, mode="same")  # over half a metre: the samples' jitter out
        if k.max() > 1.0 / MIN_CURVE_RADIUS_M:
            return "road %s-%s curves at %.1f m radius (< %.1f)" % (r.a, r.b, 1.0 / k.max(), MIN_CURVE_RADIUS_M)
    return ""


def _clearance_problem(town) -> str:
    """Two roads closer than their kerbs plus ROAD_CLEARANCE_M away from the nodes they share, or a road
    over a node it does not join."""
    width = town.road_width_m + 2.0 * town.kerb_width_m
    end_m = town.intersection_radius_m + width + NEAR_NODE_M
    pts, masks = [], []
    for r in town.roads:
        p = r.centre[::5]  # every 0.5 m
        s = r.s[::5]
        pts.append(p)
        masks.append((s > end_m) & (s < r.length_m - end_m))
    for i, r in enumerate(town.roads):
        if r.length_m < 2.0 * town.intersection_trim_m + 4.0:
            return "road %s-%s is %.1f m: too short for a lane between its junctions" % (r.a, r.b, r.length_m)
        for n, q in town.nodes.items():
            if n in (r.a, r.b):
                continue
            if np.hypot(*(pts[i] - q).T).min() < town.intersection_radius_m + width:
                return "road %s-%s runs over node %s" % (r.a, r.b, n)
        for j in range(i + 1, len(town.roads)):
            a, b = pts[i][masks[i]], pts[j]
            if not len(a):
                continue
            lo, hi = a.min(axis=0) - width - ROAD_CLEARANCE_M, a.max(axis=0) + width + ROAD_CLEARANCE_M
            if (b.max(axis=0) < lo).any() or (b.min(axis=0) > hi).any():
                continue
            shared = {r.a, r.b} & {town.roads[j].a, town.roads[j].b}
            keep = masks[j] if shared else np.ones(len(b), bool)
            if not keep.any():
                continue
            dmin = np.hypot(*(a[:, None, :] - b[keep][None, :, :]).transpose(2, 0, 1)).min()
            if dmin < width + ROAD_CLEARANCE_M:
                return "roads %s-%s and %s-%s come %.1f m close" % (r.a, r.b, town.roads[j].a, town.roads[j].b, dmin)
    return ""


def connectivity_problem(town) -> str:
    """Every allowed road direction reaches every other without a U-turn (so every place reaches every
    other place), checked on the directed graph of (road, direction) states."""
    states = [(r.index, f) for r in town.roads for f in ((True,) if r.one_way else (True, False))]

    def successors(state):
        road, fwd = state
        r = town.roads[road]
        node = r.b if fwd else r.a
        return [(q, g) for q, g in town.exits(node) if q != road]

    def reach(start, step) -> set:
        seen, stack = {start}, [start]
        while stack:
            for nxt in step(stack.pop()):
                if nxt not in seen:
                    seen.add(nxt)
                    stack.append(nxt)
        return seen

    back: Dict[Tuple[int, bool], List[Tuple[int, bool]]] = {s: [] for s in states}
    for s in states:
        for t in successors(s):
            back[t].append(s)
    fwd_seen = reach(states[0], successors)
    back_seen = reach(states[0], lambda s: back[s])
    lost = [s for s in states if s not in fwd_seen or s not in back_seen]
    if lost:
        r = town.roads[lost[0][0]]
        return "road %s-%s (%s) cannot be reached from every other road or reach them" % (
            r.a, r.b, "forward" if lost[0][1] else "backward")
    return ""


def check_spec(spec: Dict, build: Callable[[str, Dict], object], name: str = "generated town") -> str:
    """'' if the town ``build(name, spec)`` makes (``sitl.world.Town``) is usable, else why not (the
    generator draws again)."""
    from sitl.tasks import SUITES, make_tasks

    try:
        town = build(name, spec)
    except UserError as exc:
        return str(exc)
    for check in (_leave_angle_problem, _curvature_problem, _clearance_problem, connectivity_problem):
        why = check(town)
        if why:
            return why
    tasks = make_tasks(town, "corl2017", PROTOCOL_PAIRS, 0, warn=False)
    for task in SUITES["corl2017"]:
        n = sum(t.name == task for t in tasks)
        if n < PROTOCOL_PAIRS:
            return "only %d %s start/goal pairs (the full protocol needs %d)" % (n, task, PROTOCOL_PAIRS)
    return ""


# --------------------------------------------------------------------------- the entry points

def generate_spec(seed: int, build: Callable[[str, Dict], object]) -> Dict:
    """The town file of ``gen:SEED`` (a dict in the format of sitl/towns/*.json); ``build(name, spec)`` makes
    the town a draw is checked on (``sitl.world.Town``: this module sits below sitl.world, which calls it as
    ``sitl.world.generated_spec(seed)``)."""
    if not (isinstance(seed, int) and 0 <= seed <= MAX_SEED):
        raise UserError("seed %r: give a whole number 0 .. %d" % (seed, MAX_SEED))
    d = _Draw(seed)
    rejected = []
    for draw in range(MAX_DRAWS):
        spec = _draw_spec(d, seed)
        why = check_spec(spec, build, town_name(seed))
        if not why:
            spec["generated"]["draws"] = draw + 1
            return spec
        rejected.append(why)
    raise UserError("gen:%d: no usable town in %d draws (last: %s): use another seed and report this one"
                    % (seed, MAX_DRAWS, rejected[-1]))


def spec_digest(spec: Dict) -> str:
    return hashlib.sha256(json.dumps(spec, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def town_digest(town) -> str:
    """SHA-256 over the town's file and its built geometry (road centrelines and places, rounded to 1 mm):
    the same on every machine for the same seed."""
    h = hashlib.sha256()
    h.update(json.dumps({"name": town.name, "home": [town.home_lat_deg, town.home_lon_deg],
                         "geometry": [town.lane_width_m, town.kerb_width_m, town.curve_radius_m],
                         "style": town.style}, sort_keys=True).encode())
    for n, p in sorted(town.nodes.items()):
        h.update(("%s %.3f %.3f;" % (n, p[0], p[1])).encode())
    for r in town.roads:
        h.update(("%d %s %s %d %d;" % (r.index, r.a, r.b, r.one_way, len(r.centre))).encode())
        h.update(np.round(r.centre * 1000.0).astype(np.int64).tobytes())
    for k, p in sorted(town.places.items()):
        h.update(("%s %d %.3f;" % (k, p.road, p.s_m)).encode())
    return h.hexdigest()
