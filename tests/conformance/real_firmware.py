"""The real ArduPilot Rover firmware (SITL build, ``--model rover``: its own simple physics) for tests.

``find_ardurover()`` -> the binary from ``$ARDUROVER`` or ``<repo>/../shared/ardupilot/ardurover`` (None:
the tests skip with one line). ``Firmware`` starts it on a free instance number (every port probed),
in a temporary folder (its eeprom.bin and logs stay there), with ArduPilot's rover test defaults and our
``deploy/ardupilot/rover-companion.parm`` after them; connects a ground station (sysid 254) on SERIAL0,
which the firmware waits for; feeds the radio at 50 Hz on UDP; and stops it with SIGKILL after a short
grace (it ignores SIGTERM while waiting). A separate GPLv3 program that we only run.
"""
import os
import signal
import socket
import struct
import subprocess
import tempfile
import threading
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

ROOT = Path(__file__).resolve().parents[2]
PARM = ROOT / "deploy" / "ardupilot" / "rover-companion.parm"
# Where the tests put the vehicle (ArduPilot's own test site, CMAC), heading north.
HOME = (-35.363261, 149.165230, 584.0, 0.0)
FIRST_INSTANCE = 60  # probing starts here (manual runs use lower numbers)
RADIO_HZ = 50.0


def find_ardurover() -> Optional[Path]:
    env = os.environ.get("ARDUROVER")
    cands = [Path(env)] if env else []
    cands.append(ROOT.parent / "shared" / "ardupilot" / "ardurover")
    for c in cands:
        if c.is_file() and os.access(str(c), os.X_OK):
            return c
    return None


def skip_reason() -> str:
    return ("no ArduPilot SITL binary: set ARDUROVER=/path/to/ardurover or put it in ../shared/ardupilot/ "
            "(see ../shared/ardupilot/README.md)")


def _free(kind: int, port: int) -> bool:
    s = socket.socket(socket.AF_INET, kind)
    try:
        s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


def free_instance(start: int = FIRST_INSTANCE, count: int = 40) -> int:
    """The first instance N whose ports (TCP 5760-5763, UDP 5501, 9002/9003, all +10 N) are all free."""
    for n in range(start, start + count):
        tcp = [5760 + 10 * n + k for k in range(4)]
        udp = [5501 + 10 * n, 9002 + 10 * n, 9003 + 10 * n]
        if all(_free(socket.SOCK_STREAM, p) for p in tcp) and all(_free(socket.SOCK_DGRAM, p) for p in udp):
            return n
    raise RuntimeError(f"no free ArduPilot SITL instance in {start}..{start + count - 1}")


class Radio:
    """The RC receiver: 8 channels of PWM to the firmware's UDP radio input, sent at RADIO_HZ."""

    def __init__(self, port: int, channels: Sequence[int]) -> None:
        self.port = port
        self.channels = list(channels)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="radio", daemon=True)
        self._thread.start()

    def set(self, channel: int, pwm: int) -> None:
        self.channels[channel - 1] = int(pwm)

    def _run(self) -> None:
        while not self._stop.is_set():
            self._sock.sendto(struct.pack("<8H", *self.channels), ("127.0.0.1", self.port))
            self._stop.wait(1.0 / RADIO_HZ)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self._sock.close()


