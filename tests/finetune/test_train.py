"""Training end to end on tiny synthetic runs with a tiny cil (seconds, not minutes)."""
import json
import math
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from ft_synth import write_run

torch = pytest.importorskip("torch")
from finetune.cli import main as cli_main  # noqa: E402
from finetune.train import TrainConfig, train  # noqa: E402

pytestmark = pytest.mark.needs_torch

TINY = (("width", 0.125), ("image_fc", (32, 32)), ("speed_fc", (8, 8)), ("join_fc", 32),
        ("branch_fc", (16, 16)), ("speed_head_fc", (16, 16)))
TINY_CLI = ["--arch", "cil", "--width", "0.125", "--arch-set", "image_fc=32,32", "--arch-set", "speed_fc=8,8",
            "--arch-set", "join_fc=32", "--arch-set", "branch_fc=16,16", "--arch-set", "speed_head_fc=16,16"]
PATTERN = [2] * 12 + [3] * 8 + [2] * 4 + [4] * 8 + [5] * 8  # 40 frames, every command


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    for i in range(3):
        write_run(root / ("r%d" % i), PATTERN, seed=i, perturbed_every=5)
    return root


def cfg(runs, out, **kw):
    base = dict(data=(str(runs),), out=str(out), arch="cil", arch_overrides=TINY, epochs=2, batch_size=16,
                lr=3e-3, progress=False, val_fraction=0.3, threads=1)
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="module")
def trained(runs, tmp_path_factory):
    out = tmp_path_factory.mktemp("trained") / "out"
    return out, train(cfg(runs, out, epochs=6, augment="none"))


def test_scratch_run_writes_every_output_and_the_runtime_loads_the_model(trained):
    out, report = trained
    assert sorted(p.name for p in out.iterdir()) == ["ckpt.pt", "curves.png", "model.onnx", "report.json",
                                                     "report.md"]
    from inference.config import PolicyConfig
    from inference.policy import Policy
    from inference.types import CommandCode

    pol = Policy(out / "model.onnx", PolicyConfig(providers=("CPUExecutionProvider",)))
    prov = pol.meta.provenance
    assert prov["data_hash"] == report["data_hash"] and len(prov["data_hash"]) == 64
    assert prov["init_model"].startswith("scratch:cil") and prov["epochs"] == report["best_epoch"]
    # The precision the weights were trained in (auto: bf16 on an AMX-BF16 CPU) is recorded; the model is fp32.
    assert prov["training_precision"] == report["config"]["precision"] == report["precision"]["used"]
    assert report["precision"]["used"] in ("fp32", "bf16") and report["precision"]["why"].startswith("auto")
    assert pol.meta.precision == "fp32"
    pred = pol.predict(np.zeros((3, 88, 200), np.float32), 1.0, CommandCode.RIGHT)
    assert pred.branch == 2 and -1.0 <= pred.steer <= 1.0
    doc = json.loads((out / "report.json").read_text())
    for when in ("before", "after"):
        assert set(doc[when]["per_command"]) == {"FOLLOW", "LEFT", "RIGHT", "STRAIGHT"}
        assert doc[when]["per_command"]["LEFT"]["n"] > 0 and "steer_mae" in doc[when]["per_command"]["LEFT"]
    assert doc["train_summary"]["perturbed"] > 0
    md = (out / "report.md").read_text()
    assert "| LEFT |" in md and ("%s training (auto" % report["precision"]["used"]) in md
    t = doc["timing_s"]
    assert t["step_s"] > 0 and t["eval_s"] > 0 and t["export_s"] > 0 and t["load_s"] > 0
    assert t["step_s"] + t["batch_wait_s"] <= doc["train_s"] + 1e-6
    # Validation runs are whole runs, disjoint from the training runs.
    assert doc["val_summary"]["groups"] >= 1 and doc["train_summary"]["groups"] >= 1
    assert doc["val_summary"]["frames"] + doc["train_summary"]["frames"] == 120


def test_training_learns_the_synthetic_task(trained):
    _, report = trained
    # The lane's position encodes steer; 6 epochs of the tiny model must beat the random init clearly.
    assert report["after"]["steer_mae"] < 0.8 * report["before"]["steer_mae"]
    assert report["after"]["loss"] < report["before"]["loss"]


