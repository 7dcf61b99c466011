"""A fault-injecting ArduPilot-Rover-like MAVLink endpoint over real UDP, and a flaky MJPEG camera server.

Its own code (neither ``sitl`` nor the bridge tests' peer), so the fault matrix does not test the stack
against a copy of itself. The endpoint speaks what ``drive`` relies on, the way ArduPilot Rover does:
1 Hz HEARTBEAT, 10 Hz GLOBAL_POSITION_INT / GPS_RAW_INT / VFR_HUD / RC_CHANNELS, 1 Hz SYS_STATUS,
SYSID_MYGCS on PARAM_REQUEST_READ, COMMAND_ACK (accepted) for every COMMAND_LONG, the mission download
protocol, and RC_CHANNELS_OVERRIDE accepted only from system 255. Every override that arrives is
recorded with its arrival time (``time.monotonic()``), so a test measures what the autopilot received.

Faults: ``drop_out``/``drop_in`` (per-frame loss each way), ``silent`` (nothing out), ``hb_enabled``
(heartbeats alone), ``restart()`` (silence, then a fresh socket on a new port with new state),
``raw()`` (any bytes from the autopilot's own address), ``forge()`` (a valid frame as the autopilot),
and plain state: ``armed``, ``mode``, ``rc``, ``lat``/``lon``/``vx``.
Python 3.8 compatible: it also runs in the vehicle venv.
"""
import random
import socket
import threading
import time
from typing import Dict, List, Optional, Tuple

from pymavlink.dialects.v20 import ardupilotmega as mav

MANUAL, HOLD = 0, 4  # ArduPilot Rover custom modes
GCS_SYSID = 255


class Override:
    __slots__ = ("t", "steer", "throttle")

    def __init__(self, t: float, steer: int, throttle: int) -> None:
        self.t, self.steer, self.throttle = t, steer, throttle

    @property
    def released(self) -> bool:
        return self.throttle == 0 and self.steer == 0

    @property
    def engaged(self) -> bool:
        return self.throttle not in (0, 65535) and self.steer not in (0, 65535)


class _Sink:
    def __init__(self, ep: "FaultEndpoint") -> None:
        self._ep = ep

    def write(self, data: bytes) -> None:
        self._ep._out(bytes(data))


