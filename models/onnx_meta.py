"""Shared ONNX helpers of models/: the branchpilot metadata entry of a model file (read, write) and a CPU
ONNX Runtime session for checks and benchmarks.

models.export (writes models) and models.quantize (rewrites them as int8) both need these; they live
here so that neither imports the other for them (export -> quantize is the only edge between the two).
No torch: the metadata contract itself is inference.metadata's.
"""
from pathlib import Path
from typing import Union

import onnx

from inference.errors import UserError
from inference.metadata import METADATA_KEY, ModelMetadata


def set_metadata(model: onnx.ModelProto, meta: ModelMetadata) -> None:
    for p in list(model.metadata_props):
        if p.key == METADATA_KEY:
            model.metadata_props.remove(p)
    entry = model.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, meta.to_json()


def get_metadata(model: onnx.ModelProto, where: str = "model") -> ModelMetadata:
    for p in model.metadata_props:
        if p.key == METADATA_KEY:
            return ModelMetadata.from_json(p.value, where)
    raise UserError("%s has no %r metadata: export it with export-onnx (branchpilot models only)"
                    % (where, METADATA_KEY))


# ONNX Runtime 1.32's CPU layout pass (NCHWc) crashes the process (SIGSEGV at session creation) on our
# fp16 supercam_lstm_attn graph; 1.19 (the vehicle venv's) is fine, and so are the other fp16 graphs and
# every fp32 one. Disabling only that pass costs fp16 on CPU little (fp16 is for TensorRT on the TX2).
FP16_DISABLED_OPTIMIZERS = ("NchwcTransformer",)


def ort_session(model: Union[onnx.ModelProto, str, Path], fp16: bool = False, threads: int = 0):
    """A CPU session (``threads`` 0 = onnxruntime's default) for checks and benchmarks."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.log_severity_level = 3
    if threads:
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
    data = model.SerializeToString() if isinstance(model, onnx.ModelProto) else str(model)
    disabled = list(FP16_DISABLED_OPTIMIZERS) if fp16 else None
    return ort.InferenceSession(data, so, providers=["CPUExecutionProvider"], disabled_optimizers=disabled)
