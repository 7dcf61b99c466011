"""The drive loop: newest frame -> policy -> post-processing -> safety -> MAVLink, at the camera rate.

``DriveLoop.step()`` runs the named stages in order::

    sense      newest frame and telemetry, now
    freshness  frame age, camera stall, telemetry age (stale -> no policy, neutral)
    command    the route's Command for now (stop -> brake and hold; goal reached -> brake, then the loop ends)
    policy     preprocess (+ FrameBuffer for sequence models) and one ONNX run
    post       PostProcessor: thesis 5.4/5.8 rules -> requested Controls
    safety     firmware_bridge.safety.apply_safety -> applied Controls
    send       link.send_controls -> what was actually sent (released unless engaged)
    log        rolling per-stage timings, JSONL run log, ground-station values, recording

``run()`` only repeats ``step()`` at ``config.loop_rate_hz`` (paced on new camera frames when the rate
is the camera's) and counts overruns. Any exception inside ``step()`` sends neutral and releases the
channels first, then logs, then re-raises (the CLI exits non-zero so systemd restarts it).
"""
import gc
import json
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Deque, Dict, List, Optional, TextIO, Tuple

import numpy as np

from firmware_bridge.errors import UserError
from firmware_bridge.pwm import pwm_to_value
from firmware_bridge.safety import apply_safety, neutral_reason
from firmware_bridge.types import NEUTRAL, Controls, Telemetry, age_s
from inference.config import VehicleConfig
from inference.postprocess import PostProcessor
from inference.preprocess import FrameBuffer, preprocess
from inference.recording import LabelRow, RunWriter
from inference.route import FixedCommand  # noqa: F401 - re-exported: drive --command, tests, bench
from inference.route import describe as describe_command
from inference.route import gcs_values as command_gcs_values
from inference.types import Command, Frame, Prediction

log = logging.getLogger(__name__)

# Rolling window for the per-stage percentiles: 10 s at 30 Hz, long enough for a stable p99.
TIMING_WINDOW = 300
# Ground-station values (NAMED_VALUE_FLOAT) at 5 Hz: enough to watch, a few hundred bytes/s on a 57600-baud radio.
GCS_PERIOD_S = 0.2
# Each snapshot of those values goes out over the next steps, at most this many messages per step: one
# MAVLink encode + send costs tens of microseconds, and a whole snapshot (9+ messages) in one step was
# the loop's slowest step every 0.2 s (the overhead's p99).
GCS_SENDS_PER_STEP = 2
STAGES = ("frame_age", "preprocess", "inference", "post", "send", "step", "latency")


def _percentile(ordered: List[float], q: float) -> float:
    """``numpy.percentile``'s default (linear) method on an already sorted list: no array round trip."""
    pos = (len(ordered) - 1) * q / 100.0
    lo = int(pos)
    hi = min(lo + 1, len(ordered) - 1)
    return ordered[lo] + (ordered[hi] - ordered[lo]) * (pos - lo)


class Rolling:
    """The last ``n`` samples of one timing, in seconds; percentiles on demand (status period, not per step)."""

    def __init__(self, n: int = TIMING_WINDOW) -> None:
        self._d: Deque[float] = deque(maxlen=n)
        self.count = 0
        self.max = 0.0

    def add(self, x: float) -> None:
        if math.isfinite(x):
            self._d.append(x)
            self.count += 1
            self.max = max(self.max, x)

    def pct(self, q: float) -> float:
        return self.pcts(q)[0]

    def pcts(self, *qs: float) -> Tuple[float, ...]:
        """Several percentiles from one sort (a few microseconds for the 300-sample window)."""
        if not self._d:
            return tuple(float("nan") for _ in qs)
        ordered = sorted(self._d)
        return tuple(_percentile(ordered, q) for q in qs)


@dataclass(frozen=True)
class StepResult:
    t_mono_ns: int
    frame_id: int  # -1 = no frame
    new_frame: bool
    frame_age_s: float
    telemetry_age_s: float
    command: Optional[Command]
    prediction: Optional[Prediction]  # None when the policy did not run
    requested: Controls
    applied: Controls  # after the safety layer
    sent: Controls  # what the link actually sent (engaged False = released)
    reason: str  # why the applied controls are neutral ("" when driving)
    fired: Tuple[str, ...] = ()
    stop: bool = False
    timings_s: Dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class RunSummary:
    steps: int
    overruns: int
    reason: str
    duration_s: float
    timings_ms: Dict[str, Dict[str, float]]
    camera: Dict[str, int]


