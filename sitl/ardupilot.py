"""The real ArduPilot Rover firmware (a SITL build) as the simulator's autopilot; our world is its physics.

``ardurover --model JSON:127.0.0.1`` takes the vehicle's state from an external physics program over
UDP and sends its servo outputs back (ArduPilot's ``SITL-JSON-backend.md``). This module is that physics
program: the truck (``sitl.vehicle.BicycleModel``) in our town, with our camera renderer looking out of
it, driven by the firmware's SERVO1 (steering) and SERVO3 (throttle) outputs. The firmware is a separate
GPLv3 program that we start and talk to over sockets only; none of its code is part of this project.

Per instance ``N`` (``-I N``) the firmware uses (every port + 10 N):
  TCP 5760 SERIAL0 (it waits for a client here before it runs), 5762 SERIAL1, 5763 SERIAL2 (TELEM2, the
  companion's port on the truck); UDP 5501 its RC input (8 or 16 uint16 PWM per datagram, >= 20 Hz or it
  declares the radio lost); UDP 9002 the physics program (we bind it; the firmware sends there and we
  answer to the sender).

Lockstep: the firmware sends a servo packet ``<HHI16H`` (magic 18458, frame rate, frame count, 16 PWM)
and waits for the state, a compact JSON object between newlines. Each new frame count advances our
physics by 1/frame rate; a repeated frame count (the firmware re-sends when it heard nothing) gets the
last state again. So simulated time moves only as fast as we answer: ``Firmware.advance(dt)`` is the one
simulated clock for the firmware, the truck, the camera and, in ``sitl bench``, the drive loop.

Frames: our world is ENU (x east, y north, yaw counter-clockwise from east); the firmware wants NED
from home and body FRD: north = y, east = x, heading = 90 deg - yaw, gyro z = -yaw rate, and the
accelerometer feels gravity (``[0, 0, -9.80665]`` at rest). Home is the truck's start; positions are
ArduPilot's own flat-earth offsets from home (``Location::offset``), so the latitude and longitude the
firmware reports are those of our town frame.

  sitl run --ardupilot BIN ...        (or ARDUROVER=BIN) the real firmware behind sitl's links
  drive --sim --ardupilot BIN         the bundled model, the real firmware in the loop
  sitl bench --ardupilot BIN ...      the closed-loop benchmark, in lockstep with the firmware
"""
import atexit
import json
import logging
import math
import os
import shutil
import signal
import socket
import struct
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

from firmware_bridge.config import ServoChannel
from firmware_bridge.errors import UserError
from firmware_bridge.parm import load_parm
from firmware_bridge.pwm import pwm_to_value
from sitl.vehicle import BicycleModel

log = logging.getLogger(__name__)

SERVO_MAGIC = 18458  # 16 channels (29569 would be 32: SERVO_32_ENABLE, not used here)
SERVO_PACKET = struct.Struct("<HHI16H")
GRAVITY_MPS2 = 9.80665
# ArduPilot's Location: degrees of latitude to metres (LATLON_TO_M, 1e7 * 0.011131884502145034 m).
LATLON_TO_M = 111318.84502145034

# Base ports of instance 0; instance N adds 10 N to each.
SERIAL0_TCP, SERIAL1_TCP, SERIAL2_TCP = 5760, 5762, 5763
RC_UDP, PHYSICS_UDP = 5501, 9002
MAX_INSTANCE = 60  # 5760 + 600: stays below the next well-known ranges

# The radio: the firmware declares it lost after 0.5 s without a datagram; 50 Hz of simulated time.
RC_PERIOD_S = 0.02
# Physics rate asked of the firmware (SIM_RATE_HZ; ArduPilot's rover default is 1200 Hz). Each frame is
# one UDP round trip between two processes, and on a loaded machine each costs a scheduler wake-up:
# 200 Hz keeps 4 frames per 50 Hz firmware loop (SITL wants SIM_RATE_HZ above the loop rate) at a sixth
# of the default's round trips (20 s simulated: 4.1 s wall at 200 Hz, 7.2 s at 400 Hz, 14.1 s at 1200 Hz,
# measured on the shared 2-core machine).
PHYSICS_RATE_HZ = 200
# Wall seconds: the firmware answers a physics frame within milliseconds once it runs; its start (EEPROM,
# parameter defaults, sockets) takes well under a second on this machine.
START_TIMEOUT_S = 20.0
FRAME_TIMEOUT_S = 10.0
# It ignores SIGTERM while it waits for physics: SIGKILL after this grace.
KILL_GRACE_S = 0.5

