"""Independent MAVLink software accepts the simulated autopilot: MAVSDK (the C++ core through the
``mavsdk`` wheel, no server binary) connects, reads position and flight mode, arms, changes mode and
uploads/downloads a mission; MAVProxy, run non-interactively, uploads a QGC WPL mission.

The autopilot runs in real time in a thread here (the clients keep their own wall-clock timers)."""
import os
import socket
import subprocess
import threading
import time

import pytest
from waiting import wait_until

from firmware_bridge.transport import open_transport
from sitl.autopilot import SimAutopilot
from sitl.vehicle import BicycleModel

HOME = (-35.363261, 149.16523)


def _free_port(kind=socket.SOCK_DGRAM) -> int:
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class RealTimeAutopilot:
    """SimAutopilot stepped at 50 Hz on the wall clock in a background thread, until ``close()``."""

    def __init__(self, conn: str) -> None:
        self.ap = SimAutopilot(BicycleModel(), *HOME)
        self.transport = open_transport(conn)
        self.ap.add_link(self.transport, conn)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        prev = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            self.ap.step(max(1e-3, min(0.1, now - prev)))
            prev = now
            self._stop.wait(0.02)

    def wait_for(self, predicate, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(0.05)
        return predicate()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.transport.close()


def test_mavsdk_connects_reads_arms_changes_mode_and_transfers_a_mission():
    mavsdk = pytest.importorskip("mavsdk")
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.mission_raw import MissionItem, MissionRaw
    from mavsdk.plugins.telemetry import FlightMode, Telemetry

    port = _free_port()
    sim = RealTimeAutopilot("udpout:127.0.0.1:%d" % port)
    m = mavsdk.Mavsdk(mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION))
    try:
        assert m.add_any_connection("udpin://127.0.0.1:%d" % port) == mavsdk.ConnectionResult.SUCCESS
        system = m.first_autopilot(10.0)
        assert system is not None, "MAVSDK did not discover the simulated autopilot"
        tel, act, mission = Telemetry(system), Action(system), MissionRaw(system)
        assert sim.wait_for(lambda: tel.health().is_global_position_ok and tel.health().is_home_position_ok, 10.0)
        pos = tel.position()
        assert pos.latitude_deg == pytest.approx(HOME[0], abs=1e-6)
        assert pos.longitude_deg == pytest.approx(HOME[1], abs=1e-6)
        assert tel.flight_mode() == FlightMode.MANUAL

        act.arm()
        assert sim.ap.armed and sim.wait_for(tel.armed, 3.0)
        act.hold()
        assert sim.ap.mode == "HOLD" and sim.wait_for(lambda: tel.flight_mode() == FlightMode.HOLD, 3.0)

        lat0, lon0 = int(HOME[0] * 1e7), int(HOME[1] * 1e7)
        items = [MissionItem(seq=i, frame=0 if i == 0 else 6, command=16, current=int(i == 0), autocontinue=1,
                             x=lat0 + 100 * i, y=lon0 + 50 * i, z=0.0, mission_type=0) for i in range(4)]
        mission.upload_mission(items)
        stored = sim.ap.mission_items(0)
        for i, it in enumerate(stored[1:], 1):
            assert round(it.lat_deg * 1e7) == lat0 + 100 * i and round(it.lon_deg * 1e7) == lon0 + 50 * i
        down = mission.download_mission()
        assert [(d.seq, d.x, d.y) for d in down[1:]] == [(i, lat0 + 100 * i, lon0 + 50 * i) for i in range(1, 4)]
        act.disarm()
        assert not sim.ap.armed
    finally:
        m.destroy()
        sim.close()


def test_mavproxy_uploads_a_qgc_wpl_mission_non_interactively(tmp_path, venv_bin):
    exe = venv_bin / "mavproxy.py"
    if not exe.exists():
        pytest.skip("MAVProxy is not installed in this environment (dev extra)")
    from inference.routefile import write_qgc_wpl
    from sitl.world import load_town, to_inference_route

    town = load_town("town1")
    wpl = tmp_path / "route.waypoints"
    write_qgc_wpl(wpl, to_inference_route(town.route(*sorted(town.places)[:2])))
    n_items = len(wpl.read_text().splitlines()) - 1  # rows after the header, home included
    port = _free_port(socket.SOCK_STREAM)
    sim = RealTimeAutopilot("tcpin:127.0.0.1:%d" % port)
    # --target-system/-component up front: MAVProxy keeps one waypoint loader per target system, and a
    # file loaded before the vehicle is detected would otherwise go to the wrong one.
    proc = subprocess.Popen([str(exe), "--master=tcp:127.0.0.1:%d" % port, "--non-interactive",
                             "--default-modules=wp", "--target-system=1", "--target-component=1",
                             "--state-basedir=%s" % tmp_path, "--cmd=wp load %s" % wpl],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=str(tmp_path))
    try:
        ok = sim.wait_for(lambda: len(sim.ap.mission_items(0)) == n_items, 45.0)
        assert ok, "MAVProxy did not upload the mission: the autopilot holds %d of %d items" % (
            len(sim.ap.mission_items(0)), n_items)
        want = [line.split("\t") for line in wpl.read_text().splitlines()[2:]]
        got = sim.ap.mission_items(0)[1:]
        assert [it.command for it in got] == [int(w[3]) for w in want]
        for it, w in zip(got, want):
            if it.command == 16:
                assert it.lat_deg == pytest.approx(float(w[8]), abs=2e-7)
                assert it.lon_deg == pytest.approx(float(w[9]), abs=2e-7)
    finally:
        proc.terminate()
        out = proc.communicate(timeout=15)[0]
        sim.close()
    assert "MISSION_ACK: TYPE_MISSION: ACCEPTED" in out


