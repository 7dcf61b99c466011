"""experiments/bench_tables.py: bench reports split by town/weather merge into the one run's report."""
import json
import subprocess
import sys
from dataclasses import asdict

import pytest

from sitl.bench import BenchReport, EpisodeResult

pytestmark = pytest.mark.needs_torch  # sitl is not on the vehicle venv


def _ep(town, weather, task, outcome, pace):
    return EpisodeResult(task=task, town=town, weather=weather, start="A", goal="B", outcome=outcome,
                         success=outcome == "success", sim_s=30.0, wall_s=10.0, time_limit_s=70.0,
                         route_length_m=60.0, progress_m=58.0, steps=600, engaged_steps=600,
                         expert_outcome="success", expert_time_s=30.0 * (pace or 1.0), expert_mean_speed_mps=2.0,
                         mean_speed_mps=1.9, pace=pace)


def test_parts_merge_and_the_table_counts_them(root, tmp_path):
    parts = [[_ep("town1", "clear_noon", "straight", "success", 0.9), _ep("town1", "clear_noon", "navigation_dynamic",
                                                                          "collision", None)],
             [_ep("town1", "wet_cloudy_noon", "straight", "success", 0.7), _ep("town2", "wet_noon", "one_turn",
                                                                               "success", 0.8)]]
    files = []
    for i, eps in enumerate(parts):
        rep = BenchReport(model="m.onnx", suite="corl2017", episodes=eps, created="2026-12-18T0%d:00:00+0000" % (i + 1))
        f = tmp_path / ("part%d.json" % i)
        f.write_text(json.dumps(rep.to_json()))
        files.append(str(f))
    r = subprocess.run([sys.executable, "experiments/bench_tables.py", "--out", str(tmp_path / "merged")] + files,
                       capture_output=True, text=True, cwd=root, timeout=120)
    assert r.returncode == 0, r.stderr
    merged = json.loads((tmp_path / "merged.json").read_text())
    assert merged["created"] == "2026-12-18T01:00:00+0000" and len(merged["episodes"]) == 4
    assert merged["episodes"][3] == asdict(parts[1][1])
    assert (tmp_path / "merged.md").read_text().startswith("# Closed-loop benchmark: corl2017")
    lines = r.stdout.splitlines()
    assert "| training town (town1), training weathers | 100% (1/1), pace 0.90 | - | - | 0% (0/1), pace - |" in lines
    assert "| training town (town1), new weathers | 100% (1/1), pace 0.70 | - | - | - |" in lines
    assert "| new town (town2), training weathers | - | 100% (1/1), pace 0.80 | - | - |" in lines
    assert any(x.startswith("4 episodes: 3 success, 0 offroad, 1 collision") for x in lines)


def test_reports_of_different_models_are_refused(root, tmp_path):
    files = []
    for m in ("a.onnx", "b.onnx"):
        f = tmp_path / (m + ".json")
        f.write_text(json.dumps(BenchReport(model=m, suite="corl2017").to_json()))
        files.append(str(f))
    r = subprocess.run([sys.executable, "experiments/bench_tables.py"] + files, capture_output=True, text=True,
                       cwd=root, timeout=120)
    assert r.returncode != 0 and "different models" in r.stderr