_REPO = Path(__file__).resolve().parent.parent


# --------------------------------------------------------------------------- the binary and its ports

def find_binary(explicit: Optional[str] = None) -> Optional[Path]:
    """``explicit``, else ``$ARDUROVER``, else ``<repo>/../shared/ardupilot/ardurover``; None if absent."""
    for cand in (explicit, os.environ.get("ARDUROVER"), str(_REPO.parent / "shared" / "ardupilot" / "ardurover")):
        if cand:
            p = Path(cand).expanduser()
            if p.is_file() and os.access(str(p), os.X_OK):
                return p.resolve()
            if cand is explicit or cand == os.environ.get("ARDUROVER"):
                raise UserError("%s: no executable ardurover there: give the SITL build's path "
                                "(e.g. ../shared/ardupilot/ardurover)" % p)
    return None


def sitl_defaults_for(binary: Path) -> Optional[Path]:
    """ArduPilot's own rover defaults (autotest's rover.parm) next to the binary, when they are there."""
    p = binary.parent / "rover-sitl-defaults.parm"
    return p if p.is_file() else None


def instance_ports(n: int) -> Dict[str, int]:
    off = 10 * n
    return {"serial0": SERIAL0_TCP + off, "serial1": SERIAL1_TCP + off, "serial2": SERIAL2_TCP + off,
            "rc": RC_UDP + off, "physics": PHYSICS_UDP + off}


def _port_free(port: int, kind: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        if kind == socket.SOCK_STREAM:
            # As the firmware binds (SO_REUSEADDR): a closed connection's TIME_WAIT does not block it, a
            # listener or a live connection's port does.
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("0.0.0.0", port))  # the firmware binds its TCP ports on all addresses
        except OSError:
            return False
    return True


def instance_free(n: int) -> bool:
    p = instance_ports(n)
    tcp = [p["serial0"], p["serial0"] + 1, p["serial1"], p["serial2"], p["serial2"] + 1]
    return all(_port_free(x, socket.SOCK_STREAM) for x in tcp) and \
        all(_port_free(x, socket.SOCK_DGRAM) for x in (p["rc"], p["physics"], p["physics"] + 1))


def find_free_instance(first: Optional[int] = None, last: int = MAX_INSTANCE) -> int:
    """The lowest instance in [first, last] whose ports are all free (another run may hold the others);
    ``first`` defaults to ``$ARDUROVER_FIRST_INSTANCE`` or 0 (to keep clear of someone's fixed -I N runs)."""
    if first is None:
        try:
            first = max(0, int(os.environ.get("ARDUROVER_FIRST_INSTANCE", "0")))
        except ValueError:
            raise UserError("ARDUROVER_FIRST_INSTANCE=%r: give a whole number (the lowest -I N to use)"
                            % os.environ.get("ARDUROVER_FIRST_INSTANCE")) from None
    for n in range(first, last + 1):
        if instance_free(n):
            return n
    raise UserError("no free ardurover instance in -I %d..%d (ports 5760+10N.. all taken): stop other SITL runs"
                    % (first, last))


# --------------------------------------------------------------------------- the JSON physics codec

@dataclass(frozen=True)
class ServoFrame:
    frame_rate: int
    frame_count: int
    pwm: Tuple[int, ...]  # 16 values, microseconds (0 = output off)


def decode_servos(data: bytes) -> Optional[ServoFrame]:
    """The firmware's servo packet, or None for anything else (wrong size or magic)."""
    if len(data) != SERVO_PACKET.size:
        return None
    v = SERVO_PACKET.unpack(data)
    if v[0] != SERVO_MAGIC:
        return None
    return ServoFrame(frame_rate=v[1], frame_count=v[2], pwm=tuple(v[3:]))


def encode_servos(frame: ServoFrame) -> bytes:
    """The inverse of :func:`decode_servos` (what the firmware sends; for tests and tools)."""
    pwm = list(frame.pwm)[:16] + [0] * (16 - len(frame.pwm))
    return SERVO_PACKET.pack(SERVO_MAGIC, frame.frame_rate, frame.frame_count, *pwm)


