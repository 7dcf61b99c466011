"""The sitl CLI: run (real time, over UDP), route, map, bench argument errors; one-line user errors."""
import json
import subprocess
import sys
import time

import pytest
from pymavlink import mavutil

from sitl.cli import main, resolve_route
from sitl.world import load_town


def test_route_writes_a_qgc_wpl_mission(tmp_path, capsys):
    out = tmp_path / "r.waypoints"
    assert main(["route", "--town", "town1", "--route", "default", "--out", str(out)]) == 0
    lines = out.read_text().splitlines()
    assert lines[0] == "QGC WPL 110" and lines[1].split("\t")[3] == "16" and len(lines) >= 3
    assert "wrote" in capsys.readouterr().out


def test_route_by_place_names_and_errors(capsys):
    town = load_town("town1")
    a, b = sorted(town.places)[:2]
    r = resolve_route(town, "%s,%s" % (a, b))
    assert r.start.name == a and r.goal.name == b
    assert main(["route", "--route", "nowhere", "--out", "/tmp/x.waypoints"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("sitl: error: --route 'nowhere'") and err.count("\n") == 1


def test_map_writes_png_and_georeference(tmp_path):
    assert main(["map", "--town", "town1", "--out", str(tmp_path), "--max-px", "400"]) == 0
    meta = json.loads((tmp_path / "map.json").read_text())
    assert max(meta["width_px"], meta["height_px"]) == 400 and meta["m_per_px"] > 0
    assert (tmp_path / "map.png").stat().st_size > 1000


def test_run_needs_a_link(capsys):
    assert main(["--camera-port", "0", "--duration", "1"]) == 2
    assert "no --link given" in capsys.readouterr().err


def test_bad_rc_is_one_line(capsys):
    assert main(["--link", "udpout:127.0.0.1:9", "--camera-port", "0", "--rc", "7:1900"]) == 2
    assert "--rc '7:1900'" in capsys.readouterr().err


@pytest.mark.parametrize("value", ["0", "256", "mavsdk"])
def test_gcs_sysid_must_be_a_system_id(value, capsys):
    with pytest.raises(SystemExit) as info:
        main(["--link", "udpout:127.0.0.1:9", "--camera-port", "0", "--gcs-sysid", value])
    assert info.value.code == 2
    assert "--gcs-sysid: %r: give a MAVLink system id 1..255" % value in capsys.readouterr().err


def test_run_serves_mavlink_over_udp_and_drives(venv_bin):
    """The real-time process: READY, heartbeat, arm, override -> the truck moves (GLOBAL_POSITION_INT)."""
    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:14591", source_system=255)
    proc = subprocess.Popen([str(venv_bin / "sitl"), "--link", "udpout:127.0.0.1:14591", "--camera-port", "0",
                             "--duration", "6", "--rc", "7=1900"], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "READY"
        hb = gcs.wait_heartbeat(timeout=5)
        assert hb is not None and hb.type == mavutil.mavlink.MAV_TYPE_GROUND_ROVER
        assert gcs.flightmode == "MANUAL"
        start = gcs.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=3)
        gcs.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=3)
        assert ack is not None and ack.result == 0
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            gcs.mav.rc_channels_override_send(1, 1, 1500, 65535, 1700, 65535, 65535, 65535, 65535, 65535)
            time.sleep(0.05)
            while gcs.recv_match(blocking=False) is not None:  # keep pymavlink's newest-of-each-type current
                pass
        end = gcs.messages["GLOBAL_POSITION_INT"]
        moved = ((end.lat - start.lat) ** 2 + (end.lon - start.lon) ** 2) ** 0.5
        assert moved > 5  # degE7: > ~0.5 m
        assert proc.wait(timeout=15) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        gcs.close()


def test_python_dash_m_help():
    r = subprocess.run([sys.executable, "-m", "sitl", "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "bench" in r.stdout


@pytest.mark.parametrize("argv,msg", [(["bench", "--model", "none.onnx", "--out", "/tmp/x", "--episodes-per-task", "0"],
                                      "--episodes-per-task 0")])
def test_bench_argument_errors(argv, msg, capsys):
    assert main(argv) == 2
    assert msg in capsys.readouterr().err


def test_run_serves_the_camera_as_mjpeg(venv_bin):
    import socket
    import urllib.request

    import cv2
    import numpy as np

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    proc = subprocess.Popen([str(venv_bin / "sitl"), "--link", "udpout:127.0.0.1:9", "--camera-port", str(port),
                             "--duration", "5"], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "READY"
        img = None
        deadline = time.monotonic() + 10
        while img is None and time.monotonic() < deadline:
            try:
                data = urllib.request.urlopen("http://127.0.0.1:%d/snapshot.jpg" % port, timeout=2).read()
                img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            except OSError:
                time.sleep(0.2)
        assert img is not None and img.shape == (240, 320, 3)
        assert img.std() > 5  # a rendered scene, not a blank frame
    finally:
        proc.kill()
        proc.wait(timeout=10)


def test_bench_cli_writes_the_tables(tmp_path, root, capsys):
    out = tmp_path / "bench"
    rc = main(["bench", "--model", str(root / "tests" / "data" / "tiny_cil.onnx"), "--towns", "town1",
               "--weathers", "clear_noon", "--episodes-per-task", "1", "--time-limit", "3", "--out", str(out)])
    assert rc == 0
    data = json.loads((out / "bench.json").read_text())
    assert [r["task"] for r in data["table"]] == ["straight", "one_turn", "navigation", "navigation_dynamic"]
    assert all(r["episodes"] == 1 and r["success"] + r["offroad"] + r["collision"] + r["timeout"] + r["stopped"] == 1
               for r in data["table"])
    assert data["realtime_factor"] > 0 and len(data["episodes"]) == 4
    assert "| straight | town1 | clear_noon | 1 |" in (out / "bench.md").read_text()
    assert "wrote" in capsys.readouterr().out


def test_run_prints_the_endpoints_it_serves_when_ready(venv_bin):
    """After READY: each MAVLink link with the drive --mavlink that reaches it, the camera URL, the viewer page
    (both answer)."""
    import socket
    import urllib.request

    def free(kind):
        s = socket.socket(socket.AF_INET, kind)
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        s.close()
        return port

    udp, cam = free(socket.SOCK_DGRAM), free(socket.SOCK_STREAM)
    proc = subprocess.Popen([str(venv_bin / "sitl"), "--link", "udpout:127.0.0.1:%d" % udp, "--camera-port", str(cam),
                             "--duration", "20"], stdout=subprocess.PIPE, text=True)
    try:
        lines = [proc.stdout.readline().strip() for _ in range(4)]
        assert lines[0] == "READY"
        assert lines[1] == "sitl: MAVLink udpout:127.0.0.1:%d (drive --mavlink udp:127.0.0.1:%d)" % (udp, udp)
        stream = "http://127.0.0.1:%d/stream.mjpg" % cam
        assert lines[2].startswith("sitl: camera %s" % stream)
        assert lines[3] == "sitl: viewer http://127.0.0.1:%d/" % cam
        with urllib.request.urlopen(lines[3].split()[-1], timeout=5) as page:
            assert page.status == 200
    finally:
        proc.kill()
        proc.wait(5)
