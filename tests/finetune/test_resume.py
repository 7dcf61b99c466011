"""``finetune --resume OUT`` (issue 27): a run killed at an epoch's end, mid-epoch, or by SIGKILL in a real
subprocess goes on from OUT/resume.pt and ends exactly where the uninterrupted run ends (same weights, same
losses); a folder without a checkpoint, a finished run, a damaged checkpoint, changed data and flags that
contradict the run are refused in one line. Tiny cil on tiny synthetic runs, as in test_train.py."""
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from ft_synth import write_run

torch = pytest.importorskip("torch")
import finetune.train as train_mod  # noqa: E402
from finetune.cli import main as cli_main  # noqa: E402
from finetune.train import RESUME_FILE, TrainConfig, load_resume, resumed_config, train  # noqa: E402

pytestmark = pytest.mark.needs_torch

ROOT = Path(__file__).resolve().parents[2]
TINY = (("width", 0.125), ("image_fc", (32, 32)), ("speed_fc", (8, 8)), ("join_fc", 32),
        ("branch_fc", (16, 16)), ("speed_head_fc", (16, 16)))
TINY_CLI = ["--arch", "cil", "--width", "0.125", "--arch-set", "image_fc=32,32", "--arch-set", "speed_fc=8,8",
            "--arch-set", "join_fc=32", "--arch-set", "branch_fc=16,16", "--arch-set", "speed_head_fc=16,16"]
PATTERN = [2] * 12 + [3] * 8 + [2] * 4 + [4] * 8 + [5] * 8  # 40 frames, every command


class Killed(BaseException):
    """Stands for SIGKILL in process: nothing after it runs (no handler catches a BaseException here)."""


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    for i in range(3):
        write_run(root / ("r%d" % i), PATTERN, seed=i, perturbed_every=5)
    return root


def cfg(runs, out, **kw):
    # Augmentation on (its random streams are part of the state) and dropout on (torch's stream).
    base = dict(data=(str(runs),), out=str(out), arch="cil", arch_overrides=TINY, epochs=2, batch_size=16,
                lr=3e-3, progress=False, val_fraction=0.3, threads=1, export=False)
    base.update(kw)
    return TrainConfig(**base)


def kill_after(monkeypatch, epoch, mid_epoch):
    """Make the run die right after it wrote the checkpoint of ``epoch`` (a mid-epoch one when ``mid_epoch``)."""
    real = train_mod.write_resume

    def write_then_die(path, doc):
        real(path, doc)
        if doc["epoch"] == epoch and bool(doc["step_in_epoch"]) == mid_epoch:
            raise Killed()

    monkeypatch.setattr(train_mod, "write_resume", write_then_die)


def best_weights(out):
    from models.checkpoint import load_checkpoint

    return load_checkpoint(Path(out) / "ckpt.pt")[0].state_dict()


def assert_same_run(a, b, out_a, out_b):
    ha, hb = a["history"], b["history"]
    assert [h["epoch"] for h in ha] == [h["epoch"] for h in hb]
    for x, y in zip(ha, hb):
        assert x["train_loss"] == pytest.approx(y["train_loss"], rel=1e-6, abs=1e-9)
        assert x["val"]["loss"] == pytest.approx(y["val"]["loss"], rel=1e-6, abs=1e-9)
    assert a["after"]["loss"] == pytest.approx(b["after"]["loss"], rel=1e-6, abs=1e-9)
    assert a["best_epoch"] == b["best_epoch"] and a["train_frames"] == b["train_frames"]
    wa, wb = best_weights(out_a), best_weights(out_b)
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.allclose(wa[k].float(), wb[k].float(), rtol=0, atol=1e-6), k


@pytest.fixture(scope="module")
def straight(runs, tmp_path_factory):
    """The uninterrupted 2-epoch run every resumed one must reproduce."""
    out = tmp_path_factory.mktemp("straight") / "out"
    report = train(cfg(runs, out))
    assert report["best_epoch"] == 2  # epoch 2 improved: its weights are the result compared
    assert not (out / RESUME_FILE).exists()  # removed once the run finished
    return out, report