def encode_state(timestamp_s: float, gyro: Sequence[float], accel_body: Sequence[float],
                 position_ned: Sequence[float], velocity_ned: Sequence[float], attitude: Sequence[float]) -> bytes:
    """One physics frame for the firmware: compact JSON between newlines (with spaces, or without the
    newlines, the firmware silently ignores it and re-sends its servos)."""
    def r(v: Sequence[float]) -> List[float]:
        return [round(float(x), 6) for x in v]

    body = {"timestamp": round(float(timestamp_s), 6), "imu": {"gyro": r(gyro), "accel_body": r(accel_body)},
            "position": r(position_ned), "velocity": r(velocity_ned), "attitude": r(attitude)}
    return b"\n" + json.dumps(body, separators=(",", ":")).encode("ascii") + b"\n"


def decode_state(data: bytes) -> Dict:
    """Parse what :func:`encode_state` wrote (for tests and tools)."""
    return json.loads(data.decode("ascii").strip())


class GeoOffset:
    """Our town frame (ENU metres from the town's origin, WGS-84) to ArduPilot's NED offset from its home,
    so that the position the firmware derives (home + offset on its spherical earth) is ours."""

    def __init__(self, town_frame, home_lat_deg: float, home_lon_deg: float) -> None:
        self.frame = town_frame
        self.lat0, self.lon0 = home_lat_deg, home_lon_deg

    def ned(self, x_m: float, y_m: float) -> Tuple[float, float]:
        lat, lon = self.frame.to_geodetic(x_m, y_m)[:2]
        dlat = lat - self.lat0
        north = dlat * LATLON_TO_M
        east = (lon - self.lon0) * LATLON_TO_M * math.cos(math.radians(self.lat0 + 0.5 * dlat))
        return north, east


def vehicle_state_frame(st, offset: GeoOffset, t_s: float) -> bytes:
    """The JSON frame for a ``sitl.vehicle.VehicleState`` (flat ground: no roll, pitch or climb)."""
    north, east = offset.ned(st.x_m, st.y_m)
    heading = math.pi / 2.0 - st.yaw_rad  # NED yaw: 0 north, clockwise
    heading = math.atan2(math.sin(heading), math.cos(heading))
    v = st.speed_mps
    r_ned = -st.yaw_rate_rad_s  # body z points down: a left (CCW) turn is a negative yaw rate
    return encode_state(t_s, (0.0, 0.0, r_ned), (st.accel_mps2, v * r_ned, -GRAVITY_MPS2),
                        (north, east, 0.0), (v * math.cos(heading), v * math.sin(heading), 0.0),
                        (0.0, 0.0, heading))


# --------------------------------------------------------------------------- servo outputs -> actuators

@dataclass(frozen=True)
class ServoMap:
    """Which outputs drive the truck, and their calibration, from the parameter files the firmware loads:
    SERVOn_FUNCTION 26 (GroundSteering) and 70 (Throttle), SERVOn_MIN/TRIM/MAX/REVERSED."""

    steer: ServoChannel
    throttle: ServoChannel

    @classmethod
    def from_params(cls, params: Dict[str, float]) -> "ServoMap":
        def find(function: int, default: int) -> int:
            for ch in range(1, 17):
                if int(params.get("SERVO%d_FUNCTION" % ch, 0)) == function:
                    return ch
            return default

        def cal(ch: int) -> ServoChannel:
            g = lambda k, d: int(params.get("SERVO%d_%s" % (ch, k), d))  # noqa: E731 - ArduPilot's defaults
            return ServoChannel(channel=ch, pwm_min=g("MIN", 1100), pwm_trim=g("TRIM", 1500),
                                pwm_max=g("MAX", 1900), reversed=bool(g("REVERSED", 0)))

        return cls(steer=cal(find(26, 1)), throttle=cal(find(70, 3)))

    def actuators(self, pwm: Sequence[int]) -> Tuple[float, float]:
        """(steer_cmd, throttle_cmd) in [-1, 1] (+ = right, + = forward); an output that is off (0) is neutral."""
        def value(ch: ServoChannel) -> float:
            p = pwm[ch.channel - 1] if 0 < ch.channel <= len(pwm) else 0
            return 0.0 if p <= 0 else pwm_to_value(p, ch)

        return value(self.steer), value(self.throttle)


def merged_params(files: Sequence[Path]) -> Dict[str, float]:
    out: Dict[str, float] = {}
    for f in files:
        out.update(load_parm(f))
    return out


