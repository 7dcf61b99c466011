"""Read a flight log back into time-stamped samples of the radio's inputs, the vehicle's position and its
mode, in SI units: what ``finetune import VIDEO --log`` aligns with the frames of a video. Two producers:

- a telemetry log (``.tlog``: ``TlogWriter``, Mission Planner, MAVProxy, QGroundControl): the MAVLink the
  ground station received, each frame after an 8-byte wall-clock time. RC inputs from RC_CHANNELS /
  RC_CHANNELS_RAW, positions from GLOBAL_POSITION_INT, the GPS fix from GPS_RAW_INT, the mode from the
  autopilot's HEARTBEAT. Parsing is pymavlink's tlog reader (``mavutil.mavlogfile``).
- a dataflash log (``.BIN`` from the autopilot's SD card, or its text form ``.log``): RC inputs from RCIN,
  positions and the fix from GPS (primary receiver), the mode from MODE. Times are the messages' TimeUS
  (microseconds since boot) on the Unix clock of the log's GPS time, as pymavlink's DFReader sets them; a
  log whose GPS never had a time keeps seconds since boot (``FlightLog.unix_time`` False).

What a file is comes from its first bytes, not its name. A position counts only where the autopilot had a
3D fix: GPS_RAW_INT ``fix_type`` >= 3 (at most GPS_FIX_MAX_AGE_S old) or dataflash GPS ``Status`` >= 3.
Before the fix, ArduPilot streams GLOBAL_POSITION_INT at lat/lon 0, 0 (measured: ArduRover 4.7 SITL with
its GPS off, tests/data/ardurover/); such samples are kept, with NaN position, speed and course, so that a
reader never interpolates across a time without a fix.
"""
import math
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Tuple, Union

from firmware_bridge import mavlink_helpers as mh
from firmware_bridge.errors import UserError
from firmware_bridge.plausible import position_ok, speed_ok

# A receiver reports pulses of roughly 1000-2000 us; 0 and 65535 mean "no channel". Anything outside this
# band is not a stick position (issue 17: a forged 60000 engaged the truck) and the sample is dropped.
RC_PLAUSIBLE_US = (800, 2200)
GPS_FIX_3D = 3  # GPS_FIX_TYPE / dataflash GPS Status: 0 no GPS, 1 no fix, 2 2D, 3 3D, 4+ DGPS/RTK
# GPS_RAW_INT comes in the EXT_STAT stream, 1-5 Hz from the common ground stations; a fix state older than
# this says nothing about the position that follows it.
GPS_FIX_MAX_AGE_S = 3.0
# Vehicles whose HEARTBEAT custom_mode is ArduPilot Rover's mode number (the Rover firmware drives boats too).
ROVER_TYPES = (mh.mavlink2.MAV_TYPE_GROUND_ROVER, mh.mavlink2.MAV_TYPE_SURFACE_BOAT)
# The dataflash header byte pair (ArduPilot AP_Logger HEAD_BYTE1/2) and FMT's message id.
DATAFLASH_MAGIC = b"\xa3\x95\x80"
NAN = math.nan


@dataclass(frozen=True)
class RcSample:
    t_unix_s: float
    pwm: Tuple[int, ...]  # channel 1 first; 0 = not reported


@dataclass(frozen=True)
class PositionSample:
    t_unix_s: float
    lat_deg: float  # NaN: no 3D fix at this time
    lon_deg: float
    speed_mps: float  # NaN without a fix
    course_deg: float  # NaN when standing (course of a standing vehicle is noise) or without a fix


@dataclass(frozen=True)
class ModeSample:
    t_unix_s: float
    mode: int  # the autopilot's custom mode number (ArduPilot Rover: mavlink_helpers.ROVER_MODES)


