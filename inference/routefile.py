"""Route files -> ``Route``: the waypoints the truck follows, each with an optional explicit command.

Role: read what people plan routes with, check it, and say exactly what is wrong when it is wrong
(one line: file, line or feature, the problem). Formats, chosen by extension, else by content:

* ``.waypoints`` / ``.txt`` / ``.mission``: QGC WPL 110, as Mission Planner, QGroundControl and MAVProxy
  write it (``seq current frame command p1 p2 p3 p4 lat lon alt autocontinue``, tabs or spaces; row 0 is
  home), read and written by ``firmware_bridge.mission_file``.
* ``.plan``: QGroundControl plan JSON (``mission.items`` of ``SimpleItem`` / ``ComplexItem`` with
  ``params[4..6]`` = lat, lon, alt; ``mission.plannedHomePosition``), and QGC's older item form
  (``coordinate: [lat, lon, alt]`` with four ``params`` or ``param1..param4``), which QGC still opens; also
  QGC's pre-plan ``.mission`` JSON (the same items at the top level).
* ``.geojson`` / ``.json``: a LineString (optional ``properties.commands``: one per vertex), or Points in
  file order with an optional ``properties.command``; Points with a ``command`` may also mark vertices of
  a LineString in the same file. Coordinates are GeoJSON's ``[lon, lat(, alt)]``.
* ``.csv``: ``lat,lon[,command]`` with or without a header row (``lat``/``latitude``/``lat_deg``,
  ``lon``/``lng``/``longitude``/``lon_deg``, ``command``); ``#`` starts a comment.

An explicit command (FOLLOW/LEFT/RIGHT/STRAIGHT, by name or CARLA code 2..5) at a waypoint decides what the
truck is told around that waypoint (e.g. STRAIGHT through an intersection, FOLLOW through a bend that only
looks like a turn); elsewhere the route's geometry decides.

Explicit commands in missions (autopilot, ``.waypoints``, ``.plan``): a ``DO_SEND_SCRIPT_MESSAGE``
(MAV_CMD 217) item placed right after a waypoint, with ID (param1) = ``SCRIPT_MESSAGE_ID`` (16976,
ASCII "BP") and P1 (param2) = the command code 2..5. Why this item: Mission Planner offers it for Rover
(ID, P1, P2, P3 columns) and QGroundControl can add any MAV_CMD; ArduPilot stores all its params
(AP_Mission keeps param1 as uint16 and param2..4 as floats), so it survives an upload and a download;
and in AUTO it does nothing unless a Lua script listens for that ID. A waypoint's own params do not
work: ArduPilot Rover keeps only param1 (the delay, which would also stop the truck in AUTO).
The route takes what ArduPilot Rover drives in AUTO (``ROVER_NAV``: WAYPOINT and the LOITERs);
``RETURN_TO_LAUNCH`` adds home as the last waypoint. Navigation commands Rover skips (TAKEOFF, LAND,
SPLINE_WAYPOINT, ...: planners write them, often at 0,0) and DO_/CONDITION_ items are skipped and listed in
``Route.notes``; ``DO_JUMP`` is refused (unroll the loop). A mission with a home starts at home, as ArduPilot
drives it (``Route.starts_at_home``; the rules are in docs/routes.md).

Geofence and rally point files (MAVProxy's and Mission Planner's text files, ``.fen``, fence or rally items
in QGC WPL, a ``.plan`` holding only a geofence or rally points) are refused, naming what they are.
"""
import csv
import io
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

from firmware_bridge import mission_file
from firmware_bridge.errors import UserError
from firmware_bridge.types import MissionItem
from inference.types import CommandCode

log = logging.getLogger(__name__)

MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_NAV_SPLINE_WAYPOINT = 82
MAV_CMD_DO_JUMP = 177
MAV_CMD_DO_SEND_SCRIPT_MESSAGE = 217
# What ArduPilot Rover drives to in AUTO (Rover/mode_auto.cpp, ModeAuto::start_command): WAYPOINT,
# LOITER_UNLIM, LOITER_TURNS, LOITER_TIME. Every other MAV_CMD_NAV_* (TAKEOFF, LAND, SPLINE_WAYPOINT,
# LOITER_TO_ALT, ...) Rover skips ("Skipping invalid cmd"), and so do we.
ROVER_NAV = (16, 17, 18, 19)
# NAV_GUIDED_ENABLE and NAV_DELAY: Rover runs them, but they have no position to drive to.
ROVER_NAV_NO_POSITION = (92, 93)
# MAV_CMD_NAV_FENCE_RETURN_POINT .. NAV_FENCE_CIRCLE_EXCLUSION and NAV_RALLY_POINT: what MAVProxy's
# `fence save` / `rally save` write as QGC WPL; never mission items.
FENCE_CMDS = (5000, 5001, 5002, 5003, 5004)
RALLY_CMD = 5100
GIVE_MISSION = ("give the mission to drive instead: a .waypoints (Mission Planner 'Save WP File', MAVProxy "
                "'wp save', QGroundControl 'Save As' .waypoints) or a QGroundControl .plan with mission items")
