"""Replay: re-run a recorded drive through the same loop, with no link (``drive --replay RUN``).

Recording (``ReplayLog``, an observer of the drive loop, on whenever ``drive --record`` is): every step's
inputs go to ``RUN/replay.jsonl`` and every frame the loop saw to ``RUN/replay_frames/``:

- the step's clock readings (sense, send, after the send);
- the frame it ran on (id, stamps, file) and whether the camera was stalled;
- the whole telemetry snapshot and the route's command;
- whether the link's gate was open, and why not;
- what the loop requested, applied and sent, and why.

A frame that came encoded (an MJPEG stream's JPEG) is stored as those bytes, so a replay decodes the very
pixels the model saw; a raw frame (a USB camera) is stored as PNG, losslessly.

Replaying (``replay_run``) builds the loop from replay parts and steps it once per recorded step:
- ``ReplayCamera``: the recorded frames;
- ``ReplayLink``: the recorded telemetry, and the recorded gate deciding what goes out;
- ``ReplayRoute``: the recorded commands;
- ``ReplayClock``: the recorded readings;
- a real ``Policy`` (the run's model, or another one), with the run's vehicle config.

With the same model, the applied and sent controls and the reasons must come out exactly as recorded; a
step that does not is reported. With another model, the report says where the two differ on this run. The
replay is open-loop: the truck's path is the recorded one, so it shows what another model would have
commanded there, not where it would have gone.
"""
import dataclasses
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Tuple

import cv2
import numpy as np

from firmware_bridge.errors import UserError
from firmware_bridge.types import Controls, Telemetry
from inference.config import VehicleConfig, config_from_dict, to_dict
from inference.imagefile import read_image
from inference.observers import StepRecord
from inference.types import Command, CommandCode, Frame

log = logging.getLogger(__name__)

REPLAY_LOG = "replay.jsonl"
REPLAY_FRAMES = "replay_frames"
SCHEMA = 1
# Steps listed where two models differ most (the report's table; the JSON has every step).
TOP_DIFFERENCES = 10


def _controls(c: Controls) -> Dict[str, Any]:
    return {"steer": c.steer, "throttle": c.throttle, "engaged": bool(c.engaged)}


def _controls_of(d: Dict[str, Any], t_ns: int = 0) -> Controls:
    return Controls(steer=float(d["steer"]), throttle=float(d["throttle"]), engaged=bool(d["engaged"]), t_mono_ns=t_ns)


def _telemetry(t: Telemetry) -> Dict[str, Any]:
    return {f.name: (list(v) if isinstance(v, tuple) else v)
            for f, v in ((f, vars(t)[f.name]) for f in dataclasses.fields(t))}


def _telemetry_of(d: Dict[str, Any]) -> Telemetry:
    kw: Dict[str, Any] = {f.name: (tuple(d[f.name]) if isinstance(d[f.name], list) else d[f.name])
                          for f in dataclasses.fields(Telemetry) if f.name in d}
    return Telemetry(**kw)


def _command(c: Optional[Command]) -> Optional[Dict[str, Any]]:
    if c is None:
        return None
    d = {f.name: vars(c)[f.name] for f in dataclasses.fields(c)}
    d["code"] = int(c.code)
    return d


def _command_of(d: Optional[Dict[str, Any]]) -> Optional[Command]:
    if d is None:
        return None
    kw = {f.name: d[f.name] for f in dataclasses.fields(Command) if f.name in d}
    kw["code"] = CommandCode(int(kw["code"]))
    return Command(**kw)