@dataclass(frozen=True)
class FlightLog:
    kind: str  # "tlog" | "dataflash"
    rc: List[RcSample]
    positions: List[PositionSample]  # in file order; NaN positions where there was no 3D fix
    modes: List[ModeSample]  # each mode change (and the first mode), in file order; ArduPilot Rover's only
    unix_time: bool = True  # False: a dataflash log without GPS time, times are seconds since boot
    fix_reported: bool = True  # False: a tlog without GPS_RAW_INT (every position NaN: the fix is unknown)

    @property
    def fixed_positions(self) -> int:
        return sum(1 for p in self.positions if math.isfinite(p.lat_deg))


def read_flight_log(path: Union[str, Path]) -> FlightLog:
    """The RC inputs, positions and modes of a .tlog, .BIN or text dataflash .log; a file that is none of
    these, or that pymavlink cannot parse, is a one-line UserError."""
    p = Path(path).expanduser()
    if not p.is_file():
        raise UserError("%s: no such log: give the .tlog the ground station recorded or the .BIN from the "
                        "autopilot's SD card" % p)
    try:
        with open(str(p), "rb") as f:
            head = f.read(16)
    except OSError as exc:
        raise UserError("%s: cannot read it (%s)" % (p, exc.strerror or exc)) from None
    if not head:
        raise UserError("%s is empty: copy the log again" % p)
    if head.startswith(DATAFLASH_MAGIC) or head.startswith(b"FMT,"):
        return _read_dataflash(p, text=not head.startswith(DATAFLASH_MAGIC))
    return _read_tlog(p)


def read_inputs(path: Union[str, Path]) -> Tuple[List[RcSample], List[PositionSample]]:
    """(RC samples, position samples) of a flight log: ``read_flight_log`` without the modes."""
    log = read_flight_log(path)
    return log.rc, log.positions


def _read_tlog(p: Path) -> FlightLog:
    from pymavlink import mavutil

    rc: List[RcSample] = []
    pos: List[PositionSample] = []
    modes: List[ModeSample] = []
    fix: Optional[Tuple[float, int]] = None  # (time, fix_type) of the last GPS_RAW_INT
    seen_gps_raw = False
    count = 0
    try:
        mavutil.set_dialect("ardupilotmega")
        conn = mavutil.mavlogfile(str(p), robust_parsing=True)
    except Exception as exc:  # pymavlink raises bare Exceptions for unreadable logs
        raise UserError("%s: not a readable tlog (%s): give a MAVLink .tlog or a dataflash .BIN" % (p, exc)) from None
    try:
        while True:
            msg = conn.recv_match(type=["RC_CHANNELS", "RC_CHANNELS_RAW", "GLOBAL_POSITION_INT", "GPS_RAW_INT",
                                        "HEARTBEAT"], blocking=False)
            if msg is None:
                break
            count += 1
            t = float(getattr(msg, "_timestamp", NAN))
            kind = msg.get_type()
            if kind == "RC_CHANNELS":
                n = msg.chancount if 0 < msg.chancount <= 18 else 18
                rc.append(RcSample(t, tuple(int(getattr(msg, "chan%d_raw" % i)) for i in range(1, n + 1))))
            elif kind == "RC_CHANNELS_RAW":
                if int(getattr(msg, "port", 0)) != 0:  # ports > 0 carry channels 9.. of big receivers
                    continue
                rc.append(RcSample(t, tuple(int(getattr(msg, "chan%d_raw" % i)) for i in range(1, 9))))
            elif kind == "GPS_RAW_INT":
                seen_gps_raw = True
                fix = (t, int(msg.fix_type))
            elif kind == "HEARTBEAT":
                # The autopilot's own (component 1), not a ground station's or a companion's; the mode numbers
                # are ArduPilot Rover's, so another autopilot's or vehicle's modes are not read.
                if msg.get_srcComponent() != 1 or msg.autopilot != mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA \
                        or msg.type not in ROVER_TYPES:
                    continue
                mode = int(msg.custom_mode)
                if not modes or modes[-1].mode != mode:
                    modes.append(ModeSample(t, mode))
            else:
                fixed = fix is not None and fix[1] >= GPS_FIX_3D and t - fix[0] <= GPS_FIX_MAX_AGE_S
                lat, lon = mh.deg_e7(msg.lat), mh.deg_e7(msg.lon)
                vn, ve = msg.vx / 100.0, msg.vy / 100.0  # cm/s NED -> m/s
                pos.append(_position(t, lat, lon, math.hypot(vn, ve), math.degrees(math.atan2(ve, vn)), fixed))
    except Exception as exc:
        raise UserError("%s: the tlog stops parsing after %d messages (%s): copy it again" % (p, count, exc)) from None
    finally:
        conn.close()
    if count == 0:
        raise UserError("%s: no MAVLink messages in it: give the .tlog the ground station recorded, or the "
                        "autopilot's dataflash .BIN / .log" % p)
    return FlightLog("tlog", rc, pos, modes, unix_time=True, fix_reported=seen_gps_raw)