# DO_SEND_SCRIPT_MESSAGE ID that marks a branchpilot command: ASCII "BP" = 0x4250, a uint16 as AP_Mission
# stores param1; unlikely to clash with the small IDs Lua scripts use.
SCRIPT_MESSAGE_ID = 0x4250

# Consecutive waypoints closer than this are one waypoint (a double click in a planner).
DUPLICATE_M = 0.05
MIN_WAYPOINTS = 2
# A GeoJSON Point with a command marks the nearest LineString vertex within this distance.
POINT_ON_LINE_M = 3.0


@dataclass(frozen=True)
class Waypoint:
    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0
    command: Optional[CommandCode] = None  # explicit command around this waypoint; None = geometry decides
    where: str = ""  # "file.csv:7" / "feature 2" / "mission item 5": for messages


@dataclass(frozen=True)
class Route:
    waypoints: Tuple[Waypoint, ...]
    home: Optional[Tuple[float, float, float]] = None  # (lat_deg, lon_deg, alt_m) when the source has one
    source: str = ""
    # A mission (autopilot, .waypoints, .plan) as ArduPilot drives it: the first leg runs from home (or from
    # where the truck stands when it first engages, see inference.route.MissionFollower) to the first
    # waypoint. False: the first waypoint is the start (GeoJSON, CSV, a mission without a home).
    starts_at_home: bool = False
    # Items of the source left out, each "where: what and why" (a mission's TAKEOFF, DO_ items, ...).
    notes: Tuple[str, ...] = ()

    @property
    def origin(self) -> Tuple[float, float, float]:
        """Where the local ENU frame is put: home when known, else the first waypoint."""
        if self.home is not None:
            return self.home
        w = self.waypoints[0]
        return (w.lat_deg, w.lon_deg, w.alt_m)


class _Fail:
    """Builds the one-line errors for one file."""

    def __init__(self, source: str) -> None:
        self.source = source

    def __call__(self, where: str, what: str) -> UserError:
        return UserError(f"{self.source}: {where}: {what}" if where else f"{self.source}: {what}")


def _coord(value: Any, kind: str, where: str, fail: _Fail) -> float:
    limit = 90.0 if kind == "latitude" else 180.0
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise fail(where, f"{kind} {value!r} is not a number") from None
    if not math.isfinite(x) or abs(x) > limit:
        raise fail(where, f"{kind} {value!r} is outside [-{limit:g}, {limit:g}]")
    return x


def _number(value: Any, what: str, where: str, fail: _Fail, default: float = 0.0) -> float:
    if value is None or value == "":
        return default
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise fail(where, f"{what} {value!r} is not a number") from None
    if not math.isfinite(x):
        raise fail(where, f"{what} {value!r} is not finite")
    return x


def _command(value: Any, where: str, fail: _Fail) -> Optional[CommandCode]:
    if value is None or (isinstance(value, str) and value.strip() == ""):
        return None
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    try:
        return CommandCode.parse(value)
    except UserError as exc:
        raise fail(where, str(exc)) from None


def _finish(points: List[Waypoint], home: Optional[Tuple[float, float, float]], source: str,
            min_waypoints: int = MIN_WAYPOINTS) -> Route:
    """Merge duplicates, check there is something to drive, refuse unset (0, 0) positions."""
    fail = _Fail(source)
    out: List[Waypoint] = []
    for w in points:
        if w.lat_deg == 0.0 and w.lon_deg == 0.0:
            raise fail(w.where, "waypoint at latitude 0, longitude 0 (an unset position?): set its position")
        if out:
            prev = out[-1]
            # Equirectangular distance is exact enough at 5 cm.
            dn = math.radians(w.lat_deg - prev.lat_deg) * 6371000.0
            de = math.radians(((w.lon_deg - prev.lon_deg + 180.0) % 360.0) - 180.0) * 6371000.0 * math.cos(
                math.radians(w.lat_deg))
            if math.hypot(dn, de) < DUPLICATE_M:
                if w.command is not None and prev.command is not None and w.command != prev.command:
                    raise fail(w.where, f"same position as {prev.where} but a different command "
                                        f"({w.command.name} vs {prev.command.name}): keep one")
                if w.command is not None:
                    out[-1] = Waypoint(prev.lat_deg, prev.lon_deg, prev.alt_m, w.command, prev.where)
                log.debug("%s: %s duplicates %s; merged", source, w.where, prev.where)
                continue
        out.append(w)
    if len(out) < min_waypoints:
        raise fail("", f"a route needs at least {min_waypoints} distinct waypoints, found {len(out)}")
    return Route(tuple(out), home, source)


