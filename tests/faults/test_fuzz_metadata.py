"""Fuzz of the model metadata parser (hypothesis): random JSON documents, mutations of the metadata of real
models (the committed probes and the bundled models: keys dropped, values replaced by hostile ones, elements
of lists and objects changed), and byte-level damage to the JSON text. The parser may only accept a
document or raise UserError with one line; and a model it accepts has finite, nonzero scaling, a bounded
input, the pinned commands and finite declared output ranges, and preprocesses a frame to finite values.
No torch and no onnx: this runs on the vehicle venv (Python 3.8) too."""
import json
import math
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from onnx_bytes import metadata_of, with_document

from firmware_bridge.errors import UserError
from inference.config import PolicyConfig
from inference.metadata import (
    MAX_IMAGE_ELEMENTS,
    OUTPUT_RANGE_KEYS,
    REQUIRED_KEYS,
    ModelMetadata,
)
from inference.policy import Policy
from inference.preprocess import preprocess
from inference.types import CommandCode

ROOT = Path(__file__).resolve().parents[2]
MODELS = [ROOT / "tests" / "data" / "probe_cil.onnx", ROOT / "tests" / "data" / "probe_seq3.onnx",
          ROOT / "models" / "zoo" / "cil_sim.onnx", ROOT / "models" / "zoo" / "supercam_lstm_attn_sim.onnx"]
REAL = [json.loads(metadata_of(p.read_bytes())) for p in MODELS if p.exists()]
PROBE = MODELS[0].read_bytes()
KEYS = sorted(set(REQUIRED_KEYS) | {k for doc in REAL for k in doc} | {"output_ranges", "frame_spacing_s"})
FLOAT32_MAX = float(np.finfo(np.float32).max)

# Values worth hitting more often than chance: zeros, signs, the ends of float64/float32, non-finite
# numbers, a 401-digit integer, booleans (ints to Python), and the shapes of the real values gone wrong.
SPECIAL = [0, -0.0, 1, -1, 0.5, 2, 3, 4, 88, 200, 2048, 2049, 1e-320, 1e-300, 1e-45, 1e30, 1e300, 10 ** 400,
           math.nan, math.inf, -math.inf, True, False, None, "", "RGB", "BGR", "NCHW", "NTCHW", "fp16", "1",
           [], {}, [0, 0, 0], [1, 1, 1], [math.nan, 1, 1], [1, 1, 1, 1], [0.5, 0.5], [[1], 1, 1], [-1, 1],
           [1, 0], [0, math.inf], {"2": 0, "3": 1, "4": 2, "5": 3}, {"FOLLOW": 2, "LEFT": 4, "RIGHT": 3, "STRAIGHT": 5}]

scalars = st.one_of(st.none(), st.booleans(), st.integers(), st.integers(-2 ** 70, 2 ** 70),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8), st.sampled_from(SPECIAL))
json_values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=5),
                                                            st.dictionaries(st.text(max_size=6), inner, max_size=5)),
                           max_leaves=16)


@st.composite
def mutated(draw):
    """A real model's metadata with 1-4 changes."""
    doc = json.loads(json.dumps(draw(st.sampled_from(REAL))))
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["drop", "replace", "replace", "element", "element", "add"]))
        key = draw(st.sampled_from(KEYS))
        if op == "drop":
            doc.pop(key, None)
        elif op == "replace":
            doc[key] = draw(st.one_of(st.sampled_from(SPECIAL), json_values))
        elif op == "add":
            doc[draw(st.text(min_size=1, max_size=10))] = draw(json_values)
        else:
            value = doc.get(key)
            if key == "output_ranges" and not isinstance(value, dict):
                value = doc[key] = {k: [0.0, 1.0] for k in OUTPUT_RANGE_KEYS}
            if isinstance(value, list) and value:
                value[draw(st.integers(0, len(value) - 1))] = draw(st.one_of(st.sampled_from(SPECIAL), scalars))
            elif isinstance(value, dict) and value:
                k = draw(st.sampled_from(sorted(value)))
                value[k] = draw(st.one_of(st.sampled_from(SPECIAL), json_values))
    return doc


def refused_in_one_line(err: UserError) -> None:
    text = str(err)
    assert text and "\n" not in text and len(text) < 500, text


