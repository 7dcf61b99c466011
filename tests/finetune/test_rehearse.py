"""Rehearsal (finetune/rehearse.py), the closed-loop check's plumbing (finetune/simcheck.py) and the
rehearsal-set packer, on tiny synthetic runs and a tiny cil."""
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from ft_synth import write_run

torch = pytest.importorskip("torch")
from finetune import rehearse, simcheck  # noqa: E402
from finetune.cli import main as cli_main  # noqa: E402
from finetune.train import TrainConfig, train  # noqa: E402
from inference.errors import UserError  # noqa: E402

pytestmark = pytest.mark.needs_torch

TINY = (("width", 0.125), ("image_fc", (32, 32)), ("speed_fc", (8, 8)), ("join_fc", 32),
        ("branch_fc", (16, 16)), ("speed_head_fc", (16, 16)))
PATTERN = [2] * 12 + [3] * 8 + [2] * 4 + [4] * 8 + [5] * 8  # 40 frames, FOLLOW-heavy, every command
NEW_PATTERN = [2] * 30 + [5] * 10  # new data without a single turn: what made the turn branches forget


@pytest.fixture(scope="module")
def zoo(tmp_path_factory):
    """A tiny model trained on 'old' runs, shipped as zoo/m.onnx with its rehearsal set in zoo/m/rehearsal."""
    root = tmp_path_factory.mktemp("reh")
    for i in range(5):
        write_run(root / "old" / ("r%d" % i), PATTERN, seed=i)
    for i in range(2):
        write_run(root / "new" / ("n%d" % i), NEW_PATTERN, seed=20 + i)
    train(TrainConfig(data=(str(root / "old"),), out=str(root / "base"), arch="cil", arch_overrides=TINY, epochs=2,
                      batch_size=16, lr=3e-3, progress=False, threads=1, augment="none", seed=0))
    (root / "zoo").mkdir()
    shutil.copy(root / "base" / "model.onnx", root / "zoo" / "m.onnx")
    assert cli_main(["rehearsal-set", "--model", str(root / "zoo" / "m.onnx"), "--data", str(root / "old"),
                     "--out", str(root / "zoo" / "m" / "rehearsal"), "--frames", "60", "--val-frames", "40",
                     "--seed", "0"]) == 0
    return root


def test_quotas_share_equally_and_hand_a_scarce_commands_share_to_the_others():
    assert rehearse.quotas({2: 1000, 3: 1000, 4: 1000, 5: 1000}, 400) == {2: 100, 3: 100, 4: 100, 5: 100}
    assert rehearse.quotas({2: 1000, 3: 10, 4: 1000, 5: 0}, 400) == {2: 195, 3: 10, 4: 195, 5: 0}
    assert sum(rehearse.quotas({2: 5, 3: 5, 4: 5, 5: 5}, 400).values()) == 20  # fewer frames than asked: all


def test_the_packed_set_is_balanced_by_command_at_the_input_size_with_the_models_held_out_runs(zoo):
    reh = zoo / "zoo" / "m" / "rehearsal"
    doc = json.loads((reh / "rehearsal.json").read_text())
    assert doc["input_size"] == [88, 200]
    train_pc = doc["splits"]["train"]["per_command"]
    # 4 training runs hold FOLLOW 64, each turn 32: an equal share of ~60 is ~15 each, FOLLOW not dominant.
    assert max(train_pc.values()) - min(train_pc.values()) <= 10, train_pc
    assert 40 <= doc["splits"]["train"]["frames"] <= 80
    held = doc["split"]["held_out"]
    assert len(held) == 1 and doc["splits"]["val"]["runs"] == 1
    # The held-out run is the one finetune's own split (same data, fraction, seed) keeps out of training.
    from finetune.data import scan_groups
    from finetune.sampling import split_units

    refs = scan_groups([zoo / "old"])
    assert held == [refs[i].name for i in split_units([r.rows for r in refs], 0.2, 0)]
    # Frames are stored cropped and resized: 200x88 JPEGs read back with crop 0.
    run = next((reh / "val").iterdir())
    meta = json.loads((run / "meta.json").read_text())
    assert meta["camera"]["crop_top"] == 0 and meta["camera"]["width"] == 200
    import cv2

    assert cv2.imread(str(next((run / "frames").iterdir()))).shape == (88, 200, 3)