class Companion:
    """The companion computer as the autopilot sees it (sysid 255 = SYSID_MYGCS / MAV_GCS_SYSID): a pymavlink
    connection whose one thread sends a 1 Hz HEARTBEAT (``heartbeats``) and, when ``override`` is a tuple of
    8 PWM values, RC_CHANNELS_OVERRIDE at 20 Hz, and drains what comes in."""

    def __init__(self, url: str, target_system: int = 1) -> None:
        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(url, source_system=255, source_component=191, autoreconnect=False,
                                               dialect="ardupilotmega")
        self.target = target_system
        self.heartbeats = True
        self.heartbeat_sent_t = 0.0  # time.monotonic() of the last HEARTBEAT written to the link
        self.override: Optional[Tuple[int, ...]] = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="companion", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from pymavlink import mavutil

        next_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            try:
                if self.heartbeats and now >= next_hb:
                    next_hb = now + 1.0
                    self.conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                                 mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                 mavutil.mavlink.MAV_STATE_ACTIVE)
                    self.heartbeat_sent_t = time.monotonic()
                ov = self.override
                if ov is not None:
                    self.conn.mav.rc_channels_override_send(self.target, 1, *ov)
                while self.conn.recv_match(blocking=False) is not None:
                    pass
            except OSError:
                return
            self._stop.wait(0.05)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        try:
            self.conn.close()
        except OSError:
            pass


