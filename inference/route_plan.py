"""The route's plan: its geometry in a local ENU plane and its manoeuvres (pure, no vehicle state).

``RoutePlan`` prepares a route for ``inference.route.RouteFollower`` (see that module's docstring for
what a manoeuvre and its command window are); ``RoutePlan.command_at(s)`` is the noise-free answer the
simulator uses as its reference; ``plan_summary`` words it for ``python -m inference.route FILE``.
"""
import logging
import math
from dataclasses import dataclass
from typing import List, Optional, Tuple

from firmware_bridge.errors import UserError
from inference.config import RouteConfig
from inference.geodesy import LocalFrame, wrap_180_deg, wrap_deg
from inference.routefile import Route
from inference.types import CommandCode

log = logging.getLogger("inference.route")

# A waypoint whose heading change is below this is no bend at all (digitising jitter): it neither
# starts nor joins a turn cluster unless it carries an explicit command.
BEND_MIN_DEG = 1.0
# A turn cluster's extent (where its command window is anchored) is the part that makes the middle half
# of its heading change: a few degrees of jitter before or after a corner do not move the window.
_EXTENT_LO = 0.25
_EXTENT_HI = 0.75
# Corner bisector test only where the two legs are not nearly opposite (|u_in + u_out| > this; a 180 deg
# hairpin has no bisector and uses the along-track test alone).
_BISECTOR_MIN_NORM = 0.1
# Nearer to the next leg than to this one by this much (above the ~0.7 m of filtered 2 m GPS noise)
# to switch legs on distance and course alone.
_SWITCH_MARGIN_M = 1.0


@dataclass(frozen=True)
class Manoeuvre:
    """A place on the route where the truck is told something other than FOLLOW."""

    first_wp: int
    last_wp: int
    s_first_m: float  # arc length of the first / last waypoint of the cluster
    s_last_m: float
    angle_deg: float  # summed heading change over the cluster, + = clockwise (right)
    code: CommandCode
    explicit: bool
    start_m: float  # the command window [start_m, end_m) in arc length
    end_m: float

    @property
    def is_turn(self) -> bool:
        return self.code in (CommandCode.LEFT, CommandCode.RIGHT)


