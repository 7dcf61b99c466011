"""MAVLink facts shared by the bridge and the simulated autopilot (``sitl``): mode-number tables,
autopilot/vehicle-type names, unit conversions of the scaled integer fields, a codec factory and a
direct frame packer for the messages sent every drive step.

Mode numbers are ArduPilot Rover's ``Mode::Number`` (also pymavlink's ``mode_mapping_rover``) and
PX4's ``px4_custom_mode.h`` main/sub modes packed into ``custom_mode`` (main << 16 | sub << 24).
"""
import math
import struct
from typing import Dict, Optional, Tuple

from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from pymavlink.generator.mavcrc import x25crc

# ArduPilot Rover: rover/mode.h Mode::Number
ROVER_MODES: Dict[int, str] = {
    0: "MANUAL", 1: "ACRO", 2: "LEARNING", 3: "STEERING", 4: "HOLD", 5: "LOITER", 6: "FOLLOW",
    7: "SIMPLE", 8: "DOCK", 9: "CIRCLE", 10: "AUTO", 11: "RTL", 12: "SMART_RTL", 15: "GUIDED",
    16: "INITIALISING",
}
ROVER_MODE_NUMBERS: Dict[str, int] = {name: num for num, name in ROVER_MODES.items()}

# PX4: (main mode, sub mode) -> name, as QGroundControl and pymavlink name them.
PX4_MODES: Dict[Tuple[int, int], str] = {
    (1, 0): "MANUAL", (2, 0): "ALTCTL", (3, 0): "POSCTL", (5, 0): "ACRO", (6, 0): "OFFBOARD",
    (7, 0): "STABILIZED", (8, 0): "RATTITUDE", (4, 2): "TAKEOFF", (4, 3): "LOITER", (4, 4): "MISSION",
    (4, 5): "RTL", (4, 6): "LAND", (4, 7): "RTGS", (4, 8): "FOLLOWME",
}
PX4_MODE_NUMBERS: Dict[str, Tuple[int, int]] = {name: mm for mm, name in PX4_MODES.items()}

AUTOPILOT_NAMES = {
    mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA: "ArduPilot",
    mavlink2.MAV_AUTOPILOT_PX4: "PX4",
    mavlink2.MAV_AUTOPILOT_GENERIC: "generic",
}

# Ground vehicles the bridge will drive. Boats (SURFACE_BOAT) run Rover firmware too but are not ground.
GROUND_TYPES = (mavlink2.MAV_TYPE_GROUND_ROVER,)

UINT16_MAX = 65535
INT16_MAX = 32767


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    return (main_mode << 16) | (sub_mode << 24)


def mode_name(autopilot: int, custom_mode: int) -> str:
    """Heartbeat ``custom_mode`` -> mode name for ArduPilot Rover or PX4; ``MODE(n)`` when unknown."""
    if autopilot == mavlink2.MAV_AUTOPILOT_PX4:
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        name = PX4_MODES.get((main, sub if main == 4 else 0))
        return name if name else f"MODE({main}/{sub})"
    return ROVER_MODES.get(custom_mode, f"MODE({custom_mode})")


def mode_number(autopilot: int, name: str) -> Optional[Tuple[int, int]]:
    """Mode name -> (param2, param3) of MAV_CMD_DO_SET_MODE: (custom mode, 0) for ArduPilot,
    (main mode, sub mode) for PX4; None when the name is not a mode of that autopilot."""
    key = name.strip().upper()
    if autopilot == mavlink2.MAV_AUTOPILOT_PX4:
        return PX4_MODE_NUMBERS.get(key)
    num = ROVER_MODE_NUMBERS.get(key)
    return None if num is None else (num, 0)


def mode_names(autopilot: int) -> Tuple[str, ...]:
    if autopilot == mavlink2.MAV_AUTOPILOT_PX4:
        return tuple(PX4_MODE_NUMBERS)
    return tuple(ROVER_MODE_NUMBERS)


def enum_name(enum: str, value: int) -> str:
    """``enum_name("MAV_TYPE", 10) -> "GROUND_ROVER"`` (prefix stripped), or the number when unknown."""
    entry = mavlink2.enums.get(enum, {}).get(value)
    if entry is None:
        return str(value)
    name = entry.name
    prefix = enum + "_"
    return name[len(prefix):] if name.startswith(prefix) else name


def new_codec(file, system_id: int, component_id: int) -> "mavlink2.MAVLink":
    """A MAVLink 2 codec writing to ``file.write``; robust parsing so bad bytes become
    ``BAD_DATA`` messages instead of exceptions."""
    mav = mavlink2.MAVLink(file, srcSystem=system_id, srcComponent=component_id)
    mav.robust_parsing = True
    return mav


