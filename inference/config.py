"""Vehicle configuration: one TOML file per vehicle (deploy/vehicles/*.toml) -> typed frozen dataclasses.

The file holds only what differs from the defaults below. An unknown key, a wrong type or an
out-of-range value is a ``UserError`` naming the file, the key and what was expected. Every CLI takes
``--set section.key=value`` (TOML value syntax; bare words are strings) to override single values.
"""
import dataclasses
import math
import sys
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterable, Mapping, Optional, Tuple

from firmware_bridge.config import (
    ChannelConfig,
    LimitsConfig,
    LinkConfig,
    channel_problem,
    link_problem,
    spec,
)
from firmware_bridge.errors import UserError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised by the Python 3.8 run
    import tomli as tomllib


@dataclass(frozen=True)
class CameraConfig:
    source: str = spec("0", help="camera URI: 0, /dev/video0, file.mp4, a folder, gst:..., http://...")
    width: int = spec(640, min=16, max=4096)
    height: int = spec(480, min=16, max=4096)
    fps: float = spec(30.0, min=1.0, max=240.0)
    # Rows cut off the top (sky, above the horizon) and bottom (own bonnet) before resizing to the model
    # input: they depend on where the camera is mounted, not on the model.
    crop_top: int = spec(0, min=0, max=4096)
    crop_bottom: int = spec(0, min=0, max=4096)
    stall_timeout_s: float = spec(1.0, min=0.05, max=60.0, help="no new frame for this long = stalled")
    # Stalled already means neutral; a camera still dead after this long (reopen backoff tried several
    # times: a USB camera re-enumerates in ~0.5 s) ends drive with an error so systemd restarts it.
    dead_timeout_s: float = spec(5.0, min=0.5, max=3600.0, help="no frame for this long ends drive with an error")
    # Mounting, as a pinhole camera: the simulator renders from it and crop_top/crop_bottom follow from it.
    # Defaults: CARLA's CoRL 2017 camera (1.4 m high, 15 deg down, 100 deg FOV) scaled to the 1/5 truck.
    hfov_deg: float = spec(100.0, min=10.0, max=179.0, help="horizontal field of view")
    mount_height_m: float = spec(0.30, min=0.01, max=5.0, help="lens above the ground")
    pitch_deg: float = spec(-15.0, min=-89.0, max=89.0, help="optical axis above the horizontal; negative = down")
    mount_forward_m: float = spec(0.40, min=-5.0, max=5.0, help="lens ahead of the rear axle")


@dataclass(frozen=True)
class LoopConfig:
    rate_hz: float = spec(0.0, min=0.0, max=200.0, help="drive loop rate; 0 = the camera rate")
    status_period_s: float = spec(2.0, min=0.1, max=600.0)
    run_log: str = spec("", help="JSONL run log path; empty = none")
    # The capture thread turns each new frame into the model input as it arrives (once per frame, while the
    # drive thread waits for it, on an image still in cache); the step then starts at the ONNX run.
    preprocess_in_capture: bool = spec(True, help="preprocess each frame in the camera's capture thread")
    realtime_priority: int = spec(0, min=0, max=99, help="SCHED_FIFO priority of the drive process's threads "
                                  "(inference/realtime.py); 0 = normal scheduling")
    # Leaving the truck armed after drive exits lets the human drive it home on the radio; disarming is opt-in.
    disarm_on_exit: bool = spec(False, help="disarm the autopilot when drive exits (SIGINT/SIGTERM, goal)")


@dataclass(frozen=True)
class PolicyConfig:
    providers: Tuple[str, ...] = spec(("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"))
    trt_fp16: bool = spec(True)
    trt_cache_dir: str = spec("~/.cache/branchpilot/trt", help="TensorRT engine cache; first start builds it")
    intra_op_threads: int = spec(0, min=0, max=64, help="0 = onnxruntime's default")
    inter_op_threads: int = spec(1, min=0, max=64)
    warmup_runs: int = spec(3, min=0, max=1000)
    # onnxruntime's CPU threads spin after each run by default: at one run per camera frame that burns the
    # cores the capture thread and the MAVLink receiver need between frames, so it is off unless asked for.
    allow_spinning: bool = spec(False, help="let onnxruntime's CPU threads busy-wait between runs")