def test_same_seed_same_run(runs, tmp_path):
    a = train(cfg(runs, tmp_path / "a", export=False))
    b = train(cfg(runs, tmp_path / "b", export=False))
    assert [h["train_loss"] for h in a["history"]] == [h["train_loss"] for h in b["history"]]
    assert a["after"]["loss"] == b["after"]["loss"]
    c = train(cfg(runs, tmp_path / "c", export=False, seed=1))
    assert [h["train_loss"] for h in c["history"]] != [h["train_loss"] for h in a["history"]]


def test_finetune_from_onnx_with_frozen_perception_keeps_it(trained, runs, tmp_path):
    src, _ = trained
    report = train(TrainConfig(data=(str(runs),), out=str(tmp_path / "ft"), init=str(src / "model.onnx"),
                               freeze="perception", epochs=2, progress=False, val_fraction=0.3, threads=1))
    assert report["config"]["lr"] == 5e-5 and report["config"]["batch_size"] == 32  # fine-tuning defaults
    assert report["frozen_parameters"] > 0
    from models.checkpoint import load_checkpoint
    from models.onnx_load import load_from_onnx

    before, _ = load_from_onnx(src / "model.onnx")
    after, extra = load_checkpoint(tmp_path / "ft" / "ckpt.pt")
    sb, sa = before.state_dict(), after.state_dict()
    assert extra["init"] == str(src / "model.onnx")
    for name in sb:
        same = torch.equal(sb[name], sa[name])
        if name.startswith(("image.", "image_fc.")):
            assert same, name  # weights and batch-norm running statistics
    assert any(not torch.equal(sb[n], sa[n]) for n in sb if n.startswith("branches."))


def test_finetune_with_frozen_heads_learns_only_the_image_pathway(trained, runs, tmp_path):
    src, _ = trained
    report = train(TrainConfig(data=(str(runs),), out=str(tmp_path / "ft"), init=str(src / "model.onnx"),
                               freeze="heads", epochs=1, progress=False, val_fraction=0.3, threads=1, export=False))
    assert report["frozen_parameters"] > 0
    from models.checkpoint import load_checkpoint
    from models.onnx_load import load_from_onnx

    before, _ = load_from_onnx(src / "model.onnx")
    after, _ = load_checkpoint(tmp_path / "ft" / "ckpt.pt")
    sb, sa = before.state_dict(), after.state_dict()
    for name in sb:
        if name.startswith(("branches.", "join.", "speed_fc.", "speed_head.")):
            assert torch.equal(sb[name], sa[name]), name
    assert any(not torch.equal(sb[n], sa[n]) for n in sb if n.startswith("image."))


def test_early_stopping_and_ckpt_init(trained, runs, tmp_path):
    src, _ = trained
    # Nothing can change: every trainable weight moves by ~1e-30, the rest is frozen -> stops after patience.
    report = train(TrainConfig(data=(str(runs),), out=str(tmp_path / "es"), init=str(src / "ckpt.pt"),
                               freeze="perception+speed", lr=1e-30, epochs=10, patience=2, progress=False,
                               val_fraction=0.3, export=False, threads=1))
    assert report["epochs_run"] == 3 and report["best_epoch"] == 1
    assert report["stop_reason"].startswith("early stop")


def test_refuses_to_overwrite(trained, runs, tmp_path, capsys):
    src, _ = trained
    assert cli_main(["--data", str(runs), "--out", str(src)] + TINY_CLI) == 2
    assert "exists and is not empty" in capsys.readouterr().err
    assert cli_main(["--data", str(runs), "--out", str(runs / "r0" / "x")] + TINY_CLI) == 2
    assert "overlaps the input" in capsys.readouterr().err
    assert cli_main(["--data", str(runs), "--out", str(tmp_path / "o"), "--init", str(src / "model.onnx"),
                     "--arch", "cil"]) == 2
    assert "exactly one of --init" in capsys.readouterr().err