# --------------------------------------------------------------------------- missions (autopilot, WPL, plan)

def _cmd_name(cmd: int) -> str:
    from firmware_bridge.mavlink_helpers import enum_name  # local: pymavlink only when a name is needed

    return f"{enum_name('MAV_CMD', cmd)} ({cmd})"


def _refuse_fence_or_rally(cmd: int, where: str, fail: _Fail) -> None:
    if cmd in FENCE_CMDS:
        raise fail(where, f"{_cmd_name(cmd)} is a geofence item: this is a geofence file (as MAVProxy's "
                          f"'fence save' writes it), not a mission: {GIVE_MISSION}")
    if cmd == RALLY_CMD:
        raise fail(where, f"{_cmd_name(cmd)} is a rally point: this is a rally point file (as MAVProxy's "
                          f"'rally save' writes it), not a mission: {GIVE_MISSION}")


def route_from_mission(items: Sequence[MissionItem], source: str = "autopilot mission",
                       home: Optional[Tuple[float, float, float]] = None,
                       where_of=None) -> Route:
    """Mission items (home not included) -> Route, reading DO_SEND_SCRIPT_MESSAGE command marks.

    With a ``home`` the route starts there (``Route.starts_at_home``): the waypoints are the mission's,
    and the leg to the first one is added when the truck's start is known (``inference.route``).
    ``where_of(index) -> str`` names item ``index`` in messages (a file line); default "mission item SEQ".
    What the route leaves out is in ``Route.notes``; the navigation commands among it are logged.
    """
    fail = _Fail(source)
    points: List[Waypoint] = []
    notes: List[str] = []
    skipped_nav: List[str] = []
    for i, item in enumerate(items):
        where = where_of(i) if where_of is not None else f"mission item {item.seq}"
        cmd = int(item.command)
        _refuse_fence_or_rally(cmd, where, fail)
        if cmd in ROVER_NAV:
            lat = _coord(item.lat_deg, "latitude", where, fail)
            lon = _coord(item.lon_deg, "longitude", where, fail)
            points.append(Waypoint(lat, lon, float(item.alt_m) if math.isfinite(item.alt_m) else 0.0, None, where))
        elif cmd == MAV_CMD_NAV_RETURN_TO_LAUNCH:
            if home is None:
                raise fail(where, "RETURN_TO_LAUNCH but the source has no home position: "
                                  "end the mission with a waypoint instead")
            points.append(Waypoint(home[0], home[1], home[2], None, where))
        elif (cmd == MAV_CMD_DO_SEND_SCRIPT_MESSAGE and math.isfinite(item.param1)
              and int(round(item.param1)) == SCRIPT_MESSAGE_ID):
            if not points:
                raise fail(where, f"command mark (DO_SEND_SCRIPT_MESSAGE ID {SCRIPT_MESSAGE_ID}) before any waypoint: "
                                  "put it right after the waypoint it belongs to")
            code = _command(item.param2, where, fail)
            if code is None:
                raise fail(where, "command mark without a command: set P1 (param2) to 2..5")
            prev = points[-1]
            if prev.command is not None and prev.command != code:
                raise fail(where, f"second command mark for {prev.where}: keep one")
            points[-1] = Waypoint(prev.lat_deg, prev.lon_deg, prev.alt_m, code, prev.where)
        elif cmd == MAV_CMD_DO_JUMP:
            raise fail(where, "DO_JUMP is not supported by the route follower: unroll the loop into waypoints")
        elif cmd < 100 and cmd not in ROVER_NAV_NO_POSITION:
            # The rest of MAV_CMD_NAV_* (ids below 100): a planner's TAKEOFF or LAND, often at 0,0, that Rover skips.
            notes.append(f"{where}: {_cmd_name(cmd)} skipped: ArduPilot Rover does not drive it")
            skipped_nav.append(f"{where} {_cmd_name(cmd)}")
        else:
            notes.append(f"{where}: {_cmd_name(cmd)} ignored: not a position to drive to")
    if skipped_nav:
        log.warning("%s: skipped %d navigation item(s) ArduPilot Rover does not drive: %s", source,
                    len(skipped_nav), ", ".join(skipped_nav))
    if home is not None:
        if not points:
            raise fail("", "the mission has no waypoint after home: add the waypoints to drive")
        route = _finish(points, home, source, min_waypoints=1)
        return Route(route.waypoints, home, source, starts_at_home=True, notes=tuple(notes))
    route = _finish(points, home, source)
    return Route(route.waypoints, route.home, source, notes=tuple(notes))


