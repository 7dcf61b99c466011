"""Route -> the high-level command (FOLLOW / LEFT / RIGHT / STRAIGHT) each drive-loop step.

Role: the turn-by-turn directions of a navigation app, from GPS. Called once per drive-loop step
(20-30 Hz); does work only when a new GPS position arrives (5-10 Hz), otherwise re-evaluates timers.

How (all in a local ENU plane at the route's home or first waypoint, see ``inference.geodesy``):

* ``RoutePlan`` (inference/route_plan.py) prepares the route: legs, arc length ``s`` of each waypoint,
  and the *manoeuvres*: a waypoint (or a cluster of waypoints closer than ``turn_merge_m`` along the route, e.g. a corner drawn
  with several clicks) where the heading turns by more than ``turn_angle_deg`` (sign: + clockwise =
  RIGHT, - = LEFT), or where the route file gives an explicit command (STRAIGHT through an intersection;
  FOLLOW to mark a bend that is no turn). Each manoeuvre owns a window of arc length from
  ``turn_lead_m`` before its first waypoint (thesis 6.6.3: in CARLA's data the command comes early,
  before the curve) to ``turn_exit_m`` after its last (the waypoints that make the middle half of the
  cluster's heading change: jitter at its ends does not count);
  where windows of consecutive manoeuvres overlap, the later one starts at the earlier one's last
  waypoint at the soonest. ``RoutePlan.command_at(s)`` is the
  noise-free answer (the simulator's reference).
* ``RouteFollower`` tracks the truck: a light position filter (predicts with GPS speed and course over
  ground only above ``min_course_speed_mps``, blends each fix with ``position_filter_gain``, ignores a
  single far-off fix), the current leg (advance inside the acceptance radius, once past the next
  waypoint along-track, within ``turn_merge_m`` of it past the corner's bisector while heading into the
  next leg, or, in sharp turns, once nearer the next leg and heading along it: a truck cuts corners),
  along-track / cross-track on it, and the progress ``s``. A manoeuvre's command switches on when ``s``
  enters its window, and off when ``s`` leaves the window's end, or falls ``command_hysteresis_m`` back
  behind its start: 2 m GPS noise does not flicker it.
* Safety: no fix yet -> ``valid=False`` (the drive loop waits in neutral); fix lost or stale -> the
  last command for ``gps_hold_s`` (counted from the last fresh fix seen), then ``stop``; distance from
  the route above ``off_route_warn_m`` -> a warning, above ``off_route_stop_m`` for
  ``off_route_confirm_s`` -> ``stop``; both clear when the cause does. Goal reached (acceptance radius
  or past the last waypoint) -> ``stop`` and ``goal_reached``, latched.

``python -m inference.route FILE`` previews a route: its waypoints, turns and command windows.
"""
import dataclasses
import logging
import math
from dataclasses import dataclass
from typing import Callable, Iterable, List, Optional, Sequence, Tuple

from firmware_bridge.errors import UserError
from firmware_bridge.types import NAN, Telemetry, age_s
from inference.config import RouteConfig
from inference.geodesy import LocalFrame, wrap_180_deg
from inference.interfaces import CommandSource, MissionSource
from inference.route_plan import BEND_MIN_DEG, Manoeuvre, RoutePlan, plan_summary  # noqa: F401 - re-exported
from inference.routefile import DUPLICATE_M, Route, Waypoint, read_route, route_from_autopilot
from inference.types import Command, CommandCode

log = logging.getLogger(__name__)

# Off-route warning clears below this fraction of off_route_warn_m (hysteresis for the log).
_WARN_CLEAR_FRACTION = 0.8
# Moving with the course this far from the leg's bearing for this long = driving the route backwards
# (started facing the wrong way): a warning; the off-route stop follows if it goes on.
_WRONG_WAY_DEG = 120.0
_WRONG_WAY_S = 2.0
# The filter's prediction uses at most this much time since the previous fix (a longer gap is a reset).
_MAX_PREDICT_S = 2.0
# A fix beyond jump_reset_m from the prediction is ignored until this many in a row (0.3-0.6 s at
# 5-10 Hz) say the truck really is there: one glitch must not skip a leg or stop the truck.
_JUMP_CONFIRM_FIXES = 3


