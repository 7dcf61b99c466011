"""experiments/train_supercam_sim.py end to end on a tiny cil: conv features cached once (keyed by the init's
sha256) and reused, per-folder repeats, whole episodes held out, an ONNX export with its frame spacing."""
import hashlib
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

from inference.recording import LabelRow, RunWriter  # noqa: E402
from models.inputs import road_scene  # noqa: E402
from models.onnx_load import load_from_onnx  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "experiments" / "train_supercam_sim.py"
TINY_CIL = ROOT / "tests" / "data" / "tiny_cil.onnx"


def _script():
    spec = importlib.util.spec_from_file_location("train_supercam_sim", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _runs(folder: Path, n_runs: int, seed: int) -> Path:
    rng = np.random.default_rng(seed)
    for r in range(n_runs):
        with RunWriter(folder / ("run%d" % r), {"name": "test"}, "sim") as w:
            for i in range(24):
                rgb = road_scene(rng, 120, 160).transpose(1, 2, 0)
                bgr = np.ascontiguousarray((rgb[:, :, ::-1] * 255).astype(np.uint8))
                w.write(bgr, LabelRow(t_s=i / 20.0, speed_mps=1.0 + 0.05 * i, command=2 + (i // 6) % 4,
                                      steer=0.1, throttle=0.3, brake=0.0))
    return folder


def test_features_are_cached_once_then_training_reuses_them(tmp_path, caplog):
    t = _script()
    a, b = _runs(tmp_path / "a", 3, 0), _runs(tmp_path / "b", 2, 1)
    cache = tmp_path / "cache"
    sha = hashlib.sha256(TINY_CIL.read_bytes()).hexdigest()[:12]
    assert t.main(["--data", str(a), str(b), "--init", str(TINY_CIL), "--cache", str(cache), "--features-only",
                   "--threads", "1", "--out", str(tmp_path / "f")]) == 0
    files = sorted(p.name for p in cache.glob("*.npy"))
    assert len(files) == 2 and all(("_init%s" % sha) in f for f in files)
    assert not (tmp_path / "f" / "model.onnx").exists()
    caplog.set_level("INFO")
    out = tmp_path / "out"
    assert t.main(["--data", str(a), str(b), "--init", str(TINY_CIL), "--cache", str(cache), "--repeat", "1,2",
                   "--epochs", "2", "--batch-size", "8", "--val-fraction", "0.3", "--threads", "1",
                   "--out", str(out)]) == 0
    assert caplog.text.count("conv features from") == 2 and "conv features ..." not in caplog.text
    rep = json.loads((out / "report.json").read_text(encoding="utf-8"))
    assert rep["init_sha256"].startswith(sha) and rep["frames"] == 5 * 24
    held = set(rep["val_episodes"])
    assert held and rep["val_frames"] == 24 * len(held)  # whole episodes
    # folder b's training frames count twice per epoch (before turn upsampling)
    train_b = 2 * 24 - 24 * sum(1 for g in held if "/b/" in g)
    train_a = 3 * 24 - 24 * sum(1 for g in held if "/a/" in g)
    assert "%d training samples per epoch" % (train_a + 2 * train_b) in caplog.text
    assert {"loss", "gas_mae", "brake_mae"} <= set(rep["before"]) and len(rep["history"]) == 2
    _, meta = load_from_onnx(out / "model.onnx")
    assert (meta.architecture, meta.sequence_length, meta.frame_spacing_s) == ("supercam_lstm_attn", 4, 0.1)
    assert meta.provenance["init_sha256_12"] == sha
    # --max-samples stops inside the first epoch, which is still validated and exported
    out2 = tmp_path / "out2"
    assert t.main(["--data", str(a), str(b), "--init", str(TINY_CIL), "--cache", str(cache), "--epochs", "3",
                   "--max-samples", "16", "--batch-size", "8", "--val-fraction", "0.3", "--threads", "1",
                   "--out", str(out2)]) == 0
    rep2 = json.loads((out2 / "report.json").read_text(encoding="utf-8"))
    assert rep2["samples_trained"] == 16 and len(rep2["history"]) == 1 and rep2["history"][0]["frames"] == 16
    assert (out2 / "model.onnx").is_file()


def test_repeat_needs_one_count_per_folder(tmp_path):
    t = _script()
    with pytest.raises(SystemExit, match="one integer >= 1 per --data folder"):
        t.main(["--data", str(tmp_path), "--init", str(TINY_CIL), "--repeat", "1,2", "--out", str(tmp_path / "o")])