# --------------------------------------------------------------------------- the firmware and its physics

_LIVE: List["Firmware"] = []


def _die_with_parent() -> None:
    """In the child before exec: SIGKILL it when we die, however we die (SIGTERM and SIGKILL of the caller
    skip atexit, and the firmware is in its own session so that a Ctrl-C does not reach it first)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux/glibc: atexit and stop() still apply
        pass


@atexit.register
def _kill_all() -> None:  # a crash of the caller must not leave a firmware holding the ports
    for fw in list(_LIVE):
        fw.stop()


class Firmware:
    """One ``ardurover`` process with us as its JSON physics: a context manager (``stop()`` always kills it).

    ``vehicle`` is the truck it drives; ``rc`` the simulated transmitter's 16 channels (sent to its RC
    input every ``RC_PERIOD_S`` of simulated time); ``advance(dt)`` runs the firmware and the truck for
    ``dt`` simulated seconds.
    """

    def __init__(self, binary: Path, vehicle: BicycleModel, town_frame, home: Tuple[float, float, float, float],
                 parm_files: Sequence[Path], instance: Optional[int] = None, rate_hz: int = PHYSICS_RATE_HZ,
                 extra_params: Optional[Dict[str, float]] = None, log_path: Optional[Path] = None,
                 speedup: float = 1.0) -> None:
        self.binary = Path(binary)
        self.vehicle = vehicle
        self.home = home
        self.parm_files = [Path(p) for p in parm_files]
        for p in self.parm_files:
            if not p.is_file():
                raise UserError("%s: no such parameter file: give an existing .parm" % p)
        self.servo_map = ServoMap.from_params(merged_params(self.parm_files))
        self.offset = GeoOffset(town_frame, home[0], home[1])
        # The radio's 16 channels: sticks centred, throttle at neutral (above FS_THR_VALUE), switches low.
        self.rc_values: List[int] = [1500] * 16
        self.extra = dict(extra_params or {})
        self.extra.setdefault("SIM_RATE_HZ", rate_hz)
        self.instance = instance
        self.speedup = speedup
        self.log_path = log_path
        self.proc: Optional[subprocess.Popen] = None
        self.ports: Dict[str, int] = {}
        self._workdir: Optional[str] = None
        self._phys: Optional[socket.socket] = None
        self._serial0: Optional[socket.socket] = None
        self._peer = None
        self._log = None
        self.sim_s = 0.0  # physics time the firmware has been given
        self.frames = 0
        self.repeats = 0
        self.frame_rate = 0
        self.pwm: Tuple[int, ...] = (0,) * 16
        self._last_count = -1
        self._last_state = b""
        self._next_rc_s = 0.0
        self._rc_sock: Optional[socket.socket] = None

    # ---------------------------------------------------------------- life cycle

    def __enter__(self) -> "Firmware":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self) -> None:
        """Start the firmware, connect SERIAL0 and answer its first physics frame."""
        for attempt in range(3):
            n = self.instance if self.instance is not None else find_free_instance()
            self.ports = instance_ports(n)
            phys = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                phys.bind(("127.0.0.1", self.ports["physics"]))
            except OSError as exc:
                phys.close()
                if self.instance is not None or attempt == 2:
                    raise UserError("ardurover -I %d: physics port UDP %d is taken (%s): pick another instance"
                                    % (n, self.ports["physics"], exc)) from None
                continue  # another run took it between the probe and the bind
            self._phys = phys
            self.instance_used = n
            break
        self._workdir = tempfile.mkdtemp(prefix="ardurover-")
        extra = Path(self._workdir) / "sitl-physics.parm"
        extra.write_text("".join("%s,%s\n" % kv for kv in sorted(self.extra.items())))
        defaults = ",".join(str(p.resolve()) for p in self.parm_files + [extra])
        lat, lon, alt, hdg = self.home
        cmd = [str(self.binary), "--model", "JSON:127.0.0.1", "--speedup", str(self.speedup), "--defaults", defaults,
               "--home", "%.8f,%.8f,%.2f,%.1f" % (lat, lon, alt, hdg), "-I", str(self.instance_used)]
        self._log = open(self.log_path, "w", encoding="utf-8") if self.log_path else open(
            os.path.join(self._workdir, "ardurover.log"), "w", encoding="utf-8")
        log.info("starting %s", " ".join(cmd))
        self.proc = subprocess.Popen(cmd, cwd=self._workdir, stdin=subprocess.DEVNULL, stdout=self._log,
                                     stderr=subprocess.STDOUT, start_new_session=True, preexec_fn=_die_with_parent)
        _LIVE.append(self)
        self._rc_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._connect_serial0()
            self._phys.settimeout(START_TIMEOUT_S)
            self._frame(START_TIMEOUT_S)
        except BaseException:
            self.stop()
            raise

    def _connect_serial0(self) -> None:
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            if self.proc.poll() is not None:
                raise UserError("ardurover exited with %s at start (%s): see its log"
                                % (self.proc.returncode, self.log_tail() or "no output"))
            try:
                s = socket.create_connection(("127.0.0.1", self.ports["serial0"]), timeout=1.0)
                s.setblocking(False)
                self._serial0 = s
                return
            except OSError:
                if time.monotonic() > deadline:
                    raise UserError("ardurover did not open SERIAL0 (TCP %d) within %.0f s: see its log"
                                    % (self.ports["serial0"], START_TIMEOUT_S)) from None
                time.sleep(0.05)

    def log_tail(self) -> str:
        try:
            if self._log is not None:
                self._log.flush()
                with open(self._log.name, encoding="utf-8", errors="replace") as f:
                    lines = [ln.strip() for ln in f.read().splitlines() if ln.strip()]
                return lines[-1] if lines else ""
        except OSError:
            pass
        return ""

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self) -> None:
        """Kill the firmware (SIGTERM, SIGKILL after a grace: it ignores SIGTERM while waiting for physics)
        and release every socket; safe to call twice."""
        if self.proc is not None and self.proc.poll() is None:
            for sig, wait_s in ((signal.SIGTERM, KILL_GRACE_S), (signal.SIGKILL, 5.0)):
                try:
                    os.killpg(self.proc.pid, sig)
                except ProcessLookupError:
                    break
                try:
                    self.proc.wait(timeout=wait_s)
                    break
                except subprocess.TimeoutExpired:
                    continue
        for s in (self._phys, self._serial0, self._rc_sock):
            if s is not None:
                s.close()
        self._phys = self._serial0 = self._rc_sock = None
        if self._log is not None:
            self._log.close()
            self._log = None
        if self._workdir is not None:  # its eeprom.bin and logs: every start is a fresh firmware
            shutil.rmtree(self._workdir, ignore_errors=True)
            self._workdir = None
        if self in _LIVE:
            _LIVE.remove(self)

    # ---------------------------------------------------------------- lockstep

    def _send_rc(self) -> None:
        if self._rc_sock is not None:
            self._rc_sock.sendto(struct.pack("<16H", *self.rc_values), ("127.0.0.1", self.ports["rc"]))

    def _drain_serial0(self) -> None:
        try:
            while self._serial0 is not None and self._serial0.recv(65536):
                pass
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            pass

    def _frame(self, timeout_s: float = FRAME_TIMEOUT_S) -> float:
        """Answer one servo packet; the simulated seconds it advanced (0 for a repeat or junk)."""
        assert self._phys is not None
        try:
            data, peer = self._phys.recvfrom(1024)
        except socket.timeout:
            code = self.proc.poll() if self.proc else None
            raise UserError("ardurover sent no servo frame for %.0f s (%s): see its log"
                            % (timeout_s, "exited %s" % code if code is not None else self.log_tail() or "hung")) \
                from None
        fr = decode_servos(data)
        if fr is None:
            return 0.0
        self._peer = peer
        if fr.frame_count == self._last_count and self._last_state:
            self.repeats += 1
            self._phys.sendto(self._last_state, peer)
            return 0.0
        if fr.frame_count < self._last_count:  # the firmware restarted: its clock starts again
            log.warning("ardurover frame count went back (%d -> %d)", self._last_count, fr.frame_count)
        self._last_count = fr.frame_count
        self.frame_rate = fr.frame_rate or PHYSICS_RATE_HZ
        dt = 1.0 / self.frame_rate
        self.pwm = fr.pwm
        steer, throttle = self.servo_map.actuators(fr.pwm)
        st = self.vehicle.step(steer, throttle, dt) if self.frames else self.vehicle.state
        if self.frames:
            self.sim_s += dt
        self.frames += 1
        if self.sim_s >= self._next_rc_s:
            self._next_rc_s = self.sim_s + RC_PERIOD_S
            self._send_rc()
        self._last_state = vehicle_state_frame(st, self.offset, self.sim_s + 1.0)
        self._phys.sendto(self._last_state, peer)
        return dt if self.frames > 1 else 0.0

    def advance(self, dt_s: float) -> None:
        """Run the firmware and the truck for ``dt_s`` simulated seconds (whole physics frames)."""
        target = self.sim_s + dt_s - 1e-9
        self._phys.settimeout(FRAME_TIMEOUT_S)
        while self.sim_s < target:
            self._frame()
        self._drain_serial0()

    def open_serial(self, port: int, within_s: float = 10.0):
        """A ``firmware_bridge`` TCP transport to one of its serial ports. SERIAL1 and 2 open only once the
        firmware runs, so simulated time advances (``within_s`` at most) until the port accepts."""
        from firmware_bridge.transport import TcpTransport

        waited = 0.0
        while True:
            try:
                return TcpTransport("127.0.0.1", port, listen=False, name="tcp:127.0.0.1:%d" % port)
            except UserError:
                if waited >= within_s:
                    raise UserError("ardurover did not open TCP %d within %.0f s simulated (%s): see its log"
                                    % (port, within_s, self.log_tail() or "no output")) from None
            self.advance(0.05)
            waited += 0.05

    def companion_endpoint(self) -> str:
        """SERIAL2 (TELEM2 on the truck) in pymavlink/firmware_bridge spelling."""
        return "tcp:127.0.0.1:%d" % self.ports["serial2"]

    def endpoints(self) -> Dict[str, str]:
        return {"SERIAL1 (GCS)": "tcp:127.0.0.1:%d" % self.ports["serial1"],
                "SERIAL2 (TELEM2, companion)": self.companion_endpoint(),
                "RC input": "udp:127.0.0.1:%d" % self.ports["rc"]}


# --------------------------------------------------------------------------- what sitl and the bench use

class RcInput:
    """The simulated transmitter on the firmware's RC input: ``set(channel, pwm)`` like ``SimAutopilot.rc``."""

    def __init__(self, values: List[int]) -> None:
        self._v = values

    def set(self, channel: int, pwm: int) -> None:
        if not 1 <= channel <= len(self._v):
            raise UserError("RC channel %d: give 1..%d" % (channel, len(self._v)))
        self._v[channel - 1] = int(pwm)

    def get(self, channel: int) -> int:
        return self._v[channel - 1]