class FixedCommand(CommandSource):
    """Always the same command (bench tests, a drive without a route)."""

    def __init__(self, code=CommandCode.FOLLOW) -> None:
        self.code = CommandCode.parse(code)

    def command(self, telemetry: Telemetry, now_ns: int) -> Command:
        return Command(code=self.code, t_mono_ns=now_ns)

    def __repr__(self) -> str:
        return f"FixedCommand({self.code.name})"


@dataclass(frozen=True)
class RouteStatus:
    """What the follower knows, for the status line, the ground station and the run log."""

    state: str = "waiting"  # waiting | driving | gps_hold | gps_lost | off_route | goal
    leg: int = 0
    along_m: float = NAN
    cross_track_m: float = NAN  # + = right of the route
    off_route_m: float = NAN  # distance to the route near the current leg
    progress_m: float = NAN
    length_m: float = NAN
    distance_to_turn_m: float = math.inf
    distance_to_goal_m: float = NAN
    manoeuvre: int = -1  # index into plan.manoeuvres of the active one, -1 = none
    east_m: float = NAN  # filtered position in the route's ENU frame
    north_m: float = NAN
    heading_error_deg: float = NAN  # course over ground minus leg heading; NaN when slow


class RouteFollower(CommandSource):
    """Follow a ``Route``: ``command(telemetry, now_ns) -> Command`` each drive-loop step."""

    def __init__(self, route: Route, cfg: RouteConfig) -> None:
        self.cfg = cfg
        self.plan = RoutePlan(route, cfg)
        self.reset()

    def reset(self) -> None:
        self._leg = 0
        self._pos: Optional[Tuple[float, float]] = None  # filtered ENU position
        self._pos_t_ns = 0  # stamp of the last position used
        self._outliers = 0  # consecutive fixes beyond jump_reset_m from the prediction
        self._last_fresh_ns: Optional[int] = None  # drive-loop time of the last call with a fresh fix
        self._active: Optional[int] = None  # active manoeuvre index
        self._next = 0  # first manoeuvre not completed
        self._off_since_ns: Optional[int] = None
        self._warned = False
        self._wrong_since_ns: Optional[int] = None  # since when the course is against the leg
        self._wrong_warned = False
        self._goal = False
        self._last = Command(code=CommandCode.FOLLOW, valid=False, reason="waiting for a GPS fix")
        self._status = RouteStatus(length_m=self.plan.length_m)

    @property
    def route(self) -> Route:
        return self.plan.route

    @property
    def status(self) -> RouteStatus:
        return self._status

    # ---- per step

    def command(self, telemetry: Telemetry, now_ns: int) -> Command:
        cfg = self.cfg
        fresh = (telemetry.has_fix and age_s(telemetry.position_t_ns, now_ns) <= cfg.gps_stale_s
                 and age_s(telemetry.gps_t_ns, now_ns) <= cfg.gps_stale_s)
        if fresh:
            self._last_fresh_ns = now_ns
            if telemetry.position_t_ns != self._pos_t_ns:
                self._update(telemetry)
        if self._goal:
            return self._emit(Command(code=CommandCode.FOLLOW, t_mono_ns=now_ns, stop=True, goal_reached=True,
                                      reason="goal reached"), "goal")
        if not fresh:
            return self._gps_lost(telemetry, now_ns)
        st = self._status
        off = st.off_route_m
        if off > cfg.off_route_warn_m and not self._warned:
            self._warned = True
            log.warning("off route: %.1f m from the route on leg %d (warn %.1f m, stop %.1f m)",
                        off, self._leg, cfg.off_route_warn_m, cfg.off_route_stop_m)
        elif self._warned and off < _WARN_CLEAR_FRACTION * cfg.off_route_warn_m:
            self._warned = False
            log.info("back on route: %.1f m from the route", off)
        code = self._command_code(st.progress_m)
        dist = self.plan.distance_to_turn(st.progress_m)
        if off > cfg.off_route_stop_m:
            if self._off_since_ns is None:
                self._off_since_ns = now_ns
            if (now_ns - self._off_since_ns) / 1e9 >= cfg.off_route_confirm_s:
                return self._emit(Command(code=code, t_mono_ns=now_ns, distance_to_turn_m=dist, stop=True,
                                          valid=False, reason=f"off route: {off:.1f} m from the route "
                                                              f"(limit {cfg.off_route_stop_m:g} m)"), "off_route")
        else:
            self._off_since_ns = None
        reason = f"off route {off:.1f} m" if self._warned else ""
        if self._wrong_since_ns is not None and (now_ns - self._wrong_since_ns) / 1e9 >= _WRONG_WAY_S:
            if not self._wrong_warned:
                self._wrong_warned = True
                log.warning("driving against the route: course %.0f deg off leg %d", st.heading_error_deg, st.leg)
            reason = (reason + "; " if reason else "") + "driving against the route"
        elif self._wrong_since_ns is None:
            self._wrong_warned = False
        return self._emit(Command(code=code, t_mono_ns=now_ns, distance_to_turn_m=dist, reason=reason), "driving")

    def _emit(self, cmd: Command, state: str) -> Command:
        self._status = _replace(self._status, state=state, distance_to_turn_m=cmd.distance_to_turn_m,
                                manoeuvre=-1 if self._active is None else self._active)
        if state in ("driving", "goal", "off_route"):
            self._last = cmd
        return cmd

    def _gps_lost(self, telemetry: Telemetry, now_ns: int) -> Command:
        if self._last_fresh_ns is None:
            # Not a stop: the drive loop holds neutral and waits instead of ending the run.
            return self._emit(Command(code=CommandCode.FOLLOW, t_mono_ns=now_ns, valid=False,
                                      reason="waiting for a GPS fix"), "waiting")
        lost_s = (now_ns - self._last_fresh_ns) / 1e9
        why = "no GPS fix" if not telemetry.has_fix else "GPS position stale"
        last = self._last
        if lost_s <= self.cfg.gps_hold_s and not last.stop:
            return self._emit(Command(code=last.code, t_mono_ns=now_ns, distance_to_turn_m=last.distance_to_turn_m,
                                      reason=f"{why} for {lost_s:.1f} s: holding the last command"), "gps_hold")
        return self._emit(Command(code=last.code, t_mono_ns=now_ns, distance_to_turn_m=last.distance_to_turn_m,
                                  stop=True, valid=False, reason=f"{why} for {lost_s:.1f} s "
                                                                 f"(hold {self.cfg.gps_hold_s:g} s)"), "gps_lost")

    def _command_code(self, s: float) -> CommandCode:
        """The manoeuvre state machine: enter at the window start, leave at its end (or far back)."""
        ms = self.plan.manoeuvres
        if self._active is not None:
            m = ms[self._active]
            if s >= m.end_m:
                self._next = self._active + 1
                self._active = None
            elif s < m.start_m - self.cfg.command_hysteresis_m:
                self._active = None
        while self._active is None and self._next < len(ms):
            m = ms[self._next]
            if s >= m.end_m:  # skipped over a whole window (a GPS jump): it is behind us
                self._next += 1
                continue
            if s >= m.start_m:
                self._active = self._next
            break
        return ms[self._active].code if self._active is not None else CommandCode.FOLLOW

    def _update(self, tel: Telemetry) -> None:
        """A new GPS position: filter, advance legs, project, check the goal."""
        cfg = self.cfg
        plan = self.plan
        e_meas, n_meas = plan.frame.to_enu(tel.lat_deg, tel.lon_deg)
        moving = (tel.ground_speed_mps >= cfg.min_course_speed_mps and math.isfinite(tel.course_deg)
                  and age_s(tel.velocity_t_ns, tel.position_t_ns) <= cfg.gps_stale_s)
        if self._pos is None or self._pos_t_ns <= 0:
            e, n = e_meas, n_meas
        else:
            dt = (tel.position_t_ns - self._pos_t_ns) / 1e9
            e, n = self._pos
            if moving and 0.0 < dt <= _MAX_PREDICT_S:
                c = math.radians(tel.course_deg)
                e += tel.ground_speed_mps * dt * math.sin(c)
                n += tel.ground_speed_mps * dt * math.cos(c)
            jump = math.hypot(e_meas - e, n_meas - n) > cfg.jump_reset_m
            self._outliers = self._outliers + 1 if jump else 0
            if dt > _MAX_PREDICT_S or self._outliers >= _JUMP_CONFIRM_FIXES:
                log.info("route filter reset to the GPS position: %.1f m from the prediction after %.2f s",
                         math.hypot(e_meas - e, n_meas - n), dt)
                e, n = e_meas, n_meas
                self._outliers = 0
            elif jump:
                log.debug("GPS fix %.1f m from the prediction ignored", math.hypot(e_meas - e, n_meas - n))
            else:
                g = cfg.position_filter_gain
                e += g * (e_meas - e)
                n += g * (n_meas - n)
        self._pos = (e, n)
        self._pos_t_ns = tel.position_t_ns
        last_leg = plan.n_legs - 1
        course = tel.course_deg if moving else None
        # Far from the waypoint (beyond twice the off-route stop distance: a sharp turn is cut by up to
        # ~r * tan(75 deg), 11 m for a 3 m radius) a "pass" is a truck that is lost, not one past it.
        max_pass = 2.0 * cfg.off_route_stop_m
        while self._leg < last_leg and plan.passed_end(self._leg, e, n, cfg.acceptance_radius_m,
                                                       cfg.turn_merge_m, course, max_pass):
            self._leg += 1
        leg = self._leg
        along, cross = plan.project(leg, e, n)
        if leg == last_leg and plan.passed_end(leg, e, n, cfg.acceptance_radius_m, max_pass_m=max_pass):
            self._goal = True
            log.info("goal reached: %.1f m along the %.1f m route", plan.length_m, plan.length_m)
        s = plan.progress(leg, along)
        off = min(plan.segment_distance(j, e, n) for j in range(max(0, leg - 1), min(plan.n_legs, leg + 2)))
        heading_err = NAN
        if moving:
            heading_err = wrap_180_deg(tel.course_deg - plan.heading_of[leg])
        if math.isfinite(heading_err) and abs(heading_err) > _WRONG_WAY_DEG:
            if self._wrong_since_ns is None:
                self._wrong_since_ns = tel.position_t_ns
        elif moving:
            self._wrong_since_ns = None
        self._status = _replace(self._status, leg=leg, along_m=along, cross_track_m=cross, off_route_m=off,
                                progress_m=s, distance_to_goal_m=max(0.0, plan.length_m - s), east_m=e,
                                north_m=n, heading_error_deg=heading_err)


