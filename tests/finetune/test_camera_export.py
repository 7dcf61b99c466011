"""finetune records the camera of the runs it trained on in model.onnx's metadata (inference/metadata.py
``trained_camera_of_runs``, models/export.py): runs recorded by ``sitl collect`` (the producer's own meta.json)."""
import subprocess
import sys
from pathlib import Path

import pytest

from inference.config import load_vehicle_config
from inference.metadata import TrainedCamera

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
from finetune.train import TrainConfig, train  # noqa: E402
from models.export import get_metadata  # noqa: E402

pytestmark = pytest.mark.needs_torch
ROOT = Path(__file__).resolve().parents[2]
HIGH = TrainedCamera.from_config(load_vehicle_config("sim_highcam").camera)


def test_finetune_records_the_camera_of_its_runs(tmp_path):
    """Runs recorded by ``sitl collect`` on sim_highcam.toml (the producer's own meta.json), a tiny model trained on
    them by ``finetune``: its model.onnx says it was trained for that camera; with sim.toml's runs mixed in, for
    none."""
    for vehicle, seed in (("sim_highcam", 3), ("sim", 4)):
        subprocess.run([sys.executable, "-m", "sitl", "collect", "--town", "town1", "--weathers", "clear_noon",
                        "--episodes", "2", "--frames-per-episode", "20", "--fps", "10", "--vehicle", vehicle,
                        "--seed", str(seed), "--out", str(tmp_path / vehicle)], cwd=str(ROOT), check=True,
                       capture_output=True, timeout=120)
    tiny = (("width", 0.125), ("image_fc", (32, 32)), ("speed_fc", (8, 8)), ("join_fc", 32), ("branch_fc", (16, 16)),
            ("speed_head_fc", (16, 16)))

    def trained_for(*data):
        out = tmp_path / ("out_" + "_".join(Path(d).name for d in data))
        train(TrainConfig(data=tuple(str(d) for d in data), out=str(out), arch="cil", arch_overrides=tiny, epochs=1,
                          batch_size=16, progress=False, val_fraction=0.5, threads=1, check_sim=False))
        return get_metadata(onnx.load(str(out / "model.onnx"))).camera

    assert trained_for(tmp_path / "sim_highcam") == HIGH
    assert trained_for(tmp_path / "sim_highcam", tmp_path / "sim") is None
