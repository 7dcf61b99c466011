"""Fuzz of the bridge's receive path (hypothesis): random field values (NaN, inf, out-of-range integers,
any bytes in strings) for every message type VehicleLink reads, sent as the autopilot with a valid CRC,
then mutated at the byte level (flipped bytes, cut short, junk before it). No exception may escape or be
swallowed by a handler, and no decoded state may go non-finite: position, altitude and speed stay
finite numbers, angles and the battery are finite or NaN ("unknown", as MAVLink's UINT16_MAX says),
never infinite, and what send_controls reports stays finite."""
import math
import struct
import sys
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mav

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "firmware_bridge"))
from fb_peer import Rig  # noqa: E402 - the bridge tests' lockstep rig (fake clock, memory transport)

from firmware_bridge.types import Controls  # noqa: E402

# Every message VehicleLink (and its mission and command machinery) reads.
READ_TYPES = ["HEARTBEAT", "GLOBAL_POSITION_INT", "GPS_RAW_INT", "VFR_HUD", "RC_CHANNELS", "SYS_STATUS",
              "STATUSTEXT", "PARAM_VALUE", "COMMAND_ACK", "MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM",
              "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK", "MISSION_CURRENT"]
CLASSES = [mav.mavlink_map[getattr(mav, "MAVLINK_MSG_ID_" + t)] for t in READ_TYPES
           if hasattr(mav, "MAVLINK_MSG_ID_" + t)]

_INT_RANGES = {"int8_t": (-2 ** 7, 2 ** 7 - 1), "uint8_t": (0, 2 ** 8 - 1), "int16_t": (-2 ** 15, 2 ** 15 - 1),
               "uint16_t": (0, 2 ** 16 - 1), "int32_t": (-2 ** 31, 2 ** 31 - 1), "uint32_t": (0, 2 ** 32 - 1),
               "int64_t": (-2 ** 63, 2 ** 63 - 1), "uint64_t": (0, 2 ** 64 - 1)}
# Values worth hitting more often than chance would: the ends of each range, and MAVLink's sentinels.
_SPECIAL = [0, 1, 65535, 65534, 60000, 2201, 799, 2 ** 31 - 1, -2 ** 31, 2147000000]


def _scalar(ftype):
    if ftype in ("float", "double"):
        return st.floats(allow_nan=True, allow_infinity=True, width=32 if ftype == "float" else 64)
    lo, hi = _INT_RANGES[ftype]
    return st.one_of(st.integers(lo, hi), st.sampled_from([v for v in _SPECIAL if lo <= v <= hi] or [lo]))


@st.composite
def message(draw):
    cls = draw(st.sampled_from(CLASSES))
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    args = []
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes):
        n = lengths.get(name, 0)
        if ftype == "char":
            args.append(draw(st.binary(max_size=max(1, n))))
        elif n:
            args.append(draw(st.lists(_scalar(ftype), min_size=n, max_size=n)))
        else:
            args.append(draw(_scalar(ftype)))
    return cls(*args)


@st.composite
def wire(draw, rig):
    msg = draw(message())
    src = draw(st.sampled_from([(1, 1), (1, 1), (1, 1), (1, 0), (2, 1)]))  # mostly as the autopilot itself
    codec = rig.forgers.setdefault(src, mav.MAVLink(None, srcSystem=src[0], srcComponent=src[1]))
    try:
        buf = bytearray(msg.pack(codec))
    except (struct.error, OverflowError, ValueError):
        buf = bytearray()  # a value this field cannot carry: the wire can't either, bytes below still go
    mutation = draw(st.sampled_from(["none", "none", "flip", "cut", "junk"]))
    if mutation == "flip" and buf:
        for _ in range(draw(st.integers(1, 4))):
            i = draw(st.integers(0, len(buf) - 1))
            buf[i] ^= draw(st.integers(1, 255))
    elif mutation == "cut" and buf:
        buf = buf[:draw(st.integers(0, len(buf) - 1))]
    elif mutation == "junk":
        buf = bytearray(draw(st.binary(max_size=64))) + buf
    return bytes(buf)


_RIG = []


def rig():
    if not _RIG:
        r = Rig()
        r.ap.armed = True
        r.connect()
        r.forgers = {}
        _RIG.append(r)
    return _RIG[0]


def _never_infinite(x):
    return not (isinstance(x, float) and math.isinf(x))


@settings(max_examples=400, deadline=None, suppress_health_check=list(HealthCheck))
@given(data=st.data())
def test_receive_path_survives_any_frame(data):
    r = rig()
    for _ in range(data.draw(st.integers(1, 6))):
        r.b.write(data.draw(wire(r)))
    r.link.poll()
    r.link.tick()
    r.clock.advance(0.01)
    r.ap.step()  # the real autopilot keeps talking in between
    r.link.poll()
    stats = r.link.stats()
    assert stats.handler_errors == 0
    t = r.link.telemetry()
    for name in ("lat_deg", "lon_deg", "alt_m", "ground_speed_mps"):
        assert math.isfinite(getattr(t, name)), (name, getattr(t, name))
    assert -90 <= t.lat_deg <= 90 and -180 <= t.lon_deg <= 180 and 0 <= t.ground_speed_mps <= 60
    for name in ("course_deg", "heading_deg", "battery_voltage_v", "battery_remaining_pct"):
        assert _never_infinite(getattr(t, name)), name
    assert all(isinstance(v, int) for v in t.rc_channels_pwm)
    allowed, why = r.link.engagement()
    assert isinstance(allowed, bool) and why
    sent = r.link.send_controls(Controls(steer=0.1, throttle=0.1, engaged=True))
    assert math.isfinite(sent.steer) and math.isfinite(sent.throttle)