def check_accepted(meta: ModelMetadata) -> None:
    """What every accepted model guarantees the runtime."""
    assert len(meta.std) == len(meta.mean) == meta.channels == 3
    scale = meta.value_scale
    assert isinstance(scale, float) and math.isfinite(scale) and scale > 0
    for m, s in zip(meta.mean, meta.std):
        assert isinstance(s, float) and math.isfinite(s) and s > 0
        assert isinstance(m, float) and math.isfinite(m)
        gain = np.float32(scale / s)
        assert np.isfinite(gain) and gain > 0 and np.isfinite(np.float32(m / s))
        assert abs(255.0 * float(gain) - m / s) < FLOAT32_MAX
    assert math.isfinite(meta.speed_norm_mps) and meta.speed_norm_mps > 0
    assert math.isfinite(meta.frame_spacing_s) and meta.frame_spacing_s >= 0
    shape = meta.image_shape
    assert all(isinstance(d, int) and not isinstance(d, bool) and d > 0 for d in shape)
    assert int(np.prod(shape)) <= MAX_IMAGE_ELEMENTS
    assert meta.layout in ("NCHW", "NTCHW") and meta.channel_order in ("RGB", "BGR")
    for c in CommandCode:
        assert meta.branch_of(int(c)) == c.branch and meta.command_codes[c.name] == int(c)
    assert set(meta.output_ranges) == set(OUTPUT_RANGE_KEYS)
    for lo, hi in meta.output_ranges.values():
        assert math.isfinite(lo) and math.isfinite(hi) and lo < hi
    assert {"controls", "speed_pred"} <= set(meta.output_names)
    assert sorted(meta.input_names) == ["command", "image", "speed"]
    out = preprocess(np.full((60, 80, 3), 255, np.uint8), meta)
    assert out.shape == (3, meta.input_height, meta.input_width) and np.all(np.isfinite(out))


def parse(load) -> None:
    try:
        meta = load()
    except UserError as err:
        refused_in_one_line(err)
        return
    check_accepted(meta)


# A few seconds in all on a shared core; the deadline catches a document that makes parsing itself slow.
FUZZ = settings(max_examples=300, deadline=2000, suppress_health_check=list(HealthCheck))


@settings(FUZZ, max_examples=200)
@given(doc=st.one_of(json_values, st.dictionaries(st.sampled_from(KEYS), json_values, max_size=len(KEYS))))
def test_random_documents(doc):
    parse(lambda: ModelMetadata.from_dict(doc, "fuzz.onnx"))
    parse(lambda: ModelMetadata.from_json(json.dumps(doc), "fuzz.onnx"))


@FUZZ
@given(doc=mutated())
def test_mutated_real_metadata(doc):
    parse(lambda: ModelMetadata.from_dict(doc, "fuzz.onnx"))
    parse(lambda: ModelMetadata.from_json(json.dumps(doc), "fuzz.onnx"))


@FUZZ
@given(doc=st.sampled_from(REAL), cut=st.integers(0, 10 ** 6), flips=st.lists(
    st.tuples(st.integers(0, 10 ** 6), st.integers(0, 127)), max_size=4))
def test_damaged_metadata_text(doc, cut, flips):
    text = bytearray(json.dumps(doc, sort_keys=True).encode("ascii"))
    for at, b in flips:
        text[at % len(text)] = b
    text = text[:len(text) - cut % 40] if cut % 3 == 0 else text
    parse(lambda: ModelMetadata.from_json(text.decode("ascii"), "fuzz.onnx"))


CPU_ONLY = PolicyConfig(providers=("CPUExecutionProvider",), warmup_runs=1, intra_op_threads=1)


@settings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck))
@given(doc=mutated())
def test_mutated_models_through_the_runtime(tmp_path_factory, doc):
    """End to end on real files: a model whose metadata is damaged is refused in one line at load or at
    warm-up, or loads and predicts finite controls from a preprocessed frame."""
    path = tmp_path_factory.mktemp("fuzz") / "m.onnx"
    path.write_bytes(with_document(PROBE, doc))
    try:
        pol = Policy(path, CPU_ONLY)
        pol.warmup()
    except UserError as err:
        refused_in_one_line(err)
        return
    check_accepted(pol.meta)
    frame = preprocess(np.full((60, 80, 3), 128, np.uint8), pol.meta)
    image = frame if pol.meta.layout == "NCHW" else np.stack([frame] * pol.meta.sequence_length)
    pred = pol.predict(image, 1.0, CommandCode.LEFT)
    assert math.isfinite(pred.steer) and pred.branch == 1
