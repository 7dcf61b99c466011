"""The real ArduPilot Rover firmware (SITL build) with our world as its physics: it starts, takes our radio,
arms, drives our truck, and leaves no process or port behind. Needs the binary: ``ARDUROVER=BIN`` or
``<repo>/../shared/ardupilot/ardurover``; skipped with the reason otherwise."""
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from firmware_bridge.errors import UserError
from firmware_bridge.link import VehicleLink
from firmware_bridge.types import Controls
from inference.config import load_vehicle_config
from sitl import ardupilot as ap
from sitl.autopilot import SimClock
from sitl.cli import resolve_route
from sitl.params import default_parm_file
from sitl.vehicle import BicycleModel
from sitl.world import load_town

ROOT = Path(__file__).resolve().parent.parent.parent

try:
    BIN = ap.find_binary()
    WHY = "no ardurover: set ARDUROVER=BIN or put the SITL build at ../shared/ardupilot/ardurover"
except UserError as exc:
    BIN, WHY = None, str(exc)
pytestmark = pytest.mark.skipif(BIN is None, reason=WHY)


class Rig:
    """Firmware + truck + the companion's link, all on one simulated clock (as ``sitl bench`` runs it)."""

    def __init__(self) -> None:
        self.cfg = load_vehicle_config("sim", [])
        town = load_town("town1")
        route = resolve_route(town, "default")
        self.vehicle = BicycleModel()
        self.vehicle.reset(*route.pose_at(0.0))
        self.fw = ap.FirmwareAutopilot(BIN, self.vehicle, town, default_parm_file(), channels=self.cfg.channels,
                                       speedup=1000.0)
        self.clock = SimClock()
        self.link = None

    def step(self) -> None:
        self.fw.advance(0.02)
        self.clock.advance(0.02)

    def run(self, seconds: float, controls=None) -> None:
        for _ in range(int(round(seconds / 0.05))):
            for _ in range(2):
                self.step()
            self.link.poll()
            self.link.tick()
            if controls is not None:
                self.link.send_controls(Controls(steer=controls[0], throttle=controls[1], engaged=True,
                                                        t_mono_ns=self.clock()))

    def until(self, predicate, seconds: float) -> bool:
        """Run until ``predicate()`` holds, at most ``seconds`` of simulated time."""
        for _ in range(int(round(seconds / 0.05))):
            if predicate():
                return True
            self.run(0.05)
        return predicate()

    def __enter__(self):
        self.fw.start()
        self.link = VehicleLink(self.cfg.link, self.cfg.channels, transport=self.fw.companion_transport(),
                                clock=self.clock, on_wait=self.step)
        return self

    def __exit__(self, *exc):
        if self.link is not None:
            self.link.close()
        self.fw.stop()


def _live_firmware(instance: int):
    """Pids of running (not zombie) ardurover JSON processes of ``-I instance``."""
    me = ("-I\x00%d\x00" % instance).encode()
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open("/proc/%s/cmdline" % d, "rb") as f:
                    cmd = f.read()
                with open("/proc/%s/stat" % d) as f:
                    state = f.read().rsplit(")", 1)[1].split()[0]
            except OSError:
                continue
            if b"ardurover" in cmd and b"JSON" in cmd and me in cmd and state != "Z":
                out.append(int(d))
    return out


