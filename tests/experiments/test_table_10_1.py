"""experiments/table_10_1.py: the Table 10-1 layout from sitl bench reports (success, pace, speed ratio)."""
import importlib.util
import json
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "experiments" / "table_10_1.py"


def _module():
    spec = importlib.util.spec_from_file_location("table_10_1", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _ep(task, town, weather, start, success, pace, speed, outcome="success"):
    return {"task": task, "town": town, "weather": weather, "start": start, "goal": "G", "success": success,
            "outcome": outcome, "pace": pace if success else None, "mean_speed_mps": speed,
            "expert_mean_speed_mps": 2.0}


def _write(path, eps):
    path.write_text(json.dumps({"episodes": eps}), encoding="utf-8")
    return path


def test_cells_merge_reports_by_glob_and_count_an_episode_once(tmp_path):
    t = _module()
    _write(tmp_path / "sc_t1.json", [_ep("straight", "town1", "clear_noon", "A", True, 0.8, 1.6),
                                     _ep("straight", "town1", "clear_noon", "B", False, None, 1.0, "timeout")])
    # a rerun of episode B (same task, town, weather, start, goal) replaces the first one
    _write(tmp_path / "sc_t1_rerun.json", [_ep("straight", "town1", "clear_noon", "B", True, 0.6, 1.2)])
    _write(tmp_path / "sc_t3.json", [_ep("navigation", "town3", "wet_cloudy_noon", "C", False, None, 0.5,
                                         "offroad")])
    out = tmp_path / "table.md"
    assert t.main(["--out", str(out), "sc=%s" % (tmp_path / "sc_*.json")]) == 0
    text = out.read_text(encoding="utf-8")
    rows = {line.split("|")[2].strip(): line for line in text.splitlines() if line.startswith("| sc |")}
    header = text.splitlines()[0]
    assert "T1W1" in header and "T3W2" in header and "T2W1" not in header  # only the conditions run
    assert "100% (2/2) · 0.70 / 0.70" in rows["straight"]  # pace mean of 0.8, 0.6; speed (1.6+1.2)/2/2
    assert "0% (0/1) · - / 0.25" in rows["navigation"]
    assert "sc T3W2 (wet_cloudy_noon): 1 episodes; failures: 1 offroad" in text


def test_a_missing_report_is_one_clear_error(tmp_path):
    t = _module()
    try:
        t.main(["sc=%s" % (tmp_path / "none_*.json")])
    except SystemExit as exc:
        assert "no bench report matches" in str(exc)
    else:
        raise AssertionError("expected SystemExit")


def test_weathers_keeps_only_those_episodes_of_a_full_run(tmp_path, capsys):
    t = _module()
    _write(tmp_path / "run.json", [_ep("straight", "town1", "clear_noon", "A", True, 0.9, 1.8),
                                   _ep("straight", "town1", "wet_noon", "A", False, None, 1.0, "offroad"),
                                   _ep("straight", "town1", "wet_cloudy_noon", "A", True, 0.7, 1.4)])
    assert t.main(["--weathers", "clear_noon,wet_cloudy_noon", "cil=%s" % (tmp_path / "run.json")]) == 0
    text = capsys.readouterr().out
    rows = {line.split("|")[2].strip(): line for line in text.splitlines() if line.startswith("| cil |")}
    assert "100% (1/1) · 0.90 / 0.90" in rows["straight"]  # T1W1 holds clear_noon only, not wet_noon's failure
    assert "100% (1/1) · 0.70 / 0.70" in rows["straight"]  # T1W2: wet_cloudy_noon
    assert "offroad" not in text
