"""``finetune import`` on tubs Donkeycar 5.3's own classes wrote (tests/data/donkeycar/, make_tubs.py): the
archived v1 ``datastore.Tub`` (meta.json + record_N.json) and a car's ``data/`` folder of several tubs (v2 and
v1, named by ``TubHandler``), one run per tub, all or nothing. The reference values are read here from the
tubs' own files, not through the importer."""
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from finetune.cli import main as cli_main
from finetune.sampling import split_by_group, split_units
from inference.errors import UserError
from inference.recording import RunReader, find_runs

DATA = Path(__file__).resolve().parents[1] / "data" / "donkeycar"
TUB_V1, CAR_DATA = DATA / "tub_v1", DATA / "data"


def _one_error_line(capsys):
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if "error:" in ln]
    assert len(lines) == 1, err
    return lines[0]


def _v1_records(tub: Path):
    excluded = set(json.loads((tub / "exclude.json").read_text())) if (tub / "exclude.json").exists() else set()
    recs = sorted((int(re.match(r"record_(\d+)\.json", p.name).group(1)), json.loads(p.read_text()))
                  for p in tub.glob("record_*.json"))
    return [(i, r) for i, r in recs if i not in excluded], excluded


def test_v1_tub_imports_with_exclude_json_modes_and_brake(tmp_path):
    out = tmp_path / "run"
    assert cli_main(["import", str(TUB_V1), "--out", str(out)]) == 0
    rd = RunReader(out)
    kept, excluded = _v1_records(TUB_V1)
    assert excluded == {5} and len(rd.rows) == len(kept) == 11
    t0 = kept[0][1]["milliseconds"]
    for row, (_, rec) in zip(rd.rows, kept):
        assert row.steer == pytest.approx(rec["user/angle"], abs=1e-5)
        assert row.t_s == pytest.approx((rec["milliseconds"] - t0) / 1000.0)
        assert row.source == ("policy" if rec["user/mode"] == "local" else "human")
        if rec["user/throttle"] < 0:
            assert row.throttle == 0 and row.brake == pytest.approx(-rec["user/throttle"])
        else:
            assert row.throttle == pytest.approx(rec["user/throttle"]) and row.brake == 0
    assert sum(r.source == "policy" for r in rd.rows) == 2 and sum(r.brake > 0 for r in rd.rows) == 1
    assert rd.meta["import_format"] == "donkeycar_tub_v1"
    assert rd.meta["camera"]["width"] == 160 and rd.meta["camera"]["height"] == 120
    first_image = TUB_V1 / kept[0][1]["cam/image_array"]
    assert rd.frame_path(rd.rows[0].frame).read_bytes() == first_image.read_bytes()  # JPEG kept byte for byte


def test_a_car_data_folder_imports_one_run_per_tub(tmp_path, capsys):
    out = tmp_path / "runs" / "day1"
    assert cli_main(["import", str(CAR_DATA), "--out", str(out)]) == 0
    assert "imported 3 tubs" in capsys.readouterr().out
    tubs = sorted(p.name for p in CAR_DATA.iterdir() if p.is_dir())
    runs = find_runs([out])
    assert [r.name for r in runs] == tubs
    expect = {}
    for tub in CAR_DATA.iterdir():
        if (tub / "manifest.json").exists():
            manifest = (tub / "manifest.json").read_text().splitlines()
            deleted = set(json.loads(manifest[4])["deleted_indexes"])
            recs = [json.loads(ln) for ln in (tub / "catalog_0.catalog").read_text().splitlines() if ln.strip()]
            expect[tub.name] = ("donkeycar_tub_v2", [r["user/angle"] for r in recs if r["_index"] not in deleted])
        else:
            expect[tub.name] = ("donkeycar_tub_v1", [r["user/angle"] for _, r in _v1_records(tub)[0]])
    for run in runs:
        rd = RunReader(run)
        kind, angles = expect[run.name]
        assert rd.meta["import_format"] == kind
        assert [r.steer for r in rd.rows] == pytest.approx(angles, abs=1e-5)
    assert sum(len(expect[k][1]) for k in expect) == 7 + 8 + 6  # one v2 record deleted with delete_records


def test_a_bad_tub_in_the_folder_writes_nothing(tmp_path, capsys):
    data = tmp_path / "data"
    shutil.copytree(str(CAR_DATA), str(data))
    tub2 = sorted(p for p in data.iterdir() if p.is_dir())[1]
    cat = tub2 / "catalog_0.catalog"
    lines = cat.read_text().splitlines(True)
    lines[2] = lines[2][:20] + "\n"
    cat.write_text("".join(lines))
    out = tmp_path / "runs" / "day1"
    assert cli_main(["import", str(data), "--out", str(out)]) == 2
    line = _one_error_line(capsys)
    assert "catalog_0.catalog:3" in line and "not valid JSON" in line
    assert not out.exists() and list((tmp_path / "runs").iterdir()) == []  # not even the first tub's run
    assert cli_main(["import", str(data), "--out", str(out), "--on-bad", "skip"]) == 0
    assert len(find_runs([out])) == 3