def route_from_autopilot(items: Sequence[MissionItem], source: str = "autopilot mission") -> Route:
    """The autopilot's mission as downloaded, ArduPilot's home (seq 0) included -> Route from home."""
    items = sorted(items, key=lambda it: it.seq)
    home = None
    if items and items[0].seq == 0:
        h = items[0]
        if math.isfinite(h.lat_deg) and math.isfinite(h.lon_deg) and not (h.lat_deg == 0.0 and h.lon_deg == 0.0):
            home = (h.lat_deg, h.lon_deg, h.alt_m if math.isfinite(h.alt_m) else 0.0)
        items = items[1:]
    return route_from_mission(items, source, home)


def read_qgc_wpl(path: Path) -> Route:
    """QGC WPL 110 through the bridge's reader (``firmware_bridge.mission_file``); row 0 is home."""
    source = str(path)
    fail = _Fail(source)
    _read_text(path)  # our messages for a missing or binary file
    rows = mission_file.read_qgc_wpl_lines(path)
    for lineno, it in rows:  # before taking row 0 as home: a fence file's row 0 is a fence vertex
        _refuse_fence_or_rally(int(it.command), f"line {lineno}", fail)
    home = None
    if rows and rows[0][1].seq == 0:
        h = rows.pop(0)[1]
        if not (h.lat_deg == 0.0 and h.lon_deg == 0.0):  # QGC writes an all-zero row when none was set
            home = (h.lat_deg, h.lon_deg, h.alt_m)
    line_of = [n for n, _ in rows]
    return route_from_mission([it for _, it in rows], source, home, where_of=lambda i: f"line {line_of[i]}")


def _plan_params(item: Dict[str, Any], where: str, fail: _Fail) -> List[Any]:
    """The item's seven MAV_CMD params. QGC writes ``params`` with all seven; its older form (QGC's
    MissionItem JSON V1/V2, still opened by QGC) has ``coordinate: [lat, lon, alt]`` with four ``params``,
    or with ``param1`` .. ``param4``."""
    params = item.get("params")
    if isinstance(params, list) and len(params) == 7:
        return params
    coord = item.get("coordinate")
    if coord is None:
        raise fail(where, f"'params' must be a list of 7 values (or 4 with a 'coordinate'), got {params!r}")
    if not isinstance(coord, list) or not 2 <= len(coord) <= 3:
        raise fail(where, f"'coordinate' must be [lat, lon, alt], got {coord!r}")
    if params is None and all(f"param{k}" in item for k in range(1, 5)):
        params = [item[f"param{k}"] for k in range(1, 5)]
    if not isinstance(params, list) or len(params) != 4:
        raise fail(where, f"with a 'coordinate', 'params' must be a list of 4 values, got {params!r}")
    return list(params) + [coord[0], coord[1], coord[2] if len(coord) > 2 else 0.0]


def _plan_item(item: Any, where: str, fail: _Fail) -> MissionItem:
    if not isinstance(item, dict):
        raise fail(where, "expected an object")
    cmd = item.get("command")
    if not isinstance(cmd, int) or isinstance(cmd, bool):
        raise fail(where, f"'command' must be an integer MAV_CMD, got {cmd!r}")
    params = _plan_params(item, where, fail)
    # QGC writes NaN params (e.g. an unset yaw) as null.
    vals = [_number(v, f"params[{k}]", where, fail, default=math.nan) for k, v in enumerate(params)]
    lat, lon, alt = vals[4], vals[5], vals[6]
    if cmd in ROVER_NAV:
        lat = _coord(params[4], "latitude (params[4])", where, fail) if params[4] is not None else math.nan
        lon = _coord(params[5], "longitude (params[5])", where, fail) if params[5] is not None else math.nan
        if not (math.isfinite(lat) and math.isfinite(lon)):
            raise fail(where, "waypoint without a position (params[4], params[5] are null): set its position")
    return MissionItem(seq=int(item.get("doJumpId", 0) or 0), command=cmd, lat_deg=lat, lon_deg=lon,
                       alt_m=alt if math.isfinite(alt) else 0.0, frame=int(item.get("frame", 3) or 0),
                       param1=vals[0] if math.isfinite(vals[0]) else 0.0,
                       param2=vals[1] if math.isfinite(vals[1]) else 0.0,
                       param3=vals[2] if math.isfinite(vals[2]) else 0.0,
                       param4=vals[3] if math.isfinite(vals[3]) else 0.0,
                       autocontinue=1 if item.get("autoContinue", True) else 0)