# Bytes re-scanned per parse call after frames that failed their CRC, at most: a MAVLink 2 frame is <= 280
# bytes, so this covers several corrupt headers in one read at a bounded cost.
RESYNC_MAX_BYTES = 4096


def parse_resync(mav: "mavlink2.MAVLink", data: bytes) -> list:
    """``mav.parse_buffer(data)``, except that a frame failing its CRC is re-scanned from its second byte.

    A corrupt or truncated header announces a length the parser then waits for, and the frames that follow
    are consumed as its body; pymavlink drops them with it. Putting the bad frame's bytes after its start
    marker back in front of the buffer lets the parser find them (what MAVLink's C parser does byte by byte
    after a bad CRC). Returns the messages, BAD_DATA included, in stream order.
    """
    out = []
    budget = RESYNC_MAX_BYTES
    m = mav.parse_char(data)
    while m is not None:
        out.append(m)
        raw = _consumed_bytes(m)
        if raw is not None and 1 < len(raw) <= budget:
            budget -= len(raw)
            mav.buf = bytearray(raw[1:]) + mav.buf[mav.buf_index:]
            mav.buf_index = 0
            mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        m = mav.parse_char(b"")
    return out


def _consumed_bytes(m) -> Optional[bytes]:
    """The bytes a frame the parser could not trust consumed (to re-scan), or None for a good frame.

    Re-scanned: a bad CRC, bad header flags, and a message id this dialect does not know (pymavlink cannot
    check its CRC, so a random header that happens to name one swallows what follows just the same).
    Not re-scanned: "Bad prefix" runs (no frame start in them) and signature rejects (a whole, valid frame).
    """
    typ = m.get_type()
    if typ == "BAD_DATA":
        reason = str(getattr(m, "reason", ""))
        if reason.startswith("Bad prefix") or "signature" in reason.lower():
            return None
        return bytes(m.data)
    if typ.startswith("UNKNOWN_"):
        return bytes(m.get_msgbuf())
    return None


_V2_HEADER = struct.Struct("<BBBBBBBHB")


class FramePacker:
    """Unsigned MAVLink 2 frames of one message type, packed straight from its field values.

    The drive loop sends RC_CHANNELS_OVERRIDE (or MANUAL_CONTROL) and NAMED_VALUE_FLOATs every step.
    pymavlink builds a message object per frame (20 attributes for an override), re-derives the header
    and copies the buffer three times, on the drive thread, every step. This packs the
    same bytes with the same struct layout, payload truncation, CRC and the codec's sequence number and
    ids (tests compare both for random values). Signing is left to pymavlink (it keeps the signature state).
    Values are in pymavlink's constructor order (``cls.fieldnames``); missing trailing ones are 0.
    """

    def __init__(self, cls) -> None:
        # array_lengths is in wire order, fieldtypes in constructor order (orders maps one to the other)
        if any(cls.array_lengths[pos] and cls.fieldtypes[i] != "char" for i, pos in enumerate(cls.orders)):
            raise ValueError(f"FramePacker: {cls.msgname} has array fields; use the pymavlink message")
        self.cls = cls
        self._struct = cls.unpacker  # wire order
        self._wire_pos = tuple(cls.orders)  # constructor field i goes to wire position orders[i]
        self._n = len(cls.fieldnames)
        self._crc_extra = bytes((cls.crc_extra,))
        self._msgid = (cls.id & 0xFFFF, cls.id >> 16)

    def pack(self, mav: "mavlink2.MAVLink", *values) -> bytes:
        """The frame with ``mav.seq`` (the caller sends it and advances the sequence, as ``mav.send`` does)."""
        wire = [0] * self._n
        for pos, v in zip(self._wire_pos, values):
            wire[pos] = v.encode("ascii") if isinstance(v, str) else v
        payload = self._struct.pack(*wire).rstrip(b"\0") or b"\0"  # MAVLink 2 drops trailing zeros, keeps one byte
        header = _V2_HEADER.pack(mavlink2.PROTOCOL_MARKER_V2, len(payload), 0, 0, mav.seq, mav.srcSystem,
                                 mav.srcComponent, *self._msgid)
        body = header[1:] + payload
        crc = x25crc(body + self._crc_extra).crc
        return header[:1] + body + struct.pack("<H", crc)


# --- scaled integer fields -> SI (the one place they are converted) ---

def deg_e7(value: int) -> float:
    return value * 1e-7


def to_deg_e7(deg: float) -> int:
    return int(round(deg * 1e7))


def cdeg_or_nan(value: int) -> float:
    """Centidegrees (0..35999, UINT16_MAX = unknown) -> degrees."""
    return math.nan if value == UINT16_MAX else value / 100.0
