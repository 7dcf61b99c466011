"""The ONNX policy runtime: one onnxruntime session configured from the model's metadata.

Execution providers are tried in the configured order (TensorRT fp16 with an engine cache -> CUDA ->
CPU), keeping only those the installed onnxruntime build has; the one that runs is logged. A model
without branchpilot metadata, with inputs other than the metadata promises, or that outputs NaN/inf at
warm-up is refused with one line. ``predict`` is called once per drive-loop step (camera rate).
"""
import logging
import math
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple, Type, Union

import numpy as np
import onnxruntime as ort

from firmware_bridge.errors import UserError
from inference.config import PolicyConfig
from inference.metadata import METADATA_KEY, ModelMetadata, missing_io
from inference.types import CommandCode, Prediction

log = logging.getLogger(__name__)

TRT = "TensorrtExecutionProvider"
CUDA = "CUDAExecutionProvider"
CPU = "CPUExecutionProvider"

_ORT_ERRORS: Tuple[Type[BaseException], ...] = (RuntimeError, ValueError)
try:  # the exception classes live in a private module whose path has moved between releases
    from onnxruntime.capi import onnxruntime_pybind11_state as _state

    _ORT_ERRORS = _ORT_ERRORS + (_state.Fail, _state.InvalidArgument, _state.InvalidGraph,
                                 _state.InvalidProtobuf, _state.NoSuchFile, _state.RuntimeException)
except (ImportError, AttributeError):  # pragma: no cover
    pass


def _check_file(path: Path) -> None:
    if not path.is_file():
        raise UserError(f"{path}: no such model file: give --model an exported .onnx file")


def _metadata_of(session: "ort.InferenceSession", where: str) -> ModelMetadata:
    props = session.get_modelmeta().custom_metadata_map
    if METADATA_KEY not in props:
        raise UserError(f"{where}: model has no {METADATA_KEY!r} metadata: export it with export-onnx "
                        "(models.export)")
    return ModelMetadata.from_json(props[METADATA_KEY], where)


def _open(path: Path, options: Optional["ort.SessionOptions"], providers: List[Any]) -> "ort.InferenceSession":
    try:
        return ort.InferenceSession(str(path), sess_options=options, providers=providers)
    except _ORT_ERRORS as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UserError(f"{path}: onnxruntime cannot load it ({first[:200]}): give a valid exported "
                        ".onnx model") from None


def read_metadata(path: Union[str, Path]) -> ModelMetadata:
    """The branchpilot metadata of an ONNX file (via onnxruntime; the onnx package is not needed)."""
    path = Path(path).expanduser()
    _check_file(path)
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL  # only reading: skip the work
    opts.log_severity_level = 3
    return _metadata_of(_open(path, opts, [CPU]), str(path))


def choose_providers(cfg: PolicyConfig, available: Optional[List[str]] = None) -> List[Any]:
    """The configured providers the installed build has, in order, with their options; CPU always last."""
    available = list(ort.get_available_providers() if available is None else available)
    chosen: List[Any] = []
    for name in cfg.providers:
        if name not in available:
            log.info("execution provider %s not in this onnxruntime build: skipped", name)
            continue
        if name == TRT:
            cache = Path(cfg.trt_cache_dir).expanduser()
            try:
                cache.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise UserError(f"policy.trt_cache_dir {cache}: cannot create it ({exc.strerror}): "
                                "set a writable folder") from None
            chosen.append((TRT, {"trt_fp16_enable": bool(cfg.trt_fp16), "trt_engine_cache_enable": True,
                                 "trt_engine_cache_path": str(cache)}))
        else:
            chosen.append(name)
    if not any((p[0] if isinstance(p, tuple) else p) == CPU for p in chosen):
        chosen.append(CPU)  # a GPU provider falls back to CPU for nodes it cannot run
    return chosen


def checked_inputs(meta: ModelMetadata, image: np.ndarray, speed_mps: float,
                   command: CommandCode) -> Tuple[int, float]:
    """What every predict() checks before the model runs (``Policy`` and the simulator's batched policy): the
    command's CARLA code (2..5) and the image's shape, refused with a ValueError; a non-finite speed reads 0."""
    code = int(command)
    if code not in (2, 3, 4, 5):
        raise ValueError(f"command {command!r} outside the CARLA codes 2..5: refused before the model")
    if image.shape != meta.image_shape:
        raise ValueError(f"image shape {image.shape!r}, the model expects {meta.image_shape!r}")
    return code, float(speed_mps) if math.isfinite(speed_mps) else 0.0


def _static_dims(shape: List[Any]) -> List[Optional[int]]:
    return [d if isinstance(d, int) and d > 0 else None for d in shape]


