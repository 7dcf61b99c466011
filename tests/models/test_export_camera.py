"""export-onnx and the model's camera: --vehicle writes the vehicle config's camera into the metadata (fp32 and
fp16), --set-camera rewrites only the camera of an existing model (graph and weights byte for byte). The training
path is tests/finetune/test_camera_export.py."""
import json

import onnx
import pytest

from inference.config import load_vehicle_config
from inference.metadata import METADATA_KEY, TrainedCamera
from models.export import export_onnx, get_metadata, main, set_camera
from models.fixtures import build_tiny

pytestmark = pytest.mark.needs_torch
SIM = TrainedCamera.from_config(load_vehicle_config("sim").camera)
HIGH = TrainedCamera.from_config(load_vehicle_config("sim_highcam").camera)


def test_export_writes_the_camera_it_is_given(tmp_path):
    path = export_onnx(build_tiny("cil"), tmp_path / "m.onnx", camera=HIGH)
    assert get_metadata(onnx.load(str(path))).camera == HIGH
    assert get_metadata(onnx.load(str(export_onnx(build_tiny("cil"), tmp_path / "u.onnx")))).camera is None


def test_cli_vehicle_and_set_camera(tmp_path, capsys):
    out = tmp_path / "m.onnx"
    assert main(["--arch", "cil", "--set", "width=0.125", "--out", str(out), "--vehicle", "sim", "--fp16"]) == 0
    assert get_metadata(onnx.load(str(out))).camera == SIM
    assert get_metadata(onnx.load(str(tmp_path / "m.fp16.onnx"))).camera == SIM
    before = onnx.load(str(out))
    assert main(["--set-camera", str(out), "--vehicle", "sim_highcam"]) == 0
    assert "wrote camera 320x240, hfov 85.0 deg, 0.40 m high, pitch -22.0 deg" in capsys.readouterr().out
    after = onnx.load(str(out))
    assert after.graph.SerializeToString() == before.graph.SerializeToString()  # weights untouched
    doc_before = json.loads(before.metadata_props[0].value)
    doc_after = json.loads(after.metadata_props[0].value)
    assert doc_after.pop("camera") == vars(HIGH) and doc_before.pop("camera") == vars(SIM)
    assert doc_after == doc_before  # nothing else of the metadata changed, no default filled in
    assert [p.key for p in after.metadata_props] == [METADATA_KEY]


@pytest.mark.parametrize("argv, needle", [
    (["--set-camera", "m.onnx"], "--set-camera needs --vehicle V"),
    (["--set-camera", "m.onnx", "--vehicle", "sim", "--arch", "cil"], "give it only --vehicle and --out"),
    (["--set-camera", "nothing.onnx", "--vehicle", "sim"], "nothing.onnx: no such model"),
    (["--arch", "cil", "--out", "x.onnx", "--vehicle", "nowhere"], "nowhere"),
])
def test_cli_camera_errors_are_one_line(argv, needle, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    export_onnx(build_tiny("cil"), tmp_path / "m.onnx")
    assert main(argv) != 0
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1, err


def test_set_camera_refuses_a_file_that_is_not_a_model(tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a protobuf at all \xff\xfe")
    with pytest.raises(Exception, match="bad.onnx: not an ONNX model"):
        set_camera(bad, SIM)