class DryRunLink:
    """``--dry-run``: no MAVLink. Telemetry is always fresh (standing, armed, in the first allowed mode);
    the controls that would be sent are printed, one line each."""

    def __init__(self, config: VehicleConfig, out: Optional[TextIO] = None, clock=time.monotonic_ns,
                 speed_mps: float = 0.0) -> None:
        self._out = out
        self._clock = clock
        self._mode = config.link.allowed_modes[0] if config.link.allowed_modes else "MANUAL"
        self.speed_mps = speed_mps
        self.sent: List[Controls] = []

    def telemetry(self) -> Telemetry:
        now = self._clock()
        return Telemetry(t_mono_ns=now, link_alive=True, heartbeat_t_ns=now, armed=True, mode=self._mode,
                         ground_speed_mps=self.speed_mps, velocity_t_ns=now)

    def send_controls(self, controls: Controls) -> Controls:
        self.sent.append(controls)
        if self._out is not None:
            self._out.write(f"steer={controls.steer:+.3f} throttle={controls.throttle:+.3f} "
                            f"engaged={int(controls.engaged)}\n")
            self._out.flush()
        return controls

    def release(self) -> None:
        if self._out is not None:
            self._out.write("release\n")
            self._out.flush()


def _controls_json(c: Controls) -> Dict[str, Any]:
    return {"steer": _num(c.steer), "throttle": _num(c.throttle), "engaged": bool(c.engaged)}


def _num(x: float, nd: int = 5) -> Optional[float]:
    return round(float(x), nd) if x is not None and math.isfinite(x) else None


