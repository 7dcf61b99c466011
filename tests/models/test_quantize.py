import json
import shutil

import numpy as np
import onnx
import pytest

from inference.errors import UserError
from models.export import export_onnx, get_metadata, ort_session, run_session
from models.fixtures import build_tiny
from models.inputs import example_batch
from models.quantize import HELDOUT_FRACTION, input_convs, load_samples, output_layers, quantize_int8, split

pytestmark = pytest.mark.needs_torch


def _zero_points(model, weights: bool):
    """Zero points of the weight (initializer-fed) or of the activation QDQ pairs; biases (int32) left out."""
    inits = {i.name for i in model.graph.initializer}
    zps = {i.name: onnx.numpy_helper.to_array(i) for i in model.graph.initializer}
    out = []
    for n in model.graph.node:
        if n.op_type == "DequantizeLinear" and len(n.input) == 3 and n.input[2] in zps:
            is_weight = n.input[0] in inits
            if is_weight == weights and zps[n.input[2]].dtype != np.int32:
                out.append(zps[n.input[2]])
    return out


def test_int8_is_qdq_and_close_to_fp32(tmp_path, recorded_run):
    path = export_onnx(build_tiny("cil"), tmp_path / "m.onnx")
    report = quantize_int8(path, tmp_path / "m.int8.onnx", recorded_run)
    model = onnx.load(report.path)
    ops = {n.op_type for n in model.graph.node}
    assert {"QuantizeLinear", "DequantizeLinear", "Conv"} <= ops
    # weights int8 symmetric; activations uint8 (asymmetric allowed)
    w_zp, a_zp = _zero_points(model, True), _zero_points(model, False)
    assert w_zp and all(z.dtype == np.int8 and not z.any() for z in w_zp)
    assert a_zp and all(z.dtype == np.uint8 for z in a_zp)
    meta = get_metadata(model)
    assert meta.precision == "int8" and meta.provenance["calib_frames"] == report.calib_frames == 24
    assert "output layers fp32" in meta.provenance["quantization"]
    assert report.heldout_frames == 6 and report.heldout == "tail" and report.activations == "u8"
    on_disk = json.loads((tmp_path / "m.int8.json").read_text())
    assert on_disk["steer_mad"] == report.steer_mad
    # quantization perturbs, but a tiny net on frames like its calibration set stays near fp32
    assert 0.0 < report.steer_mad < 0.05 and report.gas_mad < 0.05 and report.brake_mad < 0.05
    out = run_session(ort_session(report.path), *example_batch(1, 4, "road"))
    assert out[0].shape == (4, 3) and np.isfinite(out[0]).all()


def test_output_layers_and_input_conv_stay_fp32(tmp_path, recorded_run):
    path = export_onnx(build_tiny("cil"), tmp_path / "m.onnx")
    fp32 = onnx.load(str(path))
    heads = sorted(output_layers(fp32))
    # the four branches' last FC and the speed head's last FC, nothing upstream
    assert len(heads) == 5 and all(h.endswith(".1/Gemm") for h in heads)
    assert sum("/branches/heads." in h for h in heads) == 4 and sum("/speed_head/" in h for h in heads) == 1
    assert input_convs(fp32) == ["/image/convs/convs.0/Conv"]  # the RGB input conv only
    report = quantize_int8(path, tmp_path / "m.int8.onnx", recorded_run)
    # names after quant_pre_process (batch norm folded) are those of the export
    assert sorted(report.fp32_layers) == sorted(heads + ["/image/convs/convs.0/Conv"])
    heads = list(report.fp32_layers)
    model = onnx.load(report.path)
    inits = {i.name for i in model.graph.initializer}
    producers = {o: n for n in model.graph.node for o in n.output}
    for n in model.graph.node:
        if n.op_type in ("Conv", "Gemm"):
            w = producers.get(n.input[1])
            quantized = w is not None and w.op_type == "DequantizeLinear"
            assert quantized == (n.name not in heads), n.name
            if not quantized:
                assert n.input[1] in inits  # float weight
    # and the output of an fp32 head is never squeezed through a QuantizeLinear
    qin = {n.input[0] for n in model.graph.node if n.op_type == "QuantizeLinear"}
    assert not any(n.output[0] in qin for n in model.graph.node if n.name in heads and "/convs." not in n.name)
    assert "image" not in qin  # the input conv reads the float image


def test_int8_options(tmp_path, recorded_run):
    path = export_onnx(build_tiny("supercam_lstm_attn"), tmp_path / "s.onnx")
    held = recorded_run.parent / "held"
    shutil.copytree(recorded_run, held / "run")
    rep = quantize_int8(path, tmp_path / "s.int8.onnx", recorded_run, heldout_dir=held, activations="s8",
                        method="percentile", quantize_outputs=True, quantize_input=True)
    model = onnx.load(rep.path)
    assert rep.heldout == "held" and rep.calib_frames == 30 and rep.heldout_frames == 30 and rep.fp32_layers == ()
    zps = _zero_points(model, False) + _zero_points(model, True)
    assert zps and all(z.dtype == np.int8 and not z.any() for z in zps)  # all symmetric: TensorRT's form
    assert "int8 symmetric; percentile calibration; output layers int8; input conv int8" in \
        get_metadata(model).provenance["quantization"]
    assert np.isfinite(rep.steer_mad)
    with pytest.raises(UserError, match="activations 'u16'"):
        quantize_int8(path, tmp_path / "x.onnx", recorded_run, activations="u16")
    with pytest.raises(UserError, match="method 'best'"):
        quantize_int8(path, tmp_path / "x.onnx", recorded_run, method="best")


def test_heldout_is_the_tail_of_each_run(recorded_run):
    meta = get_metadata(onnx.load(str(export_onnx(build_tiny("supercam_lstm"), recorded_run.parent / "s.onnx"))))
    runs = load_samples(recorded_run, meta)
    assert len(runs) == 1 and len(runs[0]) == 30
    assert runs[0][0][0].shape == (4, 3, 88, 200) and runs[0][0][0].dtype == np.float32
    assert runs[0][5][1] == pytest.approx(1.5) and runs[0][5][2] == 3  # speed and command from labels.csv
    # the first window repeats frame 0 (nothing older exists)
    assert np.array_equal(runs[0][0][0][0], runs[0][0][0][3])
    calib, held = split(runs)
    assert len(held) == round(30 * HELDOUT_FRACTION) and len(calib) == 30 - len(held)
    assert held[0][1] == pytest.approx(1.0 + 0.1 * 24)  # frame 24 onwards


def test_frames_only_folder_and_bad_folders(tmp_path, recorded_run):
    meta = get_metadata(onnx.load(str(export_onnx(build_tiny("cil"), tmp_path / "c.onnx"))))
    bare = tmp_path / "bare"
    shutil.copytree(recorded_run / "frames", bare / "frames")
    runs = load_samples(bare, meta)
    assert len(runs[0]) == 30 and all(s[1] == 0.0 and s[2] == 2 for s in runs[0])
    with pytest.raises(UserError, match="no such folder"):
        load_samples(tmp_path / "nope", meta)
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="holds 0 frames"):
        load_samples(tmp_path / "empty", meta)
