"""Mission protocol (MAVLink "mission microservice") as non-blocking state machines.

``MissionDownload`` and ``MissionUpload`` are fed every received message (``on_message``) and a clock
tick (``tick``); they send through a callback and never block, so the link's receive thread or a
lockstep simulation drives them, and ``VehicleLink.download_mission``/``upload_mission`` only wait
for ``done``. Items are requested one at a time, the lowest missing first; a lost request or item
is re-requested after ``item_timeout_s``; items arriving out of order or twice are stored once.
"""
import logging
import math
from typing import Callable, Dict, List, Optional, Set, Tuple

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from firmware_bridge.mavlink_helpers import deg_e7, enum_name, to_deg_e7
from firmware_bridge.types import MissionItem

log = logging.getLogger(__name__)

# 250 ms per request: ArduPilot answers a MISSION_REQUEST_INT within one 50 Hz GCS loop and a
# 57600-baud radio moves a ~50-byte MISSION_ITEM_INT frame in 9 ms, so 250 ms is a lost packet, not a slow one.
ITEM_TIMEOUT_S = 0.25
# An upload is driven by the vehicle, which re-requests lost items itself (ArduPilot after 1 s) and
# cancels after 8 s of silence (MissionItemProtocol upload_timeout_ms); give up at the same point.
UPLOAD_STALL_S = 8.0
# Retries of one request before giving up. With 20% loss each way a round trip fails with p = 0.36;
# 15 retries leave 0.36**16 = 8e-8 per item, so a 100-item mission survives such a link.
MAX_RETRIES = 15

MISSION_TYPE_MISSION = mavlink2.MAV_MISSION_TYPE_MISSION


def item_from_msg(msg) -> MissionItem:
    """MISSION_ITEM_INT (degE7) or legacy MISSION_ITEM (float degrees) -> MissionItem."""
    if msg.get_type() == "MISSION_ITEM_INT":
        lat, lon = deg_e7(msg.x), deg_e7(msg.y)
    else:
        lat, lon = float(msg.x), float(msg.y)
    return MissionItem(
        seq=msg.seq, command=msg.command, lat_deg=lat, lon_deg=lon, alt_m=float(msg.z), frame=msg.frame,
        param1=float(msg.param1), param2=float(msg.param2), param3=float(msg.param3), param4=float(msg.param4),
        current=msg.current, autocontinue=msg.autocontinue,
    )


def _nan0(x: float) -> float:
    return 0.0 if not math.isfinite(x) else x


def item_to_msg(item: MissionItem, seq: int, target_system: int, target_component: int, legacy: bool = False):
    cls = mavlink2.MAVLink_mission_item_message if legacy else mavlink2.MAVLink_mission_item_int_message
    x = item.lat_deg if legacy else to_deg_e7(_nan0(item.lat_deg))
    y = item.lon_deg if legacy else to_deg_e7(_nan0(item.lon_deg))
    return cls(
        target_system, target_component, seq, item.frame, item.command, item.current, item.autocontinue,
        item.param1, item.param2, item.param3, item.param4, x, y, float(item.alt_m), MISSION_TYPE_MISSION,
    )


def plan_key(items: List[MissionItem], skip: int) -> List[Tuple]:
    """What makes two missions the same plan: every item from ``skip`` on, not the ``current`` flag (progress,
    not plan) nor float noise below the 1e-7 deg of MISSION_ITEM_INT."""
    return [(it.seq, it.command, it.frame, round(it.lat_deg, 7), round(it.lon_deg, 7), round(it.alt_m, 2),
             round(it.param1, 4), round(it.param2, 4), round(it.param3, 4), round(it.param4, 4), it.autocontinue)
            for it in items if it.seq >= skip]


def navigation_items(items: List[MissionItem], skip_home: bool) -> List[MissionItem]:
    """Navigation waypoints in sequence order; ``skip_home`` drops ArduPilot's home at seq 0."""
    out = [it for it in sorted(items, key=lambda i: i.seq) if it.is_navigation]
    if skip_home:
        out = [it for it in out if it.seq != 0]
    return out


class _Op:
    def __init__(self, send: Callable[[object], None], target_system: int, target_component: int,
                 item_timeout_s: float, max_retries: int) -> None:
        self._send = send
        self._ts = target_system
        self._tc = target_component
        self._timeout_ns = int(item_timeout_s * 1e9)
        self._max_retries = max_retries
        self.done = False
        self.error = ""  # non-empty when done and failed
        self.retries_used = 0
        self._sent_ns = 0
        self._tries = 0

    def _fail(self, error: str) -> None:
        self.done, self.error = True, error
        log.warning("mission: %s", error)

    def _from_target(self, msg) -> bool:
        return msg.get_srcSystem() == self._ts


