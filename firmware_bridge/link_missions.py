"""The missions of a ``VehicleLink``: download, upload, and the re-check after a reconnect or a mission
changed by a ground station (``version``, ``recheck_pending``).

``Missions`` is one part of the link, given the link's ``LinkCore`` (send, wait, lock, the autopilot's
identity, the counters); its own state is the mission as last read and the transfers in flight. The
non-blocking transfers are firmware_bridge/mission.py's state machines: the link hands them each message
(``on_message``) and each tick (``tick``) with the core's lock held; ``download``/``upload`` only wait, with
a timeout, for them to finish.
"""
import dataclasses
import logging
from typing import Any, List, Optional, Tuple, Union

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from firmware_bridge.errors import UserError
from firmware_bridge.link_core import LinkCore
from firmware_bridge.mission import MissionDownload, MissionUpload, navigation_items, plan_key
from firmware_bridge.types import MissionItem

log = logging.getLogger("firmware_bridge.link")

MissionOp = Union[MissionDownload, MissionUpload]


class Missions:
    """Mission transfers and the mission as last read (see the module docstring)."""

    def __init__(self, core: LinkCore) -> None:
        self._core = core
        self._ops: List[MissionOp] = []
        self._mission: Optional[List[MissionItem]] = None  # navigation items, ArduPilot's home left out
        self._all: Optional[List[MissionItem]] = None  # every item as read, home (seq 0) included
        self._version = 0
        self._count_seen: Optional[Tuple[int, int]] = None  # MISSION_CURRENT (total, mission_id)
        self._resync: Optional[MissionDownload] = None

    @property
    def version(self) -> int:
        """Increments whenever a re-check (after a reconnect, or a change MISSION_CURRENT showed) found a
        different mission."""
        return self._version

    @property
    def recheck_pending(self) -> bool:
        """True while the mission is being re-read after a reconnect or a change: don't trust the old one."""
        with self._core.lock:
            return self._resync is not None

    @property
    def known(self) -> bool:
        """A mission was read (or written) on this link."""
        return self._mission is not None

    def items(self) -> Optional[List[MissionItem]]:
        """Every item of the last mission read (download or re-check), home (seq 0) included; None before any."""
        with self._core.lock:
            return None if self._all is None else list(self._all)

    @property
    def mission(self) -> Optional[List[MissionItem]]:
        """The last downloaded mission (navigation items), or None."""
        with self._core.lock:
            return None if self._mission is None else list(self._mission)

    def download(self, timeout_s: float, navigation_only: bool, include_home: bool) -> List[MissionItem]:
        """See ``VehicleLink.download_mission``."""
        ts, tc = self._core.require_target()
        dl = MissionDownload(self._core.send, ts, tc)
        self._run(dl, timeout_s, "download")
        items = navigation_items(dl.items, skip_home=self._skip_home() and not include_home)
        with self._core.lock:
            self._mission = navigation_items(dl.items, skip_home=self._skip_home())
            self._all = sorted(dl.items, key=lambda it: it.seq)
        if not navigation_only:
            skip = 1 if self._skip_home() and not include_home else 0
            return [it for it in dl.items if it.seq >= skip]
        log.info("mission downloaded: %d items, %d navigation waypoints, %d retries",
                 dl.count or 0, len(items), dl.retries_used)
        return list(items)

    def upload(self, items: List[MissionItem], timeout_s: float) -> None:
        """See ``VehicleLink.upload_mission``."""
        ts, tc = self._core.require_target()
        items = list(items)
        if self._skip_home() and items:
            first = items[0]
            home = MissionItem(seq=0, command=mavlink2.MAV_CMD_NAV_WAYPOINT, lat_deg=first.lat_deg,
                               lon_deg=first.lon_deg, alt_m=0.0, frame=mavlink2.MAV_FRAME_GLOBAL)
            items = [home] + items
        up = MissionUpload(self._core.send, ts, tc, items)
        self._run(up, timeout_s, "upload")
        with self._core.lock:
            self._all = [dataclasses.replace(it, seq=i) for i, it in enumerate(items)]
            self._mission = navigation_items(self._all, skip_home=self._skip_home())

    def _run(self, op: MissionOp, timeout_s: float, what: str) -> None:
        with self._core.lock:
            self._ops.append(op)
            op.start(self._core.clock())
        try:
            finished = self._core.wait(lambda: op.done, timeout_s)
        finally:
            with self._core.lock:
                if op in self._ops:
                    self._ops.remove(op)
        if not finished:
            raise UserError(f"mission {what} did not finish within {timeout_s:.0f} s: check the link")
        if op.error:
            raise UserError(f"mission {what} failed: {op.error}")

    # ------------------------------------------------------------------ called by the link, lock held

    def on_message(self, msg: Any, now: int) -> None:
        """Every message from the autopilot, to the transfers in flight."""
        for op in list(self._ops):
            op.on_message(msg, now)

    def tick(self, now: int) -> None:
        """Retries of the transfers in flight; the end of a re-check."""
        for op in list(self._ops):
            op.tick(now)
        self._finish_recheck(now)

    def start_recheck(self, now: int) -> None:
        """Read the mission again (after a reconnect, or a change MISSION_CURRENT showed), if one was read."""
        if self._mission is not None and self._resync is None:
            ts, tc = self._core.require_target()
            dl = MissionDownload(self._core.send, ts, tc)
            self._resync = dl
            self._ops.append(dl)
            dl.start(now)

    def on_mission_current(self, msg: Any, now: int) -> None:
        """A ground station replaced the mission while we are connected: its item count (or its
        mission_id, where the autopilot fills it) changes; re-read it as after a reconnect."""
        key = (int(getattr(msg, "total", 0)), int(getattr(msg, "mission_id", 0) or 0))
        seen = self._count_seen
        self._count_seen = key
        if seen is not None and key != seen:
            log.warning("MISSION_CURRENT says the mission changed (%d -> %d items): re-checking it", seen[0], key[0])
            self.start_recheck(now)

    def _finish_recheck(self, now: int) -> None:
        dl = self._resync
        if dl is None or not dl.done:
            return
        self._ops.remove(dl)
        self._resync = None
        if dl.error:
            # Still unknown: ask again (recheck_pending stays true, nobody drives the old one).
            log.warning("mission re-check failed: %s; trying again", dl.error)
            self.start_recheck(now)
            return
        items = navigation_items(dl.items, skip_home=self._skip_home())
        before = self._all
        self._all = sorted(dl.items, key=lambda it: it.seq)
        skip = 1 if self._skip_home() else 0
        # Every item but ArduPilot's home (re-set on each arming): the command marks count too; not the
        # `current` flag (progress, not plan) nor float noise below the 1e-7 deg of MISSION_ITEM_INT.
        if before is None or plan_key(before, skip) != plan_key(self._all, skip):
            self._mission = items
            self._version += 1
            self._core.counts["mission_changes"] += 1
            log.warning("the mission on the autopilot changed (%d waypoints now)", len(items))
        else:
            self._mission = items
            log.info("mission unchanged after the re-check")

    def _skip_home(self) -> bool:
        return self._core.is_ardupilot
