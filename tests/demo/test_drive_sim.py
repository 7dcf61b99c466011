"""``drive --sim`` end to end: sitl as a child process, mission upload, arm, drive loop, report.

Uses the committed tiny test model (its driving is meaningless, so the goal is not reached and the exit is
1); what is checked is the orchestration and the report. The bundled model's driving is measured by
``sitl bench`` (see models/zoo/README.md)."""
import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.e2e


def test_drive_sim_runs_and_reports(root, tmp_path):
    out = tmp_path / "report"
    r = subprocess.run([sys.executable, "-m", "branchpilot.drive", "--sim", "--model", str(root / "tests/data/tiny_cil.onnx"),
                        "--duration", "6", "--out", str(out)], capture_output=True, text=True, timeout=180, cwd=root)
    assert r.returncode == 1, r.stderr[-2000:]  # goal not reached in 6 s with a random model
    summary = json.loads((out / "summary.json").read_text())
    assert summary["goal_reached"] is False and summary["reason"] == "duration"
    assert summary["steps"] > 20 and summary["engaged_steps"] > 0
    assert summary["latency_ms"]["n"] > 0 and summary["latency_ms"]["p50"] > 0
    # The expert drove the same route (sitl route --expert-json); no pace without the goal.
    assert summary["expert_time_s"] > 0 and "pace" not in summary
    for name in ("trajectory.png", "latency.png", "drive.jsonl", "route.waypoints", "sitl.log", "expert.json"):
        assert (out / name).stat().st_size > 0, name
    assert "uploaded" in r.stderr and "ENGAGED" in r.stderr


def test_a_recorded_drive_sim_run_replays_exactly(root, tmp_path):
    """Issue 32: drive --sim --record, then drive --replay: the bundled model, real time, the real MJPEG camera
    and MAVLink link; the replay reproduces every step's controls and reasons with no link."""
    rec = tmp_path / "rec"
    r = subprocess.run([sys.executable, "-m", "branchpilot.drive", "--sim", "--duration", "8", "--web", "off",
                        "--record", str(rec), "--out", str(tmp_path / "report")],
                       capture_output=True, text=True, timeout=240, cwd=root)
    assert r.returncode == 1, r.stderr[-2000:]  # the goal is further than 8 s away
    steps = sum(1 for _ in (rec / "replay.jsonl").open()) - 1
    assert steps > 100
    frames = list((rec / "replay_frames").iterdir())
    assert frames and all(f.suffix == ".jpg" for f in frames)  # the stream's own JPEGs, not re-encoded
    r = subprocess.run([sys.executable, "-m", "branchpilot.drive", "--replay", str(rec)], capture_output=True,
                       text=True, timeout=120, cwd=root)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "%d steps, %d identical to the recording" % (steps, steps) in r.stdout


def test_drive_sim_refuses_to_overwrite_and_names_missing_model(root, tmp_path):
    r = subprocess.run([sys.executable, "-m", "branchpilot.drive", "--sim", "--model", str(tmp_path / "nope.onnx")],
                       capture_output=True, text=True, timeout=60, cwd=root)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "nope.onnx" in r.stderr and "Traceback" not in r.stderr


def test_new_report_dir_never_overwrites(tmp_path):
    from sitl.drive_sim import new_report_dir

    a = new_report_dir(str(tmp_path / "r"), "town1", "clear_noon")
    (a / "summary.json").write_text("{}")
    b = new_report_dir(str(tmp_path / "r"), "town1", "clear_noon")
    assert a != b and b.name == "r_2" and (a / "summary.json").exists()


def test_pace_against_the_expert(tmp_path):
    from sitl.drive_sim import pace_against_expert

    f = tmp_path / "expert.json"
    assert pace_against_expert(f, {"goal_reached": True, "duration_s": 50.0}) == {}  # no file: no pace
    f.write_text(json.dumps({"outcome": "success", "time_s": 40.0, "mean_speed_mps": 1.9}))
    got = pace_against_expert(f, {"goal_reached": True, "duration_s": 50.0})
    assert got == {"expert_time_s": 40.0, "expert_mean_speed_mps": 1.9, "pace": 0.8}
    assert "pace" not in pace_against_expert(f, {"goal_reached": False, "duration_s": 50.0})