def test_torchrun_two_processes(trained, runs, tmp_path):
    out = tmp_path / "ddp"
    torchrun = Path(sys.executable).parent / "torchrun"
    with socket.socket() as sock:  # a free port: other test sessions may run torchrun at the same time
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    cmd = [str(torchrun), "--nproc_per_node", "2", "--master_addr", "127.0.0.1", "--master_port", str(port), "-m", "finetune", "--data", str(runs),
           "--out", str(out), "--epochs", "2", "--batch-size", "8", "--no-progress", "-q",
           "--val-fraction", "0.3", "--threads", "1"] + TINY_CLI
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=240, cwd=str(Path(__file__).parents[2]))
    assert r.returncode == 0, r.stderr[-3000:]
    doc = json.loads((out / "report.json").read_text())
    assert doc["world_size"] == 2 and (out / "model.onnx").is_file()
    # Each rank decoded only its own runs; the counts and the data hash are over all of them, the same as
    # one process computes for the same split.
    assert doc["train_summary"]["frames"] + doc["val_summary"]["frames"] == 120
    assert doc["train_summary"]["groups"] == 2 and doc["epochs_run"] == 2
    assert doc["data_hash"] == trained[1]["data_hash"]


def test_dataloader_workers_are_reproducible(runs, tmp_path):
    a = train(cfg(runs, tmp_path / "a", export=False, epochs=1, workers=1))
    b = train(cfg(runs, tmp_path / "b", export=False, epochs=1, workers=1))
    assert a["history"][0]["train_loss"] == b["history"][0]["train_loss"]


def test_bf16_training_learns_and_exports_fp32(runs, tmp_path):
    r = train(cfg(runs, tmp_path / "bf", epochs=3, augment="none", precision="bf16"))
    assert r["after"]["loss"] < r["before"]["loss"]
    import onnx

    m = onnx.load(str(tmp_path / "bf" / "model.onnx"))
    assert {i.data_type for i in m.graph.initializer} == {onnx.TensorProto.FLOAT}


def test_scratch_output_biases_start_at_the_data_means(runs):
    from finetune.data import load_frames
    from finetune.train import init_output_biases
    from models.registry import build_model

    module = build_model("cil", **dict(TINY))
    from models.export import build_metadata

    frames = load_frames([runs], build_metadata(module))
    means = init_output_biases(module, frames, 10.0)
    assert means["brake"] == pytest.approx(1e-3) and means["gas"] == pytest.approx(0.4, abs=1e-3)
    module.eval()
    x = torch.zeros(4, 3, 88, 200)
    for head in module.branches.heads:  # the last layer's weights still act; the bias sets the prior
        assert head[-1].bias[2].item() == pytest.approx(math.log(1e-3 / (1 - 1e-3)))
    with torch.no_grad():
        _, branches, speed = module(x, torch.ones(4, 1), torch.tensor([2, 3, 4, 5]))
    assert float(branches[:, :, 2].mean()) < 0.2  # brake no longer starts at sigmoid(0) = 0.5


def test_threads_auto_times_both_counts_and_trains(runs, tmp_path, monkeypatch):
    import finetune.train as train_mod

    monkeypatch.setattr(train_mod.os, "cpu_count", lambda: 2)
    r = train(cfg(runs, tmp_path / "auto", export=False, epochs=2, threads=-1, augment="none"))
    used = r["threads"]["steps_per_threads"]
    assert set(used) == {"2", "1"} and used["2"] >= 2 and used["1"] >= 2  # each count warmed up and timed
    assert set(r["threads"]["median_ms_per_frame"]) == {"2", "1"}
    assert r["threads"]["chosen"] in (1, 2) and math.isfinite(r["after"]["loss"])


def test_fp32_forced_on_any_cpu(runs, tmp_path):
    r = train(cfg(runs, tmp_path / "fp", export=False, epochs=1, augment="none", precision="fp32"))
    assert r["config"]["precision"] == "fp32" and r["precision"]["why"] == "requested"


