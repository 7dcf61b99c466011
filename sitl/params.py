"""The simulated autopilot's parameter table: ArduPilot Rover names, types and defaults, and .parm files.

Only parameters the simulator acts on, or that the companion and its preflight read back, are modelled;
the defaults are ArduPilot Rover 4.x's (ardupilot.org/rover/docs/parameters.html) unless the comment says
otherwise. ``SIM_*`` are simulator settings named after ArduPilot SITL's own (SIM_GPS_HZ, SIM_GPS_LAG_MS,
SIM_GPS_NOISE, SIM_GPS_DISABLE, SIM_GPS_NUMSATS, SIM_GPS_LOCKTIME).

Values travel in PARAM_VALUE as float with their MAV_PARAM_TYPE, as ArduPilot does (no byte-wise
encoding), so ground stations cast integer types back themselves.

.parm files (Mission Planner / MAVProxy): one ``NAME,VALUE`` or ``NAME VALUE`` per line, ``#`` comments
(whole-line or trailing), blank lines ignored.
"""
import logging
import math
from collections import OrderedDict
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Tuple, Union

from firmware_bridge.parm import PARAM_ID_LEN, companion_parm_path, parse_parm, read_parm_text  # noqa: F401 - re-exported

log = logging.getLogger(__name__)

# MAV_PARAM_TYPE
INT8, INT16, INT32, REAL32 = 2, 4, 6, 9
_INT_RANGES = {INT8: (-128, 127), INT16: (-32768, 32767), INT32: (-2 ** 31, 2 ** 31 - 1)}


def _defaults() -> List[Tuple[str, float, int]]:
    d: List[Tuple[str, float, int]] = [
        ("FORMAT_VERSION", 16, INT16),
        ("SYSID_THISMAV", 1, INT16),
        # Ground stations and the companion send as 255; ArduPilot accepts RC override only from it.
        ("SYSID_MYGCS", 255, INT16),
        ("SYSID_ENFORCE", 0, INT8),
        ("INITIAL_MODE", 0, INT8),
        ("MODE_CH", 8, INT8),
        ("MODE1", 0, INT8), ("MODE2", 1, INT8), ("MODE3", 3, INT8),  # sim defaults (the .parm sets them):
        ("MODE4", 4, INT8), ("MODE5", 10, INT8), ("MODE6", 11, INT8),  # MANUAL ACRO STEERING HOLD AUTO RTL
        ("ARMING_CHECK", 1, INT32),
        ("ARMING_REQUIRE", 1, INT8),
        ("RC_OVERRIDE_TIME", 3.0, REAL32),  # s; 0 = overrides disabled, -1 = never time out
        ("RC_OPTIONS", 0, INT32),
        ("RCMAP_ROLL", 1, INT8),
        ("RCMAP_THROTTLE", 3, INT8),
        ("FS_ACTION", 2, INT8),  # 0 none, 1 RTL, 2 Hold, 3 SmartRTL->RTL, 4 SmartRTL->Hold
        ("FS_TIMEOUT", 1.5, REAL32),  # s a failsafe condition must last before FS_ACTION
        ("FS_GCS_ENABLE", 0, INT8),  # 0 off, 1 on, 2 on but continue an AUTO mission
        ("FS_GCS_TIMEOUT", 5.0, REAL32),  # s without a SYSID_MYGCS heartbeat = GCS lost
        ("FS_THR_ENABLE", 1, INT8),
        ("FS_THR_VALUE", 910, INT16),
        ("FS_CRASH_CHECK", 0, INT8),
        ("FS_OPTIONS", 0, INT32),
        ("CRUISE_SPEED", 2.0, REAL32),
        ("CRUISE_THROTTLE", 25, INT8),  # percent of full throttle that gives CRUISE_SPEED (AUTO feed-forward)
        ("WP_SPEED", 2.0, REAL32),  # m/s; 0 = CRUISE_SPEED
        ("WP_RADIUS", 2.0, REAL32),
        ("WP_OVERSHOOT", 2.0, REAL32),
        ("MOT_THR_MAX", 100, INT8),
        ("MOT_THR_MIN", 0, INT8),
        ("ATC_STR_RAT_FF", 0.2, REAL32),
        ("SERIAL0_PROTOCOL", 2, INT8), ("SERIAL0_BAUD", 115, INT32),
        ("SERIAL1_PROTOCOL", 2, INT8), ("SERIAL1_BAUD", 57, INT32),
        ("SERIAL2_PROTOCOL", 2, INT8), ("SERIAL2_BAUD", 57, INT32),
        ("BRD_SER2_RTSCTS", 2, INT8),
        ("GPS_TYPE", 1, INT8),
        ("BATT_MONITOR", 4, INT8),
        ("BATT_CAPACITY", 5000, INT32),  # mAh, a 4S 5000 mAh pack (sim default)
        ("LOG_BITMASK", 65535, INT32),
    ]
    for ch in range(1, 17):
        d += [("RC%d_MIN" % ch, 1100, INT16), ("RC%d_TRIM" % ch, 1500, INT16), ("RC%d_MAX" % ch, 1900, INT16),
              ("RC%d_REVERSED" % ch, 0, INT8), ("RC%d_DZ" % ch, 0 if ch not in (1, 3) else 30, INT16),
              ("RC%d_OPTION" % ch, 0, INT16)]
    for ch in range(1, 17):
        func = {1: 26, 3: 70}.get(ch, 0)  # 26 GroundSteering, 70 Throttle (Rover default outputs)
        d += [("SERVO%d_FUNCTION" % ch, func, INT16), ("SERVO%d_MIN" % ch, 1100, INT16),
              ("SERVO%d_TRIM" % ch, 1500, INT16), ("SERVO%d_MAX" % ch, 1900, INT16),
              ("SERVO%d_REVERSED" % ch, 0, INT8)]
    d += [
        ("SIM_GPS_DISABLE", 0, INT8),
        ("SIM_GPS_LOCKTIME", 0, INT16),  # s after boot before the first fix (SITL's; a cold u-blox takes ~30 s)
        ("SIM_GPS_HZ", 5, INT8),  # u-blox M8N default navigation rate on a Pixhawk (5 Hz)
        ("SIM_GPS_LAG_MS", 100, INT16),  # ArduPilot SITL's default GPS lag
        ("SIM_GPS_NOISE", 0.0, REAL32),  # m, standard deviation of the horizontal position noise
        ("SIM_GPS_NUMSATS", 10, INT16),
        ("SIM_GPS_HDOP", 1.2, REAL32),
        ("SIM_SPEEDUP", 1, INT16),
    ]
    return d


