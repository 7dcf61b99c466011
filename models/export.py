"""``export-onnx``: export a policy to ONNX with the branchpilot metadata contract.

  export-onnx --arch cil [--checkpoint ckpt.pt] --out model.onnx [--vehicle V] [--opset 13] [--fp16] [--int8 --calib DIR]
  export-onnx --set-camera model.onnx --vehicle V [--out other.onnx]

``--vehicle`` names the vehicle config (deploy/vehicles/V.toml or a path) whose camera the training frames were
recorded with: the metadata then carries that camera (inference.metadata.TrainedCamera) and ``drive --check``
compares it with the truck's; without it the camera stays unknown. ``--set-camera`` rewrites only the camera in
an existing model's metadata (the graph and its weights are copied byte for byte), in place unless ``--out``.

Writes ``--out`` (fp32); ``--fp16`` also writes ``<out>.fp16.onnx``; ``--int8`` also writes
``<out>.int8.onnx`` calibrated on the frames of a recorded run, and ``<out>.int8.json`` with its
deviation from fp32 on held-out frames (each run's tail, or ``--int8-heldout DIR``). The int8 scheme is
models.quantize's: uint8 activations, per-channel int8 weights, output layers and input conv in fp32;
``--int8-activations s8`` gives TensorRT's symmetric form, ``--int8-calib-method`` another calibration. Every file carries the metadata JSON (inference.metadata),
passes onnx.checker, and is checked against PyTorch in ONNX Runtime (fp32 and fp16) before it is kept.

Graph choices: opset 13 (TensorRT 8.2 / JetPack 4.6, the TX2's last); TorchScript exporter
(``dynamo=False``), which keeps the opset exactly; dynamic batch axis, static time and spatial axes;
no constant folding, so initializers keep the PyTorch parameter names (models.onnx_load reads them back)
and batch norm stays separate (ONNX Runtime and TensorRT fuse it into the convolution at load); only the
LSTM weights are folded into initializers (models.onnx_fold), as TensorRT's parser requires.
"""
import argparse
import datetime
import io
import logging
import os
import subprocess
import warnings
from pathlib import Path
from typing import Any, Dict, List, Optional, Union

import numpy as np
import onnx
import torch
from torch import nn

from inference.cliutil import run_cli, setup_logging
from inference.errors import UserError
from inference.metadata import (
    METADATA_KEY,
    ModelMetadata,
    TrainedCamera,
    default_output_ranges,
    vehicle_camera,
)
from models.inputs import COMMANDS, example_batch
from models.onnx_fold import fold_lstm_weights
from models.onnx_meta import (  # noqa: F401 - re-exported: the export API
    FP16_DISABLED_OPTIMIZERS,
    get_metadata,
    ort_session,
    set_metadata,
)
from models.quantize import ACTIVATIONS, METHODS
from models.registry import ARCHITECTURES, arch_of, build_model, config_of

log = logging.getLogger(__name__)

INPUT_NAMES = ("image", "speed", "command")
OUTPUT_NAMES = ("controls", "branches", "speed_pred")
DEFAULT_OPSET = 13  # TensorRT 8.2 (JetPack 4.6) and ONNX Runtime of that era
# Parity bounds on max abs difference vs PyTorch eager (issue 3): controls and branches as they are,
# speed_pred divided by speed_norm_mps so the bound is on the same ~[0, 1] scale.
PARITY_TOL = {"fp32": 1e-4, "fp16": 1e-2}
PARITY_BATCH = 8  # two samples per command; also run at batch 1 to prove the dynamic batch axis


class ParityError(UserError):
    """The exported graph does not reproduce PyTorch within the bound."""


def _git_commit() -> str:
    try:
        r = subprocess.run(["git", "rev-parse", "HEAD"], cwd=str(Path(__file__).resolve().parent),
                           capture_output=True, text=True, timeout=5)
        return r.stdout.strip() if r.returncode == 0 else ""
    except (OSError, subprocess.SubprocessError):
        return ""


