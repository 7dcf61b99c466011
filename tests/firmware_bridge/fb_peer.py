"""A scripted MAVLink autopilot peer for the bridge tests (the vehicle side, pymavlink codec only).

It answers like ArduPilot Rover where the bridge depends on it: heartbeat, SYSID_MYGCS, command ACKs
(configurable results), REQUEST_DATA_STREAM, the mission protocol (both directions, with optional
reordering), RC override accepted only from the GCS system id, optional signing. Everything it
receives is recorded with its arrival time so tests assert what the bridge actually sent.
Driven by ``step()`` (lockstep) or ``start()`` (a bounded background thread). ``Rig`` pairs it with a
VehicleLink over memory_pair on a fake clock.
"""
import random
import threading
import time
from typing import Dict, List, Optional, Tuple

from pymavlink.dialects.v20 import ardupilotmega as m

from firmware_bridge import mavlink_helpers as mh
from firmware_bridge.config import ChannelConfig, LinkConfig
from firmware_bridge.link import VehicleLink
from firmware_bridge.signing import enable_signing
from firmware_bridge.transport import memory_pair

# What VehicleLink.connect reads from an ArduPilot autopilot, at ArduPilot Rover's defaults.
ARDUPILOT_CONNECT_PARAMS = {"SYSID_MYGCS": 255.0, "RC7_MIN": 1100.0, "RC7_MAX": 1900.0, "RC1_REVERSED": 0.0,
                            "RC3_REVERSED": 0.0}


class FakeClock:
    def __init__(self, start_ns: int = 1_000_000_000) -> None:
        self.now_ns = start_ns

    def __call__(self) -> int:
        return self.now_ns

    def advance(self, dt_s: float) -> None:
        self.now_ns += int(dt_s * 1e9)