def test_runs_inside_an_unfinished_folder_import_are_skipped(tmp_path, caplog):
    """A killed folder import leaves complete runs inside its hidden folder: finetune must not train on them."""
    assert cli_main(["import", str(CAR_DATA), "--out", str(tmp_path / "done")]) == 0
    runs = tmp_path / "runs"
    runs.mkdir()
    shutil.copytree(str(tmp_path / "done"), str(runs / ".day1.importing-999999"))
    shutil.copytree(str(tmp_path / "done" / sorted(p.name for p in CAR_DATA.iterdir())[0]), str(runs / "kept"))
    assert [p.name for p in find_runs([runs])] == ["kept"]
    assert any("partial run" in r.getMessage() for r in caplog.records)
    assert cli_main(["import", str(CAR_DATA), "--out", str(runs / "day1")]) == 0  # removes what the killed one left
    assert not (runs / ".day1.importing-999999").exists() and len(find_runs([runs / "day1"])) == 3


def test_folder_without_tubs_images_or_csv_names_what_it_takes(tmp_path, capsys):
    empty = tmp_path / "notes"
    (empty / "sub").mkdir(parents=True)
    (empty / "readme.txt").write_text("hi")
    assert cli_main(["import", str(empty), "--out", str(tmp_path / "o")]) == 2
    line = _one_error_line(capsys)
    assert "not a Donkeycar tub" in line and "record_N.json" in line and "folder of tubs" in line


def test_hostile_v1_tub_files_are_one_line(tmp_path, capsys):
    tub = tmp_path / "tub"
    shutil.copytree(str(TUB_V1), str(tub))
    outside = tmp_path / "secret.json"
    outside.write_text(json.dumps({"cam/image_array": "1_cam-image_array_.jpg", "user/angle": 0.1,
                                   "user/throttle": 0.2, "user/mode": "user", "milliseconds": 5}))
    (tub / "record_3.json").unlink()
    (tub / "record_3.json").symlink_to(outside)
    assert cli_main(["import", str(tub), "--out", str(tmp_path / "o1")]) == 2
    line = _one_error_line(capsys)
    assert "record_3.json" in line and "outside" in line
    (tub / "record_3.json").unlink()
    (tub / "record_2.json").write_text('{"cam/image_array": "../../etc/passwd", "user/angle": 0.1, '
                                        '"user/throttle": 0.2, "milliseconds": 60}')
    assert cli_main(["import", str(tub), "--out", str(tmp_path / "o2")]) == 2
    line = _one_error_line(capsys)
    assert "record_2.json" in line and "must lie inside" in line
    assert cli_main(["import", str(tub), "--out", str(tmp_path / "o3"), "--on-bad", "skip"]) == 0
    assert len(RunReader(tmp_path / "o3").rows) == 9  # 12 - excluded 5 - gone 3 - bad 2
    (tub / "exclude.json").write_text('["five"]')
    assert cli_main(["import", str(tub), "--out", str(tmp_path / "o4")]) == 2
    assert "exclude.json" in _one_error_line(capsys)
    (tub / "meta.json").write_text("{not json")
    assert cli_main(["import", str(tub), "--out", str(tmp_path / "o5")]) == 2
    assert "meta.json" in _one_error_line(capsys)
    assert not any((tmp_path / n).exists() for n in ("o1", "o2", "o4", "o5"))


def test_one_run_split_message_names_a_block_size_that_works():
    with pytest.raises(UserError) as err:
        split_units([700], 0.2, seed=0)
    block = int(re.search(r"--split-block (\d+)", str(err.value)).group(1))
    assert block == 70
    split = split_by_group(np.zeros(700, np.int32), ["tub"], 0.2, seed=0, block_frames=block)
    assert len(split.train) > 400 and 120 <= len(split.val) <= 210


def test_fine_tuning_one_imported_tub_names_the_flag(tmp_path, capsys):
    pytest.importorskip("torch")
    run = tmp_path / "run"
    assert cli_main(["import", str(TUB_V1), "--out", str(run)]) == 0
    assert cli_main(["label", str(run), "--set", "FOLLOW", "0:"]) == 0
    capsys.readouterr()
    assert cli_main(["--data", str(run), "--arch", "cil", "--width", "0.125", "--epochs", "1", "--no-progress",
                     "--out", str(tmp_path / "ft")]) == 2
    line = _one_error_line(capsys)
    assert "only one run/episode (11 frames)" in line and "--split-block 5" in line  # at least two blocks