def _read_dataflash(p: Path, text: bool) -> FlightLog:
    from pymavlink import DFReader

    rc: List[RcSample] = []
    pos: List[PositionSample] = []
    modes: List[ModeSample] = []
    count = 0
    try:
        reader = DFReader.DFReader_text(str(p)) if text else DFReader.DFReader_binary(str(p))
    except Exception as exc:  # DFReader raises bare Exceptions (and struct/Index errors) on damaged logs
        raise UserError("%s: not a readable dataflash log (%s): copy it from the SD card again" % (p, exc)) from None
    unix_time = False
    try:
        while True:
            msg = reader.recv_match(type=["RCIN", "GPS", "MODE"])
            if msg is None:
                break
            count += 1
            t = float(getattr(msg, "_timestamp", NAN))
            kind = msg.get_type()
            if kind == "RCIN":
                rc.append(RcSample(t, tuple(int(getattr(msg, "C%d" % i)) for i in range(1, 17)
                                            if hasattr(msg, "C%d" % i))))
            elif kind == "GPS":
                if int(getattr(msg, "I", 0)) != 0:  # the second receiver (4.1+ logs it as GPS with I = 1)
                    continue
                unix_time = unix_time or int(getattr(msg, "GWk", 0)) > 0
                fixed = int(msg.Status) >= GPS_FIX_3D
                pos.append(_position(t, float(msg.Lat), float(msg.Lng), float(msg.Spd), float(msg.GCrs), fixed))
            else:
                mode = int(getattr(msg, "ModeNum", getattr(msg, "Mode", -1)))
                if not modes or modes[-1].mode != mode:
                    modes.append(ModeSample(t, mode))
    except Exception as exc:
        raise UserError("%s: the dataflash log stops parsing after %d messages (%s): copy it again"
                        % (p, count, exc)) from None
    finally:
        reader.close()
    if count == 0:
        raise UserError("%s: a dataflash log without RCIN, GPS or MODE messages: set LOG_BITMASK to log RC "
                        "input and GPS, or import with a .tlog" % p)
    return FlightLog("dataflash", rc, pos, modes, unix_time=unix_time, fix_reported=True)


def _position(t: float, lat: float, lon: float, speed: float, course: float, fixed: bool) -> PositionSample:
    """A position sample; NaN where there is no 3D fix or the values are not a position on the earth
    (0, 0 is what ArduPilot sends before its EKF has an origin)."""
    if not fixed or not position_ok(lat, lon) or (lat == 0.0 and lon == 0.0):
        return PositionSample(t, NAN, NAN, NAN, NAN)
    if not speed_ok(speed):
        speed = NAN
    moving = math.isfinite(speed) and speed >= 0.3
    return PositionSample(t, lat, lon, speed, course % 360.0 if moving and math.isfinite(course) else NAN)


def plausible(pwm: int) -> bool:
    return RC_PLAUSIBLE_US[0] <= int(pwm) <= RC_PLAUSIBLE_US[1]
