"""`drive --check` as the operator runs it: the `sitl` process (simulated Pixhawk over UDP, rendered
camera over MJPEG, rover-companion.parm loaded) and the `drive` CLI as separate processes.
"""
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parents[2]
MODEL = ROOT / "tests" / "data" / "tiny_cil.onnx"
READY_TIMEOUT_S = 60.0  # sitl builds its town and starts the camera server before READY


def _free_port(kind):
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_ready(proc, timeout_s):
    deadline = time.monotonic() + timeout_s
    lines = []
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            if proc.poll() is not None:
                break
            continue
        lines.append(line)
        if line.strip() == "READY":
            return True, lines
    return False, lines


def test_drive_check_against_the_sitl_process(tmp_path):
    pytest.importorskip("sitl.cli")
    udp, cam = _free_port(socket.SOCK_DGRAM), _free_port(socket.SOCK_STREAM)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    sim = subprocess.Popen([sys.executable, "-m", "sitl.cli", "--link", f"udpout:127.0.0.1:{udp}",
                            "--camera-port", str(cam), "--duration", "120"],
                           cwd=str(ROOT), env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        ready, lines = _wait_ready(sim, READY_TIMEOUT_S)
        assert ready, "sitl did not print READY:\n" + "".join(lines[-30:])
        proc = subprocess.run(
            [sys.executable, "-m", "branchpilot.drive", "--check", "--vehicle", "sim", "--model", str(MODEL),
             "--record", str(tmp_path), "--set", f"link.connection=udp:127.0.0.1:{udp}",
             "--set", f"camera.source=http://127.0.0.1:{cam}/stream.mjpg",
             # A 5 Hz loop (200 ms period): the timing verdict is tested on a simulated clock in
             # test_preflight.py; here the CPUs are shared with the simulator and other tests.
             "--set", "loop.rate_hz=5"],
            cwd=str(ROOT), env=env, capture_output=True, text=True, timeout=180)
    finally:
        sim.send_signal(signal.SIGTERM)
        try:
            sim.wait(timeout=10)
        except subprocess.TimeoutExpired:
            sim.kill()
            sim.wait(timeout=10)
    out = proc.stdout
    assert out.splitlines()[0].split()[:2] == ["CHECK", "RESULT"], proc.stdout + proc.stderr
    rows = {line[:24].strip(): line[24:].split(None, 1)[0] for line in out.splitlines()[1:-1]}
    for name in ("camera", "model", "model/config", "inference", "heartbeat", "gps", "rc switch", "disk"):
        assert rows.get(name) == "PASS", (name, out, proc.stderr[-2000:])
    assert rows.get("param SYSID_MYGCS") == "PASS" and rows.get("param RC_OVERRIDE_TIME") == "PASS", out
    assert proc.returncode == 0, out + proc.stderr[-2000:]
    assert out.splitlines()[-1].startswith("READY:")
