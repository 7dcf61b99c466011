"""int8 static quantization of an exported fp32 model with ONNX Runtime's tools, calibrated on the
frames of recorded runs, and the report of how far it strays from fp32 on held-out frames.

  quantize_int8("model.onnx", "model.int8.onnx", "runs/2026-12-01")   # or via export-onnx --int8 --calib

Default scheme (measured on the trained bundled model, models/zoo/cil_sim.onnx, and on full-width random
weights; figures in bench/results, bench_models):
- QDQ format (QuantizeLinear/DequantizeLinear pairs), opset 13. QOperator was no more accurate and
  much slower on ONNX Runtime's CPU provider.
- Weights int8, per output channel, symmetric. Activations uint8, asymmetric (``activations="u8"``): the
  U8S8 kernels are ONNX Runtime's native CPU path, and a ReLU whose output range starts at 0 is folded
  into the preceding Conv/Gemm, so int8 tensors flow from layer to layer without a float round trip.
  ``activations="s8"`` gives symmetric int8 activations (zero point 0), the form TensorRT's explicit
  quantization takes; ONNX Runtime's CPU provider then keeps every ReLU in float between a
  DequantizeLinear and a QuantizeLinear and leaves Gemms that share an input unfused, so it is slower.
  (The TX2's GPU has no int8 in TensorRT; fp16 is the TensorRT path there.)
- The output layers stay fp32: every Conv/Gemm/MatMul from which a graph output is reached without
  another such layer (cil: each branch's FC 256 -> 3 and the speed head's FC 256 -> 1). Quantizing them
  puts steer, gas and brake logits on one per-tensor scale set by the widest of them (brake logits
  reach large magnitudes), so steer, the smallest, loses most. They are a tiny share of the FLOPs.
  The input convolution (3 input channels, reading the image) stays fp32 too: ONNX Runtime's fp32 NCHWc
  kernel for a few-channel conv beats its QLinearConv there, at the same deviation (bench_models rows). The command selection (Mul, ReduceSum), tanh and sigmoid are never quantized; the LSTM stays float
  (ONNX Runtime has no static int8 LSTM). Conv, Gemm, MatMul and Relu are the quantized op types.
- MinMax calibration on CALIB_MAX samples. Percentile and Entropy (``method=``) gave the same steer
  deviation within 0.0005 on the bundled model; more frames did not help either.
The fp32 graph is first run through ``quant_pre_process`` (shape inference, batch norm folded into the
convolutions) so no float op sits between a conv and its QDQ.

Frames: each run's labels.csv rows in order (speed and command from the row, unlabelled commands as
FOLLOW), preprocessed by ``inference.preprocess`` exactly as on the truck; a folder with only
``frames/*.jpg`` is read too (speed 0, FOLLOW). Without ``heldout_dir``, the last HELDOUT_FRACTION of every
run is held out of calibration and used for the report: neighbouring frames are near-duplicates, so an
interleaved split would flatter the result. With ``heldout_dir``, every frame of ``calib_dir`` calibrates
and the report is on the frames of ``heldout_dir`` (other runs, e.g. another town).
"""
import json
import logging
import os
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Dict, List, Optional, Tuple, Union

import numpy as np
import onnx

from inference.errors import UserError
from inference.imagefile import ImageRefused, ImageTooLarge, read_image
from inference.metadata import ModelMetadata
from inference.preprocess import preprocess
from inference.types import CommandCode

log = logging.getLogger(__name__)

HELDOUT_FRACTION = 0.2  # of each run, its tail
CALIB_MAX = 200  # calibration samples; MinMax needs few, and each costs a full fp32 run on a shared CPU
HELDOUT_MAX = 100
ACTIVATIONS = ("u8", "s8")  # uint8 asymmetric (ONNX Runtime CPU) or int8 symmetric (TensorRT's form)
METHODS = ("minmax", "percentile", "entropy")
QUANTIZED_OPS = ("Conv", "Gemm", "MatMul", "Relu")
LAYER_OPS = ("Conv", "Gemm", "MatMul", "LSTM", "GRU", "RNN", "ConvTranspose")  # ops with weights