# ---------------------------------------------------------------- ground stations as users start them (issue 33)

DATA = __import__("pathlib").Path(__file__).resolve().parent.parent / "data" / "missions"


def _town_mission(tmp_path):
    from inference.routefile import write_qgc_wpl
    from sitl.world import load_town, to_inference_route

    town = load_town("town1")
    wpl = tmp_path / "route.waypoints"
    write_qgc_wpl(wpl, to_inference_route(town.route(*sorted(town.places)[:2])))
    return wpl, len(wpl.read_text().splitlines()) - 1  # rows after the header, home included


def _mavproxy(exe, port, tmp_path, *args, stdin=None):
    # unbuffered: its lines reach the pipe as it prints them, so a test can wait for one
    return subprocess.Popen([str(exe), "--master=tcp:127.0.0.1:%d" % port, "--state-basedir=%s" % tmp_path, *args],
                            stdin=stdin, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=str(tmp_path), env=dict(os.environ, PYTHONUNBUFFERED="1"))


class _Lines:
    """A process's output read line by line in a thread: wait for a line, then have them all."""

    def __init__(self, stream) -> None:
        self.lines = []
        self._thread = threading.Thread(target=lambda: self.lines.extend(stream), daemon=True)
        self._thread.start()

    def seen(self, text: str) -> bool:
        return any(text in line for line in list(self.lines))

    def all(self, timeout_s: float) -> str:
        self._thread.join(timeout_s)
        return "".join(self.lines)


def test_mavproxy_cmd_loads_mission_fence_and_rally_with_only_the_target_system(tmp_path, venv_bin):
    """`--cmd "wp load F"` runs before MAVProxy has seen the vehicle: it files the mission under target system 0,
    and the vehicle's requests, answered after its heartbeat made the target 1, find nothing ("Request for bad
    waypoint 0 (max 0)"); ArduPilot Rover 4.7 cancels the upload the same way (docs/ground_stations.md).
    With --target-system=1 alone it works, and fence and rally uploads may run at the same time."""
    exe = venv_bin / "mavproxy.py"
    if not exe.exists():
        pytest.skip("MAVProxy is not installed in this environment (dev extra)")
    wpl, n_items = _town_mission(tmp_path)
    fence, rally = DATA / "ardupilot_cmac_fence.txt", DATA / "ardupilot_rover_test_rally.txt"
    port = _free_port(socket.SOCK_STREAM)
    sim = RealTimeAutopilot("tcpin:127.0.0.1:%d" % port)
    proc = _mavproxy(exe, port, tmp_path, "--non-interactive", "--target-system=1",
                     "--cmd=wp load %s;fence load %s;rally load %s" % (wpl, fence, rally))
    try:
        def loaded():
            return [len(sim.ap.mission_items(t)) for t in (0, 1, 2)] == [n_items, 5, 2]
        assert sim.wait_for(loaded, 45.0), [len(sim.ap.mission_items(t)) for t in (0, 1, 2)]
    finally:
        proc.terminate()
        out = proc.communicate(timeout=15)[0]
        sim.close()
    for kind in ("MISSION", "FENCE", "RALLY"):
        assert "MISSION_ACK: TYPE_%s: ACCEPTED" % kind in out
    # The fence's SYS_STATUS health bit is set as ArduPilot sets it (no fence breached).
    assert "fence breach" not in out and "Request for bad" not in out


