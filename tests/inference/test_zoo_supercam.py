"""The bundled SuperCam (models/zoo/supercam_lstm_attn_sim.onnx) declares its history and runs on the vehicle
runtime (Python 3.8, onnxruntime, no torch)."""
from pathlib import Path

import numpy as np
import pytest

from inference.config import PolicyConfig
from inference.policy import Policy
from inference.types import CommandCode

MODEL = Path(__file__).resolve().parents[2] / "models" / "zoo" / "supercam_lstm_attn_sim.onnx"


def test_bundled_supercam_declares_four_frames_a_tenth_of_a_second_apart():
    if not MODEL.is_file():
        pytest.skip("%s not bundled" % MODEL)
    pol = Policy(MODEL, PolicyConfig(providers=("CPUExecutionProvider",), warmup_runs=1, intra_op_threads=1))
    m = pol.meta
    assert (m.architecture, m.layout, m.sequence_length, m.frame_spacing_s) == ("supercam_lstm_attn", "NTCHW", 4, 0.1)
    # Trained first from the cil's weights (models/zoo/train_supercam_sim.py), then continued from itself
    # (stage 8, finetune --init; models/zoo/README.md): the provenance names the step that made this file.
    assert m.provenance["init_model"].startswith(("weights:models/zoo/cil_sim.onnx",
                                                  "models/zoo/supercam_lstm_attn_sim.onnx"))
    rng = np.random.default_rng(0)
    x = rng.random((4, 3, 88, 200), dtype=np.float32)
    p = pol.predict(x, 1.5, CommandCode.FOLLOW)
    assert all(np.isfinite([p.steer, p.gas, p.brake, p.speed_pred_mps]))
    assert -1.0 <= p.steer <= 1.0 and 0.0 <= p.gas <= 1.0
