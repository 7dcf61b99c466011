"""Hostile input to finetune (issue 17 item 7): binary labels.csv, unwritable --sheets, a cut last row,
a truncated .h5. Each is one line of error (or a warning) naming the file, never a traceback."""
import os
import stat

import numpy as np
import pytest
from ft_synth import write_carla, write_run

from finetune.cli import main as cli_main
from finetune.data import scan_groups
from finetune.label import LabelFile
from inference.errors import UserError
from inference.recording import RunReader


def _one_line_error(capsys, *needles):
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if "error:" in ln]
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def test_binary_labels_csv_is_one_line(tmp_path, capsys):
    run = write_run(tmp_path / "r", [None] * 4)
    (run / "labels.csv").write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe binary junk \x00\x01\x02")
    assert cli_main(["label", str(run), "--set", "LEFT", "0:1"]) == 2
    _one_line_error(capsys, "labels.csv", "not a text")


def test_unwritable_sheets_folder_is_one_line(tmp_path, capsys):
    run = write_run(tmp_path / "r", [2] * 3)
    blocker = tmp_path / "a_file"
    blocker.write_text("x")  # a folder under a file cannot be made, even by root
    assert cli_main(["label", str(run), "--sheets", str(blocker / "sheets")]) == 2
    _one_line_error(capsys, str(blocker / "sheets"))
    assert cli_main(["label", str(run), "--sheets", str(blocker)]) == 2
    _one_line_error(capsys, str(blocker))


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes anywhere")
def test_read_only_sheets_folder_is_one_line(tmp_path, capsys):
    run = write_run(tmp_path / "r", [2] * 3)
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(stat.S_IRUSR | stat.S_IXUSR)
    try:
        assert cli_main(["label", str(run), "--sheets", str(locked / "sheets")]) == 2
        _one_line_error(capsys, str(locked / "sheets"))
        assert cli_main(["label", str(run), "--sheets", str(locked)]) == 2
        _one_line_error(capsys, str(locked))
    finally:
        locked.chmod(stat.S_IRWXU)


@pytest.mark.parametrize("cut", ["mid_row", "last_cell"])
def test_cut_last_row_is_kept_out_and_the_file_stays_well_formed(tmp_path, cut):
    run = write_run(tmp_path / "r", [None] * 6)
    p = run / "labels.csv"
    text = p.read_text()
    last = text.splitlines()[-1]
    # A recorder killed while writing its last row: "mid_row" stops inside the steer cell, "last_cell"
    # leaves every comma but loses the final flag (the row still has all 13 cells).
    p.write_text(text[:len(text) - len(last) - 1] + (last[:12] if cut == "mid_row" else last[:-2] + ","))
    complete = len(RunReader(run).rows)
    assert complete == 5
    assert cli_main(["label", str(run), "--set", "LEFT", "0:"]) == 0
    out = p.read_text()
    assert out.endswith("\n")
    lines = out.splitlines()
    assert len(lines) == 1 + 5  # header + the five complete rows; the cut row is out
    assert all(len(ln.split(",")) == len(lines[0].split(",")) for ln in lines)
    rows = RunReader(run).rows
    assert [r.frame for r in rows] == [0, 1, 2, 3, 4] and all(r.command == 3 for r in rows)
    # A second pass finds a clean file: nothing more is dropped.
    assert cli_main(["label", str(run), "--set", "RIGHT", "4"]) == 0
    assert len(RunReader(run).rows) == 5 and RunReader(run).rows[4].command == 4


def test_label_save_failure_leaves_the_file_and_no_temp(tmp_path, monkeypatch):
    run = write_run(tmp_path / "r", [None] * 3)
    before = (run / "labels.csv").read_bytes()
    lf = LabelFile(run)
    lf.set_command(lf.rows()[0], 2)
    real_replace = os.replace

    def boom(a, b):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(UserError, match="labels.csv"):
        lf.save()
    monkeypatch.setattr(os, "replace", real_replace)
    assert (run / "labels.csv").read_bytes() == before
    assert [q.name for q in run.iterdir() if q.name.startswith("labels.csv")] == ["labels.csv"]


def _truncate(path, keep=0.5):
    data = path.read_bytes()
    path.write_bytes(data[:int(len(data) * keep)])


def test_truncated_h5_is_reported_as_truncated(tmp_path, capsys):
    d = tmp_path / "carla"
    d.mkdir()
    f = write_carla(d / "data_00000.h5", n=20)
    _truncate(f)
    with pytest.raises(UserError, match=r"data_00000.h5.*truncated"):
        scan_groups([d])
    rc = cli_main(["--data", str(d), "--arch", "cil", "--out", str(tmp_path / "out"), "--no-progress", "-q"])
    assert rc == 2
    line = _one_line_error(capsys, "data_00000.h5", "truncated")
    assert "only one run" not in line


def test_truncated_h5_among_good_ones_is_skipped_with_a_warning_or_fatal(tmp_path, caplog):
    d = tmp_path / "carla"
    d.mkdir()
    write_carla(d / "data_00000.h5", n=20)
    write_carla(d / "data_00001.h5", n=20, t0_ms=0.0)  # a new episode
    _truncate(write_carla(d / "data_00002.h5", n=20, t0_ms=0.0), keep=0.8)
    refs = scan_groups([d])
    assert [r.rows for r in refs] == [20, 20]
    assert any("data_00002.h5" in r.message and "truncated" in r.message for r in caplog.records)
    with pytest.raises(UserError, match=r"data_00002.h5.*truncated"):
        scan_groups([d], on_bad="fatal")
    # Not an HDF5 file at all: named as such.
    (d / "data_00003.h5").write_bytes(np.arange(1000, dtype=np.uint8).tobytes())
    with pytest.raises(UserError, match=r"data_00003.h5.*not an HDF5"):
        scan_groups([d / "data_00003.h5"])
