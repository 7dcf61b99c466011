"""A fine-tune is judged against its init (issue 30 item 3): worse on held-out frames of the new data, it
writes no model.onnx (the candidate goes to OUT/rejected/ with its report) and exits non-zero, unless
--accept-worse; splits that leave a command untrained or hold out most of the data are errors naming the
fix, and the split is keyed on run names. On-policy frames (item 2): takeovers and the seconds before them
weigh --intervention-weight, and frames the model drove train no speed. Tiny cil on tiny synthetic runs."""
import json
from pathlib import Path

import numpy as np
import pytest
from ft_synth import synth_image, write_run

from finetune.sampling import check_split, split_units, takeover_lead_in
from inference.errors import UserError
from inference.recording import LabelRow, RunWriter

torch = pytest.importorskip("torch")
from finetune.cli import main as cli_main  # noqa: E402
from finetune.train import Rejected, TrainConfig, train, training_term_mask  # noqa: E402

pytestmark = pytest.mark.needs_torch

TINY = (("width", 0.125), ("image_fc", (32, 32)), ("speed_fc", (8, 8)), ("join_fc", 32),
        ("branch_fc", (16, 16)), ("speed_head_fc", (16, 16)))
PATTERN = [2] * 12 + [3] * 8 + [2] * 4 + [4] * 8 + [5] * 8  # 40 frames, every command


@pytest.fixture(scope="module")
def init_model(tmp_path_factory):
    """A tiny cil that has learnt the synthetic task (as test_train's), and new runs of the same task."""
    root = tmp_path_factory.mktemp("gate")
    for i in range(3):
        write_run(root / "old" / ("r%d" % i), PATTERN, seed=i)
    for i in range(3):
        write_run(root / "new" / ("n%d" % i), PATTERN, seed=10 + i)
    out = root / "init"
    train(TrainConfig(data=(str(root / "old"),), out=str(out), arch="cil", arch_overrides=TINY, epochs=6,
                      batch_size=16, lr=3e-3, progress=False, val_fraction=0.3, threads=1, augment="none"))
    return root, out / "model.onnx"


def finetune_cfg(root, init, out, **kw):
    base = dict(data=(str(root / "new"),), out=str(out), init=str(init), epochs=1, batch_size=16, progress=False,
                val_fraction=0.3, threads=1, rehearse="none", augment="none")
    base.update(kw)
    return TrainConfig(**base)


def test_a_worse_fine_tune_writes_no_model_and_goes_to_rejected(init_model, tmp_path):
    root, init = init_model
    out = tmp_path / "ft"
    with pytest.raises(Rejected) as err:
        train(finetune_cfg(root, init, out, lr=0.5))  # Adam at 0.5: the weights are thrown far off
    msg = str(err.value)
    assert msg.startswith("fine-tune rejected, worse than its init: ") and "--accept-worse" in msg
    assert str(out / "rejected") in msg and "\n" not in msg
    assert not (out / "model.onnx").exists() and not (out / "ckpt.pt").exists()
    assert sorted(p.name for p in out.iterdir()) == ["rejected"]  # no resume.pt, no .pending left
    assert sorted(p.name for p in (out / "rejected").iterdir()) == ["ckpt.pt", "curves.png", "model.onnx",
                                                                   "report.json", "report.md"]
    report = json.loads((out / "rejected" / "report.json").read_text())
    gate = report["gate"]
    assert gate["accepted"] is False and gate["folder"] == "rejected" and gate["reasons"]
    assert report["after"]["loss"] > report["before"]["loss"]
    assert any("branch got worse on held-out frames of the new data" in r for r in gate["reasons"])
    assert "**Gate: refused**" in (out / "rejected" / "report.md").read_text()


