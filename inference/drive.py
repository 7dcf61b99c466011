"""The drive loop: newest frame -> policy -> post-processing -> safety -> MAVLink, at the camera rate.

``DriveLoop.step()`` runs the named stages in order, each a method of its own::

    _sense        newest frame and telemetry, now, time since the last step
    _freshness    frame age, camera stall, telemetry age -> the step's SafetyInputs
    _hold_reason  camera stalled, the safety layer's stale-frame rule (frame_stale), the truck moving
                  backwards under forward throttle (BackwardsMonitor, latched), or the servo outputs
                  disagreeing with what was sent (EchoMonitor, latched): no policy, neutral
    command       the route's Command for now (stop -> _brake and hold; goal reached -> _brake, then the end)
    _drive        model input (_model_input: the camera's PreparedFrame or the same Preprocessor here,
                  + FrameBuffer for sequence models), one ONNX run, an output outside the model's declared
                  range is a fault (neutral), PostProcessor (thesis 5.4/5.8 rules)
    _safety       firmware_bridge.safety.judge, once: applied Controls and the NeutralReason
    _at_send      judged again as the command leaves: the frame and telemetry it came from, aged by the
                  step's work (inference), must still be fresh (stale_at_send), and a loop that cannot keep
                  its rate holds neutral (OverrunMonitor)
    _send         link.send_controls -> what was actually sent (released unless engaged)
    _log          rolling per-stage timings, then the step to each observer (inference/observers.py: JSONL
                  run log, recording, ground-station values, status line, live view)

The parts (camera, policy, route, link) are the typed interfaces of inference/interfaces.py.
``run()`` only repeats ``step()`` at ``config.loop_rate_hz`` (paced on new camera frames when the rate
is the camera's) and counts overruns. Any exception inside ``step()`` sends neutral and releases the
channels first, then logs, then re-raises (the CLI exits non-zero so systemd restarts it).
"""
import gc
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Deque, Dict, List, Optional, Sequence, TextIO, Tuple

import numpy as np

from firmware_bridge.errors import UserError
from firmware_bridge.safety import NeutralReason, SafetyInputs, frame_stale, judge, reason_text, stale_at_send
from firmware_bridge.types import NEUTRAL, Controls, Telemetry, age_s
from inference.config import VehicleConfig
from inference.interfaces import CommandSource, ControlLink, DrivePolicy, FrameSource, StepObserver
from inference.monitors import BackwardsMonitor, EchoMonitor, OverrunMonitor
from inference.observers import StepRecord, standard_observers, status_text
from inference.postprocess import PostProcessor, output_fault
from inference.preprocess import FrameBuffer, Preprocessor
from inference.recording import RunWriter
from inference.route import FixedCommand  # noqa: F401 - re-exported: drive --command, tests, bench
from inference.timing import Rolling
from inference.types import Command, Frame, Prediction, PreparedFrame

log = logging.getLogger(__name__)

STAGES = ("frame_age", "preprocess", "inference", "post", "send", "step", "latency")


@dataclass(frozen=True)
class StepResult:
    t_mono_ns: int
    frame_id: int  # -1 = no frame
    new_frame: bool
    frame_age_s: float
    telemetry_age_s: float
    command: Optional[Command]
    # None when nothing reached post-processing; a route stop's synthetic brake (not the model's) otherwise
    prediction: Optional[Prediction]
    requested: Controls
    applied: Controls  # after the safety layer
    sent: Controls  # what the link actually sent (engaged False = released)
    reason: str  # why the applied controls are neutral, for humans ("" when driving)
    # The safety rule that made them neutral (a stale frame or a stalled camera: STALE_FRAME); None when
    # driving or when the loop itself chose neutral (route stop, goal, no model, no valid command).
    cause: Optional[NeutralReason] = None
    fired: Tuple[str, ...] = ()
    stop: bool = False
    timings_s: Dict[str, float] = field(default_factory=dict)
    # Whether the model ran on this step's frame. When it did not (route stop, goal, no model, no valid
    # command, stale frame or stalled camera), ``reason`` says why.
    policy_ran: bool = False
    # The loop's clock when the command was judged at the send, and just after it was sent (a replay
    # reproduces the step's timing from them).
    t_send_ns: int = 0
    t_sent_ns: int = 0
    camera_stalled: bool = False  # what the camera said this step (camera.stalled())
    # The link's gate this step: whether controls could go out, and why not (recorded for a replay).
    gate_open: bool = False
    gate_reason: str = ""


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

    def send_named_float(self, name: str, value: float) -> None:
        """No ground station without MAVLink: nothing to send."""

    def statustext(self, text: str, severity: int = 6) -> None:
        """No ground station without MAVLink: nothing to send."""

    def engagement(self) -> Tuple[bool, str]:
        return True, "engaged (dry run)"


