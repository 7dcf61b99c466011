"""A hostile Donkeycar tub (issue 27 items 7, 8, 10): names that lead out of the tub (``../``, absolute paths,
symlinks, a catalog path of /etc/passwd), fields that are not what Donkeycar writes (``_index`` "abc" / null /
1e400, ``deleted_indexes: ["x"]``, a NUL in a name, numbers beyond a float, nesting too deep to parse) and
an import killed with SIGKILL. Each ends in one line naming the record or file and why, exit 2, nothing read
from outside the tub and nothing left behind that ``find_runs`` would read."""
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "finetune"))
from ft_synth import write_run, write_tub_v2  # noqa: E402 - the finetune tests' synthetic data

from finetune.cli import main as cli_main  # noqa: E402
from finetune.data import scan_groups  # noqa: E402
from inference.errors import UserError  # noqa: E402
from inference.recording import RunReader, find_runs  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent.parent
RECORDS = [(0.1 * k, 0.3, "user") for k in range(6)]


def _tub(tmp_path: Path, n: int = 6) -> Path:
    return write_tub_v2(tmp_path / "tub", RECORDS[:n])


def _secret(tmp_path: Path) -> bytes:
    """A JPEG outside the tub (a solid colour no tub frame has); returns its bytes."""
    ok, buf = cv2.imencode(".jpg", np.full((120, 160, 3), (13, 200, 77), np.uint8))
    (tmp_path / "secret.jpg").write_bytes(buf.tobytes())
    return buf.tobytes()


def _records(tub: Path, cat: str = "catalog_0.catalog"):
    return [json.loads(line) for line in (tub / cat).read_text().splitlines()]


def _write_records(tub: Path, recs, cat: str = "catalog_0.catalog") -> None:
    (tub / cat).write_text("".join(json.dumps(r) + "\n" for r in recs))


def _set_line(tub: Path, k: int, text: str, cat: str = "catalog_0.catalog") -> None:
    lines = (tub / cat).read_text().splitlines()
    lines[k] = text
    (tub / cat).write_text("\n".join(lines) + "\n")


def _catalogs(tub: Path, **changes) -> None:
    lines = (tub / "manifest.json").read_text().splitlines()
    cat = json.loads(lines[4])
    cat.update(changes)
    lines[4] = json.dumps(cat)
    (tub / "manifest.json").write_text("\n".join(lines) + "\n")


def _refused(capsys, argv, *needles) -> str:
    """Runs ``finetune import`` ARGV; it must exit 2 with one error line holding every needle, no traceback."""
    assert cli_main(["import"] + argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if "error:" in ln]
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def _no_run_left(out: Path) -> None:
    """Neither the run nor its hidden partial folder is there."""
    assert not out.exists()
    assert not out.parent.exists() or list(out.parent.iterdir()) == []


# -- item 7: names that lead out of the tub ---------------------------------------------------------------

def _escape_by_dotdot(tmp_path, tub):
    return "../../secret.jpg"  # tub/images/../../secret.jpg is tmp_path/secret.jpg


def _escape_by_absolute(tmp_path, tub):
    return str(tmp_path / "secret.jpg")


def _escape_by_symlink(tmp_path, tub):
    (tub / "images" / "2_cam_image_array_.jpg").unlink()
    (tub / "images" / "2_cam_image_array_.jpg").symlink_to(tmp_path / "secret.jpg")
    return "2_cam_image_array_.jpg"


def _escape_by_linked_folder(tmp_path, tub):
    (tub / "elsewhere").symlink_to(tmp_path, target_is_directory=True)
    return "../elsewhere/secret.jpg"  # stays inside the tub by name, not once the link is followed


@pytest.mark.parametrize("escape", [_escape_by_dotdot, _escape_by_absolute, _escape_by_symlink,
                                    _escape_by_linked_folder], ids=["dotdot", "absolute", "symlink", "linked_dir"])
def test_an_image_outside_the_tub_is_refused_and_never_read(tmp_path, capsys, escape):
    secret = _secret(tmp_path)
    tub = _tub(tmp_path)
    recs = _records(tub)
    recs[2]["cam/image_array"] = escape(tmp_path, tub)
    _write_records(tub, recs)
    out = tmp_path / "runs" / "run_000"
    line = _refused(capsys, [str(tub), "--out", str(out)], "catalog_0.catalog:3", "image",
                    "outside" if escape is not _escape_by_absolute else "absolute path")
    assert "fix or delete the row" in line
    _no_run_left(out)
    # Skipping bad rows imports the others; the outside JPEG is not among them (kept byte for byte if read).
    assert cli_main(["import", str(tub), "--out", str(out), "--on-bad", "skip"]) == 0
    assert len(RunReader(out).rows) == 5
    assert all(f.read_bytes() != secret for f in (out / "frames").iterdir())