def radio_calibration(channels) -> Dict[str, float]:
    """RCn_MIN/TRIM/MAX/REVERSED of the steering and throttle inputs as the vehicle config calibrates them
    (``channels.steering`` / ``channels.throttle``): the companion's overrides are PWM in that calibration,
    and a truck's radio calibration in the ground station gives the firmware the same numbers. ArduPilot's
    SITL defaults say 1000..2000 instead: with them a full 1900 us override is only 80% steering."""
    out: Dict[str, float] = {}
    for c in (channels.steering, channels.throttle):
        out.update({"RC%d_MIN" % c.channel: c.pwm_min, "RC%d_TRIM" % c.channel: c.pwm_trim,
                    "RC%d_MAX" % c.channel: c.pwm_max, "RC%d_REVERSED" % c.channel: int(bool(c.reversed))})
    return out


def home_of(town, x_m: float, y_m: float, yaw_rad: float) -> Tuple[float, float, float, float]:
    """``--home lat,lon,alt,heading`` for a truck at (x, y, yaw) in the town frame."""
    lat, lon = town.frame.to_geodetic(x_m, y_m)[:2]
    return lat, lon, 0.0, (90.0 - math.degrees(yaw_rad)) % 360.0


class FirmwareAutopilot(Firmware):
    """The firmware in the place of ``sitl.autopilot.SimAutopilot``: ``step(dt)`` advances it and the truck,
    ``rc`` is the radio, ``companion_transport()`` is SERIAL2 for ``firmware_bridge.link.VehicleLink``."""

    def __init__(self, binary: Path, vehicle: BicycleModel, town, parm_file: Optional[Path], channels=None,
                 **kw) -> None:
        st = vehicle.state
        defaults = sitl_defaults_for(Path(binary))
        files = [p for p in (defaults, parm_file) if p is not None]
        extra = dict(radio_calibration(channels) if channels is not None else {})
        extra.update(kw.pop("extra_params", None) or {})
        super().__init__(binary, vehicle, town.frame, home_of(town, st.x_m, st.y_m, st.yaw_rad), files,
                         extra_params=extra, **kw)
        self.rc = RcInput(self.rc_values)

    mode = None  # known only from its heartbeats (the link's telemetry)

    def step(self, dt_s: float) -> None:
        self.advance(dt_s)

    def companion_transport(self):
        return self.open_serial(self.ports["serial2"])