class MissionDownload(_Op):
    """MISSION_REQUEST_LIST -> MISSION_COUNT -> (MISSION_REQUEST_INT -> MISSION_ITEM_INT)* -> MISSION_ACK."""

    def __init__(self, send, target_system: int, target_component: int,
                 item_timeout_s: float = ITEM_TIMEOUT_S, max_retries: int = MAX_RETRIES) -> None:
        super().__init__(send, target_system, target_component, item_timeout_s, max_retries)
        self.count: Optional[int] = None
        self._items: Dict[int, MissionItem] = {}
        self._requested = -1

    @property
    def items(self) -> List[MissionItem]:
        return [self._items[s] for s in sorted(self._items)]

    def start(self, now_ns: int) -> None:
        self._request_list(now_ns)

    def _request_list(self, now_ns: int) -> None:
        self._send(mavlink2.MAVLink_mission_request_list_message(self._ts, self._tc, MISSION_TYPE_MISSION))
        self._sent_ns = now_ns

    def _request_next(self, now_ns: int) -> None:
        assert self.count is not None
        missing = [s for s in range(self.count) if s not in self._items]
        if not missing:
            self._send(mavlink2.MAVLink_mission_ack_message(
                self._ts, self._tc, mavlink2.MAV_MISSION_ACCEPTED, MISSION_TYPE_MISSION))
            self.done = True
            return
        if missing[0] != self._requested:
            self._tries = 0
        self._requested = missing[0]
        self._send(mavlink2.MAVLink_mission_request_int_message(self._ts, self._tc, self._requested, MISSION_TYPE_MISSION))
        self._sent_ns = now_ns

    def on_message(self, msg, now_ns: int) -> None:
        if self.done or not self._from_target(msg):
            return
        typ = msg.get_type()
        if getattr(msg, "mission_type", MISSION_TYPE_MISSION) != MISSION_TYPE_MISSION:
            return
        if typ == "MISSION_COUNT":
            if self.count is None:
                self.count = int(msg.count)
                self._tries = 0
                log.debug("mission: %d items on the autopilot", self.count)
                self._request_next(now_ns)
            elif int(msg.count) != self.count:
                self._fail(f"mission changed during download ({self.count} -> {msg.count} items)")
        elif typ in ("MISSION_ITEM_INT", "MISSION_ITEM") and self.count is not None:
            seq = int(msg.seq)
            if 0 <= seq < self.count and seq not in self._items:
                self._items[seq] = item_from_msg(msg)
                if seq == self._requested:
                    self._request_next(now_ns)
        elif typ == "MISSION_ACK" and msg.type != mavlink2.MAV_MISSION_ACCEPTED:
            self._fail("autopilot aborted the download: " + enum_name("MAV_MISSION_RESULT", msg.type))

    def tick(self, now_ns: int) -> None:
        if self.done or now_ns - self._sent_ns < self._timeout_ns:
            return
        self._tries += 1
        self.retries_used += 1
        if self._tries > self._max_retries:
            what = "MISSION_COUNT" if self.count is None else f"item {self._requested} of {self.count}"
            self._fail(f"no {what} after {self._max_retries} retries")
            return
        if self.count is None:
            self._request_list(now_ns)
        else:
            self._request_next(now_ns)


class MissionUpload(_Op):
    """MISSION_COUNT -> (MISSION_REQUEST_INT|MISSION_REQUEST <- -> MISSION_ITEM_INT)* -> MISSION_ACK.
    ``items`` are sent as seq 0..n-1 in the order given (for ArduPilot, put home first)."""

    def __init__(self, send, target_system: int, target_component: int, items: List[MissionItem],
                 item_timeout_s: float = ITEM_TIMEOUT_S, max_retries: int = MAX_RETRIES) -> None:
        super().__init__(send, target_system, target_component, item_timeout_s, max_retries)
        self._items = list(items)
        self._requested: Set[int] = set()
        self._progress_ns = 0
        self._stall_ns = int(UPLOAD_STALL_S * 1e9)

    def start(self, now_ns: int) -> None:
        self._progress_ns = now_ns
        self._send_count(now_ns)

    def _send_count(self, now_ns: int) -> None:
        self._send(mavlink2.MAVLink_mission_count_message(self._ts, self._tc, len(self._items), MISSION_TYPE_MISSION))
        self._sent_ns = now_ns

    def on_message(self, msg, now_ns: int) -> None:
        if self.done or not self._from_target(msg):
            return
        typ = msg.get_type()
        if getattr(msg, "mission_type", MISSION_TYPE_MISSION) != MISSION_TYPE_MISSION:
            return
        if typ in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            seq = int(msg.seq)
            if not 0 <= seq < len(self._items):
                self._fail(f"autopilot requested item {seq} of a {len(self._items)}-item mission")
                return
            self._requested.add(seq)
            self._tries = 0
            self._progress_ns = now_ns
            self._send(item_to_msg(self._items[seq], seq, self._ts, self._tc, legacy=(typ == "MISSION_REQUEST")))
            self._sent_ns = now_ns
        elif typ == "MISSION_ACK":
            if msg.type == mavlink2.MAV_MISSION_ACCEPTED:
                if len(self._requested) == len(self._items):
                    self.done = True
            else:
                self._fail("autopilot refused the mission: " + enum_name("MAV_MISSION_RESULT", msg.type))

    def tick(self, now_ns: int) -> None:
        if self.done:
            return
        if now_ns - self._progress_ns > self._stall_ns:
            self._fail(f"upload stalled after item {len(self._requested)} of {len(self._items)} "
                       f"({UPLOAD_STALL_S:.0f} s without a request)")
            return
        if now_ns - self._sent_ns < self._timeout_ns:
            return
        # We only restart the upload when the COUNT (nothing requested yet) or the final ACK
        # (everything sent) was lost; in between the vehicle retries its own requests. Restarting is
        # idempotent: the vehicle begins again from item 0.
        if not self._requested or len(self._requested) == len(self._items):
            self._tries += 1
            self.retries_used += 1
            if self._tries > self._max_retries:
                self._fail(f"no answer to MISSION_COUNT after {self._max_retries} retries")
                return
            self._requested.clear()
            self._send_count(now_ns)
