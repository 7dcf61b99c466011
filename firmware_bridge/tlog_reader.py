"""Read a .tlog (what ``TlogWriter``, Mission Planner and MAVProxy write) back into time-stamped samples of
the radio's inputs and the vehicle's position, in SI units: what ``finetune import VIDEO --tlog`` aligns
with the frames of a video. Parsing is pymavlink's own tlog reader (``mavutil``), which takes each frame's
8-byte wall-clock prefix as the message time.
"""
import math
from dataclasses import dataclass
from pathlib import Path
from typing import List, Tuple, Union

from firmware_bridge import mavlink_helpers as mh
from firmware_bridge.errors import UserError

# A receiver reports pulses of roughly 1000-2000 us; 0 and 65535 mean "no channel". Anything outside this
# band is not a stick position (issue 17: a forged 60000 engaged the truck) and the sample is dropped.
RC_PLAUSIBLE_US = (800, 2200)


@dataclass(frozen=True)
class RcSample:
    t_unix_s: float
    pwm: Tuple[int, ...]  # channel 1 first; 0 = not reported


@dataclass(frozen=True)
class PositionSample:
    t_unix_s: float
    lat_deg: float
    lon_deg: float
    speed_mps: float
    course_deg: float  # NaN when standing (course of a standing vehicle is noise)


def read_inputs(path: Union[str, Path]) -> Tuple[List[RcSample], List[PositionSample]]:
    """RC_CHANNELS / RC_CHANNELS_RAW (channels 1..8 of RAW, 1..chancount of RC_CHANNELS) and
    GLOBAL_POSITION_INT of a tlog, in file order. A file pymavlink cannot parse is a one-line UserError."""
    from pymavlink import mavutil

    p = Path(path).expanduser()
    if not p.is_file():
        raise UserError("%s: no such tlog: give the .tlog the autopilot link recorded" % p)
    rc: List[RcSample] = []
    pos: List[PositionSample] = []
    try:
        conn = mavutil.mavlink_connection(str(p), dialect="ardupilotmega", robust_parsing=True)
    except Exception as exc:  # pymavlink raises bare Exceptions for unreadable logs
        raise UserError("%s: not a readable tlog (%s): give a MAVLink .tlog" % (p, exc)) from None
    try:
        while True:
            msg = conn.recv_match(type=["RC_CHANNELS", "RC_CHANNELS_RAW", "GLOBAL_POSITION_INT"], blocking=False)
            if msg is None:
                break
            t = float(getattr(msg, "_timestamp", math.nan))
            kind = msg.get_type()
            if kind == "RC_CHANNELS":
                count = msg.chancount if 0 < msg.chancount <= 18 else 18
                rc.append(RcSample(t, tuple(int(getattr(msg, "chan%d_raw" % i)) for i in range(1, count + 1))))
            elif kind == "RC_CHANNELS_RAW":
                if int(getattr(msg, "port", 0)) != 0:  # ports > 0 carry channels 9.. of big receivers
                    continue
                rc.append(RcSample(t, tuple(int(getattr(msg, "chan%d_raw" % i)) for i in range(1, 9))))
            else:
                vn, ve = msg.vx / 100.0, msg.vy / 100.0  # cm/s NED -> m/s
                speed = math.hypot(vn, ve)
                course = math.degrees(math.atan2(ve, vn)) % 360.0 if speed >= 0.3 else math.nan
                pos.append(PositionSample(t, mh.deg_e7(msg.lat), mh.deg_e7(msg.lon), speed, course))
    except Exception as exc:
        raise UserError("%s: the tlog stops parsing after %d messages (%s): copy it again"
                        % (p, len(rc) + len(pos), exc)) from None
    finally:
        conn.close()
    return rc, pos


def plausible(pwm: int) -> bool:
    return RC_PLAUSIBLE_US[0] <= int(pwm) <= RC_PLAUSIBLE_US[1]