def _replace(st: RouteStatus, **kw) -> RouteStatus:
    return dataclasses.replace(st, **kw)


# --------------------------------------------------------------------------- reporting

def describe(cmd: Command) -> str:
    """The command for the status line: ``LEFT in 6.2 m``, ``FOLLOW (turn in 35 m)``, ``STOP (goal reached)``."""
    if cmd.stop:
        return f"STOP ({cmd.reason or 'route'})"
    text = cmd.code.name
    if not cmd.valid:
        return f"{text} (invalid: {cmd.reason})" if cmd.reason else f"{text} (invalid)"
    if math.isfinite(cmd.distance_to_turn_m):
        if cmd.code in (CommandCode.LEFT, CommandCode.RIGHT):
            text += f" in {cmd.distance_to_turn_m:.1f} m"
        else:
            text += f" (turn in {cmd.distance_to_turn_m:.0f} m)"
    if cmd.reason:
        text += f" ({cmd.reason})"
    return text


def gcs_values(cmd: Command) -> List[Tuple[str, float]]:
    """NAMED_VALUE_FLOAT (name <= 10 characters, value) pairs for the ground station: the command code
    (2..5), the distance to the next turn (-1 = none ahead), stop 0/1."""
    dist = cmd.distance_to_turn_m if math.isfinite(cmd.distance_to_turn_m) else -1.0
    return [("bp_cmd", float(int(cmd.code))), ("bp_turn_m", float(dist)), ("bp_rstop", 1.0 if cmd.stop else 0.0)]