def _count(doc: Dict[str, Any], section: str, *keys: str) -> int:
    part = doc.get(section)
    if not isinstance(part, dict):
        return 0
    return sum(len(part[k]) for k in keys if isinstance(part.get(k), list))


def _refuse_plan_without_mission(doc: Dict[str, Any], fail: _Fail) -> None:
    """A plan with no mission items: say what it holds (QGC saves a geofence or rally points alone so)."""
    polygons = _count(doc, "geoFence", "polygons", "polygon")
    circles = _count(doc, "geoFence", "circles")
    rally = _count(doc, "rallyPoints", "points")
    held = [f"{n} {what}" for n, what in ((polygons, "geofence polygon(s)"), (circles, "geofence circle(s)"),
                                          (rally, "rally point(s)")) if n]
    if held:
        raise fail("", f"a QGroundControl plan with no mission items, only {' and '.join(held)}: "
                       f"a geofence / rally point plan, not a route: {GIVE_MISSION}")
    raise fail("mission.items", "no mission items: add the waypoints to drive in QGroundControl's Plan view")


def read_plan(path: Path) -> Route:
    """A QGroundControl ``.plan`` (or QGC's older ``.mission`` JSON) -> Route from its planned home."""
    source = str(path)
    fail = _Fail(source)
    doc = _read_json(path)
    file_type = doc.get("fileType") if isinstance(doc, dict) else None
    if file_type in ("GeoFence", "RallyPoints"):  # QGC 3.x saved these apart from the mission
        what = "geofence" if file_type == "GeoFence" else "rally point"
        raise fail("", f"a QGroundControl {what} file (\"fileType\": \"{file_type}\"), not a route: {GIVE_MISSION}")
    if isinstance(doc, dict) and file_type is None and isinstance(doc.get("items"), list):
        mission, dot = doc, ""  # QGC's .mission of before the .plan: the mission object at the top level
    elif file_type != "Plan":
        raise fail("", "not a QGroundControl plan: expected \"fileType\": \"Plan\"")
    else:
        mission, dot = doc.get("mission"), "mission."
        if mission is None or (isinstance(mission, dict) and mission.get("items") == []):
            _refuse_plan_without_mission(doc, fail)
        if not isinstance(mission, dict) or not isinstance(mission.get("items"), list):
            raise fail("mission", "expected an object with an 'items' list")
    if not mission["items"]:
        raise fail("items", "no mission items: add the waypoints to drive in QGroundControl's Plan view")
    home = None
    hp = mission.get("plannedHomePosition")
    if hp is not None:
        where = dot + "plannedHomePosition"
        if not isinstance(hp, list) or len(hp) < 2:
            raise fail(where, f"expected [lat, lon, alt], got {hp!r}")
        home = (_coord(hp[0], "latitude", where, fail), _coord(hp[1], "longitude", where, fail),
                _number(hp[2] if len(hp) > 2 else 0.0, "altitude", where, fail))
        if home[0] == 0.0 and home[1] == 0.0:
            home = None
    items: List[MissionItem] = []
    wheres: List[str] = []
    for i, item in enumerate(mission["items"]):
        where = f"{dot}items[{i}]"
        kind = item.get("type") if isinstance(item, dict) else None
        if kind in ("SimpleItem", "missionItem"):  # "missionItem": QGC's V1 name of a simple item
            items.append(_plan_item(item, where, fail))
            wheres.append(where)
        elif kind == "ComplexItem":
            # Survey / corridor scan: QGC stores the generated mission items it will upload.
            inner = (item.get("TransectStyleComplexItem") or {}).get("Items")
            if not isinstance(inner, list) or not inner:
                raise fail(where, f"ComplexItem {item.get('complexItemType')!r} without generated items: "
                                  "convert it to waypoints in QGroundControl")
            for j, sub in enumerate(inner):
                sub_where = f"{where}.TransectStyleComplexItem.Items[{j}]"
                items.append(_plan_item(sub, sub_where, fail))
                wheres.append(sub_where)
        else:
            raise fail(where, f"unknown item type {kind!r}: expected SimpleItem or ComplexItem")
    return route_from_mission(items, source, home, where_of=lambda i: wheres[i])