def test_mixer_adds_a_command_balanced_rehearsal_share_to_every_batch():
    command = np.array([2] * 70 + [3] * 10 + [4] * 10 + [5] * 10)
    mixer = rehearse.Mixer(command, offset=1000, per_batch=8, rng=np.random.default_rng(0))
    batches = mixer.extend([list(range(i, i + 8)) for i in range(0, 80, 8)])
    assert all(len(b) == 16 and b[:8] == list(range(i * 8, i * 8 + 8)) for i, b in enumerate(batches))
    drawn = np.array([p - 1000 for b in batches for p in b[8:]])
    counts = np.bincount(command[drawn], minlength=6)[2:]
    assert list(counts) == [20, 20, 20, 20]  # 70% FOLLOW on file, a quarter each in the batches
    # Each turn pool (10 frames) is used up before any of its frames repeats.
    left = drawn[command[drawn] == 3]
    assert len(set(left[:10].tolist())) == 10
    # Single-command batches get rehearsal frames of the same command.
    same = mixer.extend([[0, 1], [75, 76]], command=np.concatenate([command[:80], command]))
    assert set(command[np.array(same[1][2:]) - 1000]) == {3}


def test_rehearsal_count_keeps_a_new_frame_and_rejects_a_bad_ratio():
    assert rehearse.rehearsal_count(32, 0.5) == 16
    assert rehearse.rehearsal_count(4, 0.99) == 3
    with pytest.raises(UserError, match="--rehearse-ratio"):
        rehearse.rehearsal_count(32, 1.0)


def test_auto_finds_the_set_beside_the_model_and_none_turns_it_off(zoo, tmp_path):
    model = zoo / "zoo" / "m.onnx"
    assert rehearse.resolve("auto", str(model)) == zoo / "zoo" / "m" / "rehearsal"
    assert rehearse.resolve("none", str(model)) is None
    alone = tmp_path / "m.onnx"
    shutil.copy(model, alone)
    assert rehearse.resolve("auto", str(alone)) is None  # nothing beside a copy: plain fine-tuning
    with pytest.raises(UserError, match="no such folder"):
        rehearse.resolve(str(tmp_path / "missing"), str(model))


def test_the_bundled_model_ships_its_rehearsal_set():
    p = rehearse.bundled_dir()
    if not rehearse.is_set(p):
        pytest.skip("models/zoo/cil_sim/rehearsal not built in this tree")
    doc = json.loads((p / "rehearsal.json").read_text())
    assert doc["input_size"] == [88, 200] and doc["splits"]["val"]["frames"] > 0
    size = sum(f.stat().st_size for f in p.rglob("*") if f.is_file())
    assert size < 20e6  # "a few MB" in the repository


@pytest.fixture(scope="module")
def rehearsed(zoo, tmp_path_factory):
    out = tmp_path_factory.mktemp("ft") / "ft"
    run, calls = _fake_bench([6, 8])  # --check-sim with a stand-in for the sitl bench process
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(simcheck, "run_process", run)
        report = train(TrainConfig(data=(str(zoo / "new"),), out=str(out), init=str(zoo / "zoo" / "m.onnx"),
                                   epochs=2, batch_size=16, progress=False, threads=1, augment="none", split_block=10,
                                   check_sim=True))
    return out, report, calls


def test_finetune_rehearses_the_set_beside_the_model_and_reports_the_original_data(rehearsed):
    out, report, _ = rehearsed
    reh = report["rehearsal"]
    assert reh["per_batch"] == 8 and reh["source"].startswith("rehearsal set")
    # The new data has no turn; the rehearsal frames bring every command into training.
    assert all(reh["train_summary"]["per_command"][c] > 0 for c in ("LEFT", "RIGHT", "STRAIGHT"))
    for when in ("before", "after"):
        assert reh[when]["per_command"]["LEFT"]["n"] > 0 and "loss" in reh[when]["per_command"]["RIGHT"]
    # Twice the steps of plain fine-tuning: half of every batch is rehearsal.
    steps = sum(report["threads"]["steps_per_threads"].values())
    assert report["train_frames"] == pytest.approx(steps * 16, abs=16)
    md = (out / "report.md").read_text()
    assert "held-out original data" in md and "## Rehearsal" in md
    assert json.loads((out / "report.json").read_text())["rehearsal"]["val_summary"]["frames"] > 0


def test_the_kept_epoch_is_chosen_on_new_and_original_validation_together(rehearsed):
    _, report, _ = rehearsed
    scores = [0.5 * (h["val"]["loss"] + h["val_original"]["loss"]) for h in report["history"]]
    assert report["best_epoch"] == 1 + int(np.argmin(scores))