# --------------------------------------------------------------------------- sources and offline replay

# --------------------------------------------------------------------------- missions as ArduPilot runs them

def anchor_route(route: Route, lat_deg: float, lon_deg: float, where: str, merge_m: float) -> Route:
    """``route`` with its start put first: a mission's first leg, from ``(lat_deg, lon_deg)`` (home or
    where the truck stood when it first engaged) to the first waypoint. A start within ``merge_m`` of
    the first waypoint adds no leg (the truck is there already), unless the route would be one point."""
    w0 = route.waypoints[0]
    frame = LocalFrame(lat_deg, lon_deg, 0.0)
    e, n = frame.to_enu(w0.lat_deg, w0.lon_deg)
    d = math.hypot(e, n)
    if d <= max(merge_m, DUPLICATE_M) and len(route.waypoints) >= 2:
        return dataclasses.replace(route, starts_at_home=False)
    if d <= DUPLICATE_M:  # a one-waypoint mission and the truck on it: a stub leg, reached at once
        frame0 = LocalFrame(w0.lat_deg, w0.lon_deg, 0.0)
        lat_deg, lon_deg = frame0.to_geodetic(0.0, -2.0 * DUPLICATE_M)
    start = Waypoint(lat_deg, lon_deg, w0.alt_m, None, where)
    return dataclasses.replace(route, waypoints=(start,) + tuple(route.waypoints), starts_at_home=False)