class ReplayLog:
    """The drive loop observer that records what a replay needs (see the module docstring) into ``run_dir``."""

    best_effort = False  # a replay log with holes would replay something else: fail the step instead

    def __init__(self, run_dir: Path, config: VehicleConfig, model: str = "", route: str = "") -> None:
        self.dir = Path(run_dir)
        self._frames = self.dir / REPLAY_FRAMES
        self._frames.mkdir(parents=True, exist_ok=True)
        self._out = open(self.dir / REPLAY_LOG, "w", encoding="utf-8")
        self._last_frame = -1
        self._file = ""
        header = {"schema": SCHEMA, "config": to_dict(config), "model": model, "route": route}
        self._out.write(json.dumps(header) + "\n")
        self._out.flush()

    def on_step(self, s: StepRecord) -> None:
        r = s.result
        frame = s.frame
        ref = None
        if frame is not None:
            if frame.frame_id != self._last_frame:
                self._file = self._write_frame(frame)
                self._last_frame = frame.frame_id
            ref = {"id": frame.frame_id, "t_mono_ns": frame.t_mono_ns, "t_source_ns": frame.t_source_ns,
                   "file": self._file}
        row = {"now": r.t_mono_ns, "t_send": r.t_send_ns, "t_sent": r.t_sent_ns, "frame": ref,
               "stalled": r.camera_stalled, "tel": _telemetry(s.telemetry), "cmd": _command(r.command),
               "gate": [bool(r.gate_open), r.gate_reason], "requested": _controls(r.requested),
               "applied": _controls(r.applied), "sent": _controls(r.sent), "reason": r.reason,
               "cause": r.cause.name if r.cause is not None else None, "policy_ran": r.policy_ran}
        self._out.write(json.dumps(row) + "\n")
        self._out.flush()

    def _write_frame(self, frame: Frame) -> str:
        if frame.encoded is not None:
            name = "%06d.jpg" % frame.frame_id
            data = frame.encoded
        else:
            name = "%06d.png" % frame.frame_id
            ok, buf = cv2.imencode(".png", frame.image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
            if not ok:
                raise ValueError("could not PNG-encode a frame of shape %r" % (frame.image.shape,))
            data = buf.tobytes()
        (self._frames / name).write_bytes(data)
        return name

    def close(self) -> None:
        self._out.close()


# ------------------------------------------------------------------ the replay parts

@dataclass
class _Step:
    row: Dict[str, Any]
    telemetry: Telemetry
    command: Optional[Command]


class ReplayClock:
    """The recorded clock readings of the current step, in the order the loop reads them (sense, the
    judgement at the send, after the send); a further reading repeats the last."""

    def __init__(self) -> None:
        self._readings: List[int] = [0]
        self._i = 0

    def set_step(self, row: Dict[str, Any]) -> None:
        self._readings = [int(row["now"]), int(row["t_send"]), int(row["t_sent"])]
        self._i = 0

    def __call__(self) -> int:
        value = self._readings[min(self._i, len(self._readings) - 1)]
        self._i += 1
        return value


class ReplayCamera:
    """The recorded frames (a FrameSource: inference/interfaces.py)."""

    ended = False
    error = ""

    def __init__(self, run_dir: Path) -> None:
        self.uri = "replay:%s" % run_dir
        self._frames = Path(run_dir) / REPLAY_FRAMES
        self._frame: Optional[Frame] = None
        self._stalled = False
        self._cache: Optional[Tuple[str, np.ndarray]] = None  # (file, its image): the frame repeats

    def set_step(self, row: Dict[str, Any]) -> None:
        self._stalled = bool(row["stalled"])
        ref = row["frame"]
        if ref is None:
            self._frame = None
            return
        if self._cache is None or self._cache[0] != ref["file"]:
            self._cache = (ref["file"], read_image(self._frames / ref["file"]))
        self._frame = Frame(image=self._cache[1], t_mono_ns=int(ref["t_mono_ns"]), frame_id=int(ref["id"]),
                            t_source_ns=int(ref["t_source_ns"]))

    def latest(self) -> Optional[Frame]:
        return self._frame

    def wait_frame(self, after_id: int, timeout_s: float) -> Optional[Frame]:
        return self._frame

    def stalled(self) -> bool:
        return self._stalled

    def stats(self) -> Dict[str, int]:
        return {}


class ReplayLink:
    """The recorded telemetry in, and the recorded gate deciding what goes out (a ControlLink)."""

    def __init__(self) -> None:
        self._tel = Telemetry()
        self._gate: Tuple[bool, str] = (False, "")

    def set_step(self, step: _Step) -> None:
        self._tel = step.telemetry
        gate = step.row["gate"]
        self._gate = (bool(gate[0]), str(gate[1]))

    def telemetry(self) -> Telemetry:
        return self._tel

    def send_controls(self, controls: Controls) -> Controls:
        if controls.engaged and self._gate[0]:
            return controls
        return Controls(engaged=False, t_mono_ns=controls.t_mono_ns)

    def release(self) -> None:
        """Nothing to release: no link."""

    def send_named_float(self, name: str, value: float) -> None:
        """No ground station in a replay."""

    def statustext(self, text: str, severity: int = 6) -> None:
        """No ground station in a replay."""

    def engagement(self) -> Tuple[bool, str]:
        return self._gate


class ReplayRoute:
    """The recorded commands (a CommandSource), for a run recorded with a route: every step has one."""

    def __init__(self) -> None:
        self._cmd: Optional[Command] = None

    def set_step(self, step: _Step) -> None:
        self._cmd = step.command

    def command(self, telemetry: Telemetry, now_ns: int) -> Command:
        if self._cmd is None:
            raise UserError("a step of the replay log has no command, though the run had a route: the log is "
                            "damaged; record the run again")
        return self._cmd


# ------------------------------------------------------------------ reading and replaying a run

@dataclass
class RecordedRun:
    dir: Path
    config: VehicleConfig
    model: str
    route: str
    steps: List[_Step] = field(default_factory=list)


def read_run(run_dir: Path) -> RecordedRun:
    """The replay log of ``run_dir``; UserError naming the file and the fix."""
    run_dir = Path(run_dir).expanduser()
    path = run_dir / REPLAY_LOG
    if not path.is_file():
        raise UserError(f"{run_dir}: no {REPLAY_LOG}: replay needs a run recorded with drive --record "
                        "(this one has none, or is not a run folder)")
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
        header = json.loads(lines[0]) if lines else {}
        if header.get("schema") != SCHEMA:
            raise ValueError(f"schema {header.get('schema')!r}, this replay reads {SCHEMA}")
        config = config_from_dict(header["config"], str(path))
        steps: List[_Step] = []
        for n, line in enumerate(lines[1:], start=2):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except ValueError:
                if n == len(lines):  # the last line of a run that was killed mid-write
                    log.warning("%s:%d: cut short (the run was killed): replaying the %d steps before it",
                                path, n, len(steps))
                    break
                raise
            steps.append(_Step(row, _telemetry_of(row["tel"]), _command_of(row["cmd"])))
    except (ValueError, KeyError, TypeError, IndexError) as exc:
        raise UserError(f"{path}: not a replay log this version reads ({exc}): record the run again") from None
    if not steps:
        raise UserError(f"{path}: no steps recorded: nothing to replay")
    return RecordedRun(run_dir, config, str(header.get("model", "")), str(header.get("route", "")), steps)


@dataclass
class StepDiff:
    index: int
    t_s: float
    frame: str
    recorded: Dict[str, Any]
    replayed: Dict[str, Any]
    steer_diff: float
    throttle_diff: float
    engaged_differs: bool
    reason_differs: bool


@dataclass
class ReplayReport:
    run: str
    model: str
    steps: int
    identical: int  # steps whose applied and sent controls and reason match the recording exactly
    engaged_recorded: int
    engaged_replayed: int
    max_steer_diff: float
    max_throttle_diff: float
    differences: List[StepDiff]

    @property
    def exact(self) -> bool:
        return self.identical == self.steps

    def to_json(self) -> Dict[str, Any]:
        d = dataclasses.asdict(self)
        d["exact"] = self.exact
        return d

    def text(self) -> str:
        lines = [f"replay of {self.run} with {self.model}: {self.steps} steps, {self.identical} identical to the "
                 f"recording (controls and reasons); engaged {self.engaged_recorded} recorded, "
                 f"{self.engaged_replayed} replayed; largest difference steer {self.max_steer_diff:.3f}, "
                 f"throttle {self.max_throttle_diff:.3f}"]
        if self.differences:
            lines.append("where they differ most (t s, frame, steer recorded -> replayed, throttle, reason):")
            worst = sorted(self.differences, key=lambda d: (-d.engaged_differs, -d.steer_diff, -d.throttle_diff))
            for d in worst[:TOP_DIFFERENCES]:
                lines.append("  %7.2f  %-12s steer %+.3f -> %+.3f  thr %+.3f -> %+.3f  %s%s" % (
                    d.t_s, d.frame, d.recorded["applied"]["steer"], d.replayed["applied"]["steer"],
                    d.recorded["applied"]["throttle"], d.replayed["applied"]["throttle"],
                    "engaged %s -> %s  " % (d.recorded["sent"]["engaged"], d.replayed["sent"]["engaged"])
                    if d.engaged_differs else "",
                    "reason %r -> %r" % (d.recorded["reason"], d.replayed["reason"]) if d.reason_differs else ""))
        return "\n".join(lines)


def _iter_steps(run: RecordedRun, loop: Any, clock: ReplayClock, camera: ReplayCamera, link: ReplayLink,
                route: ReplayRoute) -> Iterator[Tuple[_Step, Any]]:
    for step in run.steps:
        clock.set_step(step.row)
        camera.set_step(step.row)
        link.set_step(step)
        route.set_step(step)
        yield step, loop.step()


def _diff(a: float, b: float) -> float:
    if math.isfinite(a) and math.isfinite(b):
        return abs(a - b)
    return 0.0 if (math.isnan(a) and math.isnan(b)) or a == b else math.inf


def replay_run(run_dir: Path, model: Optional[str] = None, policy_factory: Any = None) -> ReplayReport:
    """Replay ``run_dir`` with ``model`` (default: the run's own) and compare every step with the recording."""
    from inference.drive import DriveLoop  # the loop imports the observers, this module among them

    run = read_run(run_dir)
    model_path = model or run.model
    if not model_path:
        raise UserError(f"{run.dir}: the run was recorded without a model (record-only): give --model M.onnx")
    if policy_factory is None:
        from inference.policy import Policy

        policy_factory = Policy
    # The run's config, but never its run log: the replay must not append to the recording it reads.
    cfg = dataclasses.replace(run.config, loop=dataclasses.replace(run.config.loop, run_log=""))
    policy = policy_factory(model_path, cfg.policy)
    clock, camera, link, route = ReplayClock(), ReplayCamera(run.dir), ReplayLink(), ReplayRoute()
    # A run recorded without a route (no command on any step) replays without one, as it ran.
    had_route = any(s.command is not None for s in run.steps)
    loop = DriveLoop(camera, policy, route if had_route else None, link, clock=clock, config=cfg,
                     status=lambda line: None)
    t0 = run.steps[0].row["now"]
    identical = engaged_rec = engaged_rep = 0
    max_steer = max_thr = 0.0
    diffs: List[StepDiff] = []
    for i, (step, r) in enumerate(_iter_steps(run, loop, clock, camera, link, route)):
        rec = step.row
        rep = {"applied": _controls(r.applied), "sent": _controls(r.sent), "reason": r.reason}
        same = (rep["applied"] == rec["applied"] and rep["sent"] == rec["sent"] and rep["reason"] == rec["reason"])
        engaged_rec += int(rec["sent"]["engaged"])
        engaged_rep += int(r.sent.engaged)
        ds = _diff(rec["applied"]["steer"], r.applied.steer)
        dt = _diff(rec["applied"]["throttle"], r.applied.throttle)
        max_steer, max_thr = max(max_steer, ds), max(max_thr, dt)
        if same:
            identical += 1
        else:
            diffs.append(StepDiff(i, (rec["now"] - t0) / 1e9, (rec["frame"] or {}).get("file", ""),
                                  {k: rec[k] for k in ("applied", "sent", "reason")}, rep, ds, dt,
                                  rec["sent"]["engaged"] != r.sent.engaged, rec["reason"] != r.reason))
    loop.observers = []  # nothing to close: no files were opened for the replay
    return ReplayReport(str(run.dir), str(model_path), len(run.steps), identical, engaged_rec, engaged_rep,
                        max_steer, max_thr, diffs)

