import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from inference.errors import UserError
from inference.metadata import METADATA_KEY, SCHEMA_VERSION, ModelMetadata
from models.checkpoint import save_checkpoint
from models.export import ParityError, export_onnx, get_metadata, main, ort_session, parity, run_session
from models.fixtures import TINY, build_tiny
from models.inputs import example_batch
from models.registry import ARCHITECTURES, config_of

pytestmark = pytest.mark.needs_torch
ARCHS = sorted(ARCHITECTURES)


@pytest.mark.parametrize("arch", ARCHS)
def test_export_parity_and_metadata(arch, tmp_path):
    m = build_tiny(arch)
    path = export_onnx(m, tmp_path / "m.onnx", provenance={"epochs": 3})
    model = onnx.load(str(path))
    assert [o.version for o in model.opset_import if o.domain in ("", "ai.onnx")] == [13]
    onnx.checker.check_model(model, full_check=True)
    # the runtime reads the metadata through onnxruntime alone
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    meta = ModelMetadata.from_json(sess.get_modelmeta().custom_metadata_map[METADATA_KEY])
    assert meta.architecture == arch and meta.arch_config == config_of(m)
    assert meta.schema_version == SCHEMA_VERSION and meta.precision == "fp32"
    assert meta.layout == ("NCHW" if arch == "cil" else "NTCHW")
    assert meta.sequence_length == m.sequence_length and meta.image_shape == tuple(example_batch(
        m.sequence_length, 1, "random")[0].shape[1:])
    assert meta.branch_map == {"2": 0, "3": 1, "4": 2, "5": 3} and meta.speed_norm_mps == 10.0
    assert meta.provenance["epochs"] == 3 and meta.provenance["opset"] == 13
    assert [i.name for i in sess.get_inputs()] == ["image", "speed", "command"]
    assert [o.name for o in sess.get_outputs()] == ["controls", "branches", "speed_pred"]
    assert sess.get_inputs()[0].shape[0] == "batch"  # dynamic batch, static rest
    assert sess.get_inputs()[0].shape[1:] == list(meta.image_shape)
    # parity again here, independently of the exporter's own check: every command, batch 4
    image, speed, command = example_batch(m.sequence_length, 4, "road", seed=11)
    with torch.no_grad():
        ref = [t.numpy() for t in m(image, speed, command)]
    for r, g in zip(ref, run_session(sess, image, speed, command)):
        assert np.max(np.abs(r - g)) <= 1e-4 * 10.0  # speed_pred is m/s (x speed_norm)
    assert not m.training


@pytest.mark.parametrize("arch", ARCHS)
def test_fp16_export_keeps_float32_io_and_parity(arch, tmp_path):
    m = build_tiny(arch)
    path = export_onnx(m, tmp_path / "m16.onnx", fp16=True, check_parity=False)  # checked below
    model = onnx.load(str(path))
    assert get_metadata(model).precision == "fp16"
    f32, f16 = onnx.TensorProto.FLOAT, onnx.TensorProto.FLOAT16
    assert [i.type.tensor_type.elem_type for i in model.graph.input][:2] == [f32, f32]
    assert all(o.type.tensor_type.elem_type == f32 for o in model.graph.output)
    assert {i.data_type for i in model.graph.initializer if i.data_type in (f32, f16)} == {f16}
    assert path.stat().st_size < 0.7 * export_onnx(m, tmp_path / "m32.onnx", check_parity=False).stat().st_size
    worst = parity(m, ort_session(path, fp16=True), "fp16")
    assert max(worst.values()) <= 1e-2


def test_parity_failure_is_loud_and_leaves_no_file(tmp_path, monkeypatch):
    m = build_tiny("cil")
    good = export_onnx(m, tmp_path / "good.onnx", check_parity=False)
    other = build_tiny("cil", seed=1)  # same architecture, other weights
    with pytest.raises(ParityError, match="differs from PyTorch"):
        parity(other, ort_session(good))
    import models.export as export

    real = export.to_onnx_proto
    monkeypatch.setattr(export, "to_onnx_proto", lambda module, opset=13: real(other, opset))
    with pytest.raises(ParityError):
        export_onnx(m, tmp_path / "bad.onnx")
    assert not (tmp_path / "bad.onnx").exists() and not (tmp_path / "bad.onnx.tmp").exists()


def test_model_without_metadata_is_refused(tmp_path):
    m = build_tiny("cil")
    path = export_onnx(m, tmp_path / "m.onnx")
    model = onnx.load(str(path))
    del model.metadata_props[:]
    onnx.save(model, str(tmp_path / "bare.onnx"))
    with pytest.raises(UserError, match="no 'branchpilot' metadata"):
        get_metadata(onnx.load(str(tmp_path / "bare.onnx")), "bare.onnx")


