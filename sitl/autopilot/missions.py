"""SimAutopilot, The mission protocol for mission, fence and rally: upload, download, clear, set current, reached.

A mixin of ``SimAutopilot`` (sitl/autopilot/core.py): its methods use the state that ``SimAutopilot.__init__`` sets up.
"""
import dataclasses
import logging
from typing import List

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from firmware_bridge.types import MissionItem
from sitl.autopilot.base import (
    _GLOBAL_FRAMES,
    _MISSION_REREQUEST_S,
    _MISSION_UPLOAD_TIMEOUT_S,
    _NAV_WITH_POSITION,
    _Link,
    _Upload,
)

log = logging.getLogger("sitl.autopilot")


class MissionsSide:
    """See the module docstring."""

    # ------------------------------------------------------------------ missions

    def _nav_items(self) -> List[MissionItem]:
        return [it for it in self.missions[0][1:] if it.command in _NAV_WITH_POSITION]

    def mission_items(self, mission_type: int = 0) -> List[MissionItem]:
        return list(self.missions[mission_type])

    def _item_from_msg(self, msg, is_int: bool) -> MissionItem:
        if is_int and msg.frame in _GLOBAL_FRAMES:
            lat, lon = msg.x / 1e7, msg.y / 1e7
        else:
            lat, lon = float(msg.x), float(msg.y)
        return MissionItem(seq=msg.seq, command=msg.command, lat_deg=lat, lon_deg=lon, alt_m=float(msg.z),
                           frame=msg.frame, param1=msg.param1, param2=msg.param2, param3=msg.param3,
                           param4=msg.param4, current=msg.current, autocontinue=msg.autocontinue)

    def _home_item(self) -> MissionItem:
        lat, lon, alt = self.home if self.home else (self.frame.lat0_deg, self.frame.lon0_deg, self.origin_alt_m)
        return MissionItem(seq=0, command=16, lat_deg=lat, lon_deg=lon, alt_m=alt, frame=0)

    def _on_mission_count(self, link: _Link, msg, now: int) -> None:
        mt = getattr(msg, "mission_type", 0)
        if mt not in self.missions:
            link.mav.mission_ack_send(msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_UNSUPPORTED, mt)
            return
        if msg.count == 0:
            self._clear(mt)
            link.mav.mission_ack_send(msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_ACCEPTED, mt)
            return
        link.uploads[mt] = _Upload(mt, msg.count, msg.get_srcSystem(), msg.get_srcComponent(), now)
        self._request_next(link, link.uploads[mt], now)

    def _request_next(self, link: _Link, up: _Upload, now: int) -> None:
        link.mav.mission_request_int_send(up.sysid, up.compid, len(up.items), up.mission_type)
        up.last_request_ns = now

    def _on_mission_item_int(self, link: _Link, msg, now: int) -> None:
        self._upload_item(link, msg, now, True)

    def _on_mission_item(self, link: _Link, msg, now: int) -> None:
        self._upload_item(link, msg, now, False)

    def _upload_item(self, link: _Link, msg, now: int, is_int: bool) -> None:
        mt = getattr(msg, "mission_type", 0)
        up = link.uploads.get(mt)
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
        self.missions[mt] = items
        del link.uploads[mt]
        if mt == 0:
            self.mission_current = 0
            self.mission_complete = False
        link.mav.mission_ack_send(up.sysid, up.compid, mavlink.MAV_MISSION_ACCEPTED, mt)
        log.info("%s: received %d %s items", link.name, len(items), ("mission", "fence", "rally")[mt])

    def _mission_upload_timer(self, link: _Link, now: int) -> None:
        for mt, up in list(link.uploads.items()):
            if now - up.last_progress_ns > _MISSION_UPLOAD_TIMEOUT_S * 1e9:
                link.mav.mission_ack_send(up.sysid, up.compid, mavlink.MAV_MISSION_OPERATION_CANCELLED, mt)
                del link.uploads[mt]
                log.info("%s: %s upload timed out", link.name, ("mission", "fence", "rally")[mt])
            elif now - up.last_request_ns > _MISSION_REREQUEST_S * 1e9:
                self._request_next(link, up, now)

    def _on_mission_request_list(self, link: _Link, msg, now: int) -> None:
        mt = getattr(msg, "mission_type", 0)
        if mt not in self.missions:
            link.mav.mission_ack_send(msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_UNSUPPORTED, mt)
            return
        items = self._download_items(mt)
        link.mav.mission_count_send(msg.get_srcSystem(), msg.get_srcComponent(), len(items), mt)

    def _download_items(self, mt: int) -> List[MissionItem]:
        if mt == 0:
            return [self._home_item()] + self.missions[0][1:]
        return self.missions[mt]

    def _send_item(self, link: _Link, msg, is_int: bool) -> None:
        mt = getattr(msg, "mission_type", 0)
        items = self._download_items(mt) if mt in self.missions else []
        if not 0 <= msg.seq < len(items):
            link.mav.mission_ack_send(msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_INVALID_SEQUENCE, mt)
            return
        it = items[msg.seq]
        cur = 1 if msg.seq == self.mission_current and mt == 0 else 0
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

    def _on_mission_request_int(self, link: _Link, msg, now: int) -> None:
        self._send_item(link, msg, True)

    def _on_mission_request(self, link: _Link, msg, now: int) -> None:
        self._send_item(link, msg, False)

    def _clear(self, mt: int) -> None:
        self.missions[mt] = [self._home_item()] if mt == 0 else []
        if mt == 0:
            self.mission_current = 0
            self.mission_complete = False

    def _on_mission_clear_all(self, link: _Link, msg, now: int) -> None:
        mt = getattr(msg, "mission_type", 0)
        if mt == 255:  # MAV_MISSION_TYPE_ALL
            for k in self.missions:
                self._clear(k)
        elif mt in self.missions:
            self._clear(mt)
        else:
            link.mav.mission_ack_send(msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_UNSUPPORTED, mt)
            return
        link.mav.mission_ack_send(msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_ACCEPTED, mt)

    def _set_current(self, seq: int) -> bool:
        if not 0 <= seq < len(self.missions[0]):
            return False
        self.mission_current = seq
        self.mission_complete = False
        for link in self.links:
            self._send_mission_current(link, self._clock())
        return True

    def _on_mission_set_current(self, link: _Link, msg, now: int) -> None:
        self._set_current(msg.seq)

    def _on_mission_ack(self, link: _Link, msg, now: int) -> None:
        pass  # end of a download; nothing to do
