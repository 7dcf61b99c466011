"""Hostile model metadata (issue 27): a model is refused at load, with one line naming the field and the fix,
when its metadata would make the runtime divide by zero, scale pixels to inf/0, allocate without bound,
feed the wrong command codes or drive on defaults it never declared. Every case here was accepted or
crashed with a traceback before (std = [0, 0, 0] passed warm-up and raised ZeroDivisionError at step 1).

Hostile files are made from the committed probe model by rewriting its metadata at the protobuf level
(onnx_bytes.py), so this runs on the vehicle venv too (Python 3.8, no onnx, no torch)."""
import json
import math
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
from onnx_bytes import metadata_of, with_document, with_metadata

from firmware_bridge.errors import UserError
from inference.config import PolicyConfig
from inference.metadata import OUTPUT_RANGE_KEYS, REQUIRED_KEYS, ModelMetadata
from inference.policy import Policy, read_metadata
from inference.preprocess import preprocess

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT / "tests" / "data"
PROBE = (DATA / "probe_cil.onnx").read_bytes()
BASE = json.loads(metadata_of(PROBE))
CPU_ONLY = PolicyConfig(providers=("CPUExecutionProvider",), warmup_runs=1, intra_op_threads=1)
SHIPPED = sorted((ROOT / "models" / "zoo").glob("*.onnx")) + sorted(DATA.glob("*.onnx"))


def changed(**kw):
    doc = dict(BASE)
    doc.update(kw)
    return doc


def without(*keys):
    return {k: v for k, v in BASE.items() if k not in keys}


def steer_first(ranges):
    return dict(BASE.get("output_ranges") or {"steer": [-1, 1], "gas": [0, 1], "brake": [0, 1],
                                               "speed_pred_mps": [0, 10]}, **ranges)


# (case, document, a word the refusal must name). Each was accepted by the old parser (then drove on it or
# crashed in the loop) or raised something other than UserError.
HOSTILE = [
    ("std zero", changed(std=[0, 0, 0]), "std"),
    ("std negative", changed(std=[1.0, 1.0, -1.0]), "std"),
    ("std NaN", changed(std=[math.nan, 1.0, 1.0]), "std"),
    ("std inf (zero gain)", changed(std=[math.inf, 1.0, 1.0]), "std"),
    ("std not numbers", changed(std=[[1], 1, 1]), "std"),
    ("std tiny (gain overflows float32)", changed(std=[1e-300, 1.0, 1.0]), "scaling"),
    ("mean NaN", changed(mean=[math.nan, 0.0, 0.0]), "mean"),
    ("mean inf", changed(mean=[0.0, -math.inf, 0.0]), "mean"),
    ("value_scale zero", changed(value_scale=0), "value_scale"),
    ("value_scale negative", changed(value_scale=-1 / 255), "value_scale"),
    ("value_scale NaN", changed(value_scale=math.nan), "value_scale"),
    ("value_scale a string", changed(value_scale="0.0039"), "value_scale"),
    ("value_scale 1e400 (inf)", changed(value_scale=math.inf), "value_scale"),
    ("value_scale a 401-digit integer", changed(value_scale=10 ** 400), "value_scale"),
    ("value_scale underflows float32", changed(value_scale=1e-320), "scaling"),
    ("speed_norm_mps inf", changed(speed_norm_mps=math.inf), "speed_norm_mps"),
    ("speed_norm_mps a string", changed(speed_norm_mps="10"), "speed_norm_mps"),
    ("input_height a string", changed(input_height="88"), "input_height"),
    ("input_width fractional", changed(input_width=200.5), "input_width"),
    ("input_height huge", changed(input_height=10 ** 9), "input_height"),
    ("sequence_length huge (21 GB of warm-up input on a graph with a dynamic time axis)",
     changed(layout="NTCHW", sequence_length=100000), "sequence_length"),
    ("sequence_length a string", changed(layout="NTCHW", sequence_length="4"), "sequence_length"),
    ("sequence_length true", changed(layout="NTCHW", sequence_length=True), "sequence_length"),
    ("command_codes LEFT and RIGHT swapped",
     changed(command_codes={"FOLLOW": 2, "LEFT": 4, "RIGHT": 3, "STRAIGHT": 5}), "command_codes"),
    ("branch_map with a boolean", changed(branch_map={"2": 0, "3": True, "4": 2, "5": 3}), "branch_map"),
    ("schema_version true", changed(schema_version=True), "schema_version"),
    ("architecture a number", changed(architecture=5), "architecture"),
    ("arch_config a string", changed(arch_config="cil"), "arch_config"),
    ("output_names without speed_pred", changed(output_names=["controls"]), "output_names"),
    ("output_ranges that accept anything",
     changed(output_ranges=steer_first({"steer": [-1e30, 1e30]})), "output_ranges"),
    ("output_ranges low above high", changed(output_ranges=steer_first({"gas": [1, 0]})), "output_ranges"),
    ("output_ranges NaN", changed(output_ranges=steer_first({"speed_pred_mps": [0, math.nan]})), "output_ranges"),
    ("output_ranges missing speed", changed(output_ranges={"steer": [-1, 1], "gas": [0, 1], "brake": [0, 1]}),
     "output_ranges"),
    ("missing branch_map", without("branch_map"), "branch_map"),
    ("missing command_codes", without("command_codes"), "command_codes"),
    ("missing value_scale", without("value_scale"), "value_scale"),
    ("missing mean and std", without("mean", "std"), "mean, std"),
    ("missing speed_norm_mps", without("speed_norm_mps"), "speed_norm_mps"),
    ("missing input size", without("input_height", "input_width"), "input_height, input_width"),
]


