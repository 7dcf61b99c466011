"""QGC WPL 110 mission files (Mission Planner's and QGroundControl's plain-text ``.waypoints``).

Format: the header line ``QGC WPL 110``, then one item per line:
``INDEX CURRENT FRAME COMMAND P1 P2 P3 P4 LAT LON ALT AUTOCONTINUE``. By convention line 1 (index 0)
is the home position, which ArduPilot overwrites; ``read_qgc_wpl`` leaves it out unless asked.
Mission Planner and QGroundControl separate the fields with tabs; files edited by hand (ArduPilot's own
``Tools/autotest/ArduRover_Tests/PauseContinue/rover_mission.txt``) mix tabs and spaces, and pymavlink's
``mavwp`` (what MAVProxy's ``wp load`` uses) splits on any whitespace and skips ``#`` lines: so do we.
"""
import math
from pathlib import Path
from typing import List, Optional, Tuple, Union

from firmware_bridge.errors import UserError
from firmware_bridge.types import MissionItem

HEADER = "QGC WPL 110"
_FIELDS = ("index", "current", "frame", "command", "param1", "param2", "param3", "param4",
           "latitude", "longitude", "altitude", "autocontinue")
_INT_FIELDS = {0, 1, 2, 3, 11}
# MAV_FRAME_GLOBAL: Mission Planner writes home in absolute (AMSL) altitude.
_HOME_FRAME = 0


def read_qgc_wpl(path: Union[str, Path], include_home: bool = False) -> List[MissionItem]:
    """Items of the file in order, home (index 0) left out unless ``include_home``. UserError naming
    the file and line on anything malformed."""
    items = [it for _, it in read_qgc_wpl_lines(path)]
    if not include_home and items and items[0].seq == 0:
        items = items[1:]
    return items


def read_qgc_wpl_lines(path: Union[str, Path]) -> List[Tuple[int, MissionItem]]:
    """(line number, item) for every item of the file, home included, for messages that name the line."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise UserError(f"mission file {p}: cannot read ({exc.strerror}): check the path") from None
    except UnicodeDecodeError:
        raise UserError(f"mission file {p}: not a text file: expected a QGC WPL 110 .waypoints file") from None
    lines = text.splitlines()
    if not lines or lines[0].strip() != HEADER:
        first = lines[0].strip()[:40] if lines else ""
        raise UserError(f"{p}:1: not a QGC WPL 110 file (first line {first!r}): save the mission as .waypoints")
    rows: List[Tuple[int, MissionItem]] = []
    for lineno, line in enumerate(lines[1:], start=2):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = line.split()
        if len(parts) != len(_FIELDS):
            raise UserError(f"{p}:{lineno}: expected {len(_FIELDS)} fields separated by tabs or spaces "
                            f"(index current frame command p1 p2 p3 p4 lat lon alt autocontinue), got {len(parts)}")
        vals = []
        for i, raw in enumerate(parts):
            try:
                v = float(raw)
            except ValueError:
                raise UserError(f"{p}:{lineno}: {_FIELDS[i]} {raw!r} is not a number") from None
            if not math.isfinite(v):
                raise UserError(f"{p}:{lineno}: {_FIELDS[i]} {raw!r} is not finite")
            if i in _INT_FIELDS:
                if v != int(v) or v < 0:
                    raise UserError(f"{p}:{lineno}: {_FIELDS[i]} {raw!r} must be a non-negative integer")
            vals.append(v)
        lat, lon = vals[8], vals[9]
        if not -90.0 <= lat <= 90.0 or not -180.0 <= lon <= 180.0:
            raise UserError(f"{p}:{lineno}: latitude/longitude {lat}, {lon} out of range (degrees expected)")
        rows.append((lineno, MissionItem(
            seq=int(vals[0]), current=int(vals[1]), frame=int(vals[2]), command=int(vals[3]), param1=vals[4],
            param2=vals[5], param3=vals[6], param4=vals[7], lat_deg=lat, lon_deg=lon, alt_m=vals[10],
            autocontinue=int(vals[11]),
        )))
    for expected, (_, it) in enumerate(rows):
        if it.seq != expected:
            raise UserError(f"{p}: item indices must run 0, 1, 2, ...; found {it.seq} at position {expected}")
    return rows


def _fmt(x: float) -> str:
    return repr(float(x)) if x != int(x) else f"{int(x)}.000000"


def write_qgc_wpl(path: Union[str, Path], items: List[MissionItem], home: Optional[MissionItem] = None) -> None:
    """Write ``items`` after a home line (``home``, or the first item's position at altitude 0),
    renumbered from 1, so Mission Planner and ``read_qgc_wpl`` read them back."""
    p = Path(path)
    items = list(items)
    if home is None:
        ref = items[0] if items else MissionItem(seq=0, command=16, lat_deg=0.0, lon_deg=0.0)
        home = MissionItem(seq=0, command=16, lat_deg=ref.lat_deg, lon_deg=ref.lon_deg, alt_m=0.0, frame=_HOME_FRAME)
    rows = [HEADER]
    for idx, it in enumerate([home] + items):
        if not (math.isfinite(it.lat_deg) and math.isfinite(it.lon_deg)):
            raise ValueError(f"mission item {idx} has no position")
        rows.append("\t".join([
            str(idx), "1" if idx == 0 else str(int(it.current)), str(int(it.frame)), str(int(it.command)),
            _fmt(it.param1), _fmt(it.param2), _fmt(it.param3), _fmt(it.param4),
            f"{it.lat_deg:.8f}", f"{it.lon_deg:.8f}", f"{it.alt_m:.6f}", str(int(it.autocontinue)),
        ]))
    try:
        p.write_text("\n".join(rows) + "\n", encoding="utf-8")
    except OSError as exc:
        raise UserError(f"mission file {p}: cannot write ({exc.strerror}): pick a writable path") from None
