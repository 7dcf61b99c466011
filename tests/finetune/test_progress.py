"""finetune.progress: plain periodic lines (no carriage return) when stderr is not a terminal, a live bar when
it is; nothing when disabled. A fake clock drives the periods."""
import io
import json
from pathlib import Path

import pytest

from finetune import progress
from finetune.cli import main as cli_main
from finetune.progress import Progress

CAR_DATA = Path(__file__).resolve().parents[1] / "data" / "donkeycar" / "data"


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


class Tty(io.StringIO):
    def isatty(self):
        return True


def _run(stream, clock, n=100, step_s=1.0, **kw):
    bar = Progress(range(n), total=n, desc="epoch 1/3", stream=stream, every_s=30.0, unit="batch", clock=clock, **kw)
    seen = []
    for i in bar:
        seen.append(i)
        clock.t += step_s
        bar.set_postfix(loss="%.4f" % (1.0 / (i + 1)))
    bar.close()
    return seen


def test_a_log_gets_plain_lines_at_most_every_period_and_one_at_the_end():
    log, clock = io.StringIO(), Clock()
    assert _run(log, clock) == list(range(100))
    text = log.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert len(lines) == 4  # at 30, 60, 90 s and the end
    assert lines[0].startswith("epoch 1/3: 30/100 batch (30%), 30 s, about 70 s left, loss=")
    assert lines[-1].startswith("epoch 1/3: 100/100 batch (100%), 100 s, done, loss=0.0100")


def test_a_short_loop_in_a_log_prints_nothing():
    log = io.StringIO()
    _run(log, Clock(), n=10)
    assert log.getvalue() == ""


def test_a_terminal_gets_a_live_bar_and_disabled_prints_nothing():
    tty = Tty()
    _run(tty, Clock(), n=20)
    assert "\r" in tty.getvalue()
    quiet, off = io.StringIO(), Tty()
    _run(quiet, Clock(), enabled=False)
    _run(off, Clock(), enabled=False)
    assert quiet.getvalue() == "" and off.getvalue() == ""


def test_unknown_total():
    log, clock = io.StringIO(), Clock()
    bar = Progress(iter(range(50)), total=None, desc="scan", stream=log, every_s=10.0, clock=clock)
    for _ in bar:
        clock.t += 1.0
    bar.close()
    assert log.getvalue().splitlines() == ["scan: 10 it, 10 s", "scan: 20 it, 20 s", "scan: 30 it, 30 s",
                                           "scan: 40 it, 40 s", "scan: 50 it, 50 s", "scan: 50 it, 50 s, done"]


def test_training_into_a_log_writes_lines_not_carriage_returns(tmp_path, capsys, monkeypatch):
    """Fine-tune on a car's data/ folder (three Donkeycar tubs, one run each) with stderr captured (not a
    terminal): the epoch's progress comes as plain lines."""
    pytest.importorskip("torch")
    runs = tmp_path / "runs"
    assert cli_main(["import", str(CAR_DATA), "--out", str(runs)]) == 0
    for run in sorted(runs.iterdir()):
        assert cli_main(["label", str(run), "--set", "FOLLOW", "0:"]) == 0
    capsys.readouterr()
    monkeypatch.setattr(progress, "DEFAULT_EVERY_S", 0.0)  # a line after every batch
    assert cli_main(["--data", str(runs), "--arch", "cil", "--width", "0.125", "--arch-set", "image_fc=16,16",
                     "--epochs", "2", "--batch-size", "4", "--threads", "1", "--out", str(tmp_path / "ft")]) == 0
    err = capsys.readouterr().err
    assert "\r" not in err
    lines = [ln for ln in err.splitlines() if ln.startswith("epoch 1/2: ")]
    assert len(lines) >= 3 and lines[-1].split(", ")[2] == "done" and "loss=" in lines[-1]
    report = json.loads((tmp_path / "ft" / "report.json").read_text())
    assert report["epochs_run"] == 2