Number = Union[int, float]


class ParamStore:
    """Ordered name -> (value, MAV_PARAM_TYPE); index order is stable (what PARAM_VALUE.param_index is)."""

    def __init__(self, defaults: Optional[Iterable[Tuple[str, Number, int]]] = None) -> None:
        self._values = OrderedDict()  # type: OrderedDict[str, float]
        self._types: Dict[str, int] = {}
        self.version = 0  # bumped on every change, so users can cache values derived from parameters
        for name, value, ptype in (defaults if defaults is not None else _defaults()):
            self.add(name, value, ptype)
        self._index = {n: i for i, n in enumerate(self._values)}
        self._names = list(self._values)

    def add(self, name: str, value: Number, ptype: int = REAL32) -> None:
        if len(name) > PARAM_ID_LEN:
            raise ValueError("parameter name %r is longer than %d characters" % (name, PARAM_ID_LEN))
        self._values[name] = self._cast(value, ptype)
        self._types[name] = ptype
        self.version += 1
        if hasattr(self, "_names"):
            self._index[name] = len(self._names)
            self._names.append(name)

    @staticmethod
    def _cast(value: Number, ptype: int) -> float:
        v = float(value)
        if not math.isfinite(v):
            raise ValueError("parameter value %r is not finite" % value)
        if ptype in _INT_RANGES:
            lo, hi = _INT_RANGES[ptype]
            return float(max(lo, min(hi, int(round(v)))))
        return float(v)

    def __contains__(self, name: str) -> bool:
        return name in self._values

    def __len__(self) -> int:
        return len(self._names)

    def __getitem__(self, name: str) -> float:
        return self._values[name]

    def get(self, name: str, default: float = 0.0) -> float:
        return self._values.get(name, default)

    def int(self, name: str, default: int = 0) -> int:
        return int(self._values.get(name, default))

    def type_of(self, name: str) -> int:
        return self._types[name]

    def index_of(self, name: str) -> int:
        return self._index[name]

    def name_at(self, index: int) -> Optional[str]:
        return self._names[index] if 0 <= index < len(self._names) else None

    def names(self) -> List[str]:
        return list(self._names)

    def set(self, name: str, value: Number) -> float:
        """Set an existing parameter (cast to its type); KeyError for an unknown name. Returns the stored value."""
        if name not in self._values:
            raise KeyError(name)
        v = self._cast(value, self._types[name])
        self._values[name] = v
        self.version += 1
        return v

    def load_file(self, path: Union[str, Path], add_unknown: bool = True) -> int:
        """Apply a Mission Planner / MAVProxy .parm file; returns how many values were set.

        Unknown names are stored as REAL32 (logged) when ``add_unknown``: the simulator does not act on
        them, but a companion that reads them back sees what the file says, as on the real autopilot.
        """
        p = Path(path)
        text = read_parm_text(p)
        n = 0
        for lineno, name, value in parse_parm(text, str(p)):
            if name in self._values:
                self.set(name, value)
            elif add_unknown:
                log.info("%s:%d: %s is not modelled by the simulator; stored without effect", p, lineno, name)
                self.add(name, value, REAL32)
            else:
                continue
            n += 1
        return n


def default_parm_file() -> Optional[Path]:
    """deploy/ardupilot/rover-companion.parm when it exists (the parameters the truck's Pixhawk gets)."""
    p = companion_parm_path()
    return p if p.is_file() else None
