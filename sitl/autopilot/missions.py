"""SimAutopilot, the mission protocol for mission, fence and rally: upload, download, clear, set current, and
the progress of AUTO through the mission (start, skip what Rover does not drive to, reached).

Owns the stored items per mission type (seq 0 of the mission is HOME), the current item and whether the
mission is complete, the waypoints reached, and each link's uploads in progress (one per mission type, as
ArduPilot keeps a MissionItemProtocol per type). Reads HOME, the frame and the links from the core.
"""
import dataclasses
import logging
from typing import Dict, List, Optional

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from firmware_bridge.types import MissionItem
from sitl.autopilot.base import (
    _GLOBAL_FRAMES,
    _MISSION_REREQUEST_S,
    _MISSION_UPLOAD_TIMEOUT_S,
    _NAV_WITH_POSITION,
    Core,
    _Link,
)

log = logging.getLogger("sitl.autopilot")


class _Upload:
    def __init__(self, mission_type: int, count: int, sysid: int, compid: int, now_ns: int) -> None:
        self.mission_type = mission_type
        self.count = count
        self.sysid = sysid
        self.compid = compid
        self.items: List[MissionItem] = []
        self.started_ns = now_ns
        self.last_progress_ns = now_ns
        self.last_request_ns = 0


class Missions:
    """See the module docstring. ``store`` maps mission type (0 mission, 1 fence, 2 rally) to its items."""

    def __init__(self, core: Core) -> None:
        self._core = core
        self.store: Dict[int, List[MissionItem]] = {0: [], 1: [], 2: []}
        self.current = 0
        self.complete = False
        self.reached: List[int] = []
        # A ground station may send the fence and the rally points at once (MAVProxy's `fence load; rally load`).
        self._uploads: Dict[_Link, Dict[int, _Upload]] = {}

    def attach(self, link: _Link) -> None:
        self._uploads[link] = {}

    # ------------------------------------------------------------------ what is stored

    def nav_items(self) -> List[MissionItem]:
        return [it for it in self.store[0][1:] if it.command in _NAV_WITH_POSITION]

    def items(self, mission_type: int = 0) -> List[MissionItem]:
        return list(self.store[mission_type])

    def total(self) -> int:
        return max(0, len(self.store[0]) - 1)

    def current_target(self) -> Optional[MissionItem]:
        """The item AUTO drives to, None when the mission is complete or the current item is out of range."""
        items = self.store[0]
        if self.complete or not 0 < self.current < len(items):
            return None
        return items[self.current]

    def _home_item(self) -> MissionItem:
        core = self._core
        lat, lon, alt = core.home if core.home else (core.frame.lat0_deg, core.frame.lon0_deg, core.origin_alt_m)
        return MissionItem(seq=0, command=16, lat_deg=lat, lon_deg=lon, alt_m=alt, frame=0)

    def home_moved(self) -> None:
        """HOME changed: seq 0 of the mission follows it."""
        if self.store[0]:
            self.store[0][0] = self._home_item()
        else:
            self.store[0] = [self._home_item()]

    # ------------------------------------------------------------------ upload

    @staticmethod
    def _item_from_msg(msg, is_int: bool) -> MissionItem:
        if is_int and msg.frame in _GLOBAL_FRAMES:
            lat, lon = msg.x / 1e7, msg.y / 1e7
        else:
            lat, lon = float(msg.x), float(msg.y)
        return MissionItem(seq=msg.seq, command=msg.command, lat_deg=lat, lon_deg=lon, alt_m=float(msg.z),
                           frame=msg.frame, param1=msg.param1, param2=msg.param2, param3=msg.param3,
                           param4=msg.param4, current=msg.current, autocontinue=msg.autocontinue)

    def on_count(self, link: _Link, msg, now: int) -> None:
        mt = getattr(msg, "mission_type", 0)
        if mt not in self.store:
            link.mav.mission_ack_send(msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_UNSUPPORTED, mt)
            return
        if msg.count == 0:
            self._clear(mt)
            link.mav.mission_ack_send(msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_ACCEPTED, mt)
            return
        uploads = self._uploads[link]
        uploads[mt] = _Upload(mt, msg.count, msg.get_srcSystem(), msg.get_srcComponent(), now)
        self._request_next(link, uploads[mt], now)

    @staticmethod
    def _request_next(link: _Link, up: _Upload, now: int) -> None:
        link.mav.mission_request_int_send(up.sysid, up.compid, len(up.items), up.mission_type)
        up.last_request_ns = now

    def on_item_int(self, link: _Link, msg, now: int) -> None:
        self._upload_item(link, msg, now, True)

    def on_item(self, link: _Link, msg, now: int) -> None:
        self._upload_item(link, msg, now, False)

    def _upload_item(self, link: _Link, msg, now: int, is_int: bool) -> None:
        mt = getattr(msg, "mission_type", 0)
        uploads = self._uploads[link]
        up = uploads.get(mt)
        if up is None:
            return
        if msg.seq != len(up.items):
            self._request_next(link, up, now)  # out of order or a duplicate: ask again for the one we need
            return
        up.items.append(self._item_from_msg(msg, is_int))
        up.last_progress_ns = now
        if len(up.items) < up.count:
            self._request_next(link, up, now)
            return
        items = up.items
        if mt == 0:
            items = [self._home_item()] + [dataclasses.replace(it, seq=i) for i, it in enumerate(items) if i > 0]
        self.store[mt] = items
        del uploads[mt]
        if mt == 0:
            self.current = 0
            self.complete = False
        link.mav.mission_ack_send(up.sysid, up.compid, mavlink.MAV_MISSION_ACCEPTED, mt)
        log.info("%s: received %d %s items", link.name, len(items), ("mission", "fence", "rally")[mt])

    def upload_timer(self, link: _Link, now: int) -> None:
        """Re-request a missing item, or give the upload up after _MISSION_UPLOAD_TIMEOUT_S (once per step)."""
        uploads = self._uploads[link]
        for mt, up in list(uploads.items()):
            if now - up.last_progress_ns > _MISSION_UPLOAD_TIMEOUT_S * 1e9:
                link.mav.mission_ack_send(up.sysid, up.compid, mavlink.MAV_MISSION_OPERATION_CANCELLED, mt)
                del uploads[mt]
                log.info("%s: %s upload timed out", link.name, ("mission", "fence", "rally")[mt])
            elif now - up.last_request_ns > _MISSION_REREQUEST_S * 1e9:
                self._request_next(link, up, now)

    # ------------------------------------------------------------------ download

    def on_request_list(self, link: _Link, msg, now: int) -> None:
        mt = getattr(msg, "mission_type", 0)
        if mt not in self.store:
            link.mav.mission_ack_send(msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_UNSUPPORTED, mt)
            return
        items = self._download_items(mt)
        link.mav.mission_count_send(msg.get_srcSystem(), msg.get_srcComponent(), len(items), mt)

    def _download_items(self, mt: int) -> List[MissionItem]:
        if mt == 0:
            return [self._home_item()] + self.store[0][1:]
        return self.store[mt]

    def _send_item(self, link: _Link, msg, is_int: bool) -> None:
        mt = getattr(msg, "mission_type", 0)
        items = self._download_items(mt) if mt in self.store else []
        if not 0 <= msg.seq < len(items):
            link.mav.mission_ack_send(msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_INVALID_SEQUENCE, mt)
            return
        it = items[msg.seq]
        cur = 1 if msg.seq == self.current and mt == 0 else 0
        if is_int:
            glob = it.frame in _GLOBAL_FRAMES
            x = int(round(it.lat_deg * 1e7)) if glob else int(it.lat_deg)
            y = int(round(it.lon_deg * 1e7)) if glob else int(it.lon_deg)
            link.mav.mission_item_int_send(msg.get_srcSystem(), msg.get_srcComponent(), msg.seq, it.frame, it.command,
                                           cur, it.autocontinue, it.param1, it.param2, it.param3, it.param4, x, y,
                                           it.alt_m, mt)
        else:
            link.mav.mission_item_send(msg.get_srcSystem(), msg.get_srcComponent(), msg.seq, it.frame, it.command, cur,
                                       it.autocontinue, it.param1, it.param2, it.param3, it.param4, it.lat_deg,
                                       it.lon_deg, it.alt_m, mt)

    def on_request_int(self, link: _Link, msg, now: int) -> None:
        self._send_item(link, msg, True)

    def on_request(self, link: _Link, msg, now: int) -> None:
        self._send_item(link, msg, False)

    # ------------------------------------------------------------------ clear, set current

    def _clear(self, mt: int) -> None:
        self.store[mt] = [self._home_item()] if mt == 0 else []
        if mt == 0:
            self.current = 0
            self.complete = False

    def on_clear_all(self, link: _Link, msg, now: int) -> None:
        mt = getattr(msg, "mission_type", 0)
        if mt == 255:  # MAV_MISSION_TYPE_ALL
            for k in self.store:
                self._clear(k)
        elif mt in self.store:
            self._clear(mt)
        else:
            link.mav.mission_ack_send(msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_UNSUPPORTED, mt)
            return
        link.mav.mission_ack_send(msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_ACCEPTED, mt)

    def set_current(self, seq: int) -> bool:
        """Make ``seq`` the current item (the caller announces MISSION_CURRENT); False when out of range."""
        if not 0 <= seq < len(self.store[0]):
            return False
        self.current = seq
        self.complete = False
        return True

    # ------------------------------------------------------------------ progress in AUTO

    def start(self) -> None:
        """Entering AUTO: from item 1 unless a mission was under way, skipping what Rover does not drive to."""
        if self.current < 1 or self.complete:
            self.current = 1
            self.complete = False
        self._skip_non_nav()

    def _skip_non_nav(self) -> None:
        items = self.store[0]
        while 0 < self.current < len(items) and items[self.current].command not in _NAV_WITH_POSITION:
            self.current += 1

    def reached_item(self, seq: int) -> None:
        """``seq`` reached: MISSION_ITEM_REACHED to every link, and on to the next item or the end."""
        self.reached.append(seq)
        for link in self._core.links:
            link.mav.mission_item_reached_send(seq)
        self._core.statustext("Reached waypoint #%d" % seq, 6)
        self.current += 1
        self._skip_non_nav()
        if self.current >= len(self.store[0]):
            self.current = len(self.store[0]) - 1
            self.complete = True
            self._core.statustext("Mission Complete", 6)
