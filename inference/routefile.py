"""Route files -> ``Route``: the waypoints the truck follows, each with an optional explicit command.

Role: read what people plan routes with, check it, and say exactly what is wrong when it is wrong
(one line: file, line or feature, the problem). Formats, chosen by extension, else by content:

* ``.waypoints`` / ``.txt`` / ``.mission``: QGC WPL 110, as Mission Planner and QGroundControl write it
  (tab-separated ``seq current frame command p1 p2 p3 p4 lat lon alt autocontinue``; row 0 is home),
  read and written by ``firmware_bridge.mission_file``.
* ``.plan``: QGroundControl plan JSON (``mission.items`` of ``SimpleItem`` / ``ComplexItem`` with
  ``params[4..6]`` = lat, lon, alt; ``mission.plannedHomePosition``).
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
Other DO_/CONDITION_ items are ignored; ``DO_JUMP`` is refused (unroll the loop); ``RETURN_TO_LAUNCH``
adds home as the last waypoint. A mission with a home starts at home, as ArduPilot drives it
(``Route.starts_at_home``; the rules are in docs/routes.md).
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
# Navigation commands with a position a rover drives to (the rest of MAV_CMD_NAV_* has none or is not
# for rovers): WAYPOINT, LOITER_UNLIM/TURNS/TIME, LAND, TAKEOFF, LOITER_TO_ALT, SPLINE_WAYPOINT.
NAV_WITH_POSITION = (16, 17, 18, 19, 21, 22, 31, 82)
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

def route_from_mission(items: Sequence[MissionItem], source: str = "autopilot mission",
                       home: Optional[Tuple[float, float, float]] = None,
                       where_of=None) -> Route:
    """Mission items (home not included) -> Route, reading DO_SEND_SCRIPT_MESSAGE command marks.

    With a ``home`` the route starts there (``Route.starts_at_home``): the waypoints are the mission's,
    and the leg to the first one is added when the truck's start is known (``inference.route``).
    ``where_of(index) -> str`` names item ``index`` in messages (a file line); default "mission item SEQ".
    """
    fail = _Fail(source)
    points: List[Waypoint] = []
    for i, item in enumerate(items):
        where = where_of(i) if where_of is not None else f"mission item {item.seq}"
        cmd = int(item.command)
        if cmd in NAV_WITH_POSITION:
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
        else:
            log.debug("%s: %s: MAV_CMD %d has no position; ignored", source, where, cmd)
    if home is not None:
        if not points:
            raise fail("", "the mission has no waypoint after home: add the waypoints to drive")
        route = _finish(points, home, source, min_waypoints=1)
        return Route(route.waypoints, home, source, starts_at_home=True)
    return _finish(points, home, source)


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
    text = _read_text(path)  # our messages for a missing or binary file
    items = mission_file.read_qgc_wpl(path, include_home=True)
    # The reader skips blank lines: map items back to their line numbers for our messages.
    line_of = [n for n, raw in enumerate(text.splitlines()[1:], start=2) if raw.strip()]
    home = None
    if items and items[0].seq == 0:
        h = items.pop(0)
        line_of.pop(0)
        if not (h.lat_deg == 0.0 and h.lon_deg == 0.0):  # QGC writes an all-zero row when none was set
            home = (h.lat_deg, h.lon_deg, h.alt_m)
    return route_from_mission(items, source, home, where_of=lambda i: f"line {line_of[i]}")


def _plan_item(item: Any, where: str, fail: _Fail) -> MissionItem:
    if not isinstance(item, dict):
        raise fail(where, "expected an object")
    cmd = item.get("command")
    params = item.get("params")
    if not isinstance(cmd, int) or isinstance(cmd, bool):
        raise fail(where, f"'command' must be an integer MAV_CMD, got {cmd!r}")
    if not isinstance(params, list) or len(params) != 7:
        raise fail(where, f"'params' must be a list of 7 values, got {params!r}")
    # QGC writes NaN params (e.g. an unset yaw) as null.
    vals = [_number(v, f"params[{k}]", where, fail, default=math.nan) for k, v in enumerate(params)]
    lat, lon, alt = vals[4], vals[5], vals[6]
    if cmd in NAV_WITH_POSITION:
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


def read_plan(path: Path) -> Route:
    source = str(path)
    fail = _Fail(source)
    doc = _read_json(path)
    if not isinstance(doc, dict) or doc.get("fileType") != "Plan":
        raise fail("", "not a QGroundControl plan: expected \"fileType\": \"Plan\"")
    mission = doc.get("mission")
    if not isinstance(mission, dict) or not isinstance(mission.get("items"), list):
        raise fail("mission", "expected an object with an 'items' list")
    home = None
    hp = mission.get("plannedHomePosition")
    if hp is not None:
        if not isinstance(hp, list) or len(hp) < 2:
            raise fail("mission.plannedHomePosition", f"expected [lat, lon, alt], got {hp!r}")
        home = (_coord(hp[0], "latitude", "mission.plannedHomePosition", fail),
                _coord(hp[1], "longitude", "mission.plannedHomePosition", fail),
                _number(hp[2] if len(hp) > 2 else 0.0, "altitude", "mission.plannedHomePosition", fail))
        if home[0] == 0.0 and home[1] == 0.0:
            home = None
    items: List[MissionItem] = []
    wheres: List[str] = []
    for i, item in enumerate(mission["items"]):
        where = f"mission.items[{i}]"
        kind = item.get("type") if isinstance(item, dict) else None
        if kind == "SimpleItem":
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


def read_geojson(path: Path) -> Route:
    source = str(path)
    fail = _Fail(source)
    doc = _read_json(path)
    if not isinstance(doc, dict):
        raise fail("", "expected a GeoJSON object")
    kind = doc.get("type")
    if kind == "FeatureCollection":
        features = doc.get("features")
        if not isinstance(features, list):
            raise fail("", "FeatureCollection without a 'features' list")
    elif kind == "Feature":
        features = [doc]
    elif kind in ("LineString", "Point"):
        features = [{"type": "Feature", "geometry": doc, "properties": {}}]
    else:
        raise fail("", f"GeoJSON type {kind!r}: expected FeatureCollection, Feature, LineString or Point")
    lines: List[Tuple[int, Dict[str, Any], List[Any]]] = []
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
    if len(lines) > 1:
        raise fail(f"feature {lines[1][0]}", "more than one LineString: a route file holds one route")
    if not lines:
        if not points:
            raise fail("", "no LineString and no Points: nothing to drive")
        return _finish(points, None, source)
    index, props, coords = lines[0]
    commands = props.get("commands")
    if commands is not None and (not isinstance(commands, list) or len(commands) != len(coords)):
        raise fail(f"feature {index}", f"'commands' must be a list with one entry per vertex ({len(coords)})")
    verts: List[Waypoint] = []
    for k, pos in enumerate(coords):
        where = f"feature {index} vertex {k}"
        lat, lon, alt = _lonlat(pos, where, fail)
        cmd = _command(commands[k], where + " command", fail) if commands is not None else None
        verts.append(Waypoint(lat, lon, alt, cmd, where))
    # Points carrying a command mark the nearest vertex (drawn on top of the line in geojson.io etc.).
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
    return _finish(verts, None, source)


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


def _is_number(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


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


def read_route(path) -> Route:
    """Read any supported route file (by extension; unknown extensions by content)."""
    p = Path(path).expanduser()
    ext = p.suffix.lower()
    if ext in (".waypoints", ".mission"):
        return read_qgc_wpl(p)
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
        if isinstance(doc, dict) and doc.get("fileType") == "Plan":
            return read_plan(p)
        return read_geojson(p)
    if ext in (".txt", ""):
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
