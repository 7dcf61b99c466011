"""drive --record, then drive --replay (issue 32 item 2), and drive --shadow (item 1), from the command line."""
import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
from probe_models import DATA

CPU = ["--set", 'policy.providers=["CPUExecutionProvider"]', "--set", "policy.warmup_runs=1"]


def _drive(args, root):
    env = dict(os.environ, PYTHONPATH=str(root))
    return subprocess.run([sys.executable, "-m", "branchpilot.drive"] + args, capture_output=True, text=True,
                          env=env, timeout=120)


@pytest.fixture
def frames(tmp_path):
    d = tmp_path / "frames"
    d.mkdir()
    for i in range(60):
        img = np.full((120, 160, 3), 60 + 2 * i, np.uint8)
        cv2.circle(img, (20 + 2 * i, 60), 10, (255, 255, 255), -1)
        cv2.imwrite(str(d / f"{i:03d}.jpg"), img)
    return d


def _model(name):
    p = DATA / (name + ".onnx")
    if not p.exists():
        pytest.skip(f"{p} missing")
    return str(p)


def test_a_recorded_real_time_run_replays_exactly(tmp_path, root, frames):
    rec = tmp_path / "rec"
    p = _drive(["--vehicle", "sim", "--model", _model("probe_cil"), "--camera", str(frames), "--camera-fps", "20",
                "--command", "FOLLOW", "--dry-run", "--record", str(rec), "--duration", "2.5"] + CPU, root)
    assert p.returncode == 0, p.stderr
    run = rec  # an empty folder becomes the run itself
    steps = sum(1 for _ in (run / "replay.jsonl").open()) - 1
    assert steps >= 20 and len(list((run / "replay_frames").iterdir())) >= 20
    out = tmp_path / "rep"
    p = _drive(["--replay", str(run), "--out", str(out)], root)
    assert p.returncode == 0, p.stdout + p.stderr
    assert f"{steps} steps, {steps} identical to the recording" in p.stdout, p.stdout
    doc = json.loads((out / "replay.json").read_text())
    assert doc["exact"] and doc["differences"] == []
    # another model on the same run: where it differs
    p = _drive(["--replay", str(run), "--model", _model("probe_nan_always")], root)
    assert p.returncode == 0, p.stderr
    assert "0 identical to the recording" in p.stdout and "where they differ most" in p.stdout


def test_replay_of_a_folder_that_is_no_run_is_one_line(tmp_path, root):
    p = _drive(["--replay", str(tmp_path)], root)
    assert p.returncode == 2
    assert p.stderr.strip().splitlines() == [
        f"drive: error: {tmp_path}: no replay.jsonl: replay needs a run recorded with drive --record (this one has "
        "none, or is not a run folder)"]


def test_shadow_sends_nothing_and_writes_its_report(tmp_path, root, frames):
    rec = tmp_path / "rec"
    p = _drive(["--vehicle", "sim", "--model", _model("probe_cil"), "--camera", str(frames), "--camera-fps", "20",
                "--command", "FOLLOW", "--dry-run", "--shadow", "--record", str(rec), "--duration", "2"] + CPU, root)
    assert p.returncode == 0, p.stderr
    assert not [x for x in p.stdout.splitlines() if x.startswith("steer=")]  # the dry run prints every send
    doc = json.loads((rec / "shadow" / "summary.json").read_text())
    assert doc["steps"] >= 20 and (rec / "shadow" / "report.html").is_file()
    # no radio on a dry run: nothing to compare with, and the report says so
    assert doc["compared"] == 0 and any("no step could be compared" in v for v in doc["verdict"])


def test_shadow_needs_a_model_and_a_record_folder(tmp_path, root):
    p = _drive(["--vehicle", "sim", "--model", _model("probe_cil"), "--shadow", "--dry-run", "--command", "FOLLOW"],
               root)
    assert p.returncode == 2 and "drive --shadow needs --model M.onnx" in p.stderr