def model_preprocessor(policy: DrivePolicy, config: VehicleConfig) -> Preprocessor:
    """The one preprocessing of this model on this vehicle (its metadata, the vehicle's crop rows)."""
    return Preprocessor(policy.meta, config.camera.crop_top, config.camera.crop_bottom)


def capture_preprocessor(policy: Optional[DrivePolicy], config: VehicleConfig) -> Optional[Preprocessor]:
    """The camera's ``prepare`` hook (``open_camera(..., prepare=...)``): the model's preprocessing, run in the
    capture thread, where there is a model and ``loop.preprocess_in_capture`` is on (the default); else None."""
    if policy is None or not config.loop.preprocess_in_capture:
        return None
    return model_preprocessor(policy, config)


class DriveLoop:
    """One drive process's loop. Hardware and clock are constructor arguments so tests inject fakes.

    ``policy`` may be None (record-only: the human drives, nothing is overridden). Each finished step goes
    to the observers (inference/observers.py): the standard ones, built from ``recorder``, ``run_log`` (else
    ``config.loop.run_log``) and ``status``, then ``observers`` (a live view, a shadow report...).
    """

    def __init__(self, camera: FrameSource, policy: Optional[DrivePolicy], route: Optional[CommandSource],
                 link: ControlLink, clock: Callable[[], int] = time.monotonic_ns,
                 config: Optional[VehicleConfig] = None, recorder: Optional[RunWriter] = None,
                 run_log: Optional[TextIO] = None, status: Optional[Callable[[str], None]] = None,
                 observers: Sequence[StepObserver] = (), shadow: bool = False) -> None:
        self.camera = camera
        self.policy = policy
        self.route = route
        self.link = link
        self.clock = clock
        self.config = config or VehicleConfig()
        self.status = status or (lambda line: log.info("%s", line))
        # Shadow mode (drive --shadow): everything runs, nothing is sent; the human drives by radio.
        self.shadow = shadow
        cfg = self.config
        self.period_s = 1.0 / cfg.loop_rate_hz
        self.post = PostProcessor(cfg.postprocess, cfg.limits, cfg.governor)
        # Frames that come without a model input (no capture hook, or it failed) are prepared here, by the
        # same Preprocessor, into one buffer reused every step (the ONNX run is synchronous; the FrameBuffer
        # copies it).
        self._preprocess: Optional[Preprocessor] = None
        self._x: Optional[np.ndarray] = None
        self._seq: Optional[FrameBuffer] = None
        if policy is not None:
            self._preprocess = model_preprocessor(policy, cfg)
            self._x = np.empty(self._preprocess.shape, np.float32)
            meta = policy.meta
            # Sequence models get their history at the spacing they were trained on (frame_spacing_s), whatever
            # the camera's rate: every new frame is pushed with its capture time and the buffer picks from them.
            if meta.layout == "NTCHW":
                self._seq = FrameBuffer(meta.sequence_length, meta.frame_spacing_s)
        self.observers: List[StepObserver] = standard_observers(
            cfg, link, drives=policy is not None, recorder=recorder, run_log=run_log, status=self.status)
        self.observers.extend(observers)
        self.timings: Dict[str, Rolling] = {k: Rolling() for k in STAGES}
        self.steps = 0
        self.overruns = 0
        self._stop = threading.Event()
        self.stop_reason = ""
        self._previous = NEUTRAL  # what the steer rate limit starts from (the applied controls, last step)
        self._sent_last = NEUTRAL  # what really went out last step (the truck answers that)
        self._camera_stalled = False
        self._prev_step_ns = 0
        self._last_frame_id = -1
        self._t0_ns = 0
        self._finished = False
        self._speed_mps = float("nan")
        self._step_times: Deque[int] = deque(maxlen=64)  # for the loop rate on the status line
        self._overrun = OverrunMonitor(self.period_s)
        self._backwards = BackwardsMonitor(cfg.channels.throttle.channel, cfg.channels.throttle.reversed)
        self._echo = EchoMonitor(cfg.channels.steering.channel, cfg.channels.throttle.channel)
        # What the model declares its outputs to be (output_fault refuses what lies far outside).
        self._output_ranges = dict(policy.meta.output_ranges) if policy is not None else {}

    # ------------------------------------------------------------------ control
    def stop(self, reason: str = "stopped") -> None:
        """Ask ``run()`` to end after the current step (signal handlers call this)."""
        if not self.stop_reason:
            self.stop_reason = reason
        self._stop.set()

    def fail_safe(self) -> None:
        """Neutral, then release: each guarded so one failing does not skip the other (in shadow mode nothing
        was ever sent, so nothing is)."""
        if self.shadow:
            return
        for what, fn in (("send neutral", lambda: self.link.send_controls(NEUTRAL)), ("release", self.link.release)):
            try:
                fn()
            except Exception:  # noqa: BLE001 - the fail-safe path must not raise over the original error
                log.exception("fail-safe: %s failed", what)
        self._previous = NEUTRAL
        self._sent_last = NEUTRAL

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
        t_start = time.perf_counter()
        timings: Dict[str, float] = {}
        frame, tel, now, dt_s = self._sense()
        new_frame, stalled, inputs = self._freshness(frame, tel, now, dt_s, timings)
        camera_stalled = self._camera_stalled
        reason, cause = self._hold_reason(frame, stalled, inputs, now, tel, dt_s)
        cmd = self.route.command(tel, now) if self.route is not None else None
        stop = bool(cmd is not None and (cmd.stop or cmd.goal_reached))
        ran = False
        if stop and cmd is not None:
            pred, requested, reason = self._brake(cmd, reason, now)
        elif self.policy is None:
            pred, requested, reason = None, NEUTRAL, reason or "no model (record only)"
        elif cmd is None or not cmd.valid:
            why = cmd.reason if cmd is not None and cmd.reason else "no valid command from the route"
            pred, requested, reason = None, NEUTRAL, reason or why
        elif reason:
            pred, requested = None, NEUTRAL
        else:
            pred, requested, reason = self._drive(frame, new_frame, cmd, timings)
            cause = NeutralReason.MODEL_OUTPUT if reason else None
            ran = True
        applied, reason, cause = self._safety(requested, inputs, reason, cause, timings)
        applied, reason, cause, t_send = self._at_send(applied, reason, cause, frame if ran else None, inputs, now,
                                                       dt_s, timings)
        sent, t_sent = self._send(applied, frame if new_frame and pred is not None else None, timings)
        gate = (True, "") if sent.engaged else self._refusal()
        if applied.engaged and not sent.engaged and not reason:
            reason = gate[1]
        timings["step"] = time.perf_counter() - t_start
        result = StepResult(t_mono_ns=now, frame_id=frame.frame_id if frame is not None else -1, new_frame=new_frame,
                            frame_age_s=timings["frame_age"], telemetry_age_s=inputs.telemetry_age_s, command=cmd,
                            prediction=pred, requested=requested, applied=applied, sent=sent, reason=reason,
                            cause=cause, fired=self.post.fired if pred is not None else (), stop=stop,
                            timings_s=timings, policy_ran=ran, t_send_ns=t_send, t_sent_ns=t_sent,
                            camera_stalled=camera_stalled, gate_open=gate[0], gate_reason=gate[1])
        self._log(result, tel, frame)
        if frame is not None:
            self._last_frame_id = frame.frame_id
        self.steps += 1
        return result

    # The stages of ``_step``, in order.
    def _sense(self) -> Tuple[Optional[Frame], Telemetry, int, float]:
        """The newest frame and telemetry, now, and the time since the previous step."""
        frame = self.camera.latest()
        tel = self.link.telemetry()
        now = self.clock()
        if self._t0_ns == 0:
            self._t0_ns = now
        dt_s = (now - self._prev_step_ns) / 1e9 if self._prev_step_ns else self.period_s
        self._prev_step_ns = now
        return frame, tel, now, dt_s

    def _freshness(self, frame: Optional[Frame], tel: Telemetry, now: int, dt_s: float,
                   timings: Dict[str, float]) -> Tuple[bool, bool, SafetyInputs]:
        """(new frame, camera stalled, what the safety layer judges this step by)."""
        frame_age = (now - frame.t_mono_ns) / 1e9 if frame is not None else math.inf
        new_frame = frame is not None and frame.frame_id != self._last_frame_id
        self._camera_stalled = bool(self.camera.stalled())
        stalled = self._camera_stalled or frame is None
        speed = tel.ground_speed_mps
        self._speed_mps = float(speed) if math.isfinite(speed) else float("nan")
        self._step_times.append(now)
        timings["frame_age"] = frame_age
        inputs = SafetyInputs(frame_age if not stalled else math.inf, age_s(tel.velocity_t_ns, now), tel.link_alive,
                              self.config.limits, dt_s, self.period_s)
        return new_frame, stalled, inputs

    def _hold_reason(self, frame: Optional[Frame], stalled: bool, inputs: SafetyInputs,
                     now: int, tel: Telemetry, dt_s: float) -> Tuple[str, Optional[NeutralReason]]:
        """Why this step's frame must not reach the policy ("" when it may): a stalled camera, the safety
        layer's stale-frame rule, or the truck moving backwards under the forward throttle the previous step
        sent (latched). Any of them forgets the sequence history and the steering filter."""
        backwards = self._backwards.update(self._sent_last.throttle if self._sent_last.engaged else 0.0,
                                           tel.ground_speed_mps, tel.course_deg, tel.heading_deg, dt_s)
        echo = self._echo.update(self._sent_last, tel, now)  # servo outputs vs what was sent (latched)
        if stalled:
            self._check_camera_alive(frame, now)
        if backwards:
            reason, cause = backwards, NeutralReason.MOVING_BACKWARDS
        elif echo:
            reason, cause = echo, NeutralReason.ACTUATION_ECHO
        elif stalled:
            reason, cause = "camera stalled", NeutralReason.STALE_FRAME
        elif frame_stale(inputs.frame_age_s, inputs.limits, inputs.loop_period_s):
            cause = NeutralReason.STALE_FRAME
            reason = reason_text(cause, inputs)
        else:
            return "", None
        if self._seq is not None:
            self._seq.reset()  # never mix frames across a gap
        self.post.reset()
        return reason, cause

    def _brake(self, cmd: Command, reason: str, now: int) -> Tuple[Prediction, Controls, str]:
        """The route wants the truck stopped: brake through the same rules (ESC brake while rolling, nothing
        at standstill). The goal ends the run; any other stop (GPS lost, off route) holds the truck until
        the route clears it."""
        pred = Prediction(steer=0.0, gas=0.0, brake=1.0, speed_pred_mps=0.0, t_mono_ns=now)
        requested = self.post.apply(pred, self._speed_mps)
        why = "goal reached" if cmd.goal_reached else "route stop: %s" % (cmd.reason or "stop")
        if cmd.goal_reached:
            self.stop(why)
        return pred, requested, reason or why

    def _drive(self, frame: Optional[Frame], new_frame: bool, cmd: Command,
               timings: Dict[str, float]) -> Tuple[Prediction, Controls, str]:
        """Model input, one policy run, post-processing; the reason is "" unless the output is a fault."""
        assert self.policy is not None and frame is not None  # no frame is a stale one: _hold_reason held
        t = time.perf_counter()
        x, prepare_s = self._model_input(frame, new_frame)
        # Where the capture thread prepared the input, its cost counts here too (it is on the latency path).
        timings["preprocess"] = time.perf_counter() - t + prepare_s
        pred = self.policy.predict(x, self._speed_mps, cmd.code)
        timings["inference"] = pred.inference_s
        t = time.perf_counter()
        fault = output_fault(pred, self._output_ranges)
        if fault:
            self.post.reset()
            requested = NEUTRAL
        else:
            requested = self.post.apply(pred, self._speed_mps)
        timings["post"] = time.perf_counter() - t
        return pred, requested, fault

    def _model_input(self, frame: Frame, new_frame: bool) -> Tuple[np.ndarray, float]:
        """The policy's input for ``frame`` (stacked with its history for sequence models) and the capture
        thread's preprocessing time (0 where it is done here)."""
        if isinstance(frame, PreparedFrame):
            x, prepare_s = frame.model_input, frame.prepare_s
        else:
            assert self._preprocess is not None
            x, prepare_s = self._preprocess(frame.image, out=self._x), 0.0
        if self._seq is not None:
            if new_frame:
                self._seq.push(x, (frame.t_source_ns or frame.t_mono_ns) / 1e9)
            x = self._seq.stacked()
        return x, prepare_s

    def _safety(self, requested: Controls, inputs: SafetyInputs, reason: str, cause: Optional[NeutralReason],
                timings: Dict[str, float]) -> Tuple[Controls, str, Optional[NeutralReason]]:
        """Layer 2 (firmware_bridge.safety), judged once: the applied controls, and why they are neutral."""
        t = time.perf_counter()
        applied, why = judge(requested, self._previous, inputs)
        if not reason and why is not None:
            reason, cause = reason_text(why, inputs), why
        timings["post"] = timings.get("post", 0.0) + (time.perf_counter() - t)
        return applied, reason, cause

    def _at_send(self, applied: Controls, reason: str, cause: Optional[NeutralReason], source: Optional[Frame],
                 inputs: SafetyInputs, now: int, dt_s: float,
                 timings: Dict[str, float]) -> Tuple[Controls, str, Optional[NeutralReason], int]:
        """The age of what is about to be sent, judged now (after inference), and the loop's rate over the
        last steps. ``source``: the frame the policy ran on (None when it did not run). Times on the loop's
        clock, so a lockstep simulation judges simulated time."""
        t_send = self.clock()
        work_s = (t_send - now) / 1e9
        # At the camera's rate a step waits for its frame: a late start is the camera's (the stale-frame
        # rule judges that), not the loop's; at a fixed rate it is the loop's.
        late_dt = dt_s if self.config.loop.rate_hz > 0 else 0.0
        overrun = self._overrun.update(work_s, late_dt)
        if not applied.engaged:
            return applied, reason, cause, t_send
        if overrun:
            return NEUTRAL, overrun, NeutralReason.OVERRUN, t_send
        if source is not None:
            frame_age = (t_send - source.t_mono_ns) / 1e9
            tel_age = inputs.telemetry_age_s + work_s
            if stale_at_send(frame_age, tel_age, inputs.limits, inputs.loop_period_s):
                limit = inputs.limits.stale_frame_periods * inputs.loop_period_s
                why = (f"stale at send: frame {frame_age:.3f} s and telemetry {tel_age:.3f} s old when the command "
                       f"left (limits {limit:.3f} s, {inputs.limits.telemetry_timeout_s:.3f} s; inference took "
                       f"{timings.get('inference', 0.0):.3f} s): the model is too slow for "
                       f"{1.0 / inputs.loop_period_s:g} Hz")
                return NEUTRAL, why, NeutralReason.STALE_AT_SEND, t_send
        return applied, reason, cause, t_send

    def _send(self, applied: Controls, timed_frame: Optional[Frame],
              timings: Dict[str, float]) -> Tuple[Controls, int]:
        """What the link really sent and the clock just after; ``timed_frame``: the new frame the policy drove on
        (its latency). In shadow mode nothing reaches the link: not even a release (the human drives)."""
        t = time.perf_counter()
        sent = NEUTRAL if self.shadow else self.link.send_controls(applied)
        t_sent = self.clock()
        timings["send"] = time.perf_counter() - t
        # The steer rate limit starts from what the servo was really given: after a release (switch off,
        # link refusal) that is not the policy's last value, so the next engagement ramps from centre. In
        # shadow mode the policy's own previous output, as if it had been sent.
        self._previous = applied if (sent.engaged or (self.shadow and applied.engaged)) else NEUTRAL
        self._sent_last = sent
        if timed_frame is not None:
            timings["latency"] = (t_sent - timed_frame.t_mono_ns) / 1e9  # capture -> MAVLink bytes written
        return sent, t_sent

    def _refusal(self) -> Tuple[bool, str]:
        """The link's gate on a step where nothing went out: (open, why not in words: armed, mode, switch,
        link). Open with nothing sent means the loop itself chose neutral."""
        if self.shadow:
            return False, "shadow mode: the human drives, nothing is sent"
        try:
            return self.link.engagement()
        except Exception:  # noqa: BLE001 - a reason for the status line must never fail the step
            log.debug("engagement() failed", exc_info=True)
            return False, "released by the link"

    def _check_camera_alive(self, frame: Optional[Frame], now: int) -> None:
        """A stalled camera is neutral; one that can never deliver (``camera.error``) or is dead for
        ``camera.dead_timeout_s`` is a UserError (step() sends neutral and releases first; exit non-zero)."""
        if self.camera.error:
            raise UserError(self.camera.error)
        last_ns = frame.t_mono_ns if frame is not None else self._t0_ns
        dead_s = (now - last_ns) / 1e9
        limit_s = self.config.camera.dead_timeout_s
        if dead_s > limit_s:
            raise UserError(f"camera {self.camera.uri}: no frame for {dead_s:.1f} s "
                            f"(camera.dead_timeout_s = {limit_s:g}): check the camera's cable or stream; "
                            "drive exits so that systemd restarts it")

    # ------------------------------------------------------------------ publishing to the observers
    def _log(self, r: StepResult, tel: Telemetry, frame: Optional[Frame]) -> None:
        """The loop's own rolling timings, then the step to every observer (inference/observers.py)."""
        for k, v in r.timings_s.items():
            if k != "frame_age" or r.new_frame:
                self.timings[k].add(v)
        record = self._record_of(r, tel, frame)
        for obs in list(self.observers):
            if not obs.best_effort:
                obs.on_step(record)  # the run log, the recording: a failure is the step's (neutral, exit)
                continue
            try:
                obs.on_step(record)
            except Exception:  # noqa: BLE001 - a view or a status line never stops the truck
                self.observers.remove(obs)
                log.exception("%s failed: it is off for the rest of the run", type(obs).__name__)

    def _record_of(self, r: StepResult, tel: Telemetry, frame: Optional[Frame]) -> StepRecord:
        return StepRecord(result=r, telemetry=tel, frame=frame, t0_ns=self._t0_ns, step=self.steps,
                          overruns=self.overruns, timings=self.timings, loop_rate_hz=self.loop_rate_hz())

    def loop_rate_hz(self) -> float:
        """Steps per second over the last few dozen steps."""
        if len(self._step_times) < 2 or self._step_times[-1] == self._step_times[0]:
            return 0.0
        return (len(self._step_times) - 1) / ((self._step_times[-1] - self._step_times[0]) / 1e9)

    def status_line(self, r: StepResult) -> str:
        """The status line the StatusLine observer prints, for step ``r`` with the loop's counters now."""
        return status_text(self._record_of(r, Telemetry(), None), self._speed_mps)

    # ------------------------------------------------------------------ the loop
    def run(self, max_steps: Optional[int] = None, duration_s: Optional[float] = None,
            sleep: Callable[[float], None] = time.sleep) -> RunSummary:
        """Repeat ``step()`` until ``max_steps``, ``duration_s``, ``stop()``, the route's goal or the source's end."""
        period_ns = int(self.period_s * 1e9)
        on_camera = self.config.loop.rate_hz == 0
        # Everything alive now (imports, the model session, config) stays alive: move it out of the cyclic
        # collector's sight, so a full collection during the loop scans only what the loop made instead of
        # the whole heap (with a big import graph, long enough to overrun a step; bench_inference shows it).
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
                if self.camera.ended:
                    if self.camera.error:  # ended without one readable frame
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
        cam_stats = self.camera.stats()
        summary = RunSummary(steps=self.steps, overruns=self.overruns, reason=self.stop_reason or "stopped",
                             duration_s=(self.clock() - start) / 1e9, timings_ms=timings, camera=cam_stats)
        self.status(f"done: {summary.reason} after {summary.steps} steps, {summary.overruns} overruns")
        return summary

    def finish(self) -> None:
        """Release the channels, close the run log and the recording (idempotent)."""
        if self._finished:
            return
        self._finished = True
        try:
            if not self.shadow:
                self.link.release()
        except Exception:  # noqa: BLE001 - still close the files
            log.exception("release at finish failed")
        for obs in self.observers:
            try:
                obs.close()
            except Exception:  # noqa: BLE001 - close the others (the recording above all)
                log.exception("closing %s failed", type(obs).__name__)