class DriveLoop:
    """One drive process's loop. Hardware and clock are constructor arguments so tests inject fakes.

    ``policy`` may be None (record-only: the human drives, nothing is overridden).
    """

    def __init__(self, camera, policy, route, link, clock: Callable[[], int] = time.monotonic_ns,
                 config: Optional[VehicleConfig] = None, recorder: Optional[RunWriter] = None,
                 run_log: Optional[TextIO] = None, status: Optional[Callable[[str], None]] = None) -> None:
        self.camera = camera
        self.policy = policy
        self.route = route
        self.link = link
        self.clock = clock
        self.config = config or VehicleConfig()
        self.recorder = recorder
        self.status = status or (lambda line: log.info("%s", line))
        cfg = self.config
        self.period_s = 1.0 / cfg.loop_rate_hz
        self.post = PostProcessor(cfg.postprocess, cfg.limits)
        meta = policy.meta if policy is not None else None
        # Sequence models get their history at the spacing they were trained on (frame_spacing_s), whatever
        # the camera's rate: every new frame is pushed with its capture time and the buffer picks from them.
        self._seq = (FrameBuffer(meta.sequence_length, getattr(meta, "frame_spacing_s", 0.0))
                     if meta is not None and meta.layout == "NTCHW" else None)
        self._run_log = run_log
        self._own_run_log = False
        if run_log is None and cfg.loop.run_log:
            self._run_log = open(cfg.loop.run_log, "a", encoding="utf-8")
            self._own_run_log = True
        self.timings: Dict[str, Rolling] = {k: Rolling() for k in STAGES}
        self.steps = 0
        self.overruns = 0
        self._stop = threading.Event()
        self.stop_reason = ""
        self._previous = NEUTRAL
        self._prev_step_ns = 0
        self._last_frame_id = -1
        self._last_recorded_id = -1
        self._was_engaged = False
        self._intervening = False
        self._t0_ns = 0
        self._next_status_ns = 0
        self._next_gcs_ns = 0
        self._gcs_pending: List[Tuple[str, float]] = []  # the current snapshot's values not yet sent
        self._x: Optional[np.ndarray] = None  # preprocess output, reused every step
        if policy is not None and cfg.loop.preprocess_in_capture and hasattr(camera, "prepare"):
            camera.prepare = self._prepare
        self._finished = False
        self._speed_mps = float("nan")
        self._step_times: Deque[int] = deque(maxlen=64)  # for the loop rate on the status line
        self._warned_no_rc = False
        # The live view's snapshot handoff (inference.web.LiveView.publish), or None: called once per step
        # with the step's immutable result, telemetry and frame; it only appends to a deque (~1 us).
        self.publish: Optional[Callable[[StepResult, Telemetry, Optional[Frame]], None]] = None

    # ------------------------------------------------------------------ control
    def stop(self, reason: str = "stopped") -> None:
        """Ask ``run()`` to end after the current step (signal handlers call this)."""
        if not self.stop_reason:
            self.stop_reason = reason
        self._stop.set()

    def fail_safe(self) -> None:
        """Neutral, then release: each guarded so one failing does not skip the other."""
        for what, fn in (("send neutral", lambda: self.link.send_controls(NEUTRAL)), ("release", self.link.release)):
            try:
                fn()
            except Exception:  # noqa: BLE001 - the fail-safe path must not raise over the original error
                log.exception("fail-safe: %s failed", what)
        self._previous = NEUTRAL

    def _prepare(self, image: np.ndarray) -> np.ndarray:
        """The model input for one frame: the camera's capture thread calls this (a new array each frame)."""
        cam = self.config.camera
        return preprocess(image, self.policy.meta, cam.crop_top, cam.crop_bottom)

    # ------------------------------------------------------------------ one step
    def step(self) -> StepResult:
        try:
            return self._step()
        except UserError:
            self.fail_safe()  # a fault the user can fix (bad crop for this camera...): its message is the report
            raise
        except BaseException:
            self.fail_safe()
            log.exception("drive step failed: sent neutral and released the channels")
            raise

    def _step(self) -> StepResult:
        cfg = self.config
        t_start = time.perf_counter()
        timings: Dict[str, float] = {}

        # sense
        frame: Optional[Frame] = self.camera.latest()
        tel: Telemetry = self.link.telemetry()
        now = self.clock()
        if self._t0_ns == 0:
            self._t0_ns = now
        dt_s = (now - self._prev_step_ns) / 1e9 if self._prev_step_ns else self.period_s
        self._prev_step_ns = now

        # freshness
        frame_age = (now - frame.t_mono_ns) / 1e9 if frame is not None else math.inf
        new_frame = frame is not None and frame.frame_id != self._last_frame_id
        stalled = bool(self.camera.stalled()) or frame is None
        tel_age = age_s(tel.velocity_t_ns, now)
        speed = float(tel.ground_speed_mps) if math.isfinite(tel.ground_speed_mps) else float("nan")
        self._speed_mps = speed
        self._step_times.append(now)
        timings["frame_age"] = frame_age
        reason = ""
        stale_limit_s = cfg.limits.stale_frame_periods * self.period_s
        if stalled:
            self._check_camera_alive(frame, now)
            reason = "camera stalled"
        elif frame_age > stale_limit_s:
            reason = f"stale frame ({frame_age:.3f} s)"
        if reason:
            if self._seq is not None:
                self._seq.reset()  # never mix frames across a gap
            self.post.reset()

        # command
        cmd: Optional[Command] = self.route.command(tel, now) if self.route is not None else None
        stop = bool(cmd is not None and (cmd.stop or cmd.goal_reached))

        # policy
        pred: Optional[Prediction] = None
        requested = NEUTRAL
        if stop:
            # Brake through the same rules (ESC brake while rolling, nothing at standstill). The goal ends the
            # run; any other stop (GPS lost, off route) holds the truck until the route clears it.
            pred = Prediction(steer=0.0, gas=0.0, brake=1.0, speed_pred_mps=0.0, t_mono_ns=now)
            requested = self.post.apply(pred, speed)
            why = "goal reached" if cmd.goal_reached else "route stop: %s" % (cmd.reason or "stop")
            reason = reason or why
            if cmd.goal_reached:
                self.stop(why)
        elif self.policy is None:
            reason = reason or "no model (record only)"
        elif cmd is None or not cmd.valid:
            reason = reason or "no valid command from the route"
        elif not reason:
            t = time.perf_counter()
            x = frame.prepared
            if x is None:
                # Into the same buffer every step (the ONNX run is synchronous; the FrameBuffer copies it).
                if self._x is None:
                    self._x = np.empty((3, self.policy.meta.input_height, self.policy.meta.input_width), np.float32)
                x = preprocess(frame.image, self.policy.meta, cfg.camera.crop_top, cfg.camera.crop_bottom,
                               out=self._x)
            if self._seq is not None:
                if new_frame:
                    self._seq.push(x, (frame.t_source_ns or frame.t_mono_ns) / 1e9)
                x = self._seq.stacked()
            # Where the capture thread prepared the input, its cost counts here too (it is on the latency path).
            timings["preprocess"] = time.perf_counter() - t + frame.prepare_s
            pred = self.policy.predict(x, speed, cmd.code)
            timings["inference"] = pred.inference_s
            # post
            t = time.perf_counter()
            requested = self.post.apply(pred, speed)
            timings["post"] = time.perf_counter() - t

        # safety
        t = time.perf_counter()
        applied = apply_safety(requested, self._previous, frame_age_s=frame_age if not stalled else math.inf,
                               telemetry_age_s=tel_age, link_alive=tel.link_alive, limits=cfg.limits,
                               dt_s=dt_s, loop_period_s=self.period_s)
        if not reason and not applied.engaged:
            reason = neutral_reason(requested, frame_age_s=frame_age, telemetry_age_s=tel_age,
                                    link_alive=tel.link_alive, limits=cfg.limits, dt_s=dt_s,
                                    loop_period_s=self.period_s)
        timings["post"] = timings.get("post", 0.0) + (time.perf_counter() - t)

        # send
        t = time.perf_counter()
        sent = self.link.send_controls(applied)
        t_sent = self.clock()
        timings["send"] = time.perf_counter() - t
        if sent is None:
            sent = applied
        # The steer rate limit starts from what the servo was really given: after a release (switch off,
        # link refusal) that is not the policy's last value, so the next engagement ramps from centre.
        self._previous = applied if sent.engaged else NEUTRAL
        if frame is not None and new_frame and pred is not None:
            timings["latency"] = (t_sent - frame.t_mono_ns) / 1e9  # capture -> MAVLink bytes written
        timings["step"] = time.perf_counter() - t_start

        # log
        result = StepResult(t_mono_ns=now, frame_id=frame.frame_id if frame is not None else -1, new_frame=new_frame,
                            frame_age_s=frame_age, telemetry_age_s=tel_age, command=cmd, prediction=pred,
                            requested=requested, applied=applied, sent=sent, reason=reason,
                            fired=self.post.fired if pred is not None else (), stop=stop, timings_s=timings)
        self._log(result, tel, frame)
        if frame is not None:
            self._last_frame_id = frame.frame_id
        self.steps += 1
        return result

    def _check_camera_alive(self, frame: Optional[Frame], now: int) -> None:
        """A stalled camera is neutral; one that can never deliver (``camera.error``) or is dead for
        ``camera.dead_timeout_s`` is a UserError (step() sends neutral and releases first; exit non-zero)."""
        error = getattr(self.camera, "error", "")
        if error:
            raise UserError(error)
        last_ns = frame.t_mono_ns if frame is not None else self._t0_ns
        dead_s = (now - last_ns) / 1e9
        limit_s = self.config.camera.dead_timeout_s
        if dead_s > limit_s:
            raise UserError(f"camera {getattr(self.camera, 'uri', '')}: no frame for {dead_s:.1f} s "
                            f"(camera.dead_timeout_s = {limit_s:g}): check the camera's cable or stream; "
                            "drive exits so that systemd restarts it")

    # ------------------------------------------------------------------ logging, recording, status
    def _log(self, r: StepResult, tel: Telemetry, frame: Optional[Frame]) -> None:
        for k, v in r.timings_s.items():
            if k != "frame_age" or r.new_frame:
                self.timings[k].add(v)
        if self._run_log is not None:
            row = {"t_s": round((r.t_mono_ns - self._t0_ns) / 1e9, 4), "step": self.steps, "frame": r.frame_id,
                   "new_frame": r.new_frame, "frame_age_ms": _num(1e3 * r.frame_age_s, 2),
                   "telemetry_age_ms": _num(1e3 * r.telemetry_age_s, 2), "speed_mps": _num(tel.ground_speed_mps, 3),
                   "lat_deg": _num(tel.lat_deg, 8), "lon_deg": _num(tel.lon_deg, 8),
                   "dist_turn_m": _num(r.command.distance_to_turn_m, 2) if r.command is not None else None,
                   "command": int(r.command.code) if r.command is not None else None,
                   "raw": None if r.prediction is None else {
                       "steer": _num(r.prediction.steer), "gas": _num(r.prediction.gas),
                       "brake": _num(r.prediction.brake), "speed_pred_mps": _num(r.prediction.speed_pred_mps, 3),
                       "branch": r.prediction.branch},
                   "fired": list(r.fired), "requested": _controls_json(r.requested),
                   "applied": _controls_json(r.applied), "sent": _controls_json(r.sent), "reason": r.reason,
                   "ms": {k: _num(1e3 * v, 3) for k, v in r.timings_s.items()}}
            self._run_log.write(json.dumps(row, separators=(",", ":")) + "\n")
            self._run_log.flush()
        if self.recorder is not None and frame is not None and frame.frame_id != self._last_recorded_id:
            self._record(r, tel, frame)
        self._was_engaged = bool(r.sent.engaged)
        now = r.t_mono_ns
        if hasattr(self.link, "send_named_float"):
            if now >= self._next_gcs_ns and not self._gcs_pending:  # a slow loop: every snapshot goes out whole
                self._next_gcs_ns = now + int(GCS_PERIOD_S * 1e9)
                self._gcs_pending = self._gcs_snapshot(r)
            if self._gcs_pending:
                self._to_gcs()
        if now >= self._next_status_ns:
            if self._next_status_ns:
                self.status(self.status_line(r))
            self._next_status_ns = now + int(self.config.loop.status_period_s * 1e9)
        if self.publish is not None:
            try:
                self.publish(r, tel, frame)
            except Exception:  # noqa: BLE001 - the live view is best effort, never stops the truck
                self.publish = None
                log.exception("live view publish failed: the live view is off for the rest of the run")

    def _gcs_snapshot(self, r: StepResult) -> List[Tuple[str, float]]:
        """The ground-station values now (sent over the next steps, ``GCS_SENDS_PER_STEP`` at a time)."""
        # NAMED_VALUE_FLOAT names are at most 10 characters.
        values = [("bp_steer", r.sent.steer), ("bp_thr", r.sent.throttle), ("bp_eng", float(r.sent.engaged)),
                  ("bp_lat_ms", 1e3 * self.timings["latency"].pct(50)),
                  ("bp_inf_ms", 1e3 * self.timings["inference"].pct(50)), ("bp_ovr", float(self.overruns))]
        if r.command is not None:
            values.extend(command_gcs_values(r.command))
        # Reversed: pop() from the end sends them in the order above.
        return [(name, float(value)) for name, value in reversed(values) if math.isfinite(value)]

    def _to_gcs(self) -> None:
        try:
            for _ in range(GCS_SENDS_PER_STEP):
                if not self._gcs_pending:
                    break
                name, value = self._gcs_pending.pop()
                self.link.send_named_float(name, value)
        except Exception:  # noqa: BLE001 - telemetry to the GCS is best effort, never stops the truck
            self._gcs_pending = []
            log.debug("send_named_float failed", exc_info=True)

    def loop_rate_hz(self) -> float:
        """Steps per second over the last few dozen steps."""
        if len(self._step_times) < 2 or self._step_times[-1] == self._step_times[0]:
            return 0.0
        return (len(self._step_times) - 1) / ((self._step_times[-1] - self._step_times[0]) / 1e9)

    def status_line(self, r: Optional[StepResult] = None) -> str:
        def ms(k: str) -> str:
            p50, p99 = self.timings[k].pcts(50, 99)
            return f"{k} {1e3 * p50:.1f}/{1e3 * p99:.1f}"

        parts = [f"step {self.steps}", f"overruns {self.overruns}"]
        if r is not None:
            parts.append("cmd %s" % (describe_command(r.command) if r.command is not None else "-"))
            parts.append("%.1f m/s" % self._speed_mps if math.isfinite(self._speed_mps) else "speed -")
            parts.append("%.1f Hz" % self.loop_rate_hz())
            parts.append("sent {} steer {:+.2f} thr {:+.2f}".format("ENGAGED" if r.sent.engaged else "released",
                                                            r.sent.steer, r.sent.throttle))
            if r.reason:
                parts.append(f"({r.reason})")
        parts.append("ms p50/p99: " + ", ".join(ms(k) for k in ("latency", "frame_age", "preprocess", "inference",
                                                                "step")))
        return " | ".join(parts)

    def _human_controls(self, tel: Telemetry) -> Tuple[float, float, float]:
        ch = self.config.channels
        steer_pwm = tel.rc_pwm(ch.steering.channel)
        thr_pwm = tel.rc_pwm(ch.throttle.channel)
        steer = pwm_to_value(steer_pwm, ch.steering) if steer_pwm is not None else float("nan")
        thr = pwm_to_value(thr_pwm, ch.throttle) if thr_pwm is not None else float("nan")
        return steer, max(thr, 0.0) if math.isfinite(thr) else thr, max(-thr, 0.0) if math.isfinite(thr) else thr

    def _record(self, r: StepResult, tel: Telemetry, frame: Frame) -> None:
        driving = bool(r.sent.engaged)
        if driving:
            self._intervening = False
            steer, thr = r.sent.steer, r.sent.throttle
            label = (steer, max(thr, 0.0), max(-thr, 0.0))
            source = "policy"
        else:
            # The human drives: labels are the radio's sticks read back through the same calibration.
            # A takeover during autonomy marks every row until autonomy resumes (the human's correction).
            if self._was_engaged and self.policy is not None:
                self._intervening = True
            label = self._human_controls(tel)
            source = "human"
        if not all(math.isfinite(v) for v in label):
            if not self._warned_no_rc:
                self._warned_no_rc = True
                log.warning("recording: no RC input readback for ch%d/ch%d yet: frames are skipped until it "
                            "arrives (is RC_CHANNELS streamed?)", self.config.channels.steering.channel,
                            self.config.channels.throttle.channel)
            return  # an unlabelled frame is worse than none
        fix = tel.has_fix
        row = LabelRow(t_s=(frame.t_mono_ns - self._t0_ns) / 1e9, steer=label[0], throttle=label[1], brake=label[2],
                       speed_mps=tel.ground_speed_mps if math.isfinite(tel.ground_speed_mps) else 0.0,
                       command=int(r.command.code) if r.command is not None and r.command.valid else None,
                       lat_deg=tel.lat_deg if fix else float("nan"), lon_deg=tel.lon_deg if fix else float("nan"),
                       course_deg=tel.course_deg, source=source, intervention=self._intervening and not driving)
        self.recorder.write(frame.image, row)
        self._last_recorded_id = frame.frame_id

    # ------------------------------------------------------------------ the loop
    def run(self, max_steps: Optional[int] = None, duration_s: Optional[float] = None,
            sleep: Callable[[float], None] = time.sleep) -> RunSummary:
        """Repeat ``step()`` until ``max_steps``, ``duration_s``, ``stop()``, the route's goal or the source's end."""
        period_ns = int(self.period_s * 1e9)
        on_camera = self.config.loop.rate_hz == 0 and hasattr(self.camera, "wait_frame")
        # Everything alive now (imports, the model session, config) stays alive: move it out of the cyclic
        # collector's sight, so a full collection during the loop scans only what the loop made (~1 ms)
        # instead of the whole heap (30-80 ms with a big import graph: an overrun each time).
        gc.collect()
        gc.freeze()
        start = self.clock()
        deadline = start + int(duration_s * 1e9) if duration_s is not None else None
        next_ns = start
        try:
            while not self._stop.is_set():
                if max_steps is not None and self.steps >= max_steps:
                    self.stop("max steps")
                    break
                if deadline is not None and self.clock() >= deadline:
                    self.stop("duration")
                    break
                if on_camera:
                    # A new frame starts the step; without one, step anyway after 1.5 periods so a stall is seen.
                    self.camera.wait_frame(self._last_frame_id, 1.5 * self.period_s)
                else:
                    delay = (next_ns - self.clock()) / 1e9
                    if delay > 0:
                        sleep(delay)
                    next_ns += period_ns
                if getattr(self.camera, "ended", False):
                    if getattr(self.camera, "error", ""):  # ended without one readable frame
                        self.fail_safe()
                        raise UserError(self.camera.error)
                    self.stop("camera source ended")  # a file or folder played to its end
                    break
                t0 = self.clock()
                self.step()
                took = self.clock() - t0
                if took > period_ns:
                    self.overruns += 1
                    if not on_camera:
                        next_ns = self.clock()  # do not try to catch up with a burst
        finally:
            gc.unfreeze()
            self.finish()
        timings = {}
        for k, v in self.timings.items():
            p50, p99 = v.pcts(50, 99)
            timings[k] = {"p50": 1e3 * p50, "p99": 1e3 * p99, "max": 1e3 * v.max, "n": v.count}
        cam_stats = self.camera.stats() if hasattr(self.camera, "stats") else {}
        summary = RunSummary(steps=self.steps, overruns=self.overruns, reason=self.stop_reason or "stopped",
                             duration_s=(self.clock() - start) / 1e9, timings_ms=timings, camera=cam_stats)
        self.status(f"done: {summary.reason} after {summary.steps} steps, {summary.overruns} overruns")
        return summary

    def finish(self) -> None:
        """Release the channels, close the run log and the recording (idempotent)."""
        if self._finished:
            return
        self._finished = True
        if getattr(self.camera, "prepare", None) == self._prepare:
            self.camera.prepare = None
        try:
            self.link.release()
        except Exception:  # noqa: BLE001 - still close the files
            log.exception("release at finish failed")
        if self.recorder is not None:
            self.recorder.close()
        if self._run_log is not None:
            self._run_log.flush()
            if self._own_run_log:
                self._run_log.close()