class Policy:
    """An exported branched policy ready to drive."""

    def __init__(self, path: Union[str, Path], policy_cfg: PolicyConfig, clock=time.monotonic_ns) -> None:
        self.path = Path(path).expanduser()
        self.cfg = policy_cfg
        self._clock = clock
        _check_file(self.path)
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.intra_op_num_threads = int(policy_cfg.intra_op_threads)
        opts.inter_op_num_threads = int(policy_cfg.inter_op_threads)
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.log_severity_level = 3
        spin = "1" if policy_cfg.allow_spinning else "0"
        opts.add_session_config_entry("session.intra_op.allow_spinning", spin)
        opts.add_session_config_entry("session.inter_op.allow_spinning", spin)
        providers = choose_providers(policy_cfg)
        self.session = _open(self.path, opts, providers)
        where = str(self.path)
        self.meta = _metadata_of(self.session, where)
        self.provider = self.session.get_providers()[0]
        log.info("policy %s (%s, %s) on %s (session providers %s)", self.path.name, self.meta.architecture,
                 self.meta.precision, self.provider, ",".join(self.session.get_providers()))
        self._check_io(where)
        # All four branches too where the graph has the output the metadata describes (one more output
        # fetched: the graph computes every branch anyway); a model without it still drives.
        outs = {o.name for o in self.session.get_outputs()}
        self.has_branches = "branches" in self.meta.output_names and "branches" in outs
        self._out_names = ["controls", "speed_pred"] + (["branches"] if self.has_branches else [])
        self._speed = np.zeros((1, 1), np.float32)
        self._command = np.zeros((1,), np.int64)
        self._image_dtype = np.float16 if self._input_type("image") == "tensor(float16)" else np.float32

    def _input_type(self, name: str) -> str:
        return {i.name: i.type for i in self.session.get_inputs()}[name]

    def _check_io(self, where: str) -> None:
        meta = self.meta
        ins = {i.name: i for i in self.session.get_inputs()}
        outs = {o.name: o for o in self.session.get_outputs()}
        missing = missing_io(meta, list(ins), list(outs))
        if missing:
            raise UserError(f"{where}: graph lacks {', '.join(missing)} that its metadata names (inputs "
                            f"{', '.join(ins)}, outputs {', '.join(outs)}): re-export the model")
        need_out = [n for n in ("controls", "speed_pred") if n not in outs]
        if need_out:
            raise UserError(f"{where}: graph has no output {', '.join(need_out)}: re-export the model with export-onnx")
        extra = [n for n in ins if n not in meta.input_names]
        if extra:
            raise UserError(f"{where}: graph needs inputs {', '.join(extra)} the runtime does not feed: "
                            "re-export the model")
        image = ins["image"]
        want = (None,) + tuple(meta.image_shape)
        dims = _static_dims(list(image.shape))
        if len(dims) != len(want) or any(d is not None and d != w for d, w in zip(dims[1:], want[1:])):
            raise UserError(f"{where}: input image has shape {list(image.shape)} but the metadata says "
                            f"{meta.layout} {['B'] + list(want[1:])}: re-export the model")
        if image.type not in ("tensor(float)", "tensor(float16)"):
            raise UserError(f"{where}: input image is {image.type}, expected float: re-export the model")
        if ins["speed"].type != "tensor(float)" or len(ins["speed"].shape) != 2:
            raise UserError(f"{where}: input speed is {ins['speed'].type} {ins['speed'].shape}, expected float "
                            "[B,1]: re-export the model")
        if ins["command"].type != "tensor(int64)" or len(ins["command"].shape) != 1:
            raise UserError(f"{where}: input command is {ins['command'].type} {ins['command'].shape}, expected "
                            "int64 [B]: re-export the model")

    def _run(self, image: np.ndarray, speed_mps: float, code: int) -> Tuple[np.ndarray, ...]:
        """(controls, speed_pred[, branches])"""
        self._speed[0, 0] = speed_mps
        self._command[0] = code
        batch = image[None]
        if batch.dtype != self._image_dtype:
            batch = batch.astype(self._image_dtype)
        return tuple(self.session.run(self._out_names, {"image": batch, "speed": self._speed,
                                                        "command": self._command}))

    def warmup(self) -> None:
        """Run every command on a blank input ``warmup_runs`` times (at least once); refuse NaN/inf output.

        The first runs are also where TensorRT builds (or loads) its engine, so the loop never pays that.
        """
        runs = max(1, int(self.cfg.warmup_runs))
        blank = np.zeros(self.meta.image_shape, np.float32)
        t0 = time.perf_counter()
        for _ in range(runs):
            for code in CommandCode:
                controls, speed_pred = self._run(blank, 0.0, int(code))[:2]
                if controls.shape[-1] != 3 or not (np.all(np.isfinite(controls)) and np.all(np.isfinite(speed_pred))):
                    what = "NaN/inf" if controls.shape[-1] == 3 else f"controls of shape {controls.shape}"
                    raise UserError(f"{self.path}: model outputs {what} at warm-up (command {code.name}): it is "
                                    "broken, re-train or re-export it")
        log.info("policy warm-up: %d x %d runs in %.1f ms", runs, len(CommandCode), 1e3 * (time.perf_counter() - t0))

    def predict(self, image: np.ndarray, speed_mps: float, command: CommandCode) -> Prediction:
        """``image`` is preprocessed: (3,H,W), or (T,3,H,W) for sequence models."""
        code, speed = checked_inputs(self.meta, image, speed_mps, command)
        t0 = time.perf_counter()
        out = self._run(image, speed, code)
        dt = time.perf_counter() - t0
        c = out[0].reshape(-1)
        branches = out[2].reshape(4, 3) if len(out) > 2 and out[2].size == 12 else None
        return Prediction(steer=float(c[0]), gas=float(c[1]), brake=float(c[2]),
                          speed_pred_mps=float(out[1].reshape(-1)[0]), branch=self.meta.branch_of(code),
                          t_mono_ns=self._clock(), inference_s=dt, branches=branches)

    def describe(self) -> Dict[str, Any]:
        return {"path": str(self.path), "architecture": self.meta.architecture, "precision": self.meta.precision,
                "provider": self.provider, "layout": self.meta.layout,
                "sequence_length": self.meta.sequence_length}