@dataclass(frozen=True)
class PostprocessConfig:
    brake_threshold: float = spec(0.1, min=0.0, max=1.0, help="brake below this is zero (thesis 5.8)")
    gas_beats_brake: bool = spec(True, help="gas > brake -> brake = 0 (thesis 5.8)")
    limit_speed: bool = spec(True, help="no gas above limits.speed_limit_mps")
    anti_stall: bool = spec(True)
    # CIL reference: measured < 2 m/s while the speed head says > 3 m/s -> push. Scaled for a 3 m/s truck.
    stall_speed_mps: float = spec(0.3, min=0.0, max=30.0)
    stall_pred_speed_mps: float = spec(0.8, min=0.0, max=30.0)
    stall_gas: float = spec(0.3, min=0.0, max=1.0)
    steer_lowpass_alpha: float = spec(1.0, min=0.0, max=1.0, help="1 = no filter; y += alpha * (x - y)")
    # Below this measured speed a negative throttle would put the ESC into reverse, not brake; 0.2 m/s is
    # above the GPS speed noise of a standing truck (u-blox M8: ~0.05-0.1 m/s).
    reverse_lockout_speed_mps: float = spec(0.2, min=0.0, max=5.0, help="no negative throttle below this speed")


@dataclass(frozen=True)
class GovernorConfig:
    """The speed governor (inference/governor.py): opt-in, off unless ``enabled``."""

    # The speed head predicts from the image the speed the expert drove there; the gas branch of a
    # behaviour-cloned model follows its speed *input* instead (Codevilla 2019's inertia). When on and the
    # model is not braking, gas is at least the expert's own speed law aimed at the speed head:
    # gas_per_mps * pred + kp * (pred - measured). gas_per_mps is what holds 1 m/s (vehicle specific: the
    # sim ESC reaches 8 m/s at full throttle, so 1/8); kp is the expert's (sitl.expert speed_kp).
    enabled: bool = spec(False, help="gas floor from the speed head's predicted speed (inference/governor.py)")
    gas_per_mps: float = spec(0.125, min=0.0, max=1.0, help="gas that holds 1 m/s (sim: 1/8)")
    kp: float = spec(0.5, min=0.0, max=5.0, help="gas per m/s of speed below the speed head's")
    # The floor only lifts inertia, never a slow-down the model asks for: it applies while the model's gas is
    # at least this share of what holds the measured speed (gas_per_mps x speed). A behaviour-cloned model
    # asks for about the holding gas when it means "go on" and for much less before a car or a stop.
    min_gas_ratio: float = spec(0.5, min=0.0, max=1.0, help="no floor while gas < this x the holding gas")
    # In a LEFT/RIGHT branch (an intersection turn) the speed law aims at no more than this speed, and above
    # it the law's gas (or brake) replaces a larger gas: the bundled model under-steers in turns taken at the
    # expert's cruise speed. 0 = off.
    turn_mps: float = spec(0.0, min=0.0, max=10.0, help="the governor's target in LEFT/RIGHT turns (0 = off)")
    # Where the speed head predicts at least this much below the measured speed (a car ahead, a curve), the
    # speed law's gas or brake aimed at the speed head replaces a larger throttle, in any branch. 0 = off.
    slow_margin_mps: float = spec(0.0, min=0.0, max=10.0,
                                  help="the speed law brakes when measured exceeds the speed head by this (0 = off)")


