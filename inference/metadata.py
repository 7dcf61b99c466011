"""The model contract: a JSON document every exported ONNX file carries in ``metadata_props``.

``models/`` writes it at export; the runtime reads it (through onnxruntime, no onnx package needed),
configures preprocessing from it, and refuses a model without it, naming what is missing.

Forward contract for every architecture:
  inputs   image   float32 [B,3,88,200] (or [B,T,3,88,200] for sequence models), RGB, values in [0,1]
           speed   float32 [B,1] measured speed in m/s (the model divides by ``speed_norm_mps`` itself)
           command int64   [B]   CARLA code 2..5
  outputs  controls   [B,3]   steer, gas, brake of the branch the command selects
           branches   [B,4,3] all four branches
           speed_pred [B,1]   predicted speed, m/s
"""
import json
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Dict, List, Mapping, Tuple

from firmware_bridge.errors import UserError
from inference.types import CommandCode

METADATA_KEY = "branchpilot"
SCHEMA_VERSION = 1

DEFAULT_COMMAND_CODES = {c.name: int(c) for c in CommandCode}
DEFAULT_BRANCH_MAP = {str(int(c)): c.branch for c in CommandCode}
DEFAULT_OUTPUTS = {
    "controls": "[B,3] steer [-1,1] (+right), gas [0,1], brake [0,1] of the branch the command selects",
    "branches": "[B,4,3] steer, gas, brake of every branch, branch index = command code - 2",
    "speed_pred": "[B,1] speed the scene calls for, m/s",
}


@dataclass(frozen=True)
class ModelMetadata:
    architecture: str  # "cil", "supercam3d", "supercam_lstm", "supercam_lstm_attn"
    arch_config: Dict[str, Any]  # the architecture's config dataclass as a dict
    input_height: int = 88
    input_width: int = 200
    channels: int = 3
    channel_order: str = "RGB"
    layout: str = "NCHW"  # "NCHW" single frame, "NTCHW" sequence
    sequence_length: int = 1
    # Sequence models: seconds between the T input frames as trained (newest last, so the history spans
    # (T-1) x this). The drive loop and the bench pick frames this far apart from the camera's stream, whatever
    # its rate. 0 = consecutive frames at whatever rate (single-frame models; exports before this field).
    frame_spacing_s: float = 0.0
    value_scale: float = 1.0 / 255.0  # pixel = uint8 * value_scale, then (pixel - mean) / std
    mean: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    std: Tuple[float, float, float] = (1.0, 1.0, 1.0)
    speed_norm_mps: float = 10.0  # speed input is divided by this inside the model
    command_codes: Dict[str, int] = field(default_factory=lambda: dict(DEFAULT_COMMAND_CODES))
    branch_map: Dict[str, int] = field(default_factory=lambda: dict(DEFAULT_BRANCH_MAP))
    input_names: Tuple[str, ...] = ("image", "speed", "command")
    output_names: Tuple[str, ...] = ("controls", "branches", "speed_pred")
    outputs: Dict[str, str] = field(default_factory=lambda: dict(DEFAULT_OUTPUTS))
    precision: str = "fp32"  # "fp32", "fp16", "int8"
    # data_hash, init_model, epochs, frames, git_commit, created (ISO 8601), tool versions ...
    provenance: Dict[str, Any] = field(default_factory=dict)
    schema_version: int = SCHEMA_VERSION

    @property
    def image_shape(self) -> Tuple[int, ...]:
        """Shape of one sample's image input without the batch axis."""
        chw = (self.channels, self.input_height, self.input_width)
        return ((self.sequence_length,) + chw) if self.layout == "NTCHW" else chw

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str, where: str = "model") -> "ModelMetadata":
        try:
            data = json.loads(text)
        except ValueError as exc:
            raise UserError("%s: metadata %r is not valid JSON (%s): re-export the model with export-onnx"
                            % (where, METADATA_KEY, exc)) from None
        return cls.from_dict(data, where)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "model") -> "ModelMetadata":
        if not isinstance(data, Mapping):
            raise UserError("%s: metadata is not a JSON object: re-export the model with export-onnx" % where)
        known = {f.name: f for f in fields(cls)}
        required = [n for n in ("architecture", "arch_config") if n not in data]
        if required:
            raise UserError("%s: metadata lacks %s: re-export the model with export-onnx"
                            % (where, ", ".join(required)))
        version = data.get("schema_version", SCHEMA_VERSION)
        if not isinstance(version, int) or version > SCHEMA_VERSION:
            raise UserError("%s: metadata schema_version %r is newer than this runtime understands (%d): "
                            "update branchpilot" % (where, version, SCHEMA_VERSION))
        # Add-only evolution: unknown keys from a newer minor export are ignored, not fatal.
        kwargs = {k: v for k, v in data.items() if k in known}
        for name in ("mean", "std", "input_names", "output_names"):
            if name in kwargs:
                kwargs[name] = tuple(kwargs[name])
        meta = cls(**kwargs)
        meta.validate(where)
        return meta

    def validate(self, where: str = "model") -> None:
        def bad(what: str) -> UserError:
            return UserError("%s: metadata %s: re-export the model with export-onnx" % (where, what))

        if self.layout not in ("NCHW", "NTCHW"):
            raise bad("layout is %r, expected NCHW or NTCHW" % self.layout)
        if self.layout == "NCHW" and self.sequence_length != 1:
            raise bad("sequence_length %d with single-frame layout NCHW" % self.sequence_length)
        if self.sequence_length < 1:
            raise bad("sequence_length %d < 1" % self.sequence_length)
        if not (isinstance(self.frame_spacing_s, (int, float)) and 0.0 <= self.frame_spacing_s < 10.0):
            raise bad("frame_spacing_s %r, expected seconds in [0, 10)" % (self.frame_spacing_s,))
        if self.layout == "NCHW" and self.frame_spacing_s != 0:
            raise bad("frame_spacing_s %r with single-frame layout NCHW" % (self.frame_spacing_s,))
        if self.channel_order not in ("RGB", "BGR"):
            raise bad("channel_order %r, expected RGB or BGR" % self.channel_order)
        if self.channels != 3 or len(self.mean) != 3 or len(self.std) != 3:
            raise bad("expects 3 channels with 3 mean and std values")
        if self.input_height <= 0 or self.input_width <= 0:
            raise bad("input size %dx%d" % (self.input_width, self.input_height))
        if not self.speed_norm_mps > 0:
            raise bad("speed_norm_mps %r must be > 0" % self.speed_norm_mps)
        if self.precision not in ("fp32", "fp16", "int8"):
            raise bad("precision %r" % self.precision)
        expected = {str(int(c)): c.branch for c in CommandCode}
        if {str(k): v for k, v in self.branch_map.items()} != expected:
            raise bad("branch_map %r differs from the pinned FOLLOW=2->0, LEFT=3->1, RIGHT=4->2, STRAIGHT=5->3"
                      % (self.branch_map,))

    def branch_of(self, code: int) -> int:
        return int(self.branch_map[str(int(code))])


def missing_io(meta: ModelMetadata, input_names: List[str], output_names: List[str]) -> List[str]:
    """Names the metadata promises that the graph lacks."""
    have = set(input_names) | set(output_names)
    return [n for n in tuple(meta.input_names) + tuple(meta.output_names) if n not in have]