def assert_one_line(err: UserError, word: str, where: str = ""):
    text = str(err)
    assert "\n" not in text and len(text) < 400, text
    assert word in text and "export-onnx" in text, text
    assert where in text


@pytest.mark.parametrize("case,doc,word", HOSTILE, ids=[c[0] for c in HOSTILE])
def test_hostile_metadata_is_refused_at_load_naming_the_field(tmp_path, case, doc, word):
    path = tmp_path / "hostile.onnx"
    path.write_bytes(with_document(PROBE, doc))
    for load in (lambda: read_metadata(path), lambda: Policy(path, CPU_ONLY)):
        with pytest.raises(UserError) as got:
            load()
        assert_one_line(got.value, word, str(path))


def test_metadata_nested_100000_deep_is_one_line_not_a_recursion_error(tmp_path):
    path = tmp_path / "deep.onnx"
    path.write_bytes(with_metadata(PROBE, {"branchpilot": '{"architecture": ' + "[" * 100000 + "]" * 100000 + "}"}))
    with pytest.raises(UserError) as got:
        Policy(path, CPU_ONLY)
    assert_one_line(got.value, "not valid JSON", str(path))


def test_missing_keys_are_all_named_with_the_fix():
    with pytest.raises(UserError) as got:
        ModelMetadata.from_dict({"architecture": "cil", "arch_config": {}}, "m.onnx")
    text = str(got.value)
    for key in REQUIRED_KEYS[2:]:
        assert key in text, key
    assert text.startswith("m.onnx: metadata lacks ") and text.endswith("re-export the model with export-onnx")


def test_a_code_built_metadata_with_zero_std_is_refused_by_preprocessing_not_divided_by():
    meta = ModelMetadata(architecture="cil", arch_config={}, std=(0.0, 0.0, 0.0))
    with pytest.raises(UserError, match="std"):
        preprocess(np.zeros((120, 160, 3), np.uint8), meta)
    with pytest.raises(UserError, match="std"):
        meta.validate("m.onnx")


@pytest.mark.parametrize("path", SHIPPED, ids=[p.name for p in SHIPPED])
def test_shipped_and_test_models_load_with_the_contracts_output_ranges(path):
    meta = read_metadata(path)
    assert set(meta.output_ranges) == set(OUTPUT_RANGE_KEYS)
    assert meta.output_ranges["steer"] == (-1.0, 1.0)
    assert meta.output_ranges["gas"] == (0.0, 1.0) and meta.output_ranges["brake"] == (0.0, 1.0)
    assert meta.output_ranges["speed_pred_mps"] == (0.0, meta.speed_norm_mps)
    assert all(s > 0 and math.isfinite(s) for s in meta.std) and all(math.isfinite(m) for m in meta.mean)


def test_declared_output_ranges_are_kept_and_round_trip():
    doc = changed(output_ranges={"steer": [-0.5, 0.5], "gas": [0, 0.8], "brake": [0, 1], "speed_pred_mps": [0, 4],
                                 "future_output": [0, 1]})
    meta = ModelMetadata.from_dict(doc, "m.onnx")
    assert meta.output_ranges == {"steer": (-0.5, 0.5), "gas": (0.0, 0.8), "brake": (0.0, 1.0),
                                  "speed_pred_mps": (0.0, 4.0)}
    assert ModelMetadata.from_json(meta.to_json()) == meta


def test_drive_refuses_a_zero_std_model_before_the_camera_in_one_line(tmp_path, venv_bin):
    """The reaction as the truck shows it: before, warm-up passed and step 1 raised ZeroDivisionError."""
    model = tmp_path / "std0.onnx"
    model.write_bytes(with_document(PROBE, changed(std=[0, 0, 0])))
    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(3):
        cv2.imwrite(str(frames / ("%06d.jpg" % i)), np.full((240, 320, 3), 90, np.uint8))
    r = subprocess.run([str(venv_bin / "drive"), "--vehicle", str(ROOT / "deploy" / "vehicles" / "sim.toml"),
                        "--model", str(model), "--camera", str(frames), "--dry-run", "--command", "FOLLOW",
                        "--duration", "2", "--set", 'policy.providers=["CPUExecutionProvider"]'],
                       capture_output=True, text=True, timeout=120, cwd=str(tmp_path))
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and "error" in ln]
    assert r.returncode == 2, r.stderr[-2000:]
    assert "Traceback" not in r.stderr and len(lines) == 1, r.stderr[-2000:]
    assert "std0.onnx" in lines[0] and "std" in lines[0] and "export-onnx" in lines[0]