# Right after its boot the firmware answers a mission upload with MAV_MISSION_NO_SPACE (measured: refused at
# 0 s, accepted at 5 s of simulated time): ``sitl run --ardupilot`` runs it this long before READY.
BOOT_SETTLE_S = 5.0
# Simulated seconds the firmware gets to use the GPS in its EKF and pass its pre-arm checks: measured 42 s
# after boot (GPS lock ~10 s, then EKF3's GPS checks), the IMUs agree after ~12 s.
ARM_READY_TIMEOUT_S = 120.0


# EKF_STATUS_REPORT.flags (ESTIMATOR_STATUS_FLAGS): an absolute horizontal position, not constant-position mode.
EKF_POS_HORIZ_ABS, EKF_CONST_POS_MODE = 16, 128


def ekf_uses_gps(link) -> bool:
    """The firmware's EKF has an absolute horizontal position (it fuses the GPS). Until then ArduPilot's AHRS
    reports the DCM fallback: the GPS's own position and velocity, at its 5 Hz and 100 ms late."""
    got = link.latest("EKF_STATUS_REPORT")
    flags = int(got[0].flags) if got else 0
    return bool(flags & EKF_POS_HORIZ_ABS) and not flags & EKF_CONST_POS_MODE


def position_settled(link, firmware: "Firmware", within_m: float = 1.5) -> bool:
    """The firmware's EKF uses GPS and its reported position is within ``within_m`` of the truck's."""
    if not ekf_uses_gps(link):
        return False
    tel = link.telemetry()
    if not (tel.position_t_ns and math.isfinite(tel.lat_deg) and tel.fix_type >= 3):
        return False
    st = firmware.vehicle.state
    lat, lon = firmware.offset.frame.to_geodetic(st.x_m, st.y_m)[:2]
    dn = (tel.lat_deg - lat) * LATLON_TO_M
    de = (tel.lon_deg - lon) * LATLON_TO_M * math.cos(math.radians(lat))
    return math.hypot(dn, de) <= within_m