def test_worse_branches_names_the_command_and_the_data():
    def ev(losses):
        return {"per_command": {n: ({"n": 5, "loss": v, "steer_mae": v} if v is not None else {"n": 0})
                                for n, v in zip(("FOLLOW", "LEFT", "RIGHT", "STRAIGHT"), losses)}}

    lines = rehearse.worse_branches(ev([0.10, 0.10, 0.10, None]), ev([0.05, 0.20, 0.104, None]), "original data")
    assert len(lines) == 1 and lines[0].startswith("LEFT branch got worse on original data: validation loss "
                                                   "0.1000 -> 0.2000 (+100%)")


def test_plain_finetune_flags_exactly_the_branches_whose_validation_loss_rose(zoo, tmp_path):
    report = train(TrainConfig(data=(str(zoo / "new"),), out=str(tmp_path / "ft"), init=str(zoo / "zoo" / "m.onnx"),
                               epochs=3, batch_size=16, lr=3e-3, progress=False, threads=1, augment="none",
                               split_block=10, rehearse="none", val_data=(str(zoo / "old" / "r1"),),
                               accept_worse=True))  # worse branches are the point: kept, so the report is read
    assert report["rehearsal"] is None
    before, after = report["before"]["per_command"], report["after"]["per_command"]
    flagged = [w.split()[0] for w in report["warnings"] if "branch got worse" in w]
    assert flagged == [c for c in ("FOLLOW", "LEFT", "RIGHT", "STRAIGHT")
                       if "loss" in after[c] and after[c]["loss"] > 1.05 * before[c]["loss"]]


# -- --check-sim ---------------------------------------------------------------------------------------------

def test_the_bench_command_is_one_sitl_bench_accepts(tmp_path):
    from sitl.cli import build_parser

    p = simcheck.SimPlan(["sim_highcam", "sim"], ["town1"], ["clear_noon", "wet_noon"], 1)
    cmd = simcheck.bench_command(tmp_path / "m.onnx", "sim_highcam", p, tmp_path / "b")
    assert cmd[1:4] == ["-m", "sitl", "bench"]
    args = build_parser().parse_args(cmd[3:])
    assert args.vehicle == "sim_highcam" and args.weathers == "clear_noon,wet_noon" and args.episodes_per_task == 1


def test_plan_takes_the_new_datas_vehicle_town_and_weathers_and_adds_the_original_vehicle(tmp_path):
    for i, (veh, wx) in enumerate((("sim_highcam", "wet_noon"), ("sim_highcam", "clear_noon"), ("sim", "wet_noon"))):
        d = tmp_path / ("r%d" % i)
        d.mkdir()
        (d / "meta.json").write_text(json.dumps({"vehicle": veh, "town": "town2", "weather": wx}))
    p = simcheck.plan([str(tmp_path / ("r%d" % i)) for i in range(3)], old_vehicle="sim")
    assert p.vehicles == ["sim_highcam", "sim"] and p.towns == ["town2"] and p.weathers == ["wet_noon", "clear_noon"]
    assert simcheck.plan([], old_vehicle="sim").vehicles == ["sim"]


def _fake_bench(successes):
    """A stand-in for the sitl bench process: writes bench.json with the given successes per call."""
    calls = []

    def run(cmd, **kw):
        out = Path(cmd[cmd.index("--out") + 1])
        out.mkdir(parents=True)
        s = successes[len(calls)]
        calls.append(cmd)
        rows = [{"task": t, "town": "town1", "weather": "clear_noon", "episodes": 2, "success": min(2, max(0, s - 2 * k))}
                for k, t in enumerate(("straight", "one_turn", "navigation", "navigation_dynamic"))]
        (out / "bench.json").write_text(json.dumps({"table": rows}))
        return subprocess.CompletedProcess(cmd, 0, "ok", None)

    return run, calls


def test_check_benches_both_models_on_both_vehicles_and_reports_a_closed_loop_loss(tmp_path):
    run, calls = _fake_bench([7, 8, 8, 5])
    p = simcheck.SimPlan(["sim_highcam", "sim"], ["town1"], ["clear_noon"], 2)
    sim = simcheck.check(tmp_path / "before.onnx", tmp_path / "after.onnx", p, tmp_path, runner=run)
    assert [c[c.index("--model") + 1] for c in calls] == [str(tmp_path / x) for x in
                                                          ("before.onnx", "after.onnx", "before.onnx", "after.onnx")]
    hc, orig = sim["runs"]
    assert (hc["before"]["success"], hc["after"]["success"], hc["after"]["episodes"]) == (7, 8, 8)
    assert simcheck.warnings(sim) == ["closed loop got worse on sim: 8/8 -> 5/8 episodes"]
    md = "\n".join(simcheck.report_lines(sim))
    assert "| sim_highcam | 88% (7/8) | 100% (8/8) |" in md and "| sim | 100% (8/8) | 62% (5/8) |" in md