def test_firmware_takes_our_radio_arms_and_drives_our_truck_then_leaves_nothing():
    with Rig() as rig:
        fw, link = rig.fw, rig.link
        link.connect(timeout_s=10.0)
        tel = link.telemetry()
        assert tel.autopilot.startswith("ArduPilot") and "ROVER" in tel.vehicle_type
        # The radio reaches its RC input: autonomy switch on ch7, mode switch on ch8 (our parm: low = MANUAL,
        # middle = HOLD).
        tel = link.telemetry
        fw.rc.set(7, 1900)
        fw.rc.set(8, 1500)
        assert rig.until(lambda: tel().rc_channels_pwm[6:8] == (1900, 1500), 10.0), tel().rc_channels_pwm
        assert rig.until(lambda: tel().mode == "HOLD", 2.0), tel().mode
        fw.rc.set(8, 1100)
        assert rig.until(lambda: tel().mode == "MANUAL", 2.0), tel().mode
        assert fw.frame_rate == ap.PHYSICS_RATE_HZ  # our SIM_RATE_HZ reached it (after its boot)
        ap.arm_when_ready(link, rig.step, rig.clock, ready=lambda: ap.position_settled(link, fw))
        assert rig.until(lambda: tel().armed, 3.0)  # its next heartbeat says so
        assert link.engagement() == (True, "engaged")
        # Drives under our physics: throttle override -> SERVO3 -> our ESC model; its EKF follows our truck.
        x0, y0, yaw0 = rig.vehicle.state.x_m, rig.vehicle.state.y_m, rig.vehicle.state.yaw_rad
        rig.run(5.0, controls=(0.0, 0.4))
        st = rig.vehicle.state
        assert math.hypot(st.x_m - x0, st.y_m - y0) > 3.0 and st.speed_mps > 0.5
        assert fw.pwm[fw.servo_map.throttle.channel - 1] > fw.servo_map.throttle.pwm_trim
        assert abs(ap_wrap(st.yaw_rad - yaw0)) < math.radians(5)
        assert ap.position_settled(link, fw, within_m=2.0)
        assert link.telemetry().ground_speed_mps == pytest.approx(st.speed_mps, abs=0.3)
        # Steering right (+) turns the truck clockwise (ENU yaw decreases).
        yaw1 = st.yaw_rad
        rig.run(1.0, controls=(0.8, 0.3))
        assert ap_wrap(rig.vehicle.state.yaw_rad - yaw1) < -math.radians(20)
        n, proc = fw.instance_used, fw.proc
    assert proc.poll() is not None  # killed and reaped
    assert ap.instance_free(n)  # no port left behind


def ap_wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def _free_udp() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.e2e
def test_sitl_run_ardupilot_gcs_sysid_sets_the_firmware_gcs_id(tmp_path):
    """``--gcs-sysid`` reaches Rover 4.7 as MAV_GCS_SYSID (SYSID_MYGCS, the old name, is in the defaults file too
    and skipped by the firmware that does not know it)."""
    from pymavlink import mavutil

    port = _free_udp()
    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:%d" % port, source_system=250)
    log = open(tmp_path / "sitl.log", "w")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([sys.executable, "-m", "sitl", "run", "--ardupilot", str(BIN), "--camera-port", "0",
                          "--link", "udpout:127.0.0.1:%d" % port, "--gcs-sysid", "245", "--duration", "120"],
                         stdout=subprocess.PIPE, stderr=log, text=True, cwd=str(ROOT), env=env, start_new_session=True)
    try:
        assert p.stdout.readline().strip() == "READY", (tmp_path / "sitl.log").read_text()[-2000:]
        assert gcs.wait_heartbeat(timeout=20) is not None
        value = None
        for _ in range(5):
            gcs.mav.param_request_read_send(1, 1, b"MAV_GCS_SYSID", -1)
            m = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=2)
            if m is not None and m.param_id == "MAV_GCS_SYSID":
                value = m.param_value
                break
        assert value == 245
    finally:
        os.killpg(p.pid, signal.SIGTERM)
        p.wait(timeout=30)
        log.close()
        gcs.close()


@pytest.mark.e2e
@pytest.mark.parametrize("how", [signal.SIGTERM, signal.SIGKILL])
def test_sitl_run_ardupilot_ends_its_firmware_however_it_is_stopped(tmp_path, how):
    log = open(tmp_path / "sitl.log", "w")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([sys.executable, "-m", "sitl", "run", "--ardupilot", str(BIN), "--camera-port", "0",
                          "--link", "udpout:127.0.0.1:%d" % _free_udp(), "--speed-factor", "5", "--duration", "120",
                          "-v"], stdout=subprocess.PIPE, stderr=log, text=True, cwd=str(ROOT), env=env,
                         start_new_session=True)
    try:
        line = p.stdout.readline()
        assert line.strip() == "READY", (tmp_path / "sitl.log").read_text()[-2000:]
        text = (tmp_path / "sitl.log").read_text()
        n = int(text.split(" -I ", 1)[1].split()[0])
        assert not ap.instance_free(n)  # the firmware holds its ports
        p.send_signal(how)
        p.wait(timeout=15)
        deadline = time.monotonic() + 5.0
        while not ap.instance_free(n) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert ap.instance_free(n)
        assert not _live_firmware(n)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
        log.close()