def test_max_frames_by_command_fine_tunes_on_the_balanced_pick(trained, runs, tmp_path):
    # 3 runs x 40 frames (FOLLOW 16, LEFT 8, RIGHT 8, STRAIGHT 8 each); r2 validates. A budget of 24 of r0
    # and r1's 80 frames: the first 24 are r0's 12 FOLLOW, 8 LEFT and 4 FOLLOW; by command, 6 of each.
    src, _ = trained
    common = dict(data=(str(runs / "r0"), str(runs / "r1")), val_data=(str(runs / "r2"),), init=str(src / "ckpt.pt"), max_frames=24,
                  epochs=1, progress=False, export=False, threads=1)
    first = train(TrainConfig(out=str(tmp_path / "first"), **common))
    assert first["train_summary"]["per_command"] == {"FOLLOW": 16, "LEFT": 8, "RIGHT": 0, "STRAIGHT": 0}
    picked = train(TrainConfig(out=str(tmp_path / "picked"), max_frames_by="command", **common))
    assert picked["train_summary"]["per_command"] == {"FOLLOW": 6, "LEFT": 6, "RIGHT": 6, "STRAIGHT": 6}
    assert picked["config"]["max_frames_by"] == "command"
    assert picked["train_summary"]["groups"] == 2  # evenly spaced: both runs give frames


def test_steer_only_data_trains_the_steering_and_leaves_gas_brake_and_speed_head(trained, runs, tmp_path):
    """--steer-only: with every run steer-only, only the steer rows of the branches' output layers and the
    layers before them move; the gas and brake rows and the whole speed head keep the initial weights."""
    src, _ = trained
    report = train(TrainConfig(data=(str(runs),), steer_only=(str(runs / "r1"), str(runs / "r0"), str(runs / "r2")),
                               out=str(tmp_path / "so"), init=str(src / "model.onnx"), epochs=1, lr=1e-3,
                               progress=False, val_fraction=0.3, threads=1, export=False))
    assert report["config"]["steer_only"] == (str(runs / "r1"), str(runs / "r0"), str(runs / "r2"))
    from models.checkpoint import load_checkpoint
    from models.onnx_load import load_from_onnx

    before, _ = load_from_onnx(src / "model.onnx")
    after, _ = load_checkpoint(tmp_path / "so" / "ckpt.pt")
    sb, sa = before.state_dict(), after.state_dict()
    for name in sb:
        if name.startswith("speed_head."):
            assert torch.equal(sb[name], sa[name]), name
    out_layers = [n for n in sb if n.startswith("branches.heads.") and sb[n].shape[0] == 3]  # (3, n) and (3,)
    assert len(out_layers) == 8  # weight and bias of each of the four branches
    for name in out_layers:
        assert torch.equal(sb[name][1:], sa[name][1:]), name  # gas and brake rows
    assert any(not torch.equal(sb[n][0], sa[n][0]) for n in out_layers)  # steer rows learnt


def test_steer_only_runs_mask_only_their_frames_and_a_path_outside_data_is_refused(runs, tmp_path, capsys):
    from finetune.data import load_groups, scan_groups
    from finetune.train import model_metadata, steer_only_runs, training_term_mask
    from inference.errors import UserError
    from models.cil import CIL, CILConfig

    refs = scan_groups([str(runs)])
    picked = steer_only_runs(refs, [str(runs / "r1")])
    assert picked == {str(runs / "r1")}
    meta = model_metadata(CIL(CILConfig(**dict(TINY))))
    frames = load_groups(refs, meta)
    mask = training_term_mask(frames, TrainConfig(data=(str(runs),), out=""), picked)
    in_r1 = np.array([frames.groups[g] == str(runs / "r1") for g in frames.group])
    assert in_r1.sum() == 40 and mask[in_r1].tolist() == [[1.0, 0.0, 0.0, 0.0]] * 40
    assert (mask[~in_r1] == 1.0).all()
    drop = training_term_mask(frames, TrainConfig(data=(str(runs),), out="", perturbed="drop-steer"), picked)
    assert (drop[frames.perturbed, 0] == 0).all() and (drop[~frames.perturbed, 0] == 1).all()
    with pytest.raises(UserError, match="--steer-only .*elsewhere: no run of --data lies under it"):
        steer_only_runs(refs, [str(tmp_path / "elsewhere")])
    assert cli_main(["--data", str(runs), "--steer-only", str(tmp_path / "elsewhere"), "--out", str(tmp_path / "x")]
                    + TINY_CLI) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no run of --data lies under it" in err[0] and not (tmp_path / "x").exists()