def _cli(argv, capsys):
    rc = main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_cli_random_init_fp16(tmp_path, capsys):
    out = tmp_path / "cil.onnx"
    sets = sum([["--set", "%s=%s" % (k, json.dumps(list(v) if isinstance(v, tuple) else v))]
                for k, v in TINY["cil"].items()], [])
    rc, stdout, err = _cli(["--arch", "cil", "--out", str(out), "--fp16"] + sets, capsys)
    assert rc == 0, err
    assert out.is_file() and (tmp_path / "cil.fp16.onnx").is_file()
    assert get_metadata(onnx.load(str(out))).arch_config["width"] == 0.125
    assert "parity ok" in stdout


def test_cli_checkpoint_and_int8(tmp_path, capsys, recorded_run):
    m = build_tiny("supercam_lstm")
    ckpt = save_checkpoint(tmp_path / "lstm.pt", m, {"epochs": 2, "data_hash": "abc"})
    out = tmp_path / "lstm.onnx"
    rc, stdout, err = _cli(["--checkpoint", str(ckpt), "--out", str(out), "--int8", "--calib", str(recorded_run)],
                           capsys)
    assert rc == 0, err
    meta = get_metadata(onnx.load(str(out)))
    assert meta.architecture == "supercam_lstm" and meta.provenance["data_hash"] == "abc"
    assert get_metadata(onnx.load(str(tmp_path / "lstm.int8.onnx"))).precision == "int8"
    report = json.loads((tmp_path / "lstm.int8.json").read_text())
    assert report["heldout_frames"] == 6 and "steer" in stdout and "u8 activations" in stdout


def test_cli_int8_options(tmp_path, capsys, recorded_run):
    out = tmp_path / "c.onnx"
    sets = sum([["--set", "%s=%s" % (k, json.dumps(list(v) if isinstance(v, tuple) else v))]
                for k, v in TINY["cil"].items()], [])
    rc, stdout, err = _cli(["--arch", "cil", "--out", str(out), "--int8", "--calib", str(recorded_run),
                            "--int8-heldout", str(recorded_run), "--int8-activations", "s8",
                            "--int8-calib-method", "entropy", "--int8-quantize-outputs"] + sets, capsys)
    assert rc == 0, err
    report = json.loads((tmp_path / "c.int8.json").read_text())
    assert report["activations"] == "s8" and report["method"] == "entropy"
    assert report["fp32_layers"] == ["/image/convs/convs.0/Conv"]  # outputs quantized, the input conv not
    assert report["heldout"] == "run" and report["heldout_frames"] == 30 and "s8 activations" in stdout


@pytest.mark.parametrize("argv, needle", [
    (["--arch", "resnet", "--out", "x.onnx"], "unknown architecture 'resnet'"),
    (["--arch", "cil"], "--out is required"),
    (["--arch", "cil", "--out", "x.onnx", "--int8"], "--int8 needs --calib"),
    (["--arch", "cil", "--out", "x.onnx", "--int8-heldout", "d"], "--int8-heldout applies with --int8 only"),
    (["--arch", "cil", "--out", "x.onnx", "--set", "widht=1"], "no key 'widht'"),
])
def test_cli_errors_are_one_line(argv, needle, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc, _, err = _cli(argv, capsys)
    assert rc == 2
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("export-onnx: error: ") and needle in lines[0], err


def test_cli_checkpoint_of_another_architecture(tmp_path, capsys):
    ckpt = save_checkpoint(tmp_path / "c.pt", build_tiny("cil"))
    rc, _, err = _cli(["--arch", "supercam3d", "--checkpoint", str(ckpt), "--out", str(tmp_path / "x.onnx")], capsys)
    assert rc == 2 and "is a cil model, not supercam3d" in err and "Traceback" not in err


@pytest.mark.parametrize("arch", ["supercam_lstm", "supercam_lstm_attn"])
def test_lstm_weights_are_initializers(arch, tmp_path):
    """TensorRT's parser needs LSTM W/R/B as initializers, not Slice/Concat chains."""
    model = onnx.load(str(export_onnx(build_tiny(arch), tmp_path / "l.onnx", check_parity=False)))
    inits = {i.name for i in model.graph.initializer}
    lstms = [n for n in model.graph.node if n.op_type == "LSTM"]
    assert len(lstms) == 1 and all(x in inits for x in lstms[0].input[1:4])
    assert "lstm.weight_ih_l0" not in inits  # folded, not stored twice


def test_out_of_range_command_selects_nothing_in_the_graph():
    """The graph cannot raise: a code outside 2..5 yields all-zero controls (no steer, gas or brake)."""
    from models.fixtures import DATA_DIR

    sess = ort_session(DATA_DIR / "tiny_cil.onnx")
    image, speed, _ = example_batch(1, 3, "road", seed=2)
    controls, branches, _ = run_session(sess, image, speed, torch.tensor([1, 6, 3]))
    assert not controls[:2].any()
    np.testing.assert_array_equal(controls[2], branches[2, 1])
