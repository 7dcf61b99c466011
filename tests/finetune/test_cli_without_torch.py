"""``finetune`` where the train extra is not installed (the on-vehicle venv, a user's laptop without torch):
--help, import and label work; training and rehearsal-set say in one line what to install. The modules are
hidden from a subprocess (``sys.modules[name] = None``: import fails, find_spec says absent), so the test runs
in the full dev venv too; in .venv38 they are absent for real."""
import json
import subprocess
import sys
from pathlib import Path

from finetune.options import TRAIN_MODULES

ROOT = Path(__file__).resolve().parents[2]
TUB_V1 = ROOT / "tests" / "data" / "donkeycar" / "tub_v1"
RUN = ("import sys\nfor m in %r: sys.modules[m] = None\nfrom finetune.cli import main\n"
       "sys.exit(main(sys.argv[1:]))\n" % (TRAIN_MODULES,))


def _finetune(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-c", RUN] + [str(a) for a in args], cwd=str(cwd),
                          capture_output=True, text=True, timeout=120)


def test_help_import_and_label_need_no_torch(tmp_path):
    for args in (["--help"], ["import", "--help"], ["label", "--help"], ["rehearsal-set", "--help"]):
        p = _finetune(*args)
        assert p.returncode == 0 and "usage: finetune" in p.stdout, (args, p.stderr)
        assert "Traceback" not in p.stderr
    run = tmp_path / "run"
    p = _finetune("import", TUB_V1, "--out", run)
    assert p.returncode == 0 and "imported 11 frames" in p.stdout, p.stderr
    p = _finetune("label", run, "--set", "FOLLOW", "0:")
    assert p.returncode == 0, p.stderr
    assert json.loads((run / "meta.json").read_text())["import_format"] == "donkeycar_tub_v1"


def test_training_without_torch_is_one_line_naming_the_install(tmp_path):
    for args, what in ((["--data", tmp_path, "--out", tmp_path / "o"], "finetune (training)"),
                       (["--resume", tmp_path / "o"], "finetune (training)"),
                       (["rehearsal-set", "--model", ROOT / "tests" / "data" / "tiny_cil.onnx", "--data", tmp_path,
                         "--out", tmp_path / "r"], "finetune rehearsal-set")):
        p = _finetune(*args)
        assert p.returncode == 2, p.stderr
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
        assert lines[0].startswith("finetune: error: %s needs PyTorch and the train extra (missing here: torch" % what)
        assert "make setup" in lines[0] and "pip install torch==2.13.0" in lines[0] and ".[train]" in lines[0]
    assert not (tmp_path / "o").exists() and not (tmp_path / "r").exists()