@dataclass(frozen=True)
class Int8Report:
    path: str
    report_path: str
    calib_frames: int
    heldout_frames: int
    steer_mad: float  # mean abs deviation from fp32 over held-out frames and all four branches
    gas_mad: float
    brake_mad: float
    speed_mad_mps: float
    controls_max_abs: float  # worst single deviation of steer/gas/brake
    activations: str = "u8"
    method: str = "minmax"
    fp32_layers: Tuple[str, ...] = ()  # Conv/Gemm/MatMul nodes left in fp32 (output layers, input conv)
    heldout: str = "tail"  # "tail" (the last HELDOUT_FRACTION of each calibration run) or the held-out folder


Sample = Tuple[np.ndarray, float, int]  # image (3,H,W) or (T,3,H,W), speed m/s, command code


def _run_samples(images: List[np.ndarray], speeds: List[float], commands: List[int], t: int) -> List[Sample]:
    out = []
    for i in range(len(images)):
        if t == 1:
            img = images[i]
        else:  # the T frames ending at i, the oldest repeated at the start of the run (FrameBuffer's rule)
            img = np.stack([images[max(0, i - t + 1 + k)] for k in range(t)])
        out.append((img, speeds[i], commands[i]))
    return out


def load_samples(calib_dir: Union[str, Path], meta: ModelMetadata) -> List[List[Sample]]:
    """Per run, its samples in order."""
    from inference.recording import RunReader, find_runs

    calib_dir = Path(calib_dir)
    if not calib_dir.is_dir():
        raise UserError("--calib %s: no such folder: give a recorded-run folder (frames/*.jpg)" % calib_dir)
    t = int(meta.sequence_length)
    runs: List[List[Sample]] = []
    if (calib_dir / "labels.csv").is_file() or list(calib_dir.rglob("labels.csv")):
        for run_path in find_runs([calib_dir]):
            reader = RunReader(run_path)
            imgs, speeds, cmds = [], [], []
            for row in reader.rows:
                imgs.append(preprocess(reader.image(row.frame), meta))
                speeds.append(0.0 if not np.isfinite(row.speed_mps) else float(row.speed_mps))
                cmds.append(int(row.command) if row.command in tuple(int(c) for c in CommandCode)
                            else int(CommandCode.FOLLOW))
            runs.append(_run_samples(imgs, speeds, cmds, t))
    else:
        files = sorted((calib_dir / "frames").glob("*.jpg")) or sorted(calib_dir.glob("*.jpg"))
        imgs = []
        for f in files:
            try:
                bgr = read_image(f)  # the header's size is checked before decoding
            except ImageTooLarge:
                raise
            except ImageRefused as exc:
                raise UserError("%s: unreadable image (%s): remove it or re-record" % (f, exc.detail)) from None
            imgs.append(preprocess(bgr, meta))
        runs.append(_run_samples(imgs, [0.0] * len(imgs), [int(CommandCode.FOLLOW)] * len(imgs), t))
    runs = [r for r in runs if r]
    if sum(len(r) for r in runs) < 2:
        raise UserError("--calib %s holds %d frames: int8 calibration needs a recorded run with frames/*.jpg "
                        "(tens of frames at least)" % (calib_dir, sum(len(r) for r in runs)))
    return runs


def split(runs: List[List[Sample]]) -> Tuple[List[Sample], List[Sample]]:
    calib, held = [], []
    for r in runs:
        n_held = max(1, int(round(len(r) * HELDOUT_FRACTION)))
        if n_held >= len(r):
            n_held = len(r) - 1 if len(r) > 1 else 0
        calib += r[:len(r) - n_held]
        held += r[len(r) - n_held:]
    if not held:
        held = calib[-1:]
    return thin(calib, CALIB_MAX), thin(held, HELDOUT_MAX)