class RoutePlan:
    """The route's geometry in a local ENU plane and its manoeuvres (pure, no vehicle state)."""

    def __init__(self, route: Route, cfg: RouteConfig) -> None:
        if len(route.waypoints) < 2:
            raise UserError(f"{route.source or 'route'}: a route needs at least 2 waypoints, "
                            f"found {len(route.waypoints)}: add the goal")
        self.route = route
        self.cfg = cfg
        lat0, lon0, alt0 = route.origin
        self.frame = LocalFrame(lat0, lon0, alt0)
        self.xy: List[Tuple[float, float]] = [self.frame.to_enu(w.lat_deg, w.lon_deg) for w in route.waypoints]
        n = len(self.xy)
        self.length_of: List[float] = []
        self.dir_of: List[Tuple[float, float]] = []
        self.heading_of: List[float] = []
        self.s_at: List[float] = [0.0]
        for i in range(n - 1):
            de = self.xy[i + 1][0] - self.xy[i][0]
            dn = self.xy[i + 1][1] - self.xy[i][1]
            length = math.hypot(de, dn)
            if length <= 0.0:  # routefile merges duplicates; guard anyway
                raise UserError(f"{route.source}: {route.waypoints[i + 1].where}: same position as the previous "
                                "waypoint: remove one")
            self.length_of.append(length)
            self.dir_of.append((de / length, dn / length))
            self.heading_of.append(wrap_deg(math.degrees(math.atan2(de, dn))))
            self.s_at.append(self.s_at[-1] + length)
        self.length_m = self.s_at[-1]
        # Heading change at each waypoint (0 at the ends): + = clockwise = right.
        self.turn_deg: List[float] = [0.0] * n
        for k in range(1, n - 1):
            self.turn_deg[k] = wrap_180_deg(self.heading_of[k] - self.heading_of[k - 1])
        self.manoeuvres: List[Manoeuvre] = self._find_manoeuvres()

    @property
    def n_legs(self) -> int:
        return len(self.length_of)

    def _find_manoeuvres(self) -> List[Manoeuvre]:
        cfg = self.cfg
        wps = self.route.waypoints
        n = len(wps)
        if wps[-1].command is not None:
            log.warning("%s: %s: a command at the last waypoint (the goal) is ignored", self.route.source, wps[-1].where)
        candidates = [k for k in range(0, n - 1)
                      if wps[k].command is not None or abs(self.turn_deg[k]) >= BEND_MIN_DEG]
        clusters: List[List[int]] = []
        for k in candidates:
            if clusters:
                c = clusters[-1]
                last, first = c[-1], c[0]
                sign_c = sum(self.turn_deg[j] for j in c)
                same_sign = (abs(self.turn_deg[k]) < BEND_MIN_DEG or abs(sign_c) < BEND_MIN_DEG
                             or (self.turn_deg[k] > 0) == (sign_c > 0))
                cmds = {wps[j].command for j in c if wps[j].command is not None}
                conflict = wps[k].command is not None and cmds and wps[k].command not in cmds
                # An explicit FOLLOW ("this bend is no turn") speaks for its own waypoint only: it must
                # not swallow a real corner drawn a few metres away.
                conflict = conflict or wps[k].command == CommandCode.FOLLOW or CommandCode.FOLLOW in cmds
                if (self.s_at[k] - self.s_at[last] < cfg.turn_merge_m
                        and self.s_at[k] - self.s_at[first] <= 2.0 * cfg.turn_merge_m
                        and same_sign and not conflict):
                    c.append(k)
                    continue
            clusters.append([k])
        found: List[Tuple[int, int, float, CommandCode, bool]] = []  # (first, last, angle, code, explicit)
        for c in clusters:
            angle = sum(self.turn_deg[j] for j in c)
            c = self._extent(c, angle)
            explicit = [cmd for cmd in (wps[j].command for j in c) if cmd is not None]
            if explicit:
                code = explicit[0]
            elif abs(angle) > cfg.turn_angle_deg:
                code = CommandCode.RIGHT if angle > 0 else CommandCode.LEFT
            else:
                continue
            found.append((c[0], c[-1], angle, code, bool(explicit)))
        out: List[Manoeuvre] = []
        starts = [self.s_at[f[0]] - cfg.turn_lead_m for f in found]
        ends = [self.s_at[f[1]] + cfg.turn_exit_m for f in found]
        for j in range(len(found) - 1):
            if starts[j + 1] < ends[j]:
                # Overlap: the later manoeuvre takes over, but not before the earlier one's last waypoint
                # and not after its own first waypoint.
                boundary = min(max(self.s_at[found[j][1]], starts[j + 1]), self.s_at[found[j + 1][0]])
                ends[j] = boundary
                starts[j + 1] = boundary
        for j, (first, last, angle, code, is_explicit) in enumerate(found):
            out.append(Manoeuvre(first, last, self.s_at[first], self.s_at[last], angle, code, is_explicit,
                                 starts[j], ends[j]))
        return [m for m in out if m.code != CommandCode.FOLLOW]

    def _extent(self, cluster: List[int], angle: float) -> List[int]:
        """The waypoints of a cluster that make the middle of its heading change (from the one that
        passes _EXTENT_LO of it to the last one starting before _EXTENT_HI), plus any explicit ones:
        small bends at the ends (digitising jitter, a recorded track) must not move the command window."""
        wps = self.route.waypoints
        if len(cluster) == 1 or abs(angle) < BEND_MIN_DEG:
            return cluster
        sign = 1.0 if angle > 0 else -1.0
        total = abs(angle)
        cum = 0.0
        lo = hi = None
        for j in cluster:
            before = cum * sign
            cum += self.turn_deg[j]
            if lo is None and cum * sign >= _EXTENT_LO * total:
                lo = j
            if before < _EXTENT_HI * total:
                hi = j
        if lo is None or hi is None or lo > hi:
            return cluster
        marked = [j for j in cluster if wps[j].command is not None]
        if marked:
            lo, hi = min(lo, marked[0]), max(hi, marked[-1])
        return [j for j in cluster if lo <= j <= hi]

    # ---- geometry queries (ENU metres)

    def project(self, leg: int, east_m: float, north_m: float) -> Tuple[float, float]:
        """(along_m from the leg's start, cross_m: + = right of the direction of travel)."""
        x0, y0 = self.xy[leg]
        ue, un = self.dir_of[leg]
        de, dn = east_m - x0, north_m - y0
        return de * ue + dn * un, de * un - dn * ue

    def segment_distance(self, leg: int, east_m: float, north_m: float) -> float:
        along, cross = self.project(leg, east_m, north_m)
        if along < 0.0:
            return math.hypot(east_m - self.xy[leg][0], north_m - self.xy[leg][1])
        if along > self.length_of[leg]:
            return math.hypot(east_m - self.xy[leg + 1][0], north_m - self.xy[leg + 1][1])
        return abs(cross)

    def progress(self, leg: int, along_m: float) -> float:
        """Arc length along the route (negative before the first waypoint, beyond the length past the goal)."""
        if leg == 0 and along_m < 0.0:
            return along_m
        if leg == self.n_legs - 1 and along_m > self.length_of[leg]:
            return self.s_at[leg] + along_m
        # Not clamped at 0: a leg entered early (acceptance radius larger than closely spaced waypoints,
        # a cut corner) starts slightly behind its first waypoint, so s does not jump ahead.
        return self.s_at[leg] + min(max(along_m, -self.s_at[leg]), self.length_of[leg])

    def passed_end(self, leg: int, east_m: float, north_m: float, acceptance_m: float,
                   corner_zone_m: float = 0.0, course_deg: Optional[float] = None,
                   max_pass_m: float = math.inf) -> bool:
        """Has the truck reached or passed the waypoint at the end of ``leg``?

        Inside the acceptance radius; or past it along-track; or, within ``corner_zone_m`` of it, past the
        bisector of the corner (a truck cuts corners) while heading closer to the next leg than to this
        one (``course_deg``; None when too slow for a course: the bisector alone then); or, moving and
        heading along the next leg, nearer to the next leg than to this one (sharp turns). The along-track
        and sharp-turn tests only within ``max_pass_m`` of the waypoint: far off, the truck is lost.
        """
        xe, ye = self.xy[leg + 1]
        dist = math.hypot(east_m - xe, north_m - ye)
        if dist <= acceptance_m:
            return True
        along, _ = self.project(leg, east_m, north_m)
        if along >= self.length_of[leg] and dist <= max_pass_m:
            return True
        if leg + 1 >= self.n_legs:
            return False
        heading_out = True
        if course_deg is not None:
            err_in = abs(wrap_180_deg(course_deg - self.heading_of[leg]))
            err_out = abs(wrap_180_deg(course_deg - self.heading_of[leg + 1]))
            heading_out = err_out <= err_in
        if dist <= corner_zone_m and heading_out:
            be = self.dir_of[leg][0] + self.dir_of[leg + 1][0]
            bn = self.dir_of[leg][1] + self.dir_of[leg + 1][1]
            if math.hypot(be, bn) > _BISECTOR_MIN_NORM and ((east_m - xe) * be + (north_m - ye) * bn) >= 0.0:
                return True
        # Sharp turns: a truck with a few metres of turning radius leaves the leg long before the corner
        # and joins the next one going back. Moving, heading along the next leg and nearer to it: there.
        if course_deg is not None and heading_out:
            d_here = self.segment_distance(leg, east_m, north_m)
            d_next = self.segment_distance(leg + 1, east_m, north_m)
            if d_next + _SWITCH_MARGIN_M < d_here and dist <= max_pass_m:
                return True
        return False

    def command_at(self, s_m: float) -> Tuple[CommandCode, Optional[int]]:
        """The command for arc length ``s_m`` without noise or hysteresis, and the manoeuvre index."""
        for j, m in enumerate(self.manoeuvres):
            if m.start_m <= s_m < m.end_m:
                return m.code, j
        return CommandCode.FOLLOW, None

    def distance_to_turn(self, s_m: float) -> float:
        """Arc length to the first waypoint of the next LEFT/RIGHT whose window is not over (0 inside one)."""
        for m in self.manoeuvres:
            if m.is_turn and s_m < m.end_m:
                return max(0.0, m.s_first_m - s_m)
        return math.inf