def _mission_home(route: Route) -> Tuple[float, float, float]:
    """The home (lat_deg, lon_deg, alt_m) a mission's first leg starts from; UserError when it has none."""
    if route.home is None:
        raise UserError(f"{route.source or 'route'}: a mission needs a home position (item 0)")
    return route.home


class MissionFollower(CommandSource):
    """A mission (a route with a home) followed as ArduPilot drives one, and kept equal to the autopilot's.

    * Start: the first leg runs from home (mission item 0) to WP1. Where the truck stands farther than
      ``off_route_stop_m`` from home when it first engages (``engaged()`` true with a fresh fix; without
      ``engaged``, at the first fresh fix), the first leg runs from that position instead. Until then the
      commands come from the route as planned from home.
    * ``mission``: the autopilot's mission as the link keeps it (``mission_version``,
      ``mission_recheck_pending``, ``mission_items()``). While the link re-reads it (after a reconnect or
      a change seen in MISSION_CURRENT) the command is a stop; a new version is replanned the same way
      (start at home or at the truck); a new mission that cannot be driven is a stop that stays.
      The old route is never driven again.
    """

    def __init__(self, route: Route, cfg: RouteConfig, engaged: Optional[Callable[[], bool]] = None,
                 mission: Optional[MissionSource] = None) -> None:
        _mission_home(route)
        self.cfg = cfg
        self._engaged = engaged
        self._mission = mission
        self._version = mission.mission_version if mission is not None else 0
        self._failed = ""
        self._plan_from(route)

    def _plan_from(self, route: Route) -> None:
        self._source_route = route
        self._anchored = not route.starts_at_home
        lat, lon, _ = _mission_home(route)
        self._follower = RouteFollower(anchor_route(route, lat, lon, "home (mission item 0)",
                                                    self.cfg.acceptance_radius_m) if route.starts_at_home else route,
                                       self.cfg)

    @property
    def plan(self) -> RoutePlan:
        return self._follower.plan

    @property
    def route(self) -> Route:
        return self._follower.route

    @property
    def status(self) -> RouteStatus:
        return self._follower.status

    @property
    def anchored(self) -> bool:
        """Whether the route's start is settled (the truck engaged once with a fix)."""
        return self._anchored

    def command(self, telemetry: Telemetry, now_ns: int) -> Command:
        held = self._check_mission(now_ns)
        if held is not None:
            return held
        if not self._anchored and self._fresh(telemetry, now_ns) and (self._engaged is None or self._engaged()):
            self._anchor(telemetry)
        return self._follower.command(telemetry, now_ns)

    def _fresh(self, tel: Telemetry, now_ns: int) -> bool:
        return (tel.has_fix and age_s(tel.position_t_ns, now_ns) <= self.cfg.gps_stale_s
                and math.isfinite(tel.lat_deg) and math.isfinite(tel.lon_deg))

    def _anchor(self, tel: Telemetry) -> None:
        self._anchored = True
        route = self._source_route
        lat, lon, _ = _mission_home(route)
        e, n = LocalFrame(lat, lon, 0.0).to_enu(tel.lat_deg, tel.lon_deg)
        d = math.hypot(e, n)
        w1 = route.waypoints[0]
        e1, n1 = LocalFrame(w1.lat_deg, w1.lon_deg, 0.0).to_enu(tel.lat_deg, tel.lon_deg)
        if math.hypot(e1, n1) <= self.cfg.acceptance_radius_m and len(route.waypoints) >= 2:
            # Standing on WP1 (ArduPilot reaches it at once): no first leg, whatever home is.
            log.info("route starts at %s, where the truck stands", w1.where)
            self._follower = RouteFollower(dataclasses.replace(route, starts_at_home=False), self.cfg)
            return
        if d <= self.cfg.off_route_stop_m:
            log.info("route starts at home (%.1f m away): first leg home -> %s", d, route.waypoints[0].where)
            return
        log.info("route starts where the truck stands, %.1f m from home (more than off_route_stop_m %.0f m): "
                 "first leg -> %s", d, self.cfg.off_route_stop_m, route.waypoints[0].where)
        self._follower = RouteFollower(anchor_route(route, tel.lat_deg, tel.lon_deg, "start position",
                                                    self.cfg.acceptance_radius_m), self.cfg)

    def _stop(self, now_ns: int, reason: str) -> Command:
        return Command(code=CommandCode.FOLLOW, t_mono_ns=now_ns, stop=True, valid=False, reason=reason)

    def _check_mission(self, now_ns: int) -> Optional[Command]:
        m = self._mission
        if m is None:
            return None
        if self._failed:
            return self._stop(now_ns, self._failed)
        if m.mission_recheck_pending:
            return self._stop(now_ns, "re-reading the autopilot's mission")
        version = m.mission_version
        if version == self._version:
            return None
        self._version = version
        items = m.mission_items()
        try:
            if not items:  # None (never read) or empty (cleared)
                raise UserError("the autopilot's mission was cleared")
            route = route_from_autopilot(items, "autopilot mission")
            self._plan_from(route)
        except UserError as exc:
            self._failed = f"mission changed and cannot be driven: {exc}"
            log.error("%s: stopping", self._failed)
            return self._stop(now_ns, self._failed)
        log.warning("the autopilot's mission changed (version %d): replanned, %d waypoints", version,
                    len(route.waypoints))
        return None