def test_mavproxy_wp_load_typed_once_connected_needs_no_ids(tmp_path, venv_bin):
    exe = venv_bin / "mavproxy.py"
    if not exe.exists():
        pytest.skip("MAVProxy is not installed in this environment (dev extra)")
    wpl, n_items = _town_mission(tmp_path)
    port = _free_port(socket.SOCK_STREAM)
    sim = RealTimeAutopilot("tcpin:127.0.0.1:%d" % port)
    proc = _mavproxy(exe, port, tmp_path, stdin=subprocess.PIPE)
    lines = _Lines(proc.stdout)
    try:
        assert sim.wait_for(lambda: 255 in sim.ap.links[0].seen_sysids, 30.0), "MAVProxy never connected"
        # past its first heartbeat from the vehicle: the target system is 1 now, and it says so
        wait_until(lambda: lines.seen("online system 1"), 30.0, "MAVProxy's 'online system 1'",
                   detail=lambda: lines.lines[-5:])
        proc.stdin.write("wp load %s\n" % wpl)
        proc.stdin.flush()
        assert sim.wait_for(lambda: len(sim.ap.mission_items(0)) == n_items, 30.0)
    finally:
        proc.terminate()
        proc.stdin.close()  # as communicate() does: MAVProxy's console ends at the end of its input
        proc.wait(timeout=15)
        out = lines.all(5.0)
        sim.close()
    assert "MISSION_ACK: TYPE_MISSION: ACCEPTED" in out


def _sitl_with_mavsdk(venv_bin, *extra):
    """`sitl run` with two links: MAVSDK (its own id, 245) on one, a pymavlink station as system 255 on the other.
    GCS failsafe timings shortened: 2 s without the GCS, then 0.5 s, then FS_ACTION (HOLD in our .parm)."""
    mavsdk = pytest.importorskip("mavsdk")
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.telemetry import Telemetry
    from pymavlink import mavutil

    p_sdk, p_gcs = _free_port(), _free_port()
    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:%d" % p_gcs, source_system=255, source_component=190)
    proc = subprocess.Popen([str(venv_bin / "sitl"), "--link", "udpout:127.0.0.1:%d" % p_sdk,
                             "--link", "udpout:127.0.0.1:%d" % p_gcs, "--camera-port", "0", "--duration", "60",
                             "--param", "FS_GCS_TIMEOUT=2", "--param", "FS_TIMEOUT=0.5", *extra],
                            stdout=subprocess.PIPE, text=True)
    m = None
    try:
        assert proc.stdout.readline().strip() == "READY"
        assert gcs.wait_heartbeat(timeout=10) is not None  # and pymavlink's udpin now knows where to answer
        m = mavsdk.Mavsdk(mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION))
        assert m.add_any_connection("udpin://127.0.0.1:%d" % p_sdk) == mavsdk.ConnectionResult.SUCCESS
        system = m.first_autopilot(10.0)
        assert system is not None, "MAVSDK did not discover sitl"
        tel = Telemetry(system)
        deadline = time.monotonic() + 10
        while not tel.health().is_global_position_ok and time.monotonic() < deadline:
            time.sleep(0.1)
        Action(system).arm()
        deadline = time.monotonic() + 5
        while not tel.armed() and time.monotonic() < deadline:  # the next heartbeat says so
            time.sleep(0.1)
        assert tel.armed()
    except BaseException:
        if m is not None:
            m.destroy()
        proc.kill()
        proc.wait(5)
        gcs.close()
        raise
    return proc, m, gcs


def _mode_after(gcs, seconds, beat=False):
    """The vehicle's mode as its heartbeats say after ``seconds`` (pymavlink station heartbeating or not)."""
    from pymavlink import mavutil

    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if beat:
            gcs.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
    return gcs.flightmode


def test_mavsdk_is_not_the_gcs_of_the_failsafe_unless_sitl_is_told(venv_bin):
    """ArduPilot (Rover::gcs_failsafe_check) watches only SYSID_MYGCS (MAV_GCS_SYSID): a station with
    another id, MAVSDK's 245, neither keeps the failsafe away nor starts it. So once the 255 station was
    heard and went quiet, the rover holds though MAVSDK is connected: what the issue saw."""
    proc, m, gcs = _sitl_with_mavsdk(venv_bin)
    try:
        assert _mode_after(gcs, 2.0, beat=True) == "MANUAL"
        assert _mode_after(gcs, 5.0) == "HOLD"
    finally:
        m.destroy()
        proc.kill()
        proc.wait(5)
        gcs.close()


def test_sitl_run_gcs_sysid_makes_mavsdk_the_gcs(venv_bin):
    proc, m, gcs = _sitl_with_mavsdk(venv_bin, "--gcs-sysid", "245")
    try:
        gcs.mav.param_request_read_send(1, 1, b"SYSID_MYGCS", -1)
        p = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=5)
        assert p is not None and p.param_value == 245
        # The 255 station comes and goes: no failsafe while MAVSDK's heartbeats arrive.
        assert _mode_after(gcs, 2.0, beat=True) == "MANUAL"
        assert _mode_after(gcs, 5.0) == "MANUAL"
        m.destroy()  # MAVSDK gone: now the GCS is lost
        m = None
        assert _mode_after(gcs, 5.0) == "HOLD"
    finally:
        if m is not None:
            m.destroy()
        proc.kill()
        proc.wait(5)
        gcs.close()
