"""Fault matrix rows with the real ``drive`` process: SIGTERM and SIGKILL while it drives and records
against the fault endpoint. SIGTERM: release within 0.5 s, exit 0, a complete run on disk. SIGKILL: no
release is possible (ArduPilot's RC_OVERRIDE_TIME takes the channels back), and still nothing
half-written: every row names a readable frame, every step-log line parses, at most one frame's
temporary file is left (ignored by readers)."""
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from fault_endpoint import FaultEndpoint
from fault_rig import BASE_SET, MODEL, REACT_S, record
from waiting import wait_until

from inference.recording import RunReader

ROOT = Path(__file__).resolve().parent.parent.parent
pytestmark = pytest.mark.skipif(not MODEL.exists(), reason="tests/data/probe_cil.onnx missing")


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _start(tmp_path):
    frames = tmp_path / "cam"
    frames.mkdir()
    for i in range(300):
        cv2.imwrite(str(frames / ("%04d.jpg" % i)), np.full((120, 160, 3), 100 + (i % 50), np.uint8))
    port = _free_udp_port()
    ep = FaultEndpoint(port)
    args = [sys.executable, "-m", "branchpilot.drive", "--vehicle", "sim", "--model", str(MODEL),
            "--mavlink", "udp:127.0.0.1:%d" % port, "--camera", str(frames), "--camera-fps", "20",
            "--command", "FOLLOW", "--record", str(tmp_path / "rec")]
    for s in BASE_SET:
        args += ["--set", s]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not any(o.engaged for o in ep.since(0)):
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        time.sleep(0.05)
    assert any(o.engaged for o in ep.since(0)), "drive never engaged"
    rec = tmp_path / "rec"

    def driving_and_recording():
        """10 rows on disk and 10 engaged steps in the run's step log (both flushed line by line)."""
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        runs = [f.parent for f in rec.rglob("labels.csv")]
        if not runs or not (runs[0] / "drive.jsonl").exists():
            return False
        rows = (runs[0] / "labels.csv").read_text().count("\n") - 1
        steps = (runs[0] / "drive.jsonl").read_text().split("\n")[:-1]  # complete lines only
        return rows >= 10 and sum(1 for line in steps if json.loads(line)["sent"]["engaged"]) >= 10

    wait_until(driving_and_recording, 30.0, "10 recorded rows and 10 engaged steps")
    return proc, ep, rec


def _drained(ep):
    """Everything drive sent before it exited has been read by the endpoint: two receive passes that began
    after this call (the first may have begun before the exit)."""
    n = ep.receive_passes
    wait_until(lambda: ep.receive_passes >= n + 2, 2.0, "the endpoint to read what drive sent before it exited")


def _check_run(run: Path):
    """The run on disk is whole: rows name readable frames; the step log parses line by line."""
    reader = RunReader(run)
    rows = reader.rows
    assert len(rows) >= 10
    for r in rows:
        assert reader.image(r.frame) is not None
    text = (run / "labels.csv").read_text()
    assert text.endswith("\n")  # no cut row
    for line in (run / "drive.jsonl").read_text().splitlines():
        json.loads(line)
    json.loads((run / "meta.json").read_text())
    return rows, sorted(p.name for p in run.rglob("*.tmp"))


def test_sigterm_while_recording_releases_and_leaves_a_whole_run(tmp_path):
    proc, ep, rec = _start(tmp_path)
    try:
        t_sig = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
        _drained(ep)
    finally:
        ep.close()
    assert proc.returncode == 0, err[-2000:]
    rel = ep.first(t_sig, lambda o: o.released)
    assert rel is not None and rel <= REACT_S
    assert not [o for o in ep.since(t_sig + rel) if o.engaged]
    run = Path(json.loads(out.splitlines()[-1])["recorded"])
    rows, tmps = _check_run(run)
    assert tmps == []
    record("SIGTERM while driving and recording", release_s=rel, exit_code=0, rows=len(rows), tmp_files=0)


def test_sigkill_while_recording_leaves_nothing_half_written(tmp_path):
    proc, ep, rec = _start(tmp_path)
    try:
        t_sig = time.monotonic()
        proc.kill()
        proc.communicate(timeout=30)
        _drained(ep)
    finally:
        ep.close()
    assert proc.returncode == -signal.SIGKILL
    assert not [o for o in ep.since(t_sig + 0.05) if o.engaged]  # nothing after the kill (a frame in flight at most)
    runs = [p for p in rec.rglob("labels.csv")]
    assert len(runs) == 1
    rows, tmps = _check_run(runs[0].parent)
    assert len(tmps) <= 1 and all(t.endswith(".jpg.tmp") for t in tmps)
    record("SIGKILL while driving and recording", release_s="none possible: RC_OVERRIDE_TIME on the autopilot",
           rows=len(rows), tmp_files=len(tmps))