def build_metadata(module: nn.Module, precision: str = "fp32", provenance: Optional[Dict[str, Any]] = None,
                   opset: int = DEFAULT_OPSET, camera: Optional[TrainedCamera] = None) -> ModelMetadata:
    cfg = module.config
    t = int(module.sequence_length)
    prov: Dict[str, Any] = {
        "created": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "git_commit": _git_commit(), "torch": torch.__version__, "onnx": onnx.__version__, "opset": opset,
        "exporter": "torch.onnx TorchScript (dynamo=False)"}
    prov.update(provenance or {})
    meta = ModelMetadata(
        architecture=arch_of(module), arch_config=config_of(module),
        input_height=cfg.input_height, input_width=cfg.input_width, channel_order="RGB",
        layout="NCHW" if t == 1 else "NTCHW", sequence_length=t,
        frame_spacing_s=float(getattr(cfg, "frame_spacing_s", 0.0)) if t > 1 else 0.0, value_scale=1.0 / 255.0,
        mean=(0.0, 0.0, 0.0), std=(1.0, 1.0, 1.0), speed_norm_mps=float(cfg.speed_norm_mps),
        input_names=INPUT_NAMES, output_names=OUTPUT_NAMES,
        # tanh steer, sigmoid gas and brake (models/common.py); the speed head is in units of speed_norm_mps
        output_ranges=default_output_ranges(float(cfg.speed_norm_mps)), precision=precision, provenance=prov,
        camera=camera)
    meta.validate("export")
    return meta


def to_onnx_proto(module: nn.Module, opset: int = DEFAULT_OPSET) -> onnx.ModelProto:
    """The traced fp32 graph of ``module`` in eval mode (module's own mode restored afterwards)."""
    was_training = module.training
    module.eval()
    try:
        example = example_batch(module.sequence_length, 2, "road", seed=0,
                                height=module.config.input_height, width=module.config.input_width)
        buf = io.BytesIO()
        with warnings.catch_warnings():
            # The legacy-exporter notice, and the LSTM batch warning that does not apply: h0/c0 are built
            # from the input's batch dimension at run time (tested at batch 1 and PARITY_BATCH).
            warnings.simplefilter("ignore")
            torch.onnx.export(
                module, example, buf, dynamo=False, opset_version=opset, do_constant_folding=False,
                input_names=list(INPUT_NAMES), output_names=list(OUTPUT_NAMES),
                dynamic_axes={n: {0: "batch"} for n in INPUT_NAMES + OUTPUT_NAMES})
    finally:
        module.train(was_training)
    model = onnx.load_from_string(buf.getvalue())
    model.producer_name = "branchpilot"
    return fold_lstm_weights(model)


def run_session(sess, image: torch.Tensor, speed: torch.Tensor, command: torch.Tensor) -> List[np.ndarray]:
    feeds = {"image": image.numpy().astype(np.float32), "speed": speed.numpy().astype(np.float32),
             "command": command.numpy().astype(np.int64)}
    return sess.run(list(OUTPUT_NAMES), feeds)


def parity(module: nn.Module, sess, precision: str = "fp32") -> Dict[str, float]:
    """Max abs differences ORT vs PyTorch eager on random and road-like inputs, every command, batch
    PARITY_BATCH and 1; raises ParityError past PARITY_TOL[precision]."""
    tol = PARITY_TOL[precision]
    norm = float(module.config.speed_norm_mps)
    worst = {n: 0.0 for n in OUTPUT_NAMES}
    was_training = module.training
    module.eval()
    try:
        for kind in ("random", "road"):
            for seed, batch in ((1, PARITY_BATCH), (2, 1)):
                image, speed, command = example_batch(module.sequence_length, batch, kind, seed,
                                                      module.config.input_height, module.config.input_width)
                if batch == 1:
                    batches = [(image, speed, torch.tensor([c])) for c in COMMANDS]
                else:
                    batches = [(image, speed, command)]
                for img, spd, cmd in batches:
                    with torch.no_grad():
                        ref = [t.numpy() for t in module(img, spd, cmd)]
                    got = run_session(sess, img, spd, cmd)
                    for name, r, g in zip(OUTPUT_NAMES, ref, got):
                        scale = norm if name == "speed_pred" else 1.0
                        if r.shape != g.shape:
                            raise ParityError("ONNX output %s has shape %s, PyTorch %s: export is broken"
                                              % (name, g.shape, r.shape))
                        worst[name] = max(worst[name], float(np.max(np.abs(r - g.astype(np.float32)))) / scale)
    finally:
        module.train(was_training)
    bad = {k: v for k, v in worst.items() if not v <= tol}
    if bad:
        raise ParityError("%s ONNX output differs from PyTorch by %s > %g: the export is not faithful"
                          % (precision, ", ".join("%s %.3g" % kv for kv in sorted(bad.items())), tol))
    return worst


