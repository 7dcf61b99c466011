"""End to end, as on the bench with the truck: ``sitl`` and ``drive`` as separate processes, MAVLink over
UDP and the camera over HTTP MJPEG, ~20 s of the policy driving; a third MAVLink client (a ground station
on the simulator's TCP port) arms the truck and watches where it goes."""
import json
import math
import os
import socket
import subprocess
import time
from pathlib import Path

import pytest
from pymavlink import mavutil
from waiting import wait_until

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.e2e

DRIVE_S = 20.0


def _port(kind) -> int:
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def _model() -> Path:
    zoo = sorted((ROOT / "models" / "zoo").glob("*.onnx")) if (ROOT / "models" / "zoo").is_dir() else []
    return zoo[0] if zoo else ROOT / "tests" / "data" / "tiny_cil.onnx"


def _drive_ready(venv_bin) -> str:
    """Why drive cannot run the loop yet ("" when it can)."""
    if not (venv_bin / "drive").exists():
        return "the drive console script is not installed"
    return ""


def test_sitl_and_drive_processes_drive_the_route(tmp_path, venv_bin):
    why = _drive_ready(venv_bin)
    if why:
        pytest.skip("end-to-end needs the drive loop: " + why)
    mav_port, gcs_port, cam_port = _port(socket.SOCK_DGRAM), _port(socket.SOCK_STREAM), _port(socket.SOCK_STREAM)
    route_file = tmp_path / "route.waypoints"
    subprocess.run([str(venv_bin / "sitl"), "route", "--town", "town1", "--route", "default", "--out", str(route_file)],
                   check=True, capture_output=True, timeout=60)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    sim = subprocess.Popen([str(venv_bin / "sitl"), "--town", "town1", "--weather", "clear_noon", "--route", "default",
                            "--link", "udpout:127.0.0.1:%d" % mav_port, "--link", "tcpin:127.0.0.1:%d" % gcs_port,
                            "--camera-port", str(cam_port), "--rc", "7=1900", "--duration", str(DRIVE_S + 40)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    drive = None
    gcs = None
    try:
        assert sim.stdout.readline().strip() == "READY"
        gcs = mavutil.mavlink_connection("tcp:127.0.0.1:%d" % gcs_port, source_system=254)
        assert gcs.wait_heartbeat(timeout=10) is not None
        run_log = tmp_path / "drive.jsonl"
        drive = subprocess.Popen([str(venv_bin / "drive"), "--vehicle", "sim", "--model", str(_model()),
                                  "--mavlink", "udp:127.0.0.1:%d" % mav_port,
                                  "--camera", "http://127.0.0.1:%d/stream.mjpg" % cam_port,
                                  "--route", str(route_file), "--duration", str(DRIVE_S), "--run-log", str(run_log),
                                  "--set", 'policy.providers=["CPUExecutionProvider"]'],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)

        def latest(mtype):
            while gcs.recv_match(blocking=False) is not None:
                pass
            return gcs.messages.get(mtype)

        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and latest("GLOBAL_POSITION_INT") is None:
            time.sleep(0.1)
        start = latest("GLOBAL_POSITION_INT")
        assert start is not None
        # The ground station arms once drive is connected (its companion heartbeat is on the link): its loop
        # runs, and logs its first step, only after the handshake.
        def drive_steps():
            assert drive.poll() is None, drive.communicate()[1][-2000:]
            return run_log.exists() and "\n" in run_log.read_text()

        wait_until(drive_steps, 60.0, "drive's first step in its run log")
        gcs.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
        assert ack is not None and ack.result == 0, ack
        out, err = drive.communicate(timeout=DRIVE_S + 60)
        assert drive.returncode == 0, err[-2000:]
        end = latest("GLOBAL_POSITION_INT")
    finally:
        if drive is not None and drive.poll() is None:
            drive.kill()
        sim.terminate()
        try:
            sim.wait(timeout=10)
        except subprocess.TimeoutExpired:
            sim.kill()
        if gcs is not None:
            gcs.close()

    rows = [json.loads(line) for line in run_log.read_text().splitlines() if line.strip()]
    engaged = [r for r in rows if r["sent"]["engaged"]]
    assert len(engaged) > 0.3 * len(rows), "the companion was engaged in %d of %d steps" % (len(engaged), len(rows))
    assert any(abs(r["sent"]["throttle"]) > 0.01 for r in engaged)
    # Where the truck went, seen by the independent ground station, measured along the planned route.
    from sitl.cli import resolve_route
    from sitl.world import load_town

    town = load_town("town1")
    route = resolve_route(town, "default")
    e0, n0 = town.frame.to_enu(start.lat / 1e7, start.lon / 1e7)
    e1, n1 = town.frame.to_enu(end.lat / 1e7, end.lon / 1e7)
    moved = math.hypot(e1 - e0, n1 - n0)
    s0, _ = route.project(e0, n0)
    s1, lat1 = route.project(e1, n1)
    print("e2e: %d steps, %d engaged, moved %.2f m, route progress %.2f -> %.2f m, lateral %.2f m" % (len(rows), len(engaged), moved, s0, s1, lat1))
    assert moved > 1.0, "the truck moved only %.2f m under the policy" % moved
    assert s1 - s0 > 1.0, "no progress along the route (%.2f m -> %.2f m)" % (s0, s1)