def test_the_cli_exits_non_zero_in_one_line_and_accept_worse_keeps_the_model(init_model, tmp_path, capsys):
    root, init = init_model
    args = ["--data", str(root / "new"), "--init", str(init), "--epochs", "1", "--batch-size", "16", "--lr", "0.5",
            "--val-fraction", "0.3", "--threads", "1", "--rehearse", "none", "--augment", "none", "--no-progress",
            "-q"]
    assert cli_main(args + ["--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("finetune: error: fine-tune rejected") and "Traceback" not in err[0]
    assert not (tmp_path / "a" / "model.onnx").exists()
    assert cli_main(args + ["--out", str(tmp_path / "b"), "--accept-worse"]) == 0
    assert (tmp_path / "b" / "model.onnx").is_file() and not (tmp_path / "b" / "rejected").exists()
    report = json.loads((tmp_path / "b" / "report.json").read_text())
    assert report["gate"]["accepted"] is True and report["gate"]["reasons"] and report["gate"]["accept_worse"]
    assert not (tmp_path / "b" / ".pending").exists()


def test_a_better_fine_tune_passes_the_gate(init_model, tmp_path):
    root, init = init_model
    report = train(finetune_cfg(root, init, tmp_path / "ft", epochs=3, lr=1e-3))
    assert report["gate"] == {"accepted": True, "reasons": [], "accept_worse": False, "folder": "."}
    assert (tmp_path / "ft" / "model.onnx").is_file() and not (tmp_path / "ft" / "rejected").exists()


def test_the_closed_loop_half_of_the_gate(init_model, tmp_path, monkeypatch):
    """--check-sim: fewer closed-loop successes than the init is a refusal, even where held-out frames
    improved (sitl bench replaced by a stand-in reporting 4/4 before and 2/4 after)."""
    from finetune import simcheck

    root, init = init_model
    calls = []

    def bench(cmd, **kw):
        out = Path(cmd[cmd.index("--out") + 1])
        out.mkdir(parents=True)
        ok = 4 if "sim_before" in out.name else 2
        calls.append(out.name)
        (out / "bench.json").write_text(json.dumps({"table": [{"task": "navigation", "success": ok, "episodes": 4}]}))
        return type("P", (), {"returncode": 0, "stdout": ""})()

    monkeypatch.setattr(simcheck, "run_process", bench)
    with pytest.raises(Rejected) as err:
        train(finetune_cfg(root, init, tmp_path / "ft", epochs=3, lr=1e-3, check_sim=True, check_sim_vehicle="sim"))
    assert "closed loop got worse on sim: 4/4 -> 2/4 episodes" in str(err.value)
    assert sorted(calls) == ["sim_after_sim", "sim_before_sim"]
    rejected = tmp_path / "ft" / "rejected"
    assert (rejected / "model.onnx").is_file() and (rejected / "sim_after_sim" / "bench.json").is_file()
    assert not (tmp_path / "ft" / "model.onnx").exists()


# -- the split -------------------------------------------------------------------------------------------------

def test_the_split_is_keyed_on_run_names_not_their_order_or_place():
    names = ["rec/run_%03d" % i for i in range(10)]
    sizes = [100] * 10
    held = {names[i] for i in split_units(sizes, 0.2, 0, names)}
    rev = names[::-1]
    assert {rev[i] for i in split_units(sizes, 0.2, 0, rev)} == held
    moved = ["/data/other/disk/recordings_2/" + n.split("/")[1] for n in names]  # the same runs copied elsewhere
    assert {names[i] for i in split_units(sizes, 0.2, 0, moved)} == held
    assert len(held) == 2
    # given in name order, the split is the one the seeded draw over the runs' order always made
    old = {names[i] for i in np.random.default_rng(0).permutation(10)[:2]}
    assert held == old


def test_the_split_keeps_every_command_on_the_training_side():
    names = ["r%d" % i for i in range(5)]
    follow = {2: 40, 3: 0, 4: 0, 5: 0}
    only_right = {2: 10, 3: 0, 4: 30, 5: 0}
    cmds = [follow, follow, follow, follow, only_right]
    for seed in range(20):  # whatever the draw, the only run with RIGHT frames trains
        assert 4 not in split_units([40] * 5, 0.4, seed, names, cmds)
    with pytest.raises(UserError) as err:  # two runs, each the only one with a command: nothing can be held out
        split_units([40, 40], 0.2, 0, ["a", "b"], [{2: 20, 3: 20}, {2: 20, 4: 20}])
    assert "no run/episode of the 2 can be held out" in str(err.value) and "--split-block" in str(err.value)


def test_check_split_names_the_fix(caplog):
    with pytest.raises(UserError) as err:
        check_split({"FOLLOW": 50, "LEFT": 10, "RIGHT": 0, "STRAIGHT": 5},
                    {"FOLLOW": 10, "LEFT": 2, "RIGHT": 8, "STRAIGHT": 1}, "held out r2", explicit_val=False)
    assert "leaves RIGHT with no training frames (all 8 are held out: held out r2)" in str(err.value)
    assert "--split-block" in str(err.value) and "--val-data" in str(err.value)
    # --val-data is the user's choice (e.g. original data, to measure forgetting): a warning, not an error
    check_split({"FOLLOW": 50, "LEFT": 10, "RIGHT": 0, "STRAIGHT": 5},
                {"FOLLOW": 10, "LEFT": 2, "RIGHT": 8, "STRAIGHT": 1}, "--val-data v", explicit_val=True)
    assert "no RIGHT frames in --data, 8 in --val-data" in caplog.text
    with pytest.raises(UserError) as err:
        check_split({"FOLLOW": 200, "LEFT": 20, "RIGHT": 10, "STRAIGHT": 6},
                    {"FOLLOW": 400, "LEFT": 40, "RIGHT": 30, "STRAIGHT": 18}, "held out r1", explicit_val=False)
    assert "holds out most of the data (488 of 724 frames" in str(err.value) and "--val-fraction" in str(err.value)
    check_split({"FOLLOW": 10, "LEFT": 0}, {"FOLLOW": 50, "LEFT": 0}, "--val-data v", explicit_val=True)  # chosen


def test_a_split_holding_out_most_of_the_frames_is_refused_before_training(tmp_path):
    # r0: 100 rows, 10 labelled; r1: 20 labelled. Row counts let r1 be held out; its 20 frames are 2/3.
    write_run(tmp_path / "d" / "r0", [2, 3, 4, 5, 2] * 2 + [None] * 90, seed=0)
    write_run(tmp_path / "d" / "r1", [2, 3, 4, 5] * 5, seed=1)
    with pytest.raises(UserError) as err:
        train(TrainConfig(data=(str(tmp_path / "d"),), out=str(tmp_path / "o"), arch="cil", arch_overrides=TINY,
                          epochs=1, progress=False, threads=1))
    assert "holds out most of the data (20 of 30 frames" in str(err.value)
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


def test_a_split_that_would_hold_out_a_commands_only_frames_is_refused_before_training(tmp_path):
    """Two runs, LEFT only in one and RIGHT only in the other (the issue's 0 RIGHT / 0 STRAIGHT training
    frames): no whole-run split trains every command, so the run stops before loading a frame."""
    write_run(tmp_path / "d" / "r0", [2] * 10 + [3] * 10, seed=0)
    write_run(tmp_path / "d" / "r1", [2] * 10 + [4] * 10, seed=1)
    with pytest.raises(UserError) as err:
        train(TrainConfig(data=(str(tmp_path / "d"),), out=str(tmp_path / "o"), arch="cil", arch_overrides=TINY,
                          epochs=1, progress=False, threads=1))
    msg = str(err.value)
    assert "no run/episode of the 2 can be held out" in msg and "--split-block 10" in msg and "--val-data" in msg
    # the fix it names works: blocks of 10 frames keep both turns on the training side
    report = train(TrainConfig(data=(str(tmp_path / "d"),), out=str(tmp_path / "o2"), arch="cil", arch_overrides=TINY,
                               epochs=1, progress=False, threads=1, split_block=10, export=False))
    assert all(report["train_summary"]["per_command"][c] > 0 for c in ("LEFT", "RIGHT"))


# -- on-policy frames --------------------------------------------------------------------------------------------

def test_takeover_lead_in_is_the_window_before_each_takeover_within_its_run():
    t = np.arange(12) * 0.5
    iv = np.zeros(12, bool)
    iv[[4, 5, 9]] = True
    group = np.array([0] * 8 + [1] * 4)
    driven = ~iv
    lead = takeover_lead_in(t, iv, group, 1.0, driven)
    # takeover at frame 4 (t 2.0): frames 2, 3 (t 1.0, 1.5); at frame 9 (run 1 starts at frame 8): frame 8 only
    assert list(np.flatnonzero(lead)) == [2, 3, 8]
    assert not takeover_lead_in(t, iv, group, 0.0, driven).any()
    driven[2] = False  # the model was not driving at frame 2 (a human drove before autonomy): the look back stops
    assert list(np.flatnonzero(takeover_lead_in(t, iv, group, 1.0, driven))) == [3, 8]


def _dagger_run(path: Path) -> Path:
    """Like sitl collect --policy: the model drives, the expert labels every frame and takes over in 20..24."""
    rng = np.random.default_rng(0)
    with RunWriter(path, {"width": 160, "height": 120, "crop_top": 20, "crop_bottom": 10}, "test",
                   extra_meta={"driver": {"policy": "m.onnx"}}) as w:
        for i in range(40):
            w.write(synth_image(0.0, rng), LabelRow(t_s=i * 0.1, steer=0.0, throttle=0.4, speed_mps=2.0, command=2,
                                                    source="expert", intervention=20 <= i < 25))
    return path


def test_on_policy_frames_train_no_speed_and_takeovers_weigh_more(tmp_path):
    from finetune.data import load_frames
    from inference.metadata import ModelMetadata

    fs = load_frames([_dagger_run(tmp_path / "dagger")], ModelMetadata(architecture="cil", arch_config={}))
    assert int(fs.interventions().sum()) == 5 and int(fs.policy_driven().sum()) == 35
    cfg = TrainConfig(data=("x",), out="o", init="m.onnx", intervention_weight=3.0, takeover_window_s=1.0)
    mask = training_term_mask(fs, cfg)
    takeover = np.arange(20, 25)
    lead = np.arange(10, 20)  # t 1.0..1.9: within 1 s before t 2.0
    assert np.all(mask[takeover] == 3.0)  # the expert drove: every term, weighed 3
    assert np.all(mask[lead, :3] == 3.0) and np.all(mask[lead, 3] == 0.0)  # the model drove: no speed term
    rest = np.setdiff1d(np.arange(40), np.r_[takeover, lead])
    assert np.all(mask[rest, :3] == 1.0) and np.all(mask[rest, 3] == 0.0)


def test_a_truck_run_weighs_the_takeover_and_skips_the_models_own_rows(tmp_path):
    """drive --record: the policy's rows are its own output (skipped), the human's takeover rows train with
    every term at the weight, the driving before autonomy as usual."""
    from finetune.data import load_frames
    from inference.metadata import ModelMetadata

    rng = np.random.default_rng(0)
    with RunWriter(tmp_path / "truck", {"width": 160, "height": 120}, "test") as w:
        for i in range(30):
            source, iv = ("policy", False) if 10 <= i < 20 else ("human", 20 <= i < 25)
            w.write(synth_image(0.0, rng), LabelRow(t_s=i * 0.1, steer=0.1, throttle=0.3, speed_mps=1.5, command=2,
                                                    source=source, intervention=iv))
    fs = load_frames([tmp_path / "truck"], ModelMetadata(architecture="cil", arch_config={}))
    assert len(fs) == 20 and fs.summary.skipped["policy_rows"] == 10
    mask = training_term_mask(fs, TrainConfig(data=("x",), out="o", init="m.onnx"))
    weighted = np.flatnonzero(mask[:, 0] == 3.0)
    assert list(weighted) == list(range(10, 15))  # the takeover (the rows before it were the policy's: skipped)
    assert np.all(mask[:, 3] > 0)  # the human drove every row that is left


class Killed(BaseException):
    """Stands for SIGKILL in process: nothing after it runs."""


@pytest.mark.parametrize("lr, accepted", [(1e-3, True), (0.5, False)])
def test_a_run_killed_before_the_verdict_leaves_no_model_and_resumes_to_it(init_model, tmp_path, monkeypatch, lr,
                                                                          accepted):
    import finetune.train as train_mod
    from finetune.train import load_resume, resumed_config

    root, init = init_model
    out = tmp_path / "ft"

    def killed(*a, **kw):
        raise Killed()

    with monkeypatch.context() as mp:
        mp.setattr(train_mod, "place_outputs", killed)
        with pytest.raises(Killed):
            train(finetune_cfg(root, init, out, epochs=3, lr=lr))
    # everything waits in .pending; OUT has no model.onnx, and resume.pt says the run is not done
    assert not (out / "model.onnx").exists() and (out / ".pending" / "model.onnx").is_file()
    assert (out / "resume.pt").is_file()
    doc = load_resume(str(out))
    if accepted:
        report = train(resumed_config(doc, str(out)), resume=doc)
        assert report["gate"]["accepted"] and (out / "model.onnx").is_file() and (out / "ckpt.pt").is_file()
    else:
        with pytest.raises(Rejected):
            train(resumed_config(doc, str(out)), resume=doc)
        assert not (out / "model.onnx").exists() and (out / "rejected" / "ckpt.pt").is_file()
    assert not (out / ".pending").exists() and not (out / "resume.pt").exists()