# --------------------------------------------------------------------------- GeoJSON

def _lonlat(pos: Any, where: str, fail: _Fail) -> Tuple[float, float, float]:
    if not isinstance(pos, (list, tuple)) or len(pos) < 2:
        raise fail(where, f"expected a position [lon, lat(, alt)], got {pos!r}")
    lon = _coord(pos[0], "longitude", where, fail)
    lat = _coord(pos[1], "latitude", where, fail)
    alt = _number(pos[2], "altitude", where, fail) if len(pos) > 2 else 0.0
    return lat, lon, alt


_GeoLine = Tuple[int, Dict[str, Any], List[Any]]  # (feature index, its properties, its coordinates)


def read_geojson(path: Path) -> Route:
    source = str(path)
    fail = _Fail(source)
    lines, points = _geojson_geometries(_geojson_features(_read_json(path), fail), source, fail)
    if len(lines) > 1:
        raise fail(f"feature {lines[1][0]}", "more than one LineString: a route file holds one route")
    if not lines:
        if not points:
            raise fail("", "no LineString and no Points: nothing to drive")
        return _finish(points, None, source)
    verts = _line_vertices(lines[0], fail)
    _mark_vertices(verts, points, fail)
    return _finish(verts, None, source)


def _geojson_features(doc: Any, fail: _Fail) -> List[Any]:
    """The features of a GeoJSON document (a bare geometry or feature is one)."""
    if not isinstance(doc, dict):
        raise fail("", "expected a GeoJSON object")
    kind = doc.get("type")
    if kind == "FeatureCollection":
        features = doc.get("features")
        if not isinstance(features, list):
            raise fail("", "FeatureCollection without a 'features' list")
        return features
    if kind == "Feature":
        return [doc]
    if kind in ("LineString", "Point"):
        return [{"type": "Feature", "geometry": doc, "properties": {}}]
    raise fail("", f"GeoJSON type {kind!r}: expected FeatureCollection, Feature, LineString or Point")


def _geojson_geometries(features: List[Any], source: str, fail: _Fail) -> Tuple[List[_GeoLine], List[Waypoint]]:
    """The LineStrings and the Points of ``features`` (polygons ignored, anything else refused)."""
    lines: List[_GeoLine] = []
    points: List[Waypoint] = []
    for i, feat in enumerate(features):
        where = f"feature {i}"
        if not isinstance(feat, dict) or not isinstance(feat.get("geometry"), dict):
            raise fail(where, "expected a Feature with a geometry")
        props = feat.get("properties") or {}
        if not isinstance(props, dict):
            raise fail(where, "'properties' must be an object")
        geom = feat["geometry"]
        gtype = geom.get("type")
        if gtype == "LineString":
            coords = geom.get("coordinates")
            if not isinstance(coords, list):
                raise fail(where, "LineString without a 'coordinates' list")
            lines.append((i, props, coords))
        elif gtype == "Point":
            lat, lon, alt = _lonlat(geom.get("coordinates"), where, fail)
            points.append(Waypoint(lat, lon, alt, _command(props.get("command"), where + " command", fail), where))
        elif gtype in ("Polygon", "MultiPolygon"):
            log.debug("%s: %s: %s ignored (not a route)", source, where, gtype)
        else:
            raise fail(where, f"geometry {gtype!r} is not a route: use one LineString or Points")
    return lines, points


def _line_vertices(line: _GeoLine, fail: _Fail) -> List[Waypoint]:
    """The LineString's vertices, each with its entry of the feature's ``commands`` list if it has one."""
    index, props, coords = line
    commands = props.get("commands")
    if commands is not None and (not isinstance(commands, list) or len(commands) != len(coords)):
        raise fail(f"feature {index}", f"'commands' must be a list with one entry per vertex ({len(coords)})")
    verts: List[Waypoint] = []
    for k, pos in enumerate(coords):
        where = f"feature {index} vertex {k}"
        lat, lon, alt = _lonlat(pos, where, fail)
        cmd = _command(commands[k], where + " command", fail) if commands is not None else None
        verts.append(Waypoint(lat, lon, alt, cmd, where))
    return verts