@dataclass(frozen=True)
class RouteConfig:
    turn_angle_deg: float = spec(30.0, min=1.0, max=179.0, help="bearing change that makes a waypoint a turn")
    turn_lead_m: float = spec(8.0, min=0.0, max=500.0, help="emit the turn command this far before the turn")
    turn_exit_m: float = spec(4.0, min=0.0, max=500.0, help="keep the turn command this far after the turn")
    acceptance_radius_m: float = spec(2.0, min=0.1, max=100.0)
    gps_hold_s: float = spec(2.0, min=0.0, max=60.0, help="keep the last command this long without GPS")
    off_route_warn_m: float = spec(5.0, min=0.1, max=1000.0)
    off_route_stop_m: float = spec(12.0, min=0.1, max=1000.0)
    min_course_speed_mps: float = spec(0.5, min=0.0, max=10.0, help="below this, GPS course is ignored")
    # Sized for a typical u-blox M8/M9 GPS: ~2 m noise, 5-10 Hz position updates.
    gps_stale_s: float = spec(1.0, min=0.05, max=60.0, help="a position older than this is no fix (5-10 missed updates)")
    off_route_confirm_s: float = spec(1.0, min=0.0, max=60.0, help="stop only after this long beyond off_route_stop_m")
    turn_merge_m: float = spec(5.0, min=0.0, max=100.0, help="bends closer than this along the route are one turn")
    command_hysteresis_m: float = spec(3.0, min=0.0, max=50.0, help="a turn command drops only this far back (1.5 x GPS noise)")
    position_filter_gain: float = spec(0.4, min=0.01, max=1.0, help="per fix; 1 = raw GPS, lower = smoother")
    jump_reset_m: float = spec(10.0, min=1.0, max=1000.0, help="a fix this far from the prediction resets the filter")
    source: str = spec("", help="where drive's route comes from without --route/--command: autopilot (the mission "
                                "on the Pixhawk), a route file, or fixed:FOLLOW; empty = give --route")


@dataclass(frozen=True)
class VehicleConfig:
    name: str = spec("vehicle")
    link: LinkConfig = field(default_factory=LinkConfig)
    channels: ChannelConfig = field(default_factory=ChannelConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    postprocess: PostprocessConfig = field(default_factory=PostprocessConfig)
    governor: GovernorConfig = field(default_factory=GovernorConfig)
    route: RouteConfig = field(default_factory=RouteConfig)

    @property
    def loop_rate_hz(self) -> float:
        return self.loop.rate_hz or self.camera.fps


def vehicles_dir() -> Path:
    """deploy/vehicles beside this package (source tree or installed)."""
    return Path(__file__).resolve().parent.parent / "deploy" / "vehicles"


def resolve_vehicle(name_or_path: str) -> Path:
    """A path, or a shipped vehicle's name ("maxx", "sim")."""
    p = Path(name_or_path).expanduser()
    if p.exists() or p.suffix == ".toml" or "/" in name_or_path:
        return p
    return vehicles_dir() / (name_or_path + ".toml")


# --------------------------------------------------------------------------- typed conversion

_TYPE_WORDS = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}


def _describe(tp: Any) -> str:
    if tp in _TYPE_WORDS:
        return _TYPE_WORDS[tp]
    if typing.get_origin(tp) in (tuple, Tuple):
        args = typing.get_args(tp)
        inner = args[0] if args else Any
        return "a list of %s" % _describe(inner).replace("an ", "").replace("a ", "")
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return "a table [%s]" % tp.__name__
    return str(tp)


def _convert(tp: Any, value: Any, key: str, where: str) -> Any:
    def fail(extra: str = "") -> UserError:
        return UserError("%s: %s: expected %s%s, got %r" % (where, key, _describe(tp), extra, value))

    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise fail()
        return build(tp, value, where, key + ".")
    if tp is bool:
        if not isinstance(value, bool):
            raise fail()
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise fail()
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise fail()
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise fail()
        return value
    if typing.get_origin(tp) in (tuple, Tuple):
        inner = (typing.get_args(tp) or (Any,))[0]
        if not isinstance(value, (list, tuple)):
            raise fail()
        return tuple(_convert(inner, v, "%s[%d]" % (key, i), where) for i, v in enumerate(value))
    raise UserError("%s: %s: unsupported config type %r" % (where, key, tp))  # pragma: no cover


def build(cls: Any, data: Mapping[str, Any], where: str, prefix: str = "") -> Any:
    """Instantiate dataclass ``cls`` from ``data``, checking keys, types and ranges."""
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in dataclasses.fields(cls)}
    for key in data:
        if key not in known:
            raise UserError("%s: unknown key %s%s: expected one of %s"
                            % (where, prefix, key, ", ".join(sorted(known))))
    kwargs: Dict[str, Any] = {}
    for name, f in known.items():
        if name not in data:
            continue
        key = prefix + name
        value = _convert(hints[name], data[name], key, where)
        md = f.metadata
        if "choices" in md and value not in md["choices"]:
            raise UserError("%s: %s: expected one of %s, got %r" % (where, key, ", ".join(map(str, md["choices"])), value))
        if "min" in md and value < md["min"]:
            raise UserError("%s: %s: expected a value >= %s, got %r" % (where, key, md["min"], value))
        if "max" in md and value > md["max"]:
            raise UserError("%s: %s: expected a value <= %s, got %r" % (where, key, md["max"], value))
        kwargs[name] = value
    return cls(**kwargs)


