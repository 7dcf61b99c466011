"""Load the weights of an exported ``.onnx`` back into its PyTorch module, so fine-tuning can start from
the file that is on the truck. The architecture and its config come from the metadata; the weights are
the graph's initializers, which keep the PyTorch parameter names (models.export exports without
constant folding; the exporter's deduplication of equal initializers shows up as Identity nodes, which
are followed), except the LSTM weights, folded for TensorRT and mapped back by models.onnx_fold.
fp16 files load as float32 (their values rounded to fp16); int8 files are refused.

  module, meta = load_from_onnx("truck/policy.onnx")   # then fine-tune it
"""
from pathlib import Path
from typing import Dict, Tuple, Union

import numpy as np
import onnx
import torch
from onnx import numpy_helper
from torch import nn

from inference.errors import UserError
from inference.metadata import ModelMetadata
from models.onnx_fold import torch_lstm_params
from models.onnx_meta import get_metadata
from models.registry import build_model


def _named_tensors(model: onnx.ModelProto) -> Dict[str, np.ndarray]:
    values = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    changed = True
    while changed:  # Identity chains from deduplicated initializers
        changed = False
        for node in model.graph.node:
            if node.op_type == "Identity" and node.input[0] in values and node.output[0] not in values:
                values[node.output[0]] = values[node.input[0]]
                changed = True
    values.update(torch_lstm_params(values))
    return values


def load_from_onnx(path: Union[str, Path]) -> Tuple[nn.Module, ModelMetadata]:
    """(module in eval mode, metadata); UserError for a missing file, no metadata, int8, or missing weights."""
    path = Path(path)
    if not path.is_file():
        raise UserError("%s not found: pass an .onnx written by export-onnx" % path)
    try:
        model = onnx.load(str(path))
    except Exception as exc:  # protobuf decode errors have several types
        raise UserError("%s is not an ONNX file (%s): pass an .onnx written by export-onnx"
                        % (path, str(exc).splitlines()[0][:120])) from None
    meta = get_metadata(model, str(path))
    if meta.precision == "int8":
        raise UserError("%s is int8 (its weights are quantized): load the fp32 export of the same model" % path)
    module = build_model(meta.architecture, **meta.arch_config)
    values = _named_tensors(model)
    state = module.state_dict()
    missing = [k for k in state if k not in values and not k.endswith("num_batches_tracked")]
    if missing:
        raise UserError("%s lacks weights %s (exported with constant folding?): re-export with export-onnx"
                        % (path, ", ".join(missing[:3]) + (" ..." if len(missing) > 3 else "")))
    new_state = {}
    for key, ref in state.items():
        if key.endswith("num_batches_tracked"):
            new_state[key] = ref
            continue
        arr = values[key]
        if tuple(arr.shape) != tuple(ref.shape):
            raise UserError("%s weight %s has shape %s, its %s config expects %s: re-export with export-onnx"
                            % (path, key, arr.shape, meta.architecture, tuple(ref.shape)))
        new_state[key] = torch.from_numpy(np.array(arr, dtype=np.float32, copy=True))
    module.load_state_dict(new_state)
    return module.eval(), meta
