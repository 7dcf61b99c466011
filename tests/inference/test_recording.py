import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from firmware_bridge.errors import UserError
from inference.recording import LABEL_COLUMNS, LabelRow, RunReader, RunWriter, find_runs


def _img(v, h=48, w=64):
    img = np.zeros((h, w, 3), np.uint8)
    img[:, :, 0] = v
    img[:, :, 2] = 255 - v
    return img


def test_round_trip_and_columns(tmp_path):
    w = RunWriter(tmp_path / "r", camera={"width": 64, "height": 48}, vehicle="sim", extra_meta={"town": "t1"})
    rows = [LabelRow(t_s=0.1 * i, steer=-0.5 + 0.1 * i, throttle=0.3, brake=0.0, speed_mps=1.25, command=2 + i % 4,
                     lat_deg=47.1 + i * 1e-6, lon_deg=8.5, course_deg=90.0, source="expert",
                     intervention=i == 2, perturbed=i == 3) for i in range(5)]
    written = [w.write(_img(40 * i), r) for i, r in enumerate(rows)]
    w.close()
    assert [r.frame for r in written] == [0, 1, 2, 3, 4]
    header = (w.path / "labels.csv").read_text().splitlines()[0]
    assert header == ",".join(LABEL_COLUMNS)
    rd = RunReader(w.path)
    assert rd.meta["schema_version"] == 1 and rd.meta["vehicle"] == "sim" and rd.meta["town"] == "t1"
    assert rd.meta["camera"] == {"width": 64, "height": 48} and rd.meta["frames"] == 5
    assert len(rd.rows) == 5
    for got, want in zip(rd.rows, written):
        assert got.frame == want.frame and got.command == want.command and got.source == "expert"
        assert got.steer == pytest.approx(want.steer, abs=1e-5)
        assert got.lat_deg == pytest.approx(want.lat_deg, abs=1e-8)
        assert got.intervention == want.intervention and got.perturbed == want.perturbed
    assert rd.frame_path(3).name == "000003.jpg"
    img = rd.image(2)
    assert img.shape == (48, 64, 3) and abs(int(img[..., 0].mean()) - 80) <= 3


def test_unlabelled_and_missing_gps_are_empty_cells(tmp_path):
    with RunWriter(tmp_path, camera={}, vehicle="maxx") as w:
        w.write(_img(0), LabelRow(source="human"))
    line = (w.path / "labels.csv").read_text().splitlines()[1].split(",")
    rec = dict(zip(LABEL_COLUMNS, line))
    assert rec["command"] == "" and rec["lat_deg"] == "" and rec["course_deg"] == ""
    row = RunReader(w.path).rows[0]
    assert row.command is None and math.isnan(row.lat_deg)


def test_never_overwrites(tmp_path):
    root = tmp_path / "rec"
    paths = []
    for _ in range(3):
        with RunWriter(root, camera={}, vehicle="sim") as w:
            w.write(_img(1), LabelRow())
        paths.append(w.path)
    assert paths[0] == root
    assert [p.name for p in paths[1:]] == ["run_000", "run_001"]
    assert find_runs([root]) == [root]  # root itself is a run
    assert set(find_runs([root / "run_000", root / "run_001"])) == set(paths[1:])
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("x")
    with RunWriter(other, camera={}, vehicle="sim") as w:
        pass
    assert w.path == other / "run_000" and (other / "notes.txt").read_text() == "x"


def test_find_runs_recursive_and_errors(tmp_path):
    for name in ("a/x", "b"):
        with RunWriter(tmp_path / "all" / name, camera={}, vehicle="sim") as w:
            w.write(_img(1), LabelRow())
    runs = find_runs([tmp_path / "all"])
    assert [p.relative_to(tmp_path / "all").as_posix() for p in runs] == ["a/x", "b"]
    with pytest.raises(UserError, match="no such folder"):
        find_runs([tmp_path / "nope"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="contains no recorded runs"):
        find_runs([tmp_path / "empty"])
    with pytest.raises(UserError, match="not a recorded run"):
        RunReader(tmp_path / "empty")


def test_explicit_frame_index_must_advance(tmp_path):
    with RunWriter(tmp_path, camera={}, vehicle="sim") as w:
        assert w.write(_img(1), LabelRow(frame=10)).frame == 10
        assert w.write(_img(1), LabelRow()).frame == 11
        with pytest.raises(ValueError):
            w.write(_img(1), LabelRow(frame=5))
        with pytest.raises(ValueError):
            w.write(_img(1), LabelRow(source="robot"))


def test_truncated_last_row_is_dropped(tmp_path):
    with RunWriter(tmp_path, camera={}, vehicle="sim") as w:
        for _ in range(3):
            w.write(_img(1), LabelRow(steer=0.25))
    p = w.path / "labels.csv"
    text = p.read_text()
    p.write_text(text + "3,0.1,0.2")  # a row cut short by a crash, no newline
    rows = RunReader(w.path).rows
    assert len(rows) == 3 and all(r.steer == 0.25 for r in rows)


_CHILD = textwrap.dedent("""
    import sys, time, numpy as np
    from inference.recording import RunWriter, LabelRow
    w = RunWriter(sys.argv[1], camera={"width": 320}, vehicle="sim")
    img = np.random.default_rng(0).integers(0, 255, (240, 320, 3), dtype=np.uint8)
    i = 0
    while i < 100000:
        w.write(img, LabelRow(t_s=i * 0.01, steer=0.1, source="policy", command=2))
        i += 1
        if i == 5:
            print("ready", flush=True)
""")


def test_recording_survives_sigkill(tmp_path, root):
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(root))
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(out)], stdout=subprocess.PIPE, env=env)
    try:
        assert proc.stdout.readline().strip() == b"ready"
        time.sleep(0.3)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    rd = RunReader(out)
    rows = rd.rows
    assert len(rows) >= 5
    assert [r.frame for r in rows] == list(range(len(rows)))
    for r in rows:  # every row's frame is a complete, decodable JPEG
        assert rd.image(r.frame).shape == (240, 320, 3)
    assert json.loads((out / "meta.json").read_text())["vehicle"] == "sim"


def test_a_frame_claiming_65000_px_is_one_line_naming_it_not_a_decode(tmp_path):
    from image_bombs import jpeg_claiming

    w = RunWriter(tmp_path / "r", camera={"width": 64, "height": 48}, vehicle="sim")
    w.write(_img(10), LabelRow())
    w.close()
    (w.path / "frames" / "000000.jpg").write_bytes(jpeg_claiming(65000, 65000))
    with pytest.raises(UserError) as exc:
        RunReader(w.path).image(0)
    assert "000000.jpg" in str(exc.value) and "65000x65000 px" in str(exc.value)


def test_find_runs_skips_the_partial_run_of_an_unfinished_import(tmp_path, caplog):
    done = RunWriter(tmp_path / "runs" / "run_000", camera={}, vehicle="sim")
    done.close()
    partial = RunWriter(tmp_path / "runs" / ".run_001.importing-4242", camera={}, vehicle="sim")
    partial.write(_img(1), LabelRow())  # what `finetune import` killed with SIGKILL leaves: not closed
    assert find_runs([tmp_path / "runs"]) == [done.path]
    assert any(".run_001.importing-4242" in r.getMessage() for r in caplog.records)
    with pytest.raises(UserError, match="partial run"):
        find_runs([partial.path])