def planned_route(source: Optional[CommandSource]) -> Optional[Route]:
    """The route a command source follows (a route file's, the autopilot's mission), None for a fixed command."""
    if isinstance(source, (RouteFollower, MissionFollower)):
        return source.route
    return None


def load_route_source(spec: str, link: Optional[MissionSource], cfg: RouteConfig) -> CommandSource:
    """``autopilot`` (the mission on the Pixhawk, through ``link``), ``fixed:NAME`` (one command
    throughout) or a route file path -> a command source. A mission (the autopilot's, a ``.waypoints``
    or ``.plan`` with a home) is a ``MissionFollower``: it starts at home or where the truck first
    engages (``link.engagement()``; without a link, at the first fresh fix), and the autopilot's is
    replanned when it changes."""
    text = spec.strip()
    engaged: Optional[Callable[[], bool]] = None
    if link is not None:
        def engaged() -> bool:
            return bool(link.engagement()[0])
    if text.lower() == "autopilot":
        if link is None:
            raise UserError("--route autopilot needs the vehicle link: connect to the autopilot, "
                            "or give a route file (.waypoints, .plan, .geojson, .csv)")
        items = link.download_mission(navigation_only=False, include_home=True)
        if not [it for it in items if it.seq != 0]:
            raise UserError("the autopilot has no mission: upload a route in QGroundControl or Mission Planner, "
                            "or give a route file")
        route = route_from_autopilot(items, "autopilot mission")
        log.info("route from the autopilot: %d waypoints%s", len(route.waypoints),
                 " from home" if route.starts_at_home else "")
        if route.home is None:
            return RouteFollower(route, cfg)
        return MissionFollower(route, cfg, engaged=engaged, mission=link)
    if text.lower().startswith("fixed:"):
        return FixedCommand(text.split(":", 1)[1])
    route = read_route(text)
    follower = MissionFollower(route, cfg, engaged=engaged) if route.starts_at_home else RouteFollower(route, cfg)
    log.info("route %s: %d waypoints, %.0f m, %d manoeuvres%s", text, len(route.waypoints),
             follower.plan.length_m, len(follower.plan.manoeuvres), " (from home)" if route.starts_at_home else "")
    return follower