def export_onnx(module: nn.Module, out_path: Union[str, Path], *, provenance: Optional[Dict[str, Any]] = None,
                opset: int = DEFAULT_OPSET, fp16: bool = False, check_parity: bool = True,
                camera: Optional[TrainedCamera] = None) -> Path:
    """Export ``module`` to ``out_path`` (fp16 when ``fp16``) with its metadata (``camera``: the camera it was
    trained for, None = unknown); checker + ORT parity.

    Nothing is left at ``out_path`` when a check fails."""
    out_path = Path(out_path)
    precision = "fp16" if fp16 else "fp32"
    model = to_onnx_proto(module, opset)
    if fp16:
        from models.fp16 import convert_to_fp16

        model = convert_to_fp16(model)
    set_metadata(model, build_metadata(module, precision, provenance, opset, camera))
    try:
        onnx.checker.check_model(model, full_check=True)
    except onnx.checker.ValidationError as exc:
        raise UserError("exported %s graph fails onnx.checker (%s): report this as a bug"
                        % (precision, str(exc).splitlines()[0][:200])) from None
    if check_parity:
        worst = parity(module, ort_session(model, fp16=fp16), precision)
        log.info("%s parity vs PyTorch: %s", precision, ", ".join("%s %.2g" % kv for kv in worst.items()))
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(out_path.name + ".tmp")
    onnx.save(model, str(tmp))
    os.replace(str(tmp), str(out_path))
    return out_path


def set_camera(model_path: Union[str, Path], camera: Optional[TrainedCamera],
               out_path: Optional[Union[str, Path]] = None) -> Path:
    """Rewrite only the camera of ``model_path``'s metadata (the graph, its weights and every other metadata
    field stay as they are, defaults not filled in), into ``out_path`` (default: in place, atomically)."""
    import dataclasses
    import json

    src = Path(model_path)
    if not src.is_file():
        raise UserError("%s: no such model: give the .onnx to rewrite" % src)
    try:
        model = onnx.load(str(src))
    except Exception as exc:  # protobuf raises DecodeError and others for a file that is not ONNX
        raise UserError("%s: not an ONNX model (%s): give a .onnx written by export-onnx"
                        % (src, str(exc).splitlines()[0][:120] if str(exc) else type(exc).__name__)) from None
    get_metadata(model, str(src))  # the model's own metadata must hold before anything is added to it
    entry = next(p for p in model.metadata_props if p.key == METADATA_KEY)
    doc = json.loads(entry.value)
    doc["camera"] = dataclasses.asdict(camera) if camera is not None else None
    entry.value = json.dumps(doc, sort_keys=True)
    get_metadata(model, str(src))  # and after
    out = Path(out_path) if out_path else src
    tmp = out.with_name(out.name + ".tmp")
    onnx.save(model, str(tmp))
    os.replace(str(tmp), str(out))
    return out


def sibling(out: Path, tag: str, suffix: str = ".onnx") -> Path:
    """model.onnx -> model.<tag>.onnx"""
    return out.with_name(out.stem + "." + tag + suffix)