def test_check_sim_benches_the_init_file_and_the_new_model_and_puts_both_rates_in_the_report(rehearsed, zoo):
    out, report, calls = rehearsed
    models = [c[c.index("--model") + 1] for c in calls]
    # the candidate is benched where it waits for the gate's verdict (OUT/.pending), then moves to OUT
    assert models == [str(zoo / "zoo" / "m.onnx"), str(out / ".pending" / "model.onnx")]
    assert report["sim_check"]["runs"][0]["after"]["command"].split("--model ")[1].startswith(str(out / "model.onnx"))
    assert [c[c.index("--vehicle") + 1] for c in calls] == ["test", "test"]  # the new runs' meta.json vehicle
    run = report["sim_check"]["runs"][0]
    assert (run["before"]["success"], run["after"]["success"]) == (6, 8)
    assert "| test | 75% (6/8) | 100% (8/8) |" in (out / "report.md").read_text()


def test_a_failing_bench_is_one_line_naming_the_model(tmp_path):
    def run(cmd, **kw):
        return subprocess.CompletedProcess(cmd, 2, "sitl bench: no such vehicle config\n", None)

    p = simcheck.SimPlan(["nope"], ["town1"], ["clear_noon"], 1)
    with pytest.raises(UserError, match=r"sitl bench of .*m.onnx failed \(exit 2: sitl bench: no such vehicle"):
        simcheck.run_bench(tmp_path / "m.onnx", "nope", p, tmp_path / "b", runner=run)


def test_finetune_does_not_import_sitl():
    import ast

    for name in ("rehearse.py", "simcheck.py", "train.py", "cli.py"):
        tree = ast.parse((Path(rehearse.__file__).parent / name).read_text())
        mods = [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)] + \
               [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
        assert not [m for m in mods if m and m.split(".")[0] == "sitl"], name


def test_an_original_vehicle_that_is_no_config_here_is_not_benched(tmp_path):
    d = tmp_path / "r0"
    d.mkdir()
    (d / "meta.json").write_text(json.dumps({"vehicle": "sim_highcam", "town": "town1", "weather": "wet_noon"}))
    assert simcheck.plan([str(d)], old_vehicle="a_truck_nobody_has").vehicles == ["sim_highcam"]


def test_a_failed_bench_still_leaves_the_model_and_the_report_then_exits_with_its_line(zoo, tmp_path):
    def run(cmd, **kw):
        return subprocess.CompletedProcess(cmd, 2, "sitl: error: no camera\n", None)

    out = tmp_path / "ft"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(simcheck, "run_process", run)
        with pytest.raises(UserError, match=r"^--check-sim: sitl bench of .* failed \(exit 2: sitl: error: no camera\)"):
            train(TrainConfig(data=(str(zoo / "new"),), out=str(out), init=str(zoo / "zoo" / "m.onnx"), epochs=1,
                              batch_size=16, progress=False, threads=1, augment="none", split_block=10,
                              rehearse="none", check_sim=True))
    assert (out / "model.onnx").is_file()
    md = (out / "report.md").read_text()
    assert "| test | failed | failed |" in md and "**Warning:** --check-sim: sitl bench of" in md


@pytest.mark.slow
def test_check_sim_runs_the_real_sitl_bench_before_and_after(zoo, tmp_path):
    """The real child process (python -m sitl bench) on the tiny model: 4 short episodes each."""
    out = tmp_path / "ft"
    report = train(TrainConfig(data=(str(zoo / "new"),), out=str(out), init=str(zoo / "zoo" / "m.onnx"), epochs=1,
                               batch_size=16, progress=False, threads=1, augment="none", split_block=10,
                               check_sim=True, check_sim_vehicle="sim", check_sim_weathers="clear_noon"))
    run = report["sim_check"]["runs"]
    assert [r["vehicle"] for r in run] == ["sim"]  # the rehearsal set's vehicle "test" is no config: skipped
    for when in ("before", "after"):
        assert run[0][when]["episodes"] == 4 and (out / ("sim_%s_sim" % when) / "bench.json").is_file()
    assert "| sim | " in (out / "report.md").read_text()