class Gcs:
    """Ground-station helpers on ``self.gcs`` (a pymavlink connection, sysid 254)."""

    gcs = None
    statustexts: List[str] = []

    # ---- ground-station helpers (pymavlink on SERIAL0)

    def recv(self, types, timeout_s: float = 5.0, cond=None):
        """The next message of ``types`` (and ``cond(msg)``) within ``timeout_s``, or None."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.gcs.recv_match(type=types, blocking=True, timeout=max(0.01, deadline - time.monotonic()))
            if msg is None:
                continue
            if msg.get_type() == "STATUSTEXT":
                self.statustexts.append(msg.text)
                if "STATUSTEXT" not in (types if isinstance(types, (list, tuple)) else [types]):
                    continue
            if cond is None or cond(msg):
                return msg
        return None

    def command(self, cmd: int, *params: float, timeout_s: float = 3.0) -> Optional[int]:
        p = list(params) + [0.0] * (7 - len(params))
        self.gcs.mav.command_long_send(self.gcs.target_system, self.gcs.target_component, cmd, 0, *p)
        ack = self.recv("COMMAND_ACK", timeout_s, cond=lambda m: m.command == cmd)
        return None if ack is None else int(ack.result)

    def param(self, name: str, timeout_s: float = 3.0) -> Optional[float]:
        for _ in range(3):
            self.gcs.mav.param_request_read_send(self.gcs.target_system, self.gcs.target_component,
                                                 name.encode(), -1)
            msg = self.recv("PARAM_VALUE", timeout_s / 3.0, cond=lambda m: m.param_id == name)
            if msg is not None:
                return float(msg.param_value)
        return None

    def set_param(self, name: str, value: float, timeout_s: float = 3.0) -> Optional[float]:
        from pymavlink import mavutil

        self.gcs.mav.param_set_send(self.gcs.target_system, self.gcs.target_component, name.encode(), float(value),
                                    mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
        msg = self.recv("PARAM_VALUE", timeout_s, cond=lambda m: m.param_id == name)
        return None if msg is None else float(msg.param_value)

    def wait_gps(self, timeout_s: float = 60.0) -> bool:
        """3D fix and the EKF's position (GLOBAL_POSITION_INT away from 0, 0)."""
        ok = self.recv("GPS_RAW_INT", timeout_s, cond=lambda m: m.fix_type >= 3) is not None
        return ok and self.recv("GLOBAL_POSITION_INT", timeout_s, cond=lambda m: m.lat != 0) is not None

    def arm(self, arm: bool = True, timeout_s: float = 30.0) -> bool:
        """MAV_CMD_COMPONENT_ARM_DISARM with param2 = 21196 (skips the pre-arm checks), retried until armed."""
        from pymavlink import mavutil

        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0, 21196.0)
            hb = self.recv("HEARTBEAT", 2.0, cond=lambda m: m.type == mavutil.mavlink.MAV_TYPE_GROUND_ROVER)
            if hb is not None and bool(hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED) == arm:
                return True
        return False

    def mode(self, timeout_s: float = 3.0) -> Optional[int]:
        from pymavlink import mavutil

        hb = self.recv("HEARTBEAT", timeout_s, cond=lambda m: m.type == mavutil.mavlink.MAV_TYPE_GROUND_ROVER)
        return None if hb is None else int(hb.custom_mode)

    def upload_mission(self, items: Sequence[Tuple[int, float, float]], timeout_s: float = 10.0) -> int:
        """``items`` = (MAV_CMD, lat, lon) with home first; MISSION_ITEM_INT protocol. -> MAV_MISSION_RESULT."""
        from pymavlink import mavutil

        m = mavutil.mavlink
        g = self.gcs
        g.mav.mission_count_send(g.target_system, g.target_component, len(items), 0)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.recv(["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], deadline - time.monotonic())
            if msg is None:
                break
            if msg.get_type() == "MISSION_ACK":
                return int(msg.type)
            cmd, lat, lon = items[msg.seq]
            frame = m.MAV_FRAME_GLOBAL if msg.seq == 0 else m.MAV_FRAME_GLOBAL_RELATIVE_ALT
            g.mav.mission_item_int_send(g.target_system, g.target_component, msg.seq, frame, cmd, 0, 1, 0, 0, 0, 0,
                                        int(round(lat * 1e7)), int(round(lon * 1e7)), 0.0, 0)
        return -1

    def download_mission(self, timeout_s: float = 10.0) -> List[Tuple[int, int, float, float]]:
        """(seq, MAV_CMD, lat, lon) of every item, home (seq 0) included."""
        g = self.gcs
        g.mav.mission_request_list_send(g.target_system, g.target_component, 0)
        cnt = self.recv("MISSION_COUNT", timeout_s)
        out = []
        for seq in range(cnt.count if cnt is not None else 0):
            g.mav.mission_request_int_send(g.target_system, g.target_component, seq, 0)
            it = self.recv("MISSION_ITEM_INT", timeout_s, cond=lambda m, s=seq: m.seq == s)
            if it is None:
                break
            out.append((it.seq, it.command, it.x / 1e7, it.y / 1e7))
        g.mav.mission_ack_send(g.target_system, g.target_component, 0, 0)
        return out



class Firmware(Gcs):
    """One ardurover process; ``gcs`` is a pymavlink connection on SERIAL0 (sysid 254), ``companion`` (when
    ``open_companion()`` was called) one on SERIAL1 as sysid 255."""

    name = "ardurover"

    def __init__(self, binary: Path, extra_defaults: Sequence[Path] = (), home=HOME, speedup: float = 1.0,
                 parm: Path = PARM) -> None:
        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink import mavutil

        self.instance = free_instance()
        self.dir = Path(tempfile.mkdtemp(prefix="ardurover-"))
        defaults = [binary.parent / "rover-sitl-defaults.parm", parm] + list(extra_defaults)
        defaults = [str(d) for d in defaults if Path(d).is_file()]
        self.log_path = self.dir / "ardurover.log"
        self._log = open(self.log_path, "wb")
        cmd = [str(binary), "--model", "rover", "--speedup", str(speedup), "--defaults", ",".join(defaults),
               "-I", str(self.instance), "--home", ",".join(str(x) for x in home)]
        self.proc = subprocess.Popen(cmd, cwd=str(self.dir), stdout=self._log, stderr=subprocess.STDOUT,
                                     start_new_session=True)
        base = 10 * self.instance
        self.serial0 = 5760 + base
        self.serial2 = 5763 + base
        self.radio = Radio(5501 + base, [1500, 1500, 1500, 1500, 1500, 1500, 1100, 1100])
        self.gcs = None
        deadline = time.monotonic() + 20.0
        while True:
            try:
                self.gcs = mavutil.mavlink_connection(f"tcp:127.0.0.1:{self.serial0}", source_system=254,
                                                      source_component=190, autoreconnect=False,
                                                      dialect="ardupilotmega")
                break
            except OSError:
                if time.monotonic() > deadline or self.proc.poll() is not None:
                    self.close()
                    raise RuntimeError(f"ardurover did not open TCP {self.serial0}: see {self.log_path}") from None
                time.sleep(0.2)
        if self.gcs.wait_heartbeat(timeout=30) is None:
            self.close()
            raise RuntimeError(f"no heartbeat from ardurover: see {self.log_path}")
        self.statustexts: List[str] = []

    @property
    def link_url(self) -> str:
        """Where drive's VehicleLink connects: SERIAL2 (TELEM2 on the truck)."""
        return f"tcp:127.0.0.1:{self.serial2}"

    def open_companion(self) -> Companion:
        self.companion = Companion(f"tcp:127.0.0.1:{self.serial0 + 2}", self.gcs.target_system)
        return self.companion

    def set_rc(self, channel: int, pwm: int) -> None:
        self.radio.set(channel, pwm)

    def close(self) -> None:
        if getattr(self, "companion", None) is not None:
            self.companion.close()
        if getattr(self, "radio", None) is not None:
            self.radio.close()
        if getattr(self, "gcs", None) is not None:
            try:
                self.gcs.close()
            except OSError:
                pass
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
                self.proc.wait(1.0)
            except (subprocess.TimeoutExpired, ProcessLookupError):
                try:
                    os.killpg(self.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                self.proc.wait(5.0)
        self._log.close()

    def __enter__(self) -> "Firmware":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _free_tcp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class SimEndpoint(Gcs):
    """Our simulated autopilot (sitl.autopilot.SimAutopilot, loading rover-companion.parm) served like the
    firmware: real-time steps in a thread, a ground station (254) and a companion (255) on two TCP links,
    the radio set directly."""

    name = "SimAutopilot"

    def __init__(self, home=HOME) -> None:
        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink import mavutil

        from firmware_bridge.transport import open_transport
        from sitl.autopilot import SimAutopilot
        from sitl.vehicle import BicycleModel

        self.ap = SimAutopilot(BicycleModel(), home[0], home[1], params_file=str(PARM), home_alt_m=home[2])
        for ch, pwm in enumerate([1500, 1500, 1500, 1500, 1500, 1500, 1100, 1100], 1):
            self.ap.rc.set(ch, pwm)
        self.ports = [_free_tcp_port(), _free_tcp_port(), _free_tcp_port()]  # GCS, companion, drive's link
        self.transports = [open_transport("tcpin:127.0.0.1:%d" % p) for p in self.ports]
        for t in self.transports:
            self.ap.add_link(t)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="simautopilot", daemon=True)
        self._thread.start()
        self.gcs = mavutil.mavlink_connection("tcp:127.0.0.1:%d" % self.ports[0], source_system=254,
                                              source_component=190, autoreconnect=False, dialect="ardupilotmega")
        self.gcs.wait_heartbeat(timeout=10)
        self.statustexts = []
        self.companion = None

    def _run(self) -> None:
        prev = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            with self._lock:
                self.ap.step(min(0.05, now - prev) or 0.001)
            prev = now
            self._stop.wait(0.01)

    @property
    def link_url(self) -> str:
        """Where drive's VehicleLink connects (the firmware: SERIAL2 = TELEM2)."""
        return "tcp:127.0.0.1:%d" % self.ports[2]

    def open_companion(self) -> Companion:
        self.companion = Companion("tcp:127.0.0.1:%d" % self.ports[1], self.gcs.target_system)
        return self.companion

    def set_rc(self, channel: int, pwm: int) -> None:
        with self._lock:
            self.ap.rc.set(channel, pwm)

    def close(self) -> None:
        if self.companion is not None:
            self.companion.close()
        try:
            self.gcs.close()
        except OSError:
            pass
        self._stop.set()
        self._thread.join(2.0)
        for t in self.transports:
            t.close()


def mode_numbers() -> Dict[str, int]:
    """ArduPilot Rover's mode numbers as pymavlink knows them."""
    from pymavlink import mavutil

    return {v: k for k, v in mavutil.mode_mapping_bynumber(mavutil.mavlink.MAV_TYPE_GROUND_ROVER).items()}