# ----------------------------------------------------------------------------------------------- CLI

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="export-onnx", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--arch", help="architecture: %s (default: the checkpoint's)" % ", ".join(ARCHITECTURES))
    p.add_argument("--checkpoint", help="checkpoint .pt written by finetune (default: random init)")
    p.add_argument("--out", required=False, help="output .onnx path")
    p.add_argument("--vehicle", help="vehicle config (name in deploy/vehicles or a .toml) whose camera the training "
                                     "frames were recorded with: written into the metadata (default: unknown camera)")
    p.add_argument("--set-camera", metavar="MODEL", help="rewrite only the camera of MODEL's metadata from --vehicle "
                                                        "(weights untouched), in place unless --out")
    p.add_argument("--opset", type=int, default=DEFAULT_OPSET, help="ONNX opset (13: TensorRT 8.2 / JetPack 4.6)")
    p.add_argument("--fp16", action="store_true", help="also write <out>.fp16.onnx")
    p.add_argument("--int8", action="store_true", help="also write <out>.int8.onnx, static int8 (needs --calib)")
    p.add_argument("--calib", help="recorded-run folder with frames to calibrate int8 on")
    p.add_argument("--int8-heldout", metavar="DIR",
                   help="recorded-run folder to report the int8 deviation on (default: the tail of each --calib run)")
    p.add_argument("--int8-activations", choices=ACTIVATIONS, default="u8",
                   help="u8: uint8 asymmetric, ONNX Runtime's fast CPU path (default); s8: int8 symmetric "
                        "(zero point 0, TensorRT's form; slower on ONNX Runtime CPU)")
    p.add_argument("--int8-calib-method", choices=METHODS, default="minmax", help="calibration; default %(default)s")
    p.add_argument("--int8-quantize-outputs", action="store_true",
                   help="also quantize the output layers (kept fp32 by default: steer loses most when quantized)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="architecture config override for a random-init export, e.g. --set width=0.5")
    p.add_argument("--seed", type=int, default=0, help="weight init seed without --checkpoint")
    p.add_argument("-v", "--verbose", action="count", default=0)
    return p


def _parse_overrides(items: List[str]) -> Dict[str, Any]:
    import json

    out: Dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise UserError("--set %r: use KEY=VALUE, e.g. --set width=0.5" % item)
        try:
            out[key.strip()] = json.loads(value)
        except ValueError:
            out[key.strip()] = value
    return out


def _main(argv: List[str]) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    camera = vehicle_camera(args.vehicle) if args.vehicle else None
    if args.set_camera:
        if args.arch or args.checkpoint or args.fp16 or args.int8 or args.overrides:
            raise UserError("--set-camera rewrites the camera of an existing model: give it only --vehicle and --out")
        if camera is None:
            raise UserError("--set-camera needs --vehicle V: the vehicle config whose camera the model was trained with")
        out = set_camera(args.set_camera, camera, args.out)
        print("wrote camera %s into %s (weights untouched)" % (camera.describe(), out))
        return 0
    if camera is None:
        log.warning("no --vehicle: the model's camera stays unknown (drive --check warns on it)")
    if not args.out:
        raise UserError("--out is required: pass the .onnx path to write")
    if args.int8 and not args.calib:
        raise UserError("--int8 needs --calib DIR: a recorded-run folder with frames/*.jpg")
    if args.int8_heldout and not args.int8:
        raise UserError("--int8-heldout applies with --int8 only: add --int8 --calib DIR")
    out = Path(args.out)
    provenance: Dict[str, Any] = {}
    if args.checkpoint:
        from models.checkpoint import load_checkpoint

        if args.overrides:
            raise UserError("--set does not apply with --checkpoint: the checkpoint carries its config")
        module, extra = load_checkpoint(args.checkpoint, arch=args.arch)
        provenance.update({k: v for k, v in extra.items() if isinstance(v, (str, int, float, bool))})
        provenance["checkpoint"] = os.path.basename(args.checkpoint)
    else:
        if not args.arch:
            raise UserError("pass --arch (%s) or --checkpoint" % ", ".join(ARCHITECTURES))
        torch.manual_seed(args.seed)
        module = build_model(args.arch, **_parse_overrides(args.overrides))
        provenance.update({"init": "random", "seed": args.seed})
    module.eval()
    export_onnx(module, out, provenance=provenance, opset=args.opset, camera=camera)
    print("wrote %s (fp32, parity ok)" % out)
    if args.fp16:
        path16 = export_onnx(module, sibling(out, "fp16"), provenance=provenance, opset=args.opset, fp16=True,
                             camera=camera)
        print("wrote %s (fp16, parity ok)" % path16)
    if args.int8:
        from models.quantize import quantize_int8

        report = quantize_int8(out, sibling(out, "int8"), args.calib, heldout_dir=args.int8_heldout,
                               activations=args.int8_activations, method=args.int8_calib_method,
                               quantize_outputs=args.int8_quantize_outputs)
        print("wrote %s (int8, %s activations; steer/gas/brake mean abs deviation from fp32 on %d held-out "
              "frames: %.4f / %.4f / %.4f; report %s)"
              % (report.path, report.activations, report.heldout_frames, report.steer_mad, report.gas_mad,
                 report.brake_mad, report.report_path))
    return 0


def main(argv: Optional[List[str]] = None) -> int:
    return run_cli("export-onnx", _main, argv)


if __name__ == "__main__":
    raise SystemExit(main())