def _mark_vertices(verts: List[Waypoint], points: List[Waypoint], fail: _Fail) -> None:
    """Points carrying a command mark the nearest vertex (drawn on top of the line in geojson.io etc.)."""
    from inference.geodesy import distance_m  # local: keeps this module's import light

    for p in points:
        if p.command is None:
            continue
        dists = [distance_m(p.lat_deg, p.lon_deg, v.lat_deg, v.lon_deg) for v in verts]
        k = min(range(len(verts)), key=dists.__getitem__)
        if dists[k] > POINT_ON_LINE_M:
            raise fail(p.where, f"Point with a command is {dists[k]:.1f} m from the nearest LineString vertex "
                                f"(max {POINT_ON_LINE_M:g} m): put it on a vertex")
        v = verts[k]
        if v.command is not None and v.command != p.command:
            raise fail(p.where, f"conflicts with the command of {v.where}: keep one")
        verts[k] = Waypoint(v.lat_deg, v.lon_deg, v.alt_m, p.command, v.where)


# --------------------------------------------------------------------------- CSV

_LAT_NAMES = ("lat", "latitude", "lat_deg")
_LON_NAMES = ("lon", "lng", "long", "longitude", "lon_deg")
_CMD_NAMES = ("command", "cmd")


def read_csv(path: Path) -> Route:
    source = str(path)
    fail = _Fail(source)
    text = _read_text(path)
    rows: List[Tuple[int, List[str]]] = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if ";" in line:
            raise fail(f"line {lineno}", "semicolons: save the CSV comma-separated with decimal points "
                                         "(lat,lon[,command])")
        if line:
            rows.append((lineno, next(csv.reader(io.StringIO(line)))))
    if not rows:
        raise fail("", "empty: expected lines of lat,lon[,command]")
    cols = (0, 1, 2)
    first = [c.strip().lower() for c in rows[0][1]]
    if first and not _is_number(first[0]):
        try:
            lat_c = next(i for i, c in enumerate(first) if c in _LAT_NAMES)
            lon_c = next(i for i, c in enumerate(first) if c in _LON_NAMES)
        except StopIteration:
            raise fail(f"line {rows[0][0]}", f"header {rows[0][1]!r} needs a lat and a lon column "
                                             "(e.g. lat,lon,command)") from None
        cmd_c = next((i for i, c in enumerate(first) if c in _CMD_NAMES), -1)
        cols = (lat_c, lon_c, cmd_c)
        rows = rows[1:]
    points: List[Waypoint] = []
    for lineno, fields in rows:
        where = f"line {lineno}"
        fields = [f.strip() for f in fields]
        if len(fields) <= max(cols[0], cols[1]):
            raise fail(where, f"expected lat,lon[,command], got {','.join(fields)!r}")
        lat = _coord(fields[cols[0]], "latitude", where, fail)
        lon = _coord(fields[cols[1]], "longitude", where, fail)
        cmd = None
        if 0 <= cols[2] < len(fields):
            cmd = _command(fields[cols[2]], where, fail)
        points.append(Waypoint(lat, lon, 0.0, cmd, where))
    return _finish(points, None, source)


# --------------------------------------------------------------------------- dispatch and helpers

def _read_text(path: Path) -> str:
    try:
        return Path(path).read_text(encoding="utf-8-sig")  # -sig: Windows tools write a BOM
    except FileNotFoundError:
        raise UserError(f"{path}: no such route file: give a .waypoints, .plan, .geojson or .csv path, "
                        "or 'autopilot'") from None
    except IsADirectoryError:
        raise UserError(f"{path}: is a folder: give a route file") from None
    except UnicodeDecodeError:
        raise UserError(f"{path}: not a text file: give a .waypoints, .plan, .geojson or .csv route") from None
    except OSError as exc:
        raise UserError(f"{path}: cannot read ({exc.strerror}): check the path and permissions") from None


def _read_json(path: Path) -> Any:
    text = _read_text(path)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise UserError(f"{path}: line {exc.lineno}: invalid JSON ({exc.msg} at column {exc.colno})") from None


# Extensions of geofence and rally point files: Mission Planner's .fen (and its rally .ral), QGC 3.x's
# .fence / .rally (JSON).
_FENCE_EXTENSIONS = {".fen": "a Mission Planner geofence file (.fen)", ".fence": "a QGroundControl geofence file",
                     ".ral": "a Mission Planner rally point file (.ral)", ".rally": "a QGroundControl rally point file"}


