"""The drive CLI end to end without MAVLink (--dry-run), in subprocesses: exit codes, signals, errors."""
import json
import os
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
from probe_models import DATA

from branchpilot.drive import main

MODEL = DATA / "probe_cil.onnx"
CPU = ["--set", 'policy.providers=["CPUExecutionProvider"]', "--set", "policy.warmup_runs=1"]


def _frames(tmp_path, n=40, shape=(120, 160, 3)):
    d = tmp_path / "frames"
    d.mkdir()
    for i in range(n):
        cv2.imwrite(str(d / f"{i:03d}.jpg"), np.full(shape, 100 + i, np.uint8))
    return d


def _drive(args, root, timeout=60, **kw):
    env = dict(os.environ, PYTHONPATH=str(root))
    return subprocess.Popen([sys.executable, "-m", "branchpilot.drive"] + args, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, **kw)


@pytest.fixture
def model():
    if not MODEL.exists():
        pytest.skip("probe model missing: run .venv/bin/python tests/inference/probe_models.py")
    return str(MODEL)


def test_dry_run_prints_controls_and_a_report(tmp_path, root, model):
    frames = _frames(tmp_path)
    log = tmp_path / "run.jsonl"
    p = _drive(["--vehicle", "sim", "--model", model, "--camera", str(frames), "--camera-fps", "20",
                "--command", "FOLLOW", "--dry-run", "--duration", "1.5", "--run-log", str(log)] + CPU, root)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    lines = out.splitlines()
    controls = [x for x in lines if x.startswith("steer=")]
    assert len(controls) >= 10 and any("engaged=1" in x for x in controls)
    assert "release" in lines
    report = json.loads(lines[-1])
    assert report["reason"] == "duration" and report["steps"] >= 10
    rows = [json.loads(x) for x in log.read_text().splitlines()]
    assert rows and rows[5]["raw"] is not None and "applied" in rows[5]


def test_sigterm_releases_and_exits_zero(tmp_path, root, model):
    frames = _frames(tmp_path)
    p = _drive(["--vehicle", "sim", "--model", model, "--camera", str(frames), "--camera-fps", "20",
                "--command", "2", "--dry-run", "--duration", "30"] + CPU, root)
    try:
        deadline = time.monotonic() + 30
        first = ""
        while time.monotonic() < deadline and not first.startswith("steer="):
            first = p.stdout.readline()
        assert first.startswith("steer=")
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    lines = out.splitlines()
    assert "release" in lines
    assert json.loads(lines[-1])["reason"] == "signal SIGTERM"


@pytest.mark.parametrize("argv,needle", [
    (["--sim", "--model", "/nope.onnx"], "no such model"),
    (["--dry-run", "--camera", "0"], "nothing to do"),
    (["--dry-run", "--model", "/nope.onnx", "--command", "2"], "no such model file"),
    (["--dry-run", "--camera-fps", "0.1", "--model", "x"], "--camera-fps"),
])
def test_user_errors_are_one_line(capsys, argv, needle):
    assert main(["--vehicle", "sim"] + argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("drive: error: ") and needle in err and "\n" not in err


def test_policy_without_command_is_a_user_error(capsys, tmp_path, model):
    frames = _frames(tmp_path, 2)
    assert main(["--vehicle", "sim", "--model", model, "--camera", str(frames), "--dry-run"] + CPU) == 2
    assert "high-level command" in capsys.readouterr().err


def test_route_source_from_the_vehicle_config(capsys, tmp_path, model):
    """No --route: route.source decides (maxx.toml: the autopilot's mission, which --dry-run cannot read)."""
    # 30 frames, not 3: a folder camera plays at its rate, and on a loaded machine 3 frames could all be gone
    # before the loop's first step, leaving no row to check.
    frames = _frames(tmp_path, 30)
    assert main(["--vehicle", "maxx", "--model", model, "--camera", str(frames), "--dry-run"] + CPU) == 2
    err = capsys.readouterr().err.strip()
    assert "route.source = autopilot needs the vehicle link" in err and "\n" not in err
    log_path = tmp_path / "steps.jsonl"
    assert main(["--vehicle", "sim", "--model", model, "--camera", str(frames), "--dry-run", "--run-log",
                 str(log_path), "--set", "route.source=fixed:LEFT"] + CPU) == 0
    rows = [json.loads(line) for line in log_path.read_text().splitlines()]
    assert rows and all(r["command"] == 3 for r in rows)  # LEFT, from route.source


def test_video_replay_ends_with_the_file_and_records_with_the_model(tmp_path, root, model):
    clip = tmp_path / "clip.avi"
    vw = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (160, 120))
    for i in range(15):
        vw.write(np.full((120, 160, 3), 60 + 8 * i, np.uint8))
    vw.release()
    p = _drive(["--vehicle", "sim", "--model", model, "--camera", str(clip), "--camera-fps", "30",
                "--command", "FOLLOW", "--dry-run", "--duration", "20", "--record", str(tmp_path / "rec")] + CPU, root)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    report = json.loads(out.splitlines()[-1])
    assert report["reason"] == "camera source ended" and report["recorded"] == str(tmp_path / "rec")
    rows = [json.loads(x) for x in (tmp_path / "rec" / "drive.jsonl").read_text().splitlines()]
    assert len(rows) >= 10 and rows[3]["raw"] is not None
    from inference.recording import RunReader

    run = RunReader(tmp_path / "rec")
    assert run.meta["model"] == model
    # The dry-run link drives (engaged) so the rows are the policy's, one per new frame.
    assert len(run.rows) >= 10 and all(r.source == "policy" and r.command == 2 for r in run.rows)


def test_refused_realtime_priority_does_not_add_to_a_one_line_error(capsys, monkeypatch):
    # maxx asks for SCHED_FIFO; where that is refused (no root, no LimitRTPRIO) a bad model is still one line.
    def refuse(*a):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse, raising=False)
    assert main(["--vehicle", "maxx", "--dry-run", "--model", "/nope.onnx", "--command", "2"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("drive: error: ") and "no such model file" in err and "\n" not in err


def test_refused_realtime_priority_is_one_warning_when_the_drive_starts(tmp_path, model, caplog, monkeypatch):
    import logging

    def refuse(*a):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse, raising=False)
    frames = _frames(tmp_path, 5, shape=(480, 640, 3))  # maxx crops 120 + 40 rows
    with caplog.at_level(logging.WARNING, logger="inference.realtime"):
        assert main(["--vehicle", "maxx", "--model", model, "--camera", str(frames), "--camera-fps", "20",
                     "--command", "FOLLOW", "--dry-run", "--duration", "0.5"] + CPU) == 0
    msgs = [r.getMessage() for r in caplog.records if r.name == "inference.realtime"]
    assert len(msgs) == 1 and "LimitRTPRIO=10" in msgs[0]


def test_a_crop_that_does_not_fit_the_camera_is_neutral_then_one_line(tmp_path, model, capsys):
    frames = _frames(tmp_path, 5)  # 120 rows: maxx's crop of 120 + 40 leaves none
    argv = ["--vehicle", "maxx", "--set", "loop.realtime_priority=0", "--model", model, "--camera", str(frames),
            "--camera-fps", "20", "--command", "FOLLOW", "--dry-run", "--duration", "2"] + CPU
    assert main(argv) == 2
    out, err = capsys.readouterr()
    assert "release" in out.splitlines()  # the dry-run link printed the fail-safe release
    err = err.strip()
    assert err.startswith("drive: error: ") and "crop" in err and "\n" not in err