def plan_summary(plan: RoutePlan) -> List[str]:
    """Human-readable lines: the route, its waypoints' positions and the command windows."""
    lines = [f"{plan.route.source}: {len(plan.route.waypoints)} waypoints, {plan.length_m:.1f} m, "
             f"ENU origin {plan.frame.lat0_deg:.7f}, {plan.frame.lon0_deg:.7f}"
             f"{' (home)' if plan.route.home is not None else ' (first waypoint)'}"]
    for k, w in enumerate(plan.route.waypoints):
        e, n = plan.xy[k]
        mark = f" {w.command.name} (explicit)" if w.command is not None else ""
        lines.append(f"  wp {k:3d} {w.lat_deg:.7f} {w.lon_deg:.7f}  s {plan.s_at[k]:7.1f} m  "
                     f"E {e:7.1f} N {n:7.1f}  turn {plan.turn_deg[k]:+6.1f} deg{mark}  [{w.where}]")
    if not plan.manoeuvres:
        lines.append("  commands: FOLLOW throughout")
    for m in plan.manoeuvres:
        wp = f"wp {m.first_wp}" if m.first_wp == m.last_wp else f"wp {m.first_wp}-{m.last_wp}"
        lines.append(f"  {m.code.name:8s} at {wp} ({m.angle_deg:+.0f} deg{', explicit' if m.explicit else ''}): "
                     f"from s {m.start_m:.1f} m to {m.end_m:.1f} m")
    return lines