def _is_number(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def _refuse_fence_or_rally_text(path: Path, text: str) -> None:
    """The plain-text geofence and rally files of MAVProxy and Mission Planner: refused, named."""
    rows = [ln.split() for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not rows:
        return
    if any(r[0].upper() == "RALLY" for r in rows):
        raise UserError(f"{path}: a rally point file ('RALLY lat lon alt break_alt land_dir flags' lines, as "
                        f"MAVProxy's 'rally save' and Mission Planner write it), not a route: {GIVE_MISSION}")
    if "," not in text and all(len(r) == 2 and _is_number(r[0]) and _is_number(r[1]) for r in rows):
        raise UserError(f"{path}: a geofence file ('lat lon' per line, return point first, as MAVProxy's "
                        f"'fence save' and Mission Planner's .fen write it), not a route: {GIVE_MISSION}; "
                        "a route of plain points is a CSV of lat,lon lines")


def read_route(path) -> Route:
    """Read any supported route file (by extension; unknown extensions by content)."""
    p = Path(path).expanduser()
    ext = p.suffix.lower()
    if ext in _FENCE_EXTENSIONS:
        _read_text(p)  # a missing file is a missing file
        raise UserError(f"{p}: {_FENCE_EXTENSIONS[ext]}, not a route: {GIVE_MISSION}")
    if ext == ".waypoints":
        return read_qgc_wpl(p)
    if ext == ".mission":  # Mission Planner's QGC WPL, or QGroundControl's JSON of before the .plan
        return read_plan(p) if _read_text(p).lstrip().startswith("{") else read_qgc_wpl(p)
    if ext == ".plan":
        return read_plan(p)
    if ext == ".geojson":
        return read_geojson(p)
    if ext == ".csv":
        return read_csv(p)
    text = _read_text(p).lstrip()
    if text.startswith("QGC WPL"):
        return read_qgc_wpl(p)
    if text.startswith("{"):
        doc = _read_json(p)
        if isinstance(doc, dict) and (doc.get("fileType") in ("Plan", "GeoFence", "RallyPoints")
                                      or (doc.get("groundStation") == "QGroundControl" and "items" in doc)):
            return read_plan(p)
        return read_geojson(p)
    if ext in (".txt", ""):
        _refuse_fence_or_rally_text(p, text)
        return read_csv(p)
    raise UserError(f"{p}: unknown route format {ext!r}: use .waypoints (QGC WPL 110), .plan, .geojson or .csv")


def route_to_mission(route: Route, alt_m: Optional[float] = None) -> List[MissionItem]:
    """Route -> mission items to upload (no home): NAV_WAYPOINTs, each explicit command as a
    DO_SEND_SCRIPT_MESSAGE mark after its waypoint. ``route_from_mission`` reads it back unchanged."""
    items: List[MissionItem] = []
    for w in route.waypoints:
        items.append(MissionItem(seq=len(items) + 1, command=MAV_CMD_NAV_WAYPOINT, lat_deg=w.lat_deg,
                                 lon_deg=w.lon_deg, alt_m=w.alt_m if alt_m is None else alt_m, frame=3))
        if w.command is not None:
            items.append(MissionItem(seq=len(items) + 1, command=MAV_CMD_DO_SEND_SCRIPT_MESSAGE, lat_deg=0.0,
                                     lon_deg=0.0, alt_m=0.0, frame=2, param1=float(SCRIPT_MESSAGE_ID),
                                     param2=float(int(w.command))))
    return items


def write_qgc_wpl(path, route: Route) -> None:
    """Write ``route`` as QGC WPL 110 (home row 0, then the mission of ``route_to_mission``)."""
    h = route.home if route.home is not None else route.origin
    home = MissionItem(seq=0, command=MAV_CMD_NAV_WAYPOINT, lat_deg=h[0], lon_deg=h[1], alt_m=h[2], frame=0)
    mission_file.write_qgc_wpl(path, route_to_mission(route), home=home)


def write_csv(path, route: Route) -> None:
    rows = ["lat,lon,command"]
    for w in route.waypoints:
        rows.append(f"{w.lat_deg:.9f},{w.lon_deg:.9f},{w.command.name if w.command is not None else ''}")
    Path(path).write_text("\n".join(rows) + "\n", encoding="utf-8")


def write_geojson(path, route: Route) -> None:
    coords = [[round(w.lon_deg, 9), round(w.lat_deg, 9)] for w in route.waypoints]
    commands = [w.command.name if w.command is not None else None for w in route.waypoints]
    props: Dict[str, Any] = {"name": route.source or "route"}
    if any(c is not None for c in commands):
        props["commands"] = commands
    doc = {"type": "FeatureCollection",
           "features": [{"type": "Feature", "properties": props,
                         "geometry": {"type": "LineString", "coordinates": coords}}]}
    Path(path).write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
