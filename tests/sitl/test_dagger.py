"""sitl collect --policy (sitl/dagger.py): on-policy runs labelled by the expert, the take-over rule, the
options' errors, and --skip-bench-routes."""
import argparse
import random
from pathlib import Path

import numpy as np
import pytest

from firmware_bridge.errors import UserError
from inference.recording import RunReader, find_runs
from sitl.bench import make_tasks
from sitl.collect import ManoeuvreCover, _pick_route, add_collect_args, bench_pairs, main_collect
from sitl.dagger import BACK_FRACTION, _TakeoverRule
from sitl.world import load_town

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "tests" / "data" / "tiny_cil.onnx"


def args(*argv):
    p = argparse.ArgumentParser()
    add_collect_args(p)
    return p.parse_args(list(argv))


def test_the_policy_drives_and_every_frame_it_saw_is_written_with_the_expert_label(tmp_path, capsys):
    out = tmp_path / "dagger"
    # The tiny fixture model drives badly: the expert takes over whenever it is 0.15 m off the lane centre.
    rc = main_collect(args("--policy", str(TINY), "--town", "town1", "--weathers", "clear_noon", "--episodes", "1",
                           "--seed", "3", "--out", str(out), "--takeover-lateral", "0.15", "--frames-per-episode", "300",
                           "--set", "governor.enabled=false"))
    assert rc == 0
    line = capsys.readouterr().out
    assert "sitl collect --policy: 1 episodes" in line
    runs = find_runs([out])
    assert len(runs) == 1
    run = RunReader(runs[0])
    rows = run.rows
    assert 40 <= len(rows) <= 301  # one row per drive step the policy ran, to the end of the episode (<= 15 s)
    t = np.array([r.t_s for r in rows])
    # A new frame at every 20 Hz step, never the same frame twice (sitl.bench.autopilot_dt_s).
    assert np.allclose(np.diff(t), 0.05, atol=0.011)
    assert all(r.source == "expert" and r.command in (2, 3, 4, 5) for r in rows)
    took = np.array([r.intervention for r in rows])
    assert 0 < took.sum() < len(rows)  # the policy drove part of it, the expert took over part of it
    meta = run.meta
    assert meta["driver"]["policy"] == str(TINY) and len(meta["driver"]["sha256_12"]) == 12
    assert meta["expert"]["noise_fraction"] == 0.0
    assert meta["driver"]["overrides"] == ["governor.enabled=false"]
    assert all(not r.perturbed for r in rows)


def test_takeover_rule_hands_back_within_a_third_and_counts_takeovers():
    rule = _TakeoverRule(0.0, 0.3, random.Random(0))
    seq = [0.0, 0.2, 0.31, 0.25, 0.12, 0.09, 0.0, -0.35, -0.05]
    drives = [rule.expert_drives(0.05 * i, lat) for i, lat in enumerate(seq)]
    assert drives == [False, False, True, True, True, False, False, True, False]
    assert rule.takeovers == 2 and BACK_FRACTION * 0.3 == pytest.approx(0.1)
    never = _TakeoverRule(0.0, 0.0, random.Random(0))
    assert not any(never.expert_drives(0.05 * i, 0.9) for i in range(20))


def test_expert_share_is_the_long_run_share_of_time_in_spells():
    rule = _TakeoverRule(0.3, 0.0, random.Random(1))
    drives = np.array([rule.expert_drives(0.05 * i, 0.0) for i in range(40000)])  # 2,000 s
    assert drives.mean() == pytest.approx(0.3, abs=0.06)
    switches = np.count_nonzero(np.diff(drives.astype(int)))
    assert switches < 40000 / 20  # spells of 1-3 s (20-60 steps), not step-by-step coin flips


def test_policy_option_errors_are_one_line(tmp_path):
    base = ["--town", "town1", "--episodes", "1", "--out", str(tmp_path / "o")]
    with pytest.raises(UserError, match="--policy .*no such model file"):
        main_collect(args("--policy", str(tmp_path / "missing.onnx"), *base))
    with pytest.raises(UserError, match="--expert-share 1"):
        main_collect(args("--policy", str(TINY), "--expert-share", "1", *base))
    with pytest.raises(UserError, match="drop --fps"):
        main_collect(args("--policy", str(TINY), "--fps", "10", *base))
    assert not (tmp_path / "o").exists()  # nothing half-written


def test_skip_bench_routes_keeps_the_benchmark_pairs_out():
    town = load_town("town1")
    avoid = bench_pairs(town, 3)
    assert {(t.start, t.goal) for t in make_tasks(town, "corl2017", 3, 0)} <= avoid
    cover = ManoeuvreCover(town, (), avoid)
    assert not set(cover.keys_of) & avoid and cover.keys_of
    rng = np.random.default_rng(0)
    for _ in range(20):
        r = _pick_route(town, rng, {}, (), avoid)
        assert (r.start.name, r.goal.name) not in avoid
    assert bench_pairs(town, 0) == set()


def test_traffic_and_a_lead_car_are_recorded(tmp_path, capsys):
    out = tmp_path / "traffic"
    rc = main_collect(args("--policy", str(TINY), "--town", "town1", "--weathers", "clear_noon", "--episodes", "1",
                           "--seed", "5", "--out", str(out), "--traffic", "3", "--lead-cars", "1",
                           "--frames-per-episode", "40"))
    assert rc == 0
    run = RunReader(find_runs([out])[0])
    assert run.meta["traffic"] == 3 and run.meta["lead_car"] is True
    assert "car ahead" in capsys.readouterr().out