def thin(xs: List[Sample], n: int) -> List[Sample]:
    """``n`` samples evenly spread over ``xs`` (all of them when there are fewer)."""
    if len(xs) <= n:
        return xs
    idx = np.linspace(0, len(xs) - 1, n).round().astype(int)
    return [xs[i] for i in idx]


def output_layers(model: onnx.ModelProto) -> List[str]:
    """Names of the Conv/Gemm/MatMul nodes from which a graph output is reached without passing another
    layer with weights: the layers whose outputs are the model's outputs up to elementwise ops."""
    consumers: Dict[str, List[onnx.NodeProto]] = {}
    for n in model.graph.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)
    outputs = {o.name for o in model.graph.output}

    def reaches_output(tensor: str, seen: set) -> bool:
        if tensor in outputs:
            return True
        for c in consumers.get(tensor, []):
            if c.op_type in LAYER_OPS or id(c) in seen:
                continue
            seen.add(id(c))
            if any(reaches_output(o, seen) for o in c.output):
                return True
        return False

    return [n.name for n in model.graph.node if n.op_type in ("Conv", "Gemm", "MatMul")
            and any(reaches_output(o, set()) for o in n.output)]


def input_convs(model: onnx.ModelProto) -> List[str]:
    """Names of the Conv nodes that read a graph input through no other layer with weights (the RGB input
    conv; a Reshape or Transpose may sit between)."""
    consumers: Dict[str, List[onnx.NodeProto]] = {}
    for n in model.graph.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)
    found: List[str] = []
    seen: set = set()
    todo = [i.name for i in model.graph.input]
    while todo:
        for c in consumers.get(todo.pop(), []):
            if id(c) in seen:
                continue
            seen.add(id(c))
            if c.op_type == "Conv":
                found.append(c.name)
            elif c.op_type not in LAYER_OPS:
                todo.extend(c.output)
    return [n.name for n in model.graph.node if n.name in found]


def _feeds(s: Sample) -> Dict[str, np.ndarray]:
    img, speed, cmd = s
    return {"image": img[None].astype(np.float32), "speed": np.array([[speed]], np.float32),
            "command": np.array([cmd], np.int64)}


class _Reader:
    """onnxruntime.quantization CalibrationDataReader over our samples."""

    def __init__(self, samples: List[Sample]):
        self._it = iter(samples)

    def get_next(self):
        s = next(self._it, None)
        return None if s is None else _feeds(s)

    def rewind(self):  # some onnxruntime versions call it
        pass