@pytest.fixture(scope="module")
def interrupted(runs, tmp_path_factory):
    """A 2-epoch run killed right after its epoch-1 checkpoint (kept pristine: tests copy it)."""
    out = tmp_path_factory.mktemp("interrupted") / "out"
    mp = pytest.MonkeyPatch()
    kill_after(mp, epoch=1, mid_epoch=False)
    try:
        with pytest.raises(Killed):
            train(cfg(runs, out))
    finally:
        mp.undo()
    return out


def copy_of(src, tmp_path):
    dst = tmp_path / "out"
    shutil.copytree(str(src), str(dst))
    return dst


def test_killed_after_epoch_1_resumes_to_the_uninterrupted_result(straight, interrupted, runs, tmp_path):
    out = copy_of(interrupted, tmp_path)
    doc = load_resume(str(out))
    assert doc["epoch"] == 1 and doc["step_in_epoch"] == 0 and not doc["loop_done"]
    assert doc["config"]["epochs"] == 2 and doc["config"]["lr"] == 3e-3 and doc["lr_scheduler"] is None
    assert doc["optimizer"]["state"] and doc["arch"] == "cil"  # Adam's moments travel with the weights
    assert sorted(p.name for p in out.iterdir()) == ["ckpt.pt", RESUME_FILE]
    resumed = train(resumed_config(doc, str(out)), resume=doc)
    assert resumed["resumes"] == [{"epoch": 1, "step_in_epoch": 0, "global_step": doc["global_step"]}]
    assert_same_run(resumed, straight[1], out, straight[0])
    assert not (out / RESUME_FILE).exists() and (out / "report.json").exists()


def test_killed_mid_epoch_resumes_from_the_step_checkpoint(straight, runs, tmp_path, monkeypatch):
    out = tmp_path / "out"
    kill_after(monkeypatch, epoch=2, mid_epoch=True)
    with pytest.raises(Killed):
        train(cfg(runs, out, checkpoint_every=2))
    monkeypatch.undo()
    doc = load_resume(str(out))
    assert doc["epoch"] == 2 and doc["step_in_epoch"] >= 1 and doc["per_rank"][0]["partial"]["count"] > 0
    resumed = train(resumed_config(doc, str(out)), resume=doc)
    assert_same_run(resumed, straight[1], out, straight[0])


