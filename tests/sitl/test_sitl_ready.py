"""Issue 32 item 5: sitl prints the drive command that connects to it, ready to paste, and with --ready that
command drives as it is (the design card's command with the simulator's link and camera)."""
import shlex
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.e2e
ROOT = Path(__file__).resolve().parents[2]


def _free_port(kind):
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _sitl(*extra):
    mav, cam = _free_port(socket.SOCK_DGRAM), _free_port(socket.SOCK_STREAM)
    p = subprocess.Popen([sys.executable, "-m", "sitl", "run", "--link", "udpout:127.0.0.1:%d" % mav,
                          "--camera-port", str(cam), "--duration", "120", *extra], stdout=subprocess.PIPE,
                         stderr=subprocess.DEVNULL, text=True, cwd=str(ROOT))
    lines = []
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        line = p.stdout.readline()
        if not line:
            break
        lines.append(line.rstrip("\n"))
        if line.startswith("sitl: ready:") or (not extra and line.startswith("sitl: before it drives")):
            break
    return p, lines


def test_sitl_prints_the_drive_command_and_what_it_still_needs():
    p, lines = _sitl()
    try:
        cmd = [x for x in lines if x.startswith("sitl: drive with: ")]
        assert cmd and "--route autopilot" in cmd[0] and "--mavlink udp:127.0.0.1:" in cmd[0], lines
        assert any(x.startswith("sitl: before it drives: a mission") for x in lines), lines
    finally:
        p.kill()
        p.wait()


def test_with_ready_the_printed_command_drives_as_it_is(tmp_path):
    p, lines = _sitl("--ready")
    try:
        assert any(x.startswith("sitl: ready: ") for x in lines), lines
        line = next(x for x in lines if x.startswith("sitl: drive with: "))
        argv = shlex.split(line[len("sitl: drive with: "):])
        assert argv[0] == "drive"
        log = tmp_path / "drive.jsonl"
        r = subprocess.run([sys.executable, "-m", "branchpilot.drive"] + argv[1:] +
                           ["--duration", "8", "--run-log", str(log)], capture_output=True, text=True,
                           timeout=120, cwd=str(ROOT))
        assert r.returncode == 0, r.stderr[-2000:]
        import json

        rows = [json.loads(x) for x in log.read_text().splitlines()]
        assert sum(row["sent"]["engaged"] for row in rows) > 50, r.stderr[-1500:]
        assert max(row["speed_mps"] or 0.0 for row in rows) > 0.5  # it drove
    finally:
        p.kill()
        p.wait()