def arm_when_ready(link, advance_one, clock, timeout_s: float = ARM_READY_TIMEOUT_S, retry_s: float = 1.0,
                   ready=None) -> None:
    """Arm through ``link`` (normal arming: the pre-arm checks apply), retrying each ``retry_s`` of simulated
    time; ``advance_one()`` moves the lockstep one autopilot step and ``clock()`` is the link's simulated
    clock (ns); ``ready()`` (e.g. :func:`position_settled`) must hold first, as a driver waits for the
    GPS before arming. UserError with the last refusal."""
    start = clock()
    while ready is not None and not ready():
        if (clock() - start) / 1e9 > timeout_s:
            raise UserError("the ArduPilot firmware reported no position within %.0f s simulated: see its log"
                            % timeout_s)
        advance_one()
        link.poll()
        link.tick()
    while True:
        try:
            link.arm(True, timeout_s=2.0)
            return
        except UserError as exc:
            if (clock() - start) / 1e9 > timeout_s:
                raise UserError("the ArduPilot firmware did not arm within %.0f s simulated: %s" % (timeout_s, exc)) \
                    from None
            log.debug("not armed yet: %s", exc)
        until = clock() + int(retry_s * 1e9)
        while clock() < until:
            advance_one()
            link.poll()
            link.tick()


# --------------------------------------------------------------------------- sitl run --ardupilot

class SerialBridge:
    """Bytes both ways between one of sitl's ``--link`` endpoints and one firmware serial port."""

    def __init__(self, outside, firmware_side, name: str) -> None:
        self.outside, self.inside, self.name = outside, firmware_side, name

    def pump(self) -> None:
        for _ in range(64):
            data = self.outside.read(0.0)
            if not data:
                break
            self.inside.write(data)
        for _ in range(64):
            data = self.inside.read(0.0)
            if not data:
                break
            self.outside.write(data)

    def close(self) -> None:
        self.outside.close()
        self.inside.close()