Sample = Tuple[float, float, float, float, float]  # (lat_deg, lon_deg, speed_mps, course_deg, t_s)


def telemetry_from_sample(lat_deg: float, lon_deg: float, speed_mps: float, course_deg: float,
                          t_ns: int, fix_type: int = 3, position_t_ns: Optional[int] = None) -> Telemetry:
    """A Telemetry as the bridge would assemble it from one GPS sample (NaN lat/lon = no fix)."""
    has = math.isfinite(lat_deg) and math.isfinite(lon_deg)
    return Telemetry(t_mono_ns=t_ns, link_alive=True, heartbeat_t_ns=t_ns, armed=True, mode="MANUAL",
                     fix_type=fix_type if has else 0, satellites=12 if has else 0, gps_t_ns=t_ns,
                     lat_deg=lat_deg, lon_deg=lon_deg, alt_m=0.0,
                     position_t_ns=(t_ns if position_t_ns is None else position_t_ns) if has else 0,
                     ground_speed_mps=speed_mps, course_deg=course_deg, velocity_t_ns=t_ns)


def replay(source, samples: Iterable[Sample], t0_ns: int = 1_000_000_000) -> List[Command]:
    """Run ``source.command`` over (lat, lon, speed, course, t_s) samples, offline; a sample with NaN
    lat/lon is a dropout (no fix: the previous position keeps its stamp and ages)."""
    out: List[Command] = []
    last_pos = (NAN, NAN)
    last_pos_t = 0
    for lat, lon, speed, course, t_s in samples:
        t_ns = t0_ns + int(round(t_s * 1e9))
        if math.isfinite(lat) and math.isfinite(lon):
            last_pos, last_pos_t = (lat, lon), t_ns
            tel = telemetry_from_sample(lat, lon, speed, course, t_ns)
        else:
            tel = telemetry_from_sample(NAN, NAN, speed, course, t_ns)
            tel = _with_stale_position(tel, last_pos, last_pos_t)
        out.append(source.command(tel, t_ns))
    return out


def _with_stale_position(tel: Telemetry, pos: Tuple[float, float], pos_t_ns: int) -> Telemetry:
    return dataclasses.replace(tel, lat_deg=pos[0], lon_deg=pos[1], position_t_ns=pos_t_ns, fix_type=0)


def main(argv: Optional[List[str]] = None) -> int:
    """``python -m inference.route ROUTE [--vehicle V] [--set route.k=v]``: check a route file and show
    the commands the truck will get, before driving it."""
    import argparse

    from inference.cliutil import add_config_args, run_cli, setup_logging
    from inference.config import load_vehicle_config

    def body(args_list: List[str]) -> int:
        p = argparse.ArgumentParser(prog="python -m inference.route",
                                    description="Check a route file and show the commands the truck will "
                                                "get (turns and where each command is given), before driving it.")
        p.add_argument("route", help="a route file: .waypoints, .plan, .geojson or .csv")
        add_config_args(p)
        args = p.parse_args(args_list)
        setup_logging(args.verbose)
        cfg = load_vehicle_config(args.vehicle, args.overrides).route
        route = read_route(args.route)
        follower = MissionFollower(route, cfg) if route.starts_at_home else RouteFollower(route, cfg)
        print("\n".join(plan_summary(follower.plan)))
        if route.starts_at_home:
            print(f"  a mission: the first leg runs from home (wp 0 above), or from where the truck stands when it "
                  f"first engages if that is farther than {cfg.off_route_stop_m:g} m from home (docs/routes.md)")
        return 0

    return run_cli("python -m inference.route", body, argv)


__all__: Sequence[str] = ("CommandSource", "FixedCommand", "Manoeuvre", "MissionFollower", "RoutePlan", "RouteStatus",
                          "RouteFollower", "anchor_route",
                          "describe", "gcs_values", "load_route_source", "plan_summary", "main", "replay", "telemetry_from_sample", "Sample")


if __name__ == "__main__":  # pragma: no cover - exercised through the CLI test
    raise SystemExit(main())