@pytest.mark.parametrize("paths", [["/etc/passwd"], ["../outside.catalog"], ["link.catalog"]],
                         ids=["etc_passwd", "dotdot", "symlink"])
def test_a_catalog_path_outside_the_tub_is_refused_and_never_read(tmp_path, capsys, paths):
    secret = _secret(tmp_path)
    tub = _tub(tmp_path)
    # A well-formed catalog outside the tub whose records name the outside JPEG: read, it would import.
    rec = dict(_records(tub)[0], **{"cam/image_array": str(tmp_path / "secret.jpg")})
    (tmp_path / "outside.catalog").write_text(json.dumps(rec) + "\n")
    (tub / "link.catalog").symlink_to(tmp_path / "outside.catalog")
    _catalogs(tub, paths=paths)
    out = tmp_path / "runs" / "run_000"
    _refused(capsys, [str(tub), "--out", str(out)], "manifest.json:5", "catalog path %r" % paths[0],
             "outside" if paths[0] != "/etc/passwd" else "absolute path")
    _no_run_left(out)  # and so the outside JPEG was copied nowhere
    assert (tmp_path / "secret.jpg").read_bytes() == secret


def test_a_manifest_linked_from_outside_the_tub_is_refused(tmp_path, capsys):
    other = _tub(tmp_path / "other")
    tub = _tub(tmp_path)
    (tub / "manifest.json").unlink()
    (tub / "manifest.json").symlink_to(other / "manifest.json")
    _refused(capsys, [str(tub), "--out", str(tmp_path / "runs" / "r")], "manifest.json", "outside")


def test_a_fifo_named_as_an_image_is_refused_without_blocking(tmp_path):
    tub = _tub(tmp_path)
    fifo = tub / "images" / "3_cam_image_array_.jpg"
    fifo.unlink()
    os.mkfifo(str(fifo))  # reading it would block for ever
    out = tmp_path / "runs" / "run_000"
    p = subprocess.run([sys.executable, "-m", "finetune", "import", str(tub), "--out", str(out)], cwd=str(ROOT),
                       capture_output=True, text=True, timeout=30)
    assert p.returncode == 2, p.stderr
    assert "Traceback" not in p.stderr
    assert "catalog_0.catalog:4" in p.stderr and "not a regular file" in p.stderr


def test_an_image_folder_symlink_out_of_the_folder_is_refused(tmp_path, capsys):
    secret = _secret(tmp_path)
    folder = tmp_path / "photos"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / ("%06d.jpg" % i)), np.full((120, 160, 3), 40 * i, np.uint8))
    (folder / "000001.jpg").unlink()
    (folder / "000001.jpg").symlink_to(tmp_path / "secret.jpg")
    (folder / "labels.csv").write_text("frame,steer,throttle\n0,0,0.3\n1,0,0.3\n2,0,0.3\n")
    out = tmp_path / "runs" / "run_000"
    _refused(capsys, [str(folder), "--out", str(out)], "labels.csv:3", "000001.jpg", "outside")
    assert cli_main(["import", str(folder), "--out", str(out), "--on-bad", "skip"]) == 0
    assert all(f.read_bytes() != secret for f in (out / "frames").iterdir())


# -- item 8: fields Donkeycar never writes ----------------------------------------------------------------

def _with_field(rec, key: str, raw_json: str) -> str:
    """``rec`` as a JSON line whose ``key`` holds ``raw_json`` as written (json.dumps cannot write 1e400)."""
    return json.dumps(dict(rec, **{key: "@@"})).replace('"@@"', raw_json, 1)


@pytest.mark.parametrize("key, raw, needles", [
    ("_index", '"abc"', ("_index 'abc'", "not a record index")),
    ("_index", "null", ("_index None", "not a record index")),
    ("_index", "1e400", ("_index inf", "not a record index")),
    ("cam/image_array", '"a\\u0000b.jpg"', ("image 'a\\x00b.jpg'", "control character")),
    ("user/angle", "1" + "0" * 400, ("user/angle 1000", "is not a number")),
    ("_timestamp_ms", "1e308", ("_timestamp_ms 1e+308 outside",)),
    (None, "[" * 100000, ("not valid JSON", "nested too deep")),
], ids=["index_text", "index_null", "index_1e400", "nul_in_name", "angle_beyond_float", "timestamp_1e308",
        "deep_nesting"])