def quantize_int8(fp32_path: Union[str, Path], out_path: Union[str, Path], calib_dir: Union[str, Path], *,
                  heldout_dir: Optional[Union[str, Path]] = None, activations: str = "u8",
                  method: str = "minmax", quantize_outputs: bool = False,
                  quantize_input: bool = False) -> Int8Report:
    """Write the int8 model and ``<out>.json`` (the report); returns the report.

    ``activations`` "u8" (default) or "s8" (symmetric, TensorRT's form); ``method`` the calibration
    (minmax, percentile, entropy); ``quantize_outputs`` also quantizes the output layers (less accurate,
    kept for comparison); ``quantize_input`` also the input conv (slower on ONNX Runtime CPU); ``heldout_dir`` evaluates on that folder's frames instead of each run's tail."""
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    from models.onnx_meta import get_metadata, ort_session, set_metadata

    if activations not in ACTIVATIONS:
        raise UserError("int8 activations %r: use %s" % (activations, " or ".join(ACTIVATIONS)))
    if method not in METHODS:
        raise UserError("int8 calibration method %r: use one of %s" % (method, ", ".join(METHODS)))
    fp32_path, out_path = Path(fp32_path), Path(out_path)
    meta = get_metadata(onnx.load(str(fp32_path)), str(fp32_path))
    if meta.precision != "fp32":
        raise UserError("%s is %s: quantize the fp32 export" % (fp32_path, meta.precision))
    if heldout_dir is None:
        calib, held = split(load_samples(calib_dir, meta))
    else:
        if Path(heldout_dir).resolve() == Path(calib_dir).resolve():
            log.warning("int8: the held-out folder is the calibration folder: the reported deviation flatters int8")
        calib = thin([s for r in load_samples(calib_dir, meta) for s in r], CALIB_MAX)
        held = thin([s for r in load_samples(heldout_dir, meta) for s in r], HELDOUT_MAX)
    log.info("int8: calibrating on %d samples, evaluating on %d held-out", len(calib), len(held))
    u8 = activations == "u8"
    with tempfile.TemporaryDirectory() as tmp:
        pre = os.path.join(tmp, "pre.onnx")
        quant_pre_process(str(fp32_path), pre, skip_symbolic_shape=True)
        pre_model = onnx.load(pre)
        keep = ([] if quantize_input else input_convs(pre_model)) + \
            ([] if quantize_outputs else output_layers(pre_model))
        q_tmp = os.path.join(tmp, "q.onnx")
        quantize_static(pre, q_tmp, _Reader(calib), quant_format=QuantFormat.QDQ, per_channel=True,
                        activation_type=QuantType.QUInt8 if u8 else QuantType.QInt8,
                        weight_type=QuantType.QInt8, op_types_to_quantize=list(QUANTIZED_OPS),
                        nodes_to_exclude=keep,
                        calibrate_method={"minmax": CalibrationMethod.MinMax,
                                          "percentile": CalibrationMethod.Percentile,
                                          "entropy": CalibrationMethod.Entropy}[method],
                        extra_options={"ActivationSymmetric": not u8, "WeightSymmetric": True})
        qmodel = onnx.load(q_tmp)
    prov = dict(meta.provenance)
    prov.update({"quantization": "onnxruntime static QDQ; weights int8 symmetric per channel; activations %s; "
                                 "%s calibration; output layers %s; input conv %s"
                                 % ("uint8 asymmetric" if u8 else "int8 symmetric", method,
                                    "int8" if quantize_outputs else "fp32", "int8" if quantize_input else "fp32"),
                 "calib_dir": os.path.basename(os.path.normpath(str(calib_dir))), "calib_frames": len(calib)})
    meta8 = ModelMetadata.from_dict(dict(asdict(meta), precision="int8", provenance=prov))
    set_metadata(qmodel, meta8)
    onnx.checker.check_model(qmodel)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(qmodel, str(out_path))

    s32, s8 = ort_session(fp32_path), ort_session(out_path)
    dev, spd = [], []
    for s in held:
        f = _feeds(s)
        b32, p32 = s32.run(["branches", "speed_pred"], f)
        b8, p8 = s8.run(["branches", "speed_pred"], f)
        dev.append(np.abs(b8 - b32)[0])  # (4, 3)
        spd.append(float(np.abs(p8 - p32).max()))
    d = np.stack(dev)  # (N, 4, 3)
    report = Int8Report(path=str(out_path), report_path=str(out_path.with_suffix(".json")),
                        calib_frames=len(calib), heldout_frames=len(held),
                        steer_mad=float(d[:, :, 0].mean()), gas_mad=float(d[:, :, 1].mean()),
                        brake_mad=float(d[:, :, 2].mean()), speed_mad_mps=float(np.mean(spd)),
                        controls_max_abs=float(d.max()), activations=activations, method=method,
                        fp32_layers=tuple(keep),
                        heldout="tail" if heldout_dir is None else os.path.basename(os.path.normpath(str(heldout_dir))))
    Path(report.report_path).write_text(json.dumps(asdict(report), indent=2) + "\n")
    log.info("int8 deviation from fp32: steer %.4f gas %.4f brake %.4f (mean abs, %d held-out frames)",
             report.steer_mad, report.gas_mad, report.brake_mad, report.heldout_frames)
    return report