def test_sigkill_of_a_real_finetune_then_resume(straight, runs, tmp_path):
    """A real `finetune` process SIGKILLed as soon as its first checkpoint exists, then `finetune --resume`."""
    out = tmp_path / "out"
    args = ["--data", str(runs), "--out", str(out)] + TINY_CLI + [
        "--epochs", "2", "--batch-size", "16", "--lr", "3e-3", "--val-fraction", "0.3", "--threads", "1",
        "--no-progress", "--checkpoint-every", "1", "-q"]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "finetune"] + args, cwd=str(ROOT), env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 180
        while not (out / RESUME_FILE).exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert (out / RESUME_FILE).exists(), proc.communicate(timeout=5)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert not (out / "report.json").exists()  # it really died mid-run
    killed_at = load_resume(str(out))
    assert killed_at["global_step"] >= 1 and not killed_at["loop_done"]
    assert cli_main(["--resume", str(out), "--no-progress"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["resumes"][0]["global_step"] == killed_at["global_step"]
    ref = dict(straight[1])
    assert_same_run(report, ref, out, straight[0])


def test_resume_refuses_a_folder_without_a_checkpoint(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    for folder, words in ((tmp_path / "empty", "no checkpoint"), (tmp_path / "nowhere", "no such folder")):
        assert cli_main(["--resume", str(folder)]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and words in err and str(folder) in err, err


def test_resume_refuses_a_finished_run(straight, capsys):
    assert cli_main(["--resume", str(straight[0])]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "finished" in err, err


def test_resume_refuses_flags_that_contradict_the_run_and_accepts_agreeing_ones(interrupted, runs, tmp_path, capsys):
    out = copy_of(interrupted, tmp_path)
    for flags, named in ((["--lr", "0.01"], "--lr 0.01"), (["--epochs", "5"], "--epochs 5"),
                         (["--data", str(tmp_path)], "--data"), (["--seed", "3"], "--seed 3"),
                         (["--arch-set", "join_fc=64"], "--arch-set"), (["--crop-top", "4"], "--crop-top 4"),
                         (["--out", str(tmp_path / "elsewhere")], "drop --out")):
        assert cli_main(["--resume", str(out)] + flags) == 2, flags
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and named in err and "Traceback" not in err, err
    assert (out / RESUME_FILE).exists() and not (out / "report.json").exists()  # nothing touched
    # Flags that agree with the run, and the ones that change no number, are accepted.
    assert cli_main(["--resume", str(out), "--data", str(runs), "--lr", "3e-3", "--epochs", "2", "--no-progress",
                     "--checkpoint-every", "50", "-q"]) == 0
    assert (out / "report.json").exists() and not (out / RESUME_FILE).exists()


def test_resume_refuses_a_damaged_checkpoint_and_changed_data(interrupted, runs, tmp_path, capsys):
    out = copy_of(interrupted, tmp_path)
    data = (out / RESUME_FILE).read_bytes()
    (out / RESUME_FILE).write_bytes(data[:len(data) // 2])
    assert cli_main(["--resume", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "cannot be read" in err, err

    # The same run over data that changed since: refused by the data hash, nothing written.
    moved = tmp_path / "runs"
    shutil.copytree(str(runs), str(moved))
    out2 = tmp_path / "out2"
    shutil.copytree(str(interrupted), str(out2))
    doc = load_resume(str(out2))
    doc["config"]["data"] = (str(moved),)
    train_mod.write_resume(out2 / RESUME_FILE, doc)
    labels = moved / "r1" / "labels.csv"
    lines = labels.read_text().splitlines()
    lines[3] = lines[3].replace("0.4", "0.5", 1)
    labels.write_text("\n".join(lines) + "\n")
    assert cli_main(["--resume", str(out2)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "data differ" in err, err
    assert not (out2 / "report.json").exists()


def _torchrun(extra):
    import socket

    with socket.socket() as sock:  # a free port: other test sessions may run torchrun at the same time
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    return [str(Path(sys.executable).parent / "torchrun"), "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
            "--master_port", str(port), "-m", "finetune"] + extra


@pytest.mark.slow
def test_torchrun_run_killed_mid_epoch_resumes_on_two_processes(runs, tmp_path):
    """Every rank's streams and partial sums are in the checkpoint; one process cannot resume a 2-rank run."""
    def args(out):
        return ["--data", str(runs), "--out", str(out), "--epochs", "20", "--patience", "100", "--batch-size", "8",
                "--no-progress", "-q", "--val-fraction", "0.3", "--threads", "1", "--checkpoint-every", "2"] + TINY_CLI

    r = subprocess.run(_torchrun(args(tmp_path / "a")), capture_output=True, text=True, timeout=600, cwd=str(ROOT))
    assert r.returncode == 0, r.stderr[-3000:]
    out = tmp_path / "b"
    proc = subprocess.Popen(_torchrun(args(out)), cwd=str(ROOT), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 300
        while not (out / RESUME_FILE).exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        # torchrun's workers are its children in sessions of their own: kill them, then the agent
        for pid in Path("/proc/%d/task/%d/children" % (proc.pid, proc.pid)).read_text().split():
            os.kill(int(pid), signal.SIGKILL)
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait(timeout=30)
    killed_at = load_resume(str(out))
    assert killed_at["world"] == 2 and not killed_at["loop_done"] and not (out / "report.json").exists()
    assert cli_main(["--resume", str(out)]) == 2  # one process: refused, the run needs its two ranks
    r = subprocess.run(_torchrun(["--resume", str(out), "-q", "--no-progress"]), capture_output=True, text=True,
                       timeout=600, cwd=str(ROOT))
    assert r.returncode == 0, r.stderr[-3000:]
    a = json.loads((tmp_path / "a" / "report.json").read_text())
    b = json.loads((out / "report.json").read_text())
    assert_same_run(b, a, out, tmp_path / "a")