class FakeAutopilot:
    def __init__(
        self,
        transport,
        clock=time.monotonic_ns,
        sysid: int = 1,
        compid: int = 1,
        autopilot: int = m.MAV_AUTOPILOT_ARDUPILOTMEGA,
        vehicle_type: int = m.MAV_TYPE_GROUND_ROVER,
        params: Optional[Dict[str, float]] = None,
        heartbeat_period_s: float = 1.0,
        telemetry_period_s: float = 0.1,
        key: Optional[bytes] = None,
        seed: int = 0,
    ) -> None:
        self.t = transport
        self.clock = clock
        self.mav = mh.new_codec(self.t, sysid, compid)
        if key is not None:
            enable_signing(self.mav, key)
        self.sysid, self.compid = sysid, compid
        self.autopilot, self.vehicle_type = autopilot, vehicle_type
        # ArduPilot's defaults for what the link reads at connect (SYSID_MYGCS, the switch's calibration and
        # the override channels' direction); a test's ``params`` replaces them.
        self.params = dict(ARDUPILOT_CONNECT_PARAMS if params is None else params)
        self.heartbeat_period_ns = int(heartbeat_period_s * 1e9)
        self.telemetry_period_ns = int(telemetry_period_s * 1e9)
        self.heartbeat_enabled = True
        self.mission_enabled = True  # False: mission requests go unanswered
        self.telemetry_enabled = True
        self.armed = False
        self.custom_mode = 0  # MANUAL
        self.rc = [1500] * 18
        self.rc[6] = 1900  # ch7 autonomy switch high
        self.gps = dict(fix_type=3, lat=-353632610, lon=1491652300, alt=584000, vel=150, cog=9000, sats=12)
        self.pos = dict(lat=-353632610, lon=1491652300, alt=584070, vx=0, vy=150, hdg=9000)
        self.voltage_mv = 16200
        self.battery_pct = 87
        # command id -> (result or None for "never answer", STATUSTEXT reason sent before a refusal)
        self.command_results: Dict[int, Tuple[Optional[int], str]] = {}
        self.mission: List[object] = []  # MISSION_ITEM_INT messages, seq 0 = home
        self.mission_reorder = 0.0  # probability of also sending a neighbouring item, out of order
        self.uploaded: List[object] = []
        self._upload_count = None
        self._upload_req_ns = 0
        self._upload_src = 255
        self.overrides: Dict[int, int] = {}  # channel -> PWM currently overridden (RC from the GCS only)
        self.received: List[Tuple[int, object]] = []
        self.intervals: Dict[int, float] = {}  # msg id -> interval us
        self.streams: Dict[int, int] = {}  # stream id -> rate Hz
        self.rng = random.Random(seed)
        self._next_hb = 0
        self._next_tel = 0
        self._stop = threading.Event()
        self._thread = None

    # ---- driving
    def step(self) -> None:
        now = self.clock()
        data = self.t.read(0.0)
        if data:
            for msg in self.mav.parse_buffer(data) or []:
                if msg.get_type() != "BAD_DATA":
                    self.received.append((now, msg))
                    self._handle(msg)
        if self.heartbeat_enabled and now >= self._next_hb:
            self._next_hb = now + self.heartbeat_period_ns
            self.send_heartbeat()
        if self._upload_count is not None and now - self._upload_req_ns > 1_000_000_000:
            # ArduPilot's MissionItemProtocol re-requests the next item after 1 s without it
            self._request_upload_item(len(self.uploaded))
        if self.telemetry_enabled and now >= self._next_tel:
            self._next_tel = now + self.telemetry_period_ns
            self.send_telemetry()

    def start(self, max_s: float = 30.0) -> None:
        def run():
            end = time.monotonic() + max_s
            while not self._stop.is_set() and time.monotonic() < end:
                self.step()
                time.sleep(0.002)

        self._thread = threading.Thread(target=run, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)

    # ---- sending
    def send(self, msg) -> None:
        self.mav.send(msg)

    def send_heartbeat(self) -> None:
        base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (m.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        self.send(m.MAVLink_heartbeat_message(self.vehicle_type, self.autopilot, base, self.custom_mode,
                                              m.MAV_STATE_ACTIVE, 3))

    def send_telemetry(self) -> None:
        g, p = self.gps, self.pos
        self.send(m.MAVLink_gps_raw_int_message(0, g["fix_type"], g["lat"], g["lon"], g["alt"], 100, 100,
                                                g["vel"], g["cog"], g["sats"]))
        self.send(m.MAVLink_global_position_int_message(0, p["lat"], p["lon"], p["alt"], 1000, p["vx"], p["vy"], 0,
                                                        p["hdg"]))
        self.send(m.MAVLink_rc_channels_message(0, 18, *self.rc, 200))
        self.send(m.MAVLink_sys_status_message(0, 0, 0, 0, self.voltage_mv, 0, self.battery_pct, 0, 0, 0, 0, 0, 0))

    def statustext(self, text: str, severity: int = m.MAV_SEVERITY_CRITICAL) -> None:
        self.send(m.MAVLink_statustext_message(severity, text.encode()))

    # ---- queries for tests
    def messages(self, typ: str) -> List[object]:
        return [msg for _, msg in self.received if msg.get_type() == typ]

    def clear(self) -> None:
        self.received.clear()

    # ---- protocol
    def _ack(self, command: int, result: int) -> None:
        self.send(m.MAVLink_command_ack_message(command, result))

    def _handle(self, msg) -> None:
        typ = msg.get_type()
        src = msg.get_srcSystem()
        if typ == "PARAM_REQUEST_READ":
            pid = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
            if pid in self.params:
                self.send(m.MAVLink_param_value_message(pid.encode(), self.params[pid], m.MAV_PARAM_TYPE_INT16, 1, 0))
        elif typ == "COMMAND_LONG":
            result, reason = self.command_results.get(msg.command, (m.MAV_RESULT_ACCEPTED, ""))
            if result is None:
                return
            if result != m.MAV_RESULT_ACCEPTED:
                if reason:
                    self.statustext(reason)
                self._ack(msg.command, result)
                return
            if msg.command == m.MAV_CMD_SET_MESSAGE_INTERVAL:
                self.intervals[int(msg.param1)] = msg.param2
            elif msg.command == m.MAV_CMD_COMPONENT_ARM_DISARM:
                self.armed = msg.param1 == 1.0
            elif msg.command == m.MAV_CMD_DO_SET_MODE:
                if self.autopilot == m.MAV_AUTOPILOT_PX4:
                    self.custom_mode = mh.px4_custom_mode(int(msg.param2), int(msg.param3))
                else:
                    self.custom_mode = int(msg.param2)
            self._ack(msg.command, m.MAV_RESULT_ACCEPTED)
        elif typ == "REQUEST_DATA_STREAM":
            self.streams[msg.req_stream_id] = msg.req_message_rate
        elif typ == "RC_CHANNELS_OVERRIDE":
            if src != int(self.params.get("SYSID_MYGCS", self.params.get("MAV_GCS_SYSID", 255))):
                return  # ArduPilot ignores RC override from anyone but its GCS
            for i in range(18):
                v = getattr(msg, f"chan{i + 1}_raw")
                if i < 8:
                    if v == 0:
                        self.overrides.pop(i + 1, None)
                    elif v != mh.UINT16_MAX:
                        self.overrides[i + 1] = v
                else:
                    if v == mh.UINT16_MAX - 1:
                        self.overrides.pop(i + 1, None)
                    elif v not in (0, mh.UINT16_MAX):
                        self.overrides[i + 1] = v
        elif typ.startswith("MISSION_REQUEST") and not self.mission_enabled:
            pass
        elif typ == "MISSION_REQUEST_LIST":
            self.send(m.MAVLink_mission_count_message(src, 190, len(self.mission), 0))
        elif typ in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            seq = msg.seq
            if self.mission_reorder and self.rng.random() < self.mission_reorder:
                other = self.rng.choice([s for s in (seq - 1, seq + 1) if 0 <= s < len(self.mission)] or [seq])
                self.send(self.mission[other])
            if 0 <= seq < len(self.mission):
                self.send(self.mission[seq])
        elif typ == "MISSION_COUNT":
            self._upload_count = msg.count
            self._upload_src = src
            self.uploaded = []
            if msg.count == 0:
                self._upload_count = None
                self.send(m.MAVLink_mission_ack_message(src, 190, m.MAV_MISSION_ACCEPTED, 0))
            else:
                self._request_upload_item(0)
        elif typ == "MISSION_ITEM_INT" and self._upload_count is not None:
            if msg.seq == len(self.uploaded):
                self.uploaded.append(msg)
            if len(self.uploaded) == self._upload_count:
                self.mission = list(self.uploaded)
                self._upload_count = None
                self.send(m.MAVLink_mission_ack_message(src, 190, m.MAV_MISSION_ACCEPTED, 0))
            else:
                self._request_upload_item(len(self.uploaded))

    def _request_upload_item(self, seq: int) -> None:
        self._upload_req_ns = self.clock()
        self.send(m.MAVLink_mission_request_int_message(self._upload_src, 190, seq, 0))

    def set_mission(self, points: List[Tuple[int, float, float]], home: Tuple[float, float] = (-35.0, 149.0)) -> None:
        """``points`` as (MAV_CMD, lat_deg, lon_deg); a home item is put at seq 0 like ArduPilot."""
        items = [(m.MAV_CMD_NAV_WAYPOINT, home[0], home[1])] + list(points)
        self.mission = [
            m.MAVLink_mission_item_int_message(255, 190, i, m.MAV_FRAME_GLOBAL_RELATIVE_ALT, cmd, 0, 1, 0, 0, 0, 0,
                                               mh.to_deg_e7(lat), mh.to_deg_e7(lon), 5.0 + i, 0)
            for i, (cmd, lat, lon) in enumerate(items)
        ]


class Rig:
    """The link and a FakeAutopilot in lockstep on a fake clock; ``realtime``: both on the monotonic clock, the
    autopilot in its own thread (``ap.start``), the link waiting without stepping it."""

    def __init__(self, link_kw=None, peer_kw=None, channels=None, link_key=None, realtime=False):
        self.clock = FakeClock()
        self.a, self.b = memory_pair()
        clock = time.monotonic_ns if realtime else self.clock
        self.ap = FakeAutopilot(self.b, clock=clock, **(peer_kw or {}))
        cfg = LinkConfig(connection="memory", **(link_kw or {}))
        self.link = VehicleLink(cfg, channels or ChannelConfig(), transport=self.a, clock=clock,
                                on_wait=None if realtime else self._on_wait)

    def _on_wait(self):
        self.clock.advance(0.002)
        self.ap.step()

    def pump(self, seconds: float, dt_s: float = 0.01) -> None:
        """Advance both ends in lockstep for ``seconds`` of fake time."""
        for _ in range(max(1, int(round(seconds / dt_s)))):
            self.clock.advance(dt_s)
            self.ap.step()
            self.link.poll()
            self.link.tick()

    def connect(self):
        self.link.connect(timeout_s=3.0)
        self.pump(0.5)  # first telemetry in, and the autonomy switch held long enough (firmware_bridge/rc.py)
        return self