@pytest.mark.e2e
def test_drive_sim_with_the_real_firmware_reaches_the_goal_of_a_short_route(tmp_path, venv_bin):
    """``drive --sim --ardupilot`` in real time: ~45 s until the firmware's EKF uses the GPS, then the
    shortest straight task of town1 (31.9 m); 123 s on the shared 2-core machine."""
    from sitl.bench import make_tasks

    town = load_town("town1")
    task = min((t for t in make_tasks(town, "corl2017", 5, 0) if t.name == "straight"), key=lambda t: t.length_m)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([str(venv_bin / "drive"), "--sim", "--ardupilot", str(BIN), "--route",
                        "%s,%s" % (task.start, task.goal), "--duration", "240", "--out", str(tmp_path / "run")],
                       capture_output=True, text=True, env=env, cwd=str(ROOT), timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    import json

    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["goal_reached"] and summary["engaged_steps"] > 0


def test_bench_episode_drives_engaged_in_lockstep_with_the_firmware():
    """``sitl bench --ardupilot``: one straight episode, cut to 12 s of driving; the bundled model drives
    engaged and the truck makes progress along the route on the one simulated clock."""
    from sitl.bench import run_bench

    model = ROOT / "models" / "zoo" / "cil_sim.onnx"
    if not model.is_file():
        pytest.skip("no bundled model (models/zoo/cil_sim.onnx)")
    rep = run_bench(str(model), towns=["town1"], weathers=["clear_noon"], tasks=["straight"], episodes_per_task=1,
                    time_limit_s=12.0, ardupilot=str(BIN))
    (e,) = rep.episodes
    assert e.outcome in ("timeout", "success") and e.engaged_steps > 0.8 * e.steps
    assert e.progress_m > 2.0 and e.sim_s == pytest.approx(12.0, abs=0.1)


def test_bench_clock_and_the_firmware_clock_advance_together():
    """The lockstep clock counts the time the firmware really ran: it advances in whole 5 ms physics
    frames, so a step that is not a whole number of them (1/60 s ran 4 frames) made its world run 1.2x the
    benchmark's clock (every speed and pace 1.2x too high)."""
    from inference.config import load_vehicle_config
    from inference.policy import Policy
    from sitl.bench import LockstepEpisode, make_tasks
    from sitl.weather import get_weather
    from sitl.world import load_town

    model = ROOT / "models" / "zoo" / "cil_sim.onnx"
    if not model.is_file():
        pytest.skip("no bundled model (models/zoo/cil_sim.onnx)")
    cfg = load_vehicle_config("sim", ['policy.providers=["CPUExecutionProvider"]'])
    town = load_town("town1")
    task = [t for t in make_tasks(town, "corl2017", 1, 0) if t.name == "straight"][0]
    ep = LockstepEpisode(town, get_weather("clear_noon"), task, Policy(str(model), cfg.policy), cfg,
                         ardupilot=str(BIN), expert=False)
    try:
        ep.prepare()
        fw0, ep0, clock0 = ep.firmware.sim_s, ep.sim_s, ep.clock()
        for _ in range(40):  # 2 s of driving
            ep.drive_step()
        assert ep.firmware.sim_s - fw0 == pytest.approx(ep.sim_s - ep0, abs=0.006)
        assert (ep.clock() - clock0) / 1e9 == pytest.approx(ep.sim_s - ep0, abs=0.006)
        assert ep.sim_s - ep0 == pytest.approx(2.0, abs=0.02)
    finally:
        ep.link.close()
        ep.firmware.stop()