def to_dict(obj: Any) -> Dict[str, Any]:
    """Dataclass -> plain dict with lists for tuples (what TOML holds)."""
    out: Dict[str, Any] = {}
    values = vars(obj)
    for f in dataclasses.fields(obj):
        v = values[f.name]
        if dataclasses.is_dataclass(v):
            out[f.name] = to_dict(v)
        elif isinstance(v, tuple):
            out[f.name] = list(v)
        else:
            out[f.name] = v
    return out


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"%s"' % v.replace("\\", "\\\\").replace('"', '\\"')
    if isinstance(v, list):
        return "[%s]" % ", ".join(_toml_value(x) for x in v)
    raise TypeError(type(v))  # pragma: no cover


def to_toml(obj: Any) -> str:
    """Write a config dataclass as TOML (round-trips through ``load_vehicle_config``)."""
    lines = []

    def emit(d: Dict[str, Any], table: str) -> None:
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
        if table and scalars:
            lines.append("\n[%s]" % table)
        for k, v in scalars.items():
            lines.append("%s = %s" % (k, _toml_value(v)))
        for k, v in d.items():
            if isinstance(v, dict):
                emit(v, (table + "." if table else "") + k)

    emit(to_dict(obj), "")
    return "\n".join(lines).lstrip("\n") + "\n"


# --------------------------------------------------------------------------- overrides and loading

def _parse_override(item: str) -> Tuple[Tuple[str, ...], Any]:
    if "=" not in item:
        raise UserError("--set %r: expected section.key=value, e.g. --set limits.speed_limit_mps=2.0" % item)
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise UserError("--set %r: expected section.key=value" % item)
    try:
        value = tomllib.loads("v = " + raw.strip())["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()  # a bare word is a string: --set camera.source=/dev/video1
    return tuple(key.split(".")), value


def apply_overrides(data: Dict[str, Any], overrides: Iterable[str]) -> Dict[str, Any]:
    for item in overrides:
        path, value = _parse_override(item)
        node = data
        for part in path[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise UserError("--set %s: %s is a value, not a section" % (item, part))
            node = child
        node[path[-1]] = value
    return data


def config_from_dict(data: Mapping[str, Any], where: str) -> VehicleConfig:
    """A ``VehicleConfig`` from what ``to_dict`` wrote (a recorded run's), checked as a TOML file is."""
    cfg = build(VehicleConfig, data, where)
    problem = channel_problem(cfg.channels) or link_problem(cfg.link)
    if problem is not None:
        raise UserError("%s: %s: %s" % (where, problem[0], problem[1]))
    return cfg


def load_vehicle_config(path: Optional[str] = None, overrides: Iterable[str] = ()) -> VehicleConfig:
    """Load ``path`` (a file or a shipped vehicle name; None = defaults) and apply ``--set`` overrides."""
    data: Dict[str, Any] = {}
    where = "defaults"
    if path is not None:
        p = resolve_vehicle(path)
        where = str(p)
        if not p.is_file():
            shipped = ", ".join(sorted(x.stem for x in vehicles_dir().glob("*.toml")))
            raise UserError("%s: no such vehicle config: give a TOML path or one of: %s" % (p, shipped))
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        except UnicodeDecodeError:
            raise UserError("%s: not a text file: give a TOML vehicle config" % p) from None
        except tomllib.TOMLDecodeError as exc:
            raise UserError("%s: invalid TOML (%s): fix the file" % (p, exc)) from None
    overrides = list(overrides)
    if overrides:
        data = apply_overrides(data, overrides)
        where = where + " with --set"
    cfg = build(VehicleConfig, data, where)
    problem = channel_problem(cfg.channels) or link_problem(cfg.link)
    if problem is not None:
        raise UserError("%s: %s: %s" % (where, problem[0], problem[1]))
    return cfg