class FaultEndpoint:
    def __init__(self, drive_port: int, seed: int = 0, mission: Optional[List[Tuple[float, float]]] = None) -> None:
        self.drive_addr = ("127.0.0.1", drive_port)
        self.rng = random.Random(seed)
        self.drop_out = 0.0
        self.drop_in = 0.0
        self.silent = False
        self.hb_enabled = True
        self.armed = True
        self.mode = MANUAL
        self.rc = [1500] * 16
        self.rc[6] = 1900  # ch7: autonomy switch on
        self.lat, self.lon = 47.3977, 8.5456
        self.vx = 100  # cm/s north: rolling slowly
        self.hdg_cdeg = 0  # heading north (GLOBAL_POSITION_INT.hdg)
        # What the companion reads at connect, at ArduPilot Rover's defaults.
        self.params = {"SYSID_MYGCS": GCS_SYSID, "RC7_MIN": 1100, "RC7_MAX": 1900, "RC1_REVERSED": 0,
                       "RC3_REVERSED": 0}
        self.mission = list(mission or [])  # (lat, lon) waypoints; seq 0 = home
        self.overrides: List[Override] = []
        self.heartbeats_sent: List[Tuple[float, bool, int]] = []  # (t, armed, mode) as sent (before loss)
        self.frames_out = 0
        self.delivered: Dict[str, float] = {}  # message type -> time.monotonic() it last left (after loss)
        self._sending = ""
        self.receive_passes = 0  # reads of the socket to empty: two more after X, and what X sent is in
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._open_socket()
        self._thread = threading.Thread(target=self._run, name="fault-endpoint", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ plumbing
    def _open_socket(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.codec = mav.MAVLink(_Sink(self), srcSystem=1, srcComponent=1)
        self.codec.robust_parsing = True
        self._next_hb = 0.0
        self._next_tel = 0.0
        self._next_sys = 0.0

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def _out(self, data: bytes) -> None:
        if self.silent or (self.drop_out and self.rng.random() < self.drop_out):
            return
        try:
            self.sock.sendto(data, self.drive_addr)
            self.frames_out += 1
            if self._sending:
                self.delivered[self._sending] = time.monotonic()
        except OSError:
            pass

    def send(self, msg) -> None:
        with self._lock:
            self._sending = msg.get_type()
            try:
                self.codec.send(msg)
            finally:
                self._sending = ""

    def raw(self, data: bytes) -> None:
        """Bytes from the autopilot's own address (garbage, truncated frames): loss does not apply."""
        try:
            self.sock.sendto(data, self.drive_addr)
        except OSError:
            pass

    def forge(self, msg) -> bytes:
        """A valid frame (good CRC, the autopilot's system id) with whatever values ``msg`` holds."""
        with self._lock:
            buf = msg.pack(self.codec)
            self.codec.seq = (self.codec.seq + 1) % 256
        self.raw(buf)
        return buf

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()

    def restart(self, gap_s: float, armed: bool = True, mission: Optional[List[Tuple[float, float]]] = None) -> float:
        """Reboot: silent for ``gap_s``, then a new socket (new port, as a restarted SITL gets) and fresh state.
        Returns the monotonic time the new autopilot starts talking."""
        self.silent = True
        time.sleep(gap_s)
        with self._lock:
            self.sock.close()
            self._open_socket()
            self.armed = armed
            if mission is not None:
                self.mission = list(mission)
        self.silent = False
        return time.monotonic()

    # ------------------------------------------------------------------ the autopilot
    def heartbeat(self) -> None:
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        self.heartbeats_sent.append((time.monotonic(), self.armed, self.mode))
        self.send(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GROUND_ROVER, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, base,
                                                self.mode, mav.MAV_STATE_ACTIVE, 3))

    def _telemetry(self) -> None:
        lat, lon = int(self.lat * 1e7), int(self.lon * 1e7)
        self.send(mav.MAVLink_global_position_int_message(0, lat, lon, 400000, 1000, self.vx, 0, 0, self.hdg_cdeg))
        self.send(mav.MAVLink_gps_raw_int_message(0, 3, lat, lon, 400000, 100, 100, abs(self.vx), 0, 12))
        self.send(mav.MAVLink_vfr_hud_message(abs(self.vx) / 100.0, abs(self.vx) / 100.0, 0, 20, 400.0, 0.0))
        self.send(mav.MAVLink_rc_channels_message(0, 16, *(list(self.rc) + [65535, 65535]), 200))

    def _run(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic()
            if self.hb_enabled and now >= self._next_hb:
                self._next_hb = now + 1.0
                self.heartbeat()
            if now >= self._next_tel:
                self._next_tel = now + 0.1
                self._telemetry()
            if now >= self._next_sys:
                self._next_sys = now + 1.0
                self.send(mav.MAVLink_sys_status_message(0, 0, 0, 0, 16000, 0, 80, 0, 0, 0, 0, 0, 0))
            self._receive()
            self.receive_passes += 1
            time.sleep(0.002)

    def _receive(self) -> None:
        while True:
            try:
                data, _ = self.sock.recvfrom(65535)
            except (BlockingIOError, OSError):
                return
            if self.drop_in and self.rng.random() < self.drop_in:
                continue
            with self._lock:
                msgs = self.codec.parse_buffer(data) or []
            t = time.monotonic()
            for msg in msgs:
                self._handle(msg, t)

    def _handle(self, msg, t: float) -> None:
        typ = msg.get_type()
        src = msg.get_srcSystem()
        if typ == "RC_CHANNELS_OVERRIDE" and src == GCS_SYSID:
            self.overrides.append(Override(t, msg.chan1_raw, msg.chan3_raw))
        elif typ == "PARAM_REQUEST_READ":
            pid = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
            pid = pid.rstrip("\x00")
            if pid in self.params:
                self.send(mav.MAVLink_param_value_message(pid.encode(), float(self.params[pid]),
                                                          mav.MAV_PARAM_TYPE_INT16, len(self.params), 0))
        elif typ == "COMMAND_LONG":
            self.send(mav.MAVLink_command_ack_message(msg.command, mav.MAV_RESULT_ACCEPTED))
        elif typ == "MISSION_REQUEST_LIST":
            self.send(mav.MAVLink_mission_count_message(src, msg.get_srcComponent(), len(self.mission), 0))
        elif typ in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and 0 <= msg.seq < len(self.mission):
            lat, lon = self.mission[msg.seq]
            self.send(mav.MAVLink_mission_item_int_message(
                src, msg.get_srcComponent(), msg.seq, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_CMD_NAV_WAYPOINT,
                0, 1, 0, 0, 0, 0, int(lat * 1e7), int(lon * 1e7), 0.0, 0))

    # ------------------------------------------------------------------ what arrived
    def since(self, t0: float) -> List[Override]:
        return [o for o in list(self.overrides) if o.t >= t0]

    def first(self, t0: float, pred) -> Optional[float]:
        """Seconds from ``t0`` to the first override after it for which ``pred`` holds, or None."""
        for o in self.since(t0):
            if pred(o):
                return o.t - t0
        return None

    def first_heartbeat(self, t0: float, pred) -> Optional[float]:
        for t, armed, mode in list(self.heartbeats_sent):
            if t >= t0 and pred(armed, mode):
                return t
        return None


class FlakyMjpeg:
    """An MJPEG camera server (multipart/x-mixed-replace, 20 Hz) that can ``stall`` (connection open, no
    more parts), ``close`` (drop the connection, refuse new ones) or answer ``garbage`` (bytes that are
    not HTTP: ``http.client.BadStatusLine`` in the client) until ``mode`` is "ok" again."""

    def __init__(self, rate_hz: float = 20.0, shape=(120, 160, 3), level: int = 128) -> None:
        import cv2
        import numpy as np

        ok, jpg = cv2.imencode(".jpg", np.full(shape, level, np.uint8))
        self._part = (b"--f\r\nContent-Type: image/jpeg\r\nContent-Length: %d\r\n\r\n" % len(jpg)) + jpg.tobytes() + b"\r\n"
        self.period_s = 1.0 / rate_hz
        self.mode = "ok"
        self.connections = 0
        self._stop = threading.Event()
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(16)
        self.sock.settimeout(0.1)
        self.url = "http://127.0.0.1:%d/stream.mjpg" % self.sock.getsockname()[1]
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except (socket.timeout, OSError):
                continue
            self.connections += 1
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def _serve(self, conn: socket.socket) -> None:
        try:
            conn.settimeout(2.0)
            conn.recv(4096)
            if self.mode == "close":
                return
            if self.mode == "garbage":
                conn.sendall(b"\x00\xffGARBAGE not http at all\r\n\r\n")
                return
            conn.sendall(b"HTTP/1.0 200 OK\r\nContent-Type: multipart/x-mixed-replace; boundary=f\r\n\r\n")
            while not self._stop.is_set():
                if self.mode in ("close", "garbage"):
                    return  # the stream restarts: this connection dies
                if self.mode == "ok":
                    conn.sendall(self._part)
                time.sleep(self.period_s)
        except OSError:
            pass
        finally:
            conn.close()

    def close(self) -> None:
        self._stop.set()
        self.sock.close()
