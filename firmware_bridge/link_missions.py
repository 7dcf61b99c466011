"""The mission side of ``VehicleLink``: download, upload, and the re-check after a reconnect or a mission
changed by a ground station (``mission_version``, ``mission_recheck_pending``).

A mixin: its methods use the link's state (``_lock``, ``_send``, ``_target``, ``_mission*``, ``_wait``), set
up by ``VehicleLink.__init__``; the non-blocking transfers are firmware_bridge/mission.py's state machines,
stepped by the link's ``poll``/``tick``.
"""
import dataclasses
import logging
from typing import List, Optional

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from firmware_bridge.errors import UserError
from firmware_bridge.mission import MissionDownload, MissionUpload, navigation_items, plan_key
from firmware_bridge.types import MissionItem

log = logging.getLogger("firmware_bridge.link")


class MissionSide:
    """Mission methods of ``VehicleLink`` (see the module docstring)."""

    @property
    def mission_version(self) -> int:
        """Increments whenever a re-check (after a reconnect, or a change MISSION_CURRENT showed) found a
        different mission."""
        return self._mission_version

    @property
    def mission_recheck_pending(self) -> bool:
        """True while the mission is being re-read after a reconnect or a change: don't trust the old one."""
        with self._lock:
            return self._resync_download is not None

    def mission_items(self) -> Optional[List[MissionItem]]:
        """Every item of the last mission read (download or re-check), home (seq 0) included; None before any."""
        with self._lock:
            return None if self._mission_all is None else list(self._mission_all)

    @property
    def mission(self) -> Optional[List[MissionItem]]:
        """The last downloaded mission (navigation items), or None."""
        with self._lock:
            return None if self._mission is None else list(self._mission)

    def download_mission(self, timeout_s: float = 30.0, navigation_only: bool = True,
                         include_home: bool = False) -> List[MissionItem]:
        """The autopilot's mission in sequence order, ArduPilot's home (seq 0) skipped unless
        ``include_home``: navigation waypoints only, or every item (DO_ commands too) when
        ``navigation_only`` is False."""
        ts, tc = self._require_target()
        dl = MissionDownload(self._send, ts, tc)
        self._run_mission_op(dl, timeout_s, "download")
        items = navigation_items(dl.items, skip_home=self._skip_home() and not include_home)
        with self._lock:
            self._mission = navigation_items(dl.items, skip_home=self._skip_home())
            self._mission_all = sorted(dl.items, key=lambda it: it.seq)
        if not navigation_only:
            skip = 1 if self._skip_home() and not include_home else 0
            return [it for it in dl.items if it.seq >= skip]
        log.info("mission downloaded: %d items, %d navigation waypoints, %d retries",
                 dl.count or 0, len(items), dl.retries_used)
        return list(items)

    def upload_mission(self, items: List[MissionItem], timeout_s: float = 30.0) -> None:
        """Replace the autopilot's mission with ``items``. For ArduPilot a home item (seq 0, the first
        item's position) is put first, as ArduPilot expects and overwrites."""
        ts, tc = self._require_target()
        items = list(items)
        if self._skip_home() and items:
            first = items[0]
            home = MissionItem(seq=0, command=mavlink2.MAV_CMD_NAV_WAYPOINT, lat_deg=first.lat_deg,
                               lon_deg=first.lon_deg, alt_m=0.0, frame=mavlink2.MAV_FRAME_GLOBAL)
            items = [home] + items
        up = MissionUpload(self._send, ts, tc, items)
        self._run_mission_op(up, timeout_s, "upload")
        with self._lock:
            self._mission_all = [dataclasses.replace(it, seq=i) for i, it in enumerate(items)]
            self._mission = navigation_items(self._mission_all, skip_home=self._skip_home())

    def _run_mission_op(self, op, timeout_s: float, what: str) -> None:
        with self._lock:
            self._mission_ops.append(op)
            op.start(self._clock())
        try:
            finished = self._wait(lambda: op.done, timeout_s)
        finally:
            with self._lock:
                if op in self._mission_ops:
                    self._mission_ops.remove(op)
        if not finished:
            raise UserError(f"mission {what} did not finish within {timeout_s:.0f} s: check the link")
        if op.error:
            raise UserError(f"mission {what} failed: {op.error}")

    def _start_mission_recheck(self, now: int) -> None:
        if self._mission is not None and self._resync_download is None:
            dl = MissionDownload(self._send, self._target[0], self._target[1])
            self._resync_download = dl
            self._mission_ops.append(dl)
            dl.start(now)

    def _on_mission_current(self, msg, now: int) -> None:
        """A ground station replaced the mission while we are connected: its item count (or its
        mission_id, where the autopilot fills it) changes; re-read it as after a reconnect."""
        key = (int(getattr(msg, "total", 0)), int(getattr(msg, "mission_id", 0) or 0))
        seen = self._mission_count_seen
        self._mission_count_seen = key
        if seen is not None and key != seen:
            log.warning("MISSION_CURRENT says the mission changed (%d -> %d items): re-checking it", seen[0], key[0])
            self._start_mission_recheck(now)

    def _finish_resync(self, now: int) -> None:
        dl = self._resync_download
        if dl is None or not dl.done:
            return
        self._mission_ops.remove(dl)
        self._resync_download = None
        if dl.error:
            # Still unknown: ask again (mission_recheck_pending stays true, nobody drives the old one).
            log.warning("mission re-check failed: %s; trying again", dl.error)
            self._start_mission_recheck(now)
            return
        items = navigation_items(dl.items, skip_home=self._skip_home())
        before = self._mission_all
        self._mission_all = sorted(dl.items, key=lambda it: it.seq)
        skip = 1 if self._skip_home() else 0
        # Every item but ArduPilot's home (re-set on each arming): the command marks count too; not the
        # `current` flag (progress, not plan) nor float noise below the 1e-7 deg of MISSION_ITEM_INT.
        if before is None or plan_key(before, skip) != plan_key(self._mission_all, skip):
            self._mission = items
            self._mission_version += 1
            self._stats["mission_changes"] += 1
            log.warning("the mission on the autopilot changed (%d waypoints now)", len(items))
        else:
            self._mission = items
            log.info("mission unchanged after the re-check")

    def _skip_home(self) -> bool:
        return self._autopilot == mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA
