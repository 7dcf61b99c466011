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

Parsing is strict, because a model is input a user (or an attacker) can hand the truck: every field has its
type, range and finiteness checked at load, the keys the runtime configures itself from must be present
(``REQUIRED_KEYS``: a model never drives on a default it was perhaps not trained with), and anything wrong
ends in one ``UserError`` line naming the field and the fix. ``output_ranges`` says the range of each output
(``OUTPUT_RANGE_KEYS``); exports before that field get the contract's (``default_output_ranges``).

``camera`` is the camera the model was trained for (``TrainedCamera``: resolution, horizontal field of view,
mounting height and pitch, the crop rows), written at export from the training runs' ``meta.json`` camera
or a vehicle config; ``drive --check`` compares it with the truck's (deploy/camera_contract.py). Optional and
checked as strictly as the rest when present: an export before the field, or one whose data came from no
known camera, loads with ``camera = None``, the "unknown camera" state (``camera_state``).
"""
import json
import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Callable, Dict, Iterable, List, Mapping, Optional, Tuple

from firmware_bridge.errors import UserError
from inference.types import CommandCode

METADATA_KEY = "branchpilot"
SCHEMA_VERSION = 1
FIX = "re-export the model with export-onnx"

DEFAULT_COMMAND_CODES = {c.name: int(c) for c in CommandCode}
DEFAULT_BRANCH_MAP = {str(int(c)): c.branch for c in CommandCode}
DEFAULT_OUTPUTS = {
    "controls": "[B,3] steer [-1,1] (+right), gas [0,1], brake [0,1] of the branch the command selects",
    "branches": "[B,4,3] steer, gas, brake of every branch, branch index = command code - 2",
    "speed_pred": "[B,1] speed the scene calls for, m/s",
}
INPUT_NAMES = ("image", "speed", "command")
OUTPUT_NAMES = ("controls", "branches", "speed_pred")
NEEDED_OUTPUTS = ("controls", "speed_pred")  # what the drive loop reads; "branches" is optional

# Keys the runtime configures preprocessing and the command -> branch mapping from: a model lacking one is
# refused (issue 27: a model without branch_map, command_codes or value_scale drove on the defaults).
# Optional, with a documented default for older exports: frame_spacing_s (0 = consecutive frames),
# output_ranges (the contract's), outputs (descriptions), provenance, schema_version (1), camera (None =
# unknown camera).
REQUIRED_KEYS = ("architecture", "arch_config", "input_height", "input_width", "channels", "channel_order",
                 "layout", "sequence_length", "value_scale", "mean", "std", "speed_norm_mps", "command_codes",
                 "branch_map", "input_names", "output_names", "precision")

# Bounds against nonsense, far from any real model (88x200, T <= 8): a hostile document must not make the
# runtime allocate gigabytes at warm-up (T x 3 x H x W floats, at most 128 MiB) or loop over a huge history.
MAX_INPUT_SIDE = 2048
MAX_SEQUENCE_LENGTH = 64
MAX_IMAGE_ELEMENTS = 2 ** 25
MAX_FRAME_SPACING_S = 10.0
SPEED_NORM_RANGE_MPS = (0.01, 100.0)
MAX_SPEED_PRED_MPS = 100.0  # a declared speed-head range beyond this is no vehicle's (the truck: ~25 m/s)
# Preprocessing is ``pixel * value_scale / std - mean / std`` in float32 for pixels 0..255: each gain and
# every result must stay a normal, finite float32 with room to spare (1.2e-38 .. 3.4e38).
SCALE_BOUNDS = (1e-30, 1e30)

# The range of each output, as the contract fixes it (models/common.py: steer = tanh, gas and brake =
# sigmoid); the speed head is linear in units of speed_norm_mps, so its range is [0, speed_norm_mps].
OUTPUT_RANGE_KEYS = ("steer", "gas", "brake", "speed_pred_mps")
CONTROL_RANGES = {"steer": (-1.0, 1.0), "gas": (0.0, 1.0), "brake": (0.0, 1.0)}


# The trained camera's keys, each as the vehicle config's CameraConfig has it (inference/config.py) and with its
# bounds: (kind, low, high).
CAMERA_KEYS: Dict[str, Tuple[str, float, float]] = {
    "width": ("int", 16, 4096), "height": ("int", 16, 4096),
    "hfov_deg": ("float", 10.0, 179.0), "mount_height_m": ("float", 0.01, 5.0), "pitch_deg": ("float", -89.0, 89.0),
    "crop_top": ("int", 0, 4096), "crop_bottom": ("int", 0, 4096),
}
# A recorded run's meta.json camera spells the mounting height as the renderer does (sitl collect: height_m)
# or as the vehicle config does (drive --record: mount_height_m).
_RECORDED_ALIASES = {"mount_height_m": ("mount_height_m", "height_m")}


@dataclass(frozen=True)
class TrainedCamera:
    """The camera a model was trained for: the frames' resolution, the lens's horizontal field of view, its height
    above the ground and pitch (negative = down), and the rows cropped off before the resize to the input."""

    width: int
    height: int
    hfov_deg: float
    mount_height_m: float
    pitch_deg: float
    crop_top: int
    crop_bottom: int

    @classmethod
    def from_config(cls, cam: Any) -> "TrainedCamera":
        """From a vehicle config's ``CameraConfig`` (the camera the training frames were recorded with)."""
        return cls(width=int(cam.width), height=int(cam.height), hfov_deg=float(cam.hfov_deg),
                   mount_height_m=float(cam.mount_height_m), pitch_deg=float(cam.pitch_deg),
                   crop_top=int(cam.crop_top), crop_bottom=int(cam.crop_bottom))

    @classmethod
    def from_values(cls, values: Mapping[str, Any]) -> "TrainedCamera":
        """From a mapping with every one of CAMERA_KEYS (checked before), each made its field's type."""
        v = values
        return cls(width=int(v["width"]), height=int(v["height"]), hfov_deg=float(v["hfov_deg"]),
                   mount_height_m=float(v["mount_height_m"]), pitch_deg=float(v["pitch_deg"]),
                   crop_top=int(v["crop_top"]), crop_bottom=int(v["crop_bottom"]))

    @classmethod
    def from_recorded(cls, camera: Any, crop: Optional[Tuple[int, int]] = None) -> Optional["TrainedCamera"]:
        """From a recorded run's ``meta.json`` camera section (``crop`` = the rows training used instead, as
        ``finetune --crop-top/--crop-bottom``); None when it lacks one of the fields or one is out of range."""
        if not isinstance(camera, Mapping):
            return None
        data: Dict[str, Any] = {}
        for key in CAMERA_KEYS:
            names = _RECORDED_ALIASES.get(key, (key,))
            value = next((camera[n] for n in names if n in camera), None)
            if value is None:
                return None
            data[key] = value
        if crop is not None:
            data["crop_top"], data["crop_bottom"] = int(crop[0]), int(crop[1])
        if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in data.values()):
            for key, (kind, _, _) in CAMERA_KEYS.items():
                if kind == "int" and float(data[key]).is_integer():
                    data[key] = int(data[key])
        if _camera_problem(data):
            return None
        return cls.from_values(data)

    def describe(self) -> str:
        return ("%dx%d, hfov %.1f deg, %.2f m high, pitch %+.1f deg, rows %d..%d"
                % (self.width, self.height, self.hfov_deg, self.mount_height_m, self.pitch_deg, self.crop_top,
                   self.height - self.crop_bottom))


def trained_camera(cameras: Iterable[Any], crop: Optional[Tuple[int, int]] = None) -> Optional[TrainedCamera]:
    """The one camera every training group was recorded with: ``cameras`` holds each recorded run's ``meta.json``
    camera section (None for a group without one, a CARLA episode); None unless all of them describe the same
    camera (a model trained on several cameras is not trained for one)."""
    found = [TrainedCamera.from_recorded(c, crop) for c in cameras]
    if not found or any(c is None for c in found) or len(set(found)) != 1:
        return None
    return found[0]


def trained_camera_of_runs(groups: Iterable[str], crop: Optional[Tuple[int, int]] = None) -> Optional[TrainedCamera]:
    """``trained_camera`` of the training groups ``groups``: each recorded run folder's ``meta.json`` camera
    (inference/recording.py); anything else (a CARLA episode) has none."""
    from pathlib import Path

    from inference.recording import RunReader, is_run

    return trained_camera([RunReader(g).meta.get("camera") if is_run(Path(g)) else None for g in groups], crop)


def vehicle_camera(vehicle: str) -> TrainedCamera:
    """The camera of a vehicle config (a name in deploy/vehicles or a .toml path; UserError naming it when it
    does not load)."""
    from inference.config import load_vehicle_config

    return TrainedCamera.from_config(load_vehicle_config(vehicle).camera)


def camera_state(meta: "ModelMetadata") -> str:
    """The model's camera in words: what it was trained for, or the unknown-camera state and the fix."""
    if meta.camera is None:
        return ("unknown camera: the model's metadata carries none (exported before the camera contract, or "
                "trained on runs of several or unknown cameras); export-onnx --set-camera MODEL --vehicle V "
                "records the vehicle config whose camera it was trained with")
    return "trained for " + meta.camera.describe()


def default_output_ranges(speed_norm_mps: Any) -> Dict[str, Tuple[float, float]]:
    """The contract's output ranges for a model with this speed normalisation."""
    ranges = dict(CONTROL_RANGES)
    ranges["speed_pred_mps"] = (0.0, _as_float(speed_norm_mps))
    return ranges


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
    input_names: Tuple[str, ...] = INPUT_NAMES
    output_names: Tuple[str, ...] = OUTPUT_NAMES
    outputs: Dict[str, str] = field(default_factory=lambda: dict(DEFAULT_OUTPUTS))
    # (low, high) of each output in OUTPUT_RANGE_KEYS: steer, gas, brake, speed_pred_mps (m/s). An output
    # outside its range by more than a margin is a fault, like NaN. Empty (the default, and every export
    # before this field) = default_output_ranges(speed_norm_mps), filled in at construction.
    output_ranges: Dict[str, Tuple[float, float]] = field(default_factory=dict)
    precision: str = "fp32"  # "fp32", "fp16", "int8"
    # data_hash, init_model, epochs, frames, git_commit, created (ISO 8601), tool versions ...
    provenance: Dict[str, Any] = field(default_factory=dict)
    schema_version: int = SCHEMA_VERSION
    # The camera the model was trained for; None = unknown (exports before this field).
    camera: Optional[TrainedCamera] = None

    def __post_init__(self) -> None:
        if not self.output_ranges:
            object.__setattr__(self, "output_ranges", default_output_ranges(self.speed_norm_mps))

    @property
    def image_shape(self) -> Tuple[int, ...]:
        """Shape of one sample's image input without the batch axis."""
        chw = (self.channels, self.input_height, self.input_width)
        return ((self.sequence_length,) + chw) if self.layout == "NTCHW" else chw

    def to_json(self) -> str:
        doc = asdict(self)
        if doc["camera"] is None:
            del doc["camera"]  # unknown: written as exports before the field were, absent
        return json.dumps(doc, sort_keys=True)

    @classmethod
    def from_json(cls, text: str, where: str = "model") -> "ModelMetadata":
        try:
            data = json.loads(text)
        except (ValueError, TypeError, RecursionError) as exc:
            why = str(exc).splitlines()[0][:80] if str(exc) else type(exc).__name__
            raise UserError("%s: metadata %r is not valid JSON (%s): %s" % (where, METADATA_KEY, why, FIX)) from None
        return cls.from_dict(data, where)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "model") -> "ModelMetadata":
        if not isinstance(data, Mapping):
            raise UserError("%s: metadata is not a JSON object: %s" % (where, FIX))
        problem, fix = _problem(data)
        if problem:
            raise UserError("%s: metadata %s: %s" % (where, problem, fix))
        missing = [n for n in REQUIRED_KEYS if n not in data]
        if missing:
            raise UserError("%s: metadata lacks %s (a model must declare them, the runtime does not guess): %s"
                            % (where, ", ".join(missing), FIX))
        # Add-only evolution: unknown keys from a newer minor export are ignored, not fatal.
        known = {f.name for f in fields(cls)}
        kwargs = {k: v for k, v in data.items() if k in known}
        for name in ("mean", "std"):
            kwargs[name] = tuple(float(v) for v in kwargs[name])
        for name in ("input_names", "output_names"):
            kwargs[name] = tuple(kwargs[name])
        for name in ("value_scale", "speed_norm_mps", "frame_spacing_s"):
            if name in kwargs:
                kwargs[name] = float(kwargs[name])
        for name in ("arch_config", "command_codes", "branch_map", "outputs", "provenance"):
            if name in kwargs:
                kwargs[name] = dict(kwargs[name])
        if "output_ranges" in kwargs:
            kwargs["output_ranges"] = {k: (float(kwargs["output_ranges"][k][0]), float(kwargs["output_ranges"][k][1]))
                                       for k in OUTPUT_RANGE_KEYS}
        if kwargs.get("camera") is not None:
            cam = kwargs["camera"]
            kwargs["camera"] = TrainedCamera.from_values(cam)
        meta = cls(**kwargs)
        meta.validate(where)
        return meta

    def validate(self, where: str = "model") -> None:
        """UserError naming the first field that breaks the contract (types, ranges, finiteness)."""
        values = vars(self)
        d = {f.name: values[f.name] for f in fields(self)}
        if isinstance(d["camera"], TrainedCamera):
            d["camera"] = asdict(d["camera"])
        problem, fix = _problem(d)
        if problem:
            raise UserError("%s: metadata %s: %s" % (where, problem, fix))

    def branch_of(self, code: int) -> int:
        return int(self.branch_map[str(int(code))])


def missing_io(meta: ModelMetadata, input_names: List[str], output_names: List[str]) -> List[str]:
    """Names the metadata promises that the graph lacks."""
    have = set(input_names) | set(output_names)
    return [n for n in tuple(meta.input_names) + tuple(meta.output_names) if n not in have]


# -- checks ----------------------------------------------------------------------------------------------------
# Each takes the raw value (as JSON gives it, or as the dataclass holds it) and returns what is wrong or "".

def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _as_float(v: Any) -> float:
    """``v`` as a float; NaN when it is not a number (bools are not) or does not fit one."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return math.nan
    try:
        return float(v)
    except OverflowError:
        return math.nan


def _finite(v: Any) -> bool:
    return math.isfinite(_as_float(v))


def _int_in(name: str, v: Any, lo: int, hi: int) -> str:
    if not (_is_int(v) and lo <= v <= hi):
        return "%s is %s, expected an integer in [%d, %d]" % (name, _show(v), lo, hi)
    return ""


def _one_of(name: str, v: Any, allowed: Tuple[str, ...]) -> str:
    if not (isinstance(v, str) and v in allowed):
        return "%s is %s, expected one of %s" % (name, _show(v), ", ".join(allowed))
    return ""


def _per_channel(name: str, v: Any, positive: bool) -> str:
    want = "3 finite numbers > 0 (one per channel)" if positive else "3 finite numbers (one per channel)"
    if not isinstance(v, (list, tuple)) or len(v) != 3:
        return "%s is %s, expected %s" % (name, _show(v), want)
    for x in v:
        if not _finite(x) or (positive and not _as_float(x) > 0):
            return "%s is %s, expected %s" % (name, _show(v), want)
    return ""


def _pinned_map(name: str, v: Any, pinned: Dict[str, int], what: str) -> str:
    if not isinstance(v, Mapping) or not all(_is_int(x) for x in v.values()) \
            or {str(k): x for k, x in v.items()} != pinned or len(v) != len(pinned):
        return "%s %s differs from the pinned %s" % (name, _show(v), what)
    return ""


def _names(name: str, v: Any, allowed: Tuple[str, ...], needed: Tuple[str, ...]) -> str:
    if not isinstance(v, (list, tuple)) or not all(isinstance(x, str) for x in v) or len(set(v)) != len(v):
        return "%s is %s, expected a list of distinct names" % (name, _show(v))
    unknown = [x for x in v if x not in allowed]
    lacking = [x for x in needed if x not in v]
    if unknown or lacking:
        return "%s is %s, expected %s%s" % (name, _show(v), ", ".join(needed),
                                            "" if needed == allowed else " (and optionally the rest of %s)"
                                            % ", ".join(allowed))
    return ""


def _ranges(v: Any) -> str:
    if not isinstance(v, Mapping):
        return "output_ranges is %s, expected an object of (low, high) per output" % _show(v)
    lacking = [k for k in OUTPUT_RANGE_KEYS if k not in v]
    if lacking:
        return "output_ranges lacks %s" % ", ".join(lacking)
    for k in OUTPUT_RANGE_KEYS:
        r = v[k]
        if not (isinstance(r, (list, tuple)) and len(r) == 2 and _finite(r[0]) and _finite(r[1])
                and _as_float(r[0]) < _as_float(r[1])):
            return "output_ranges %s is %s, expected finite [low, high] with low < high" % (k, _show(r))
        lo, hi = _as_float(r[0]), _as_float(r[1])
        bound = CONTROL_RANGES.get(k, (0.0, MAX_SPEED_PRED_MPS))
        if lo < bound[0] or hi > bound[1]:
            return ("output_ranges %s is %s, outside the contract's [%g, %g] (the drive loop would accept "
                    "outputs no vehicle can use)" % (k, _show(r), bound[0], bound[1]))
    return ""


def _camera_problem(v: Any) -> str:
    """What is wrong with a trained camera object (None is fine: unknown), or ""."""
    if not isinstance(v, Mapping):
        return "camera is %s, expected an object with %s (or null: unknown)" % (_show(v), ", ".join(CAMERA_KEYS))
    lacking = [k for k in CAMERA_KEYS if k not in v]
    if lacking:
        return "camera lacks %s" % ", ".join(lacking)
    for key, (kind, lo, hi) in CAMERA_KEYS.items():
        x = v[key]
        if kind == "int":
            if not (_is_int(x) and lo <= x <= hi):
                return "camera %s is %s, expected an integer in [%d, %d]" % (key, _show(x), lo, hi)
        elif not (_finite(x) and lo <= _as_float(x) <= hi):
            return "camera %s is %s, expected a number in [%g, %g]" % (key, _show(x), lo, hi)
    if v["crop_top"] + v["crop_bottom"] >= v["height"]:
        return "camera crop_top %d + crop_bottom %d leave no rows of %d" % (v["crop_top"], v["crop_bottom"], v["height"])
    return ""


def _scaling(value_scale: Any, mean: Any, std: Any) -> str:
    """The float32 affine of preprocessing, ``pixel * value_scale / std - mean / std`` for pixels 0..255, stays
    finite and nonzero (value_scale, mean and std are already checked one by one)."""
    lo, hi = SCALE_BOUNDS
    try:
        for m, s in zip(mean, std):
            gain = float(value_scale) / float(s)
            offset = float(m) / float(s)
            if not (lo <= gain <= hi and abs(offset) <= hi and abs(255.0 * gain - offset) <= hi):
                return ("scaling value_scale %s, mean %s, std %s maps pixels to zero or beyond float32 "
                        "(value_scale / std must lie in [%g, %g])" % (_show(value_scale), _show(mean), _show(std), lo, hi))
    except (OverflowError, ZeroDivisionError, TypeError, ValueError):
        return "scaling value_scale %s, mean %s, std %s is not computable" % (_show(value_scale), _show(mean), _show(std))
    return ""


def _problem(d: Mapping[str, Any]) -> Tuple[str, str]:
    """(what is wrong with the metadata ``d``, the fix), checking the keys it has; ("", "") when nothing is."""
    version = _version_problem(d)
    if version[0]:
        return version
    why = _value_problem(d) or _combination_problem(d)
    return (why, FIX) if why else ("", "")


def _version_problem(d: Mapping[str, Any]) -> Tuple[str, str]:
    if "schema_version" in d:
        v = d["schema_version"]
        if not _is_int(v) or v < 1:
            return "schema_version %s is not a version number (1, 2, ...)" % _show(v), FIX
        if v > SCHEMA_VERSION:
            return ("schema_version %s is newer than this runtime understands (%d)" % (_show(v), SCHEMA_VERSION),
                    "update branchpilot")
    return "", ""


def _value_problem(d: Mapping[str, Any]) -> str:
    """The first key whose value alone breaks the contract, "" when none."""
    for name, check in _CHECKS:
        if name in d:
            why = check(d[name])
            if why:
                return why
    if "output_ranges" in d:
        why = _ranges(d["output_ranges"])
        if why:
            return why
    if d.get("camera") is not None:
        return _camera_problem(d["camera"])
    return ""


def _combination_problem(d: Mapping[str, Any]) -> str:
    """Keys that are each fine but not together: the layout and the sequence, the input size, the scaling."""
    layout, t = d.get("layout"), d.get("sequence_length", 1)
    if layout == "NCHW" and t != 1:
        return "sequence_length %d with single-frame layout NCHW" % t
    if layout == "NCHW" and _as_float(d.get("frame_spacing_s", 0.0)) != 0:
        return "frame_spacing_s %g with single-frame layout NCHW" % _as_float(d["frame_spacing_s"])
    if "input_height" in d and "input_width" in d:
        n = (t if layout == "NTCHW" else 1) * 3 * d["input_height"] * d["input_width"]
        if n > MAX_IMAGE_ELEMENTS:
            return "input %d x 3 x %d x %d is %d values, more than %d" % (
                t if layout == "NTCHW" else 1, d["input_height"], d["input_width"], n, MAX_IMAGE_ELEMENTS)
    if all(k in d for k in ("value_scale", "mean", "std")):
        return _scaling(d["value_scale"], d["mean"], d["std"])
    return ""


# (key, check of its value alone), in the order they are reported.
_CHECKS: List[Tuple[str, Callable[[Any], str]]] = [
    ("architecture", lambda v: "" if isinstance(v, str) and 0 < len(v) <= 100 else
     "architecture is %s, expected a name such as cil" % _show(v)),
    ("arch_config", lambda v: "" if isinstance(v, Mapping) and all(isinstance(k, str) for k in v) else
     "arch_config is %s, expected an object" % _show(v)),
    ("provenance", lambda v: "" if isinstance(v, Mapping) else "provenance is %s, expected an object" % _show(v)),
    ("outputs", lambda v: "" if isinstance(v, Mapping) and all(isinstance(x, str) for x in v.values()) else
     "outputs is %s, expected an object of descriptions" % _show(v)),
    ("input_height", lambda v: _int_in("input_height", v, 1, MAX_INPUT_SIDE)),
    ("input_width", lambda v: _int_in("input_width", v, 1, MAX_INPUT_SIDE)),
    ("channels", lambda v: _int_in("channels", v, 3, 3)),
    ("channel_order", lambda v: _one_of("channel_order", v, ("RGB", "BGR"))),
    ("layout", lambda v: _one_of("layout", v, ("NCHW", "NTCHW"))),
    ("sequence_length", lambda v: _int_in("sequence_length", v, 1, MAX_SEQUENCE_LENGTH)),
    ("frame_spacing_s", lambda v: "" if _finite(v) and 0.0 <= _as_float(v) < MAX_FRAME_SPACING_S else
     "frame_spacing_s is %s, expected seconds in [0, %g)" % (_show(v), MAX_FRAME_SPACING_S)),
    ("value_scale", lambda v: "" if _finite(v) and _as_float(v) > 0 else
     "value_scale is %s, expected a finite number > 0 (1/255 for pixels in [0, 1])" % _show(v)),
    ("mean", lambda v: _per_channel("mean", v, positive=False)),
    ("std", lambda v: _per_channel("std", v, positive=True)),
    ("speed_norm_mps", lambda v: "" if _finite(v) and SPEED_NORM_RANGE_MPS[0] <= _as_float(v) <= SPEED_NORM_RANGE_MPS[1]
     else "speed_norm_mps is %s, expected m/s in [%g, %g]" % ((_show(v),) + SPEED_NORM_RANGE_MPS)),
    ("command_codes", lambda v: _pinned_map("command_codes", v, DEFAULT_COMMAND_CODES,
                                            "FOLLOW=2, LEFT=3, RIGHT=4, STRAIGHT=5")),
    ("branch_map", lambda v: _pinned_map("branch_map", v, DEFAULT_BRANCH_MAP,
                                         "FOLLOW=2->0, LEFT=3->1, RIGHT=4->2, STRAIGHT=5->3")),
    ("input_names", lambda v: _names("input_names", v, INPUT_NAMES, INPUT_NAMES)),
    ("output_names", lambda v: _names("output_names", v, OUTPUT_NAMES, NEEDED_OUTPUTS)),
    ("precision", lambda v: _one_of("precision", v, ("fp32", "fp16", "int8"))),
]