def test_a_hostile_record_field_is_one_line_naming_the_record(tmp_path, capsys, key, raw, needles):
    tub = _tub(tmp_path)
    _set_line(tub, 1, raw if key is None else _with_field(_records(tub)[1], key, raw))
    out = tmp_path / "runs" / "run_000"
    _refused(capsys, [str(tub), "--out", str(out)], "catalog_0.catalog:2", *needles)
    _no_run_left(out)
    assert cli_main(["import", str(tub), "--out", str(out), "--on-bad", "skip"]) == 0
    assert len(RunReader(out).rows) == 5


@pytest.mark.parametrize("deleted, needle", [(["x"], "deleted_indexes holds 'x'"),
                                             (5, "deleted_indexes 5 is not a list"),
                                             ([[1]], "deleted_indexes holds [1]")])
def test_hostile_deleted_indexes_are_one_line_naming_the_manifest(tmp_path, capsys, deleted, needle):
    tub = _tub(tmp_path)
    _catalogs(tub, deleted_indexes=deleted)
    out = tmp_path / "runs" / "run_000"
    _refused(capsys, [str(tub), "--out", str(out)], "manifest.json:5", needle)
    _catalogs(tub, deleted_indexes=[1.0, 4])  # what a JSON writer may make of an integer still deletes
    assert cli_main(["import", str(tub), "--out", str(out)]) == 0
    assert len(RunReader(out).rows) == 4


def test_a_nul_in_a_catalog_path_is_one_line(tmp_path, capsys):
    tub = _tub(tmp_path)
    _catalogs(tub, paths=["catalog_0\u0000.catalog"])
    _refused(capsys, [str(tub), "--out", str(tmp_path / "runs" / "r")], "manifest.json:5", "control character")



# -- item 10: an import killed with SIGKILL -------------------------------------------------------------

# Runs ``finetune import`` and kills it with SIGKILL (no handler, no cleanup) as it stores its 10th frame.
_KILLED_IMPORT = """
import os, signal, sys
from inference import recording
store = recording.RunWriter._store
def killing_store(self, jpeg, row):
    if self.count == 10:
        os.kill(os.getpid(), signal.SIGKILL)
    return store(self, jpeg, row)
recording.RunWriter._store = killing_store
from finetune.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_an_import_killed_mid_way_leaves_nothing_find_runs_reads_and_the_next_import_cleans_up(tmp_path, caplog):
    tub = write_tub_v2(tmp_path / "tub", [(0.01 * k, 0.3, "user") for k in range(30)])
    runs = tmp_path / "runs"
    done = write_run(runs / "run_done", [2] * 4)
    out = runs / "run_000"
    p = subprocess.run([sys.executable, "-c", _KILLED_IMPORT, "import", str(tub), "--out", str(out)],
                       cwd=str(ROOT), capture_output=True, text=True, timeout=120)
    assert p.returncode == -signal.SIGKILL, p.stderr
    left = [q for q in runs.iterdir() if q.name != "run_done"]
    assert len(left) == 1 and left[0].name.startswith(".run_000.importing-")  # what the kill left
    assert len(list((left[0] / "frames").glob("*.jpg"))) == 10
    assert not out.exists()
    # Training never reads it: find_runs skips it with a warning naming it, scan_groups sees one run.
    assert find_runs([runs]) == [done]
    assert any(left[0].name in r.getMessage() and "has not finished" in r.getMessage() for r in caplog.records)
    assert [g.name for g in scan_groups([runs])] == [str(done)]
    with pytest.raises(UserError, match="partial run"):
        find_runs([left[0]])
    # The next import to the same --out removes it and completes.
    assert cli_main(["import", str(tub), "--out", str(out)]) == 0
    assert sorted(q.name for q in runs.iterdir()) == ["run_000", "run_done"]
    assert len(RunReader(out).rows) == 30


def test_an_import_still_running_into_the_same_out_is_not_removed(tmp_path, capsys):
    tub = _tub(tmp_path)
    out = tmp_path / "runs" / "run_000"
    other = out.parent / (".run_000.importing-%d" % os.getppid())  # a live process, not this one
    (other / "frames").mkdir(parents=True)
    _refused(capsys, [str(tub), "--out", str(out)], "another finetune import", str(other))
    assert other.is_dir()
