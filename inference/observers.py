"""What the drive loop hands each finished step to: its observers, given to ``DriveLoop`` at construction.

The loop publishes one immutable ``StepRecord`` per step (the step's result, the telemetry and frame it
ran on, and the loop's counters and rolling timings) and every observer's ``on_step`` acts on it; none
of them feeds anything back into the loop. ``close()`` runs once when the loop finishes.

  RunLog        one JSON line per step (raw prediction, requested/applied/sent controls, reason, timings)
  Recorder      frames + labels for fine-tuning (the human's sticks while released, the policy's while driving)
  GroundStation NAMED_VALUE_FLOAT to the ground station at 5 Hz, spread over steps (best effort)
  StatusLine    the one-line status every ``loop.status_period_s`` (with the reason whenever not driving)
  (inference.web.LiveView is one too: the read-only live page.)

Each runs in the drive loop's thread at the loop's rate: an observer does only what its job needs there
(a write, a deque append) and keeps anything slow for its own thread.
"""
import json
import logging
import math
from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Mapping, Optional, TextIO, Tuple

from firmware_bridge.pwm import pwm_to_value
from firmware_bridge.types import Controls, Telemetry
from inference.config import VehicleConfig
from inference.interfaces import ControlLink
from inference.recording import LabelRow, RunWriter
from inference.route import describe as describe_command
from inference.route import gcs_values as command_gcs_values
from inference.timing import Rolling
from inference.types import Frame

log = logging.getLogger("inference.drive")

# Ground-station values (NAMED_VALUE_FLOAT) at 5 Hz: enough to watch, a few hundred bytes/s on a 57600-baud radio.
GCS_PERIOD_S = 0.2
# Why the companion is not driving goes to the ground station's messages (STATUSTEXT) when it changes, at most
# this often: a flapping reason (a switch on the edge) must not flood a 57600-baud radio.
GCS_REASON_MIN_S = 1.0
# Each snapshot of those values goes out over the next steps, at most this many messages per step: each
# message is one MAVLink encode + send, and a whole snapshot (9+ messages) in one step would make that step
# the slowest of every 0.2 s (it would set the overhead's p99).
GCS_SENDS_PER_STEP = 2


@dataclass(frozen=True)
class StepRecord:
    """One finished step as the observers see it. ``result`` is ``inference.drive.StepResult``."""

    result: Any
    telemetry: Telemetry
    frame: Optional[Frame]
    t0_ns: int  # the loop's first step
    step: int  # this step's index (0 = the first)
    overruns: int  # steps that overran the loop period so far
    timings: Mapping[str, Rolling]  # the loop's rolling per-stage timings (read them, do not add to them)
    loop_rate_hz: float  # measured over the last few dozen steps

    @property
    def t_s(self) -> float:
        return (self.result.t_mono_ns - self.t0_ns) / 1e9


def _num(x: Optional[float], nd: int = 5) -> Optional[float]:
    return round(float(x), nd) if x is not None and math.isfinite(x) else None


def _controls_json(c: Controls) -> Dict[str, Any]:
    return {"steer": _num(c.steer), "throttle": _num(c.throttle), "engaged": bool(c.engaged)}


class RunLog:
    """One JSON line per step. ``own``: close the file at the end (the loop opened it from the config)."""

    best_effort = False  # a run log that cannot be written fails the step (neutral first)

    def __init__(self, out: TextIO, own: bool = False) -> None:
        self.out = out
        self._own = own

    def on_step(self, s: StepRecord) -> None:
        r, tel = s.result, s.telemetry
        row = {"t_s": round(s.t_s, 4), "step": s.step, "frame": r.frame_id,
               "new_frame": r.new_frame, "frame_age_ms": _num(1e3 * r.frame_age_s, 2),
               "telemetry_age_ms": _num(1e3 * r.telemetry_age_s, 2), "speed_mps": _num(tel.ground_speed_mps, 3),
               "lat_deg": _num(tel.lat_deg, 8), "lon_deg": _num(tel.lon_deg, 8),
               "dist_turn_m": _num(r.command.distance_to_turn_m, 2) if r.command is not None else None,
               "command": int(r.command.code) if r.command is not None else None,
               "raw": None if r.prediction is None else {
                   "steer": _num(r.prediction.steer), "gas": _num(r.prediction.gas),
                   "brake": _num(r.prediction.brake), "speed_pred_mps": _num(r.prediction.speed_pred_mps, 3),
                   "branch": r.prediction.branch},
               "policy_ran": r.policy_ran,
               "fired": list(r.fired), "requested": _controls_json(r.requested),
               "applied": _controls_json(r.applied), "sent": _controls_json(r.sent), "reason": r.reason,
               "ms": {k: _num(1e3 * v, 3) for k, v in r.timings_s.items()}}
        self.out.write(json.dumps(row, separators=(",", ":")) + "\n")
        self.out.flush()

    def close(self) -> None:
        self.out.flush()
        if self._own:
            self.out.close()


class Recorder:
    """Frames and labels for fine-tuning (``RunWriter``), one row per new frame. While the companion drives,
    the labels are what it sent (source policy); while released, the radio's sticks read back through the
    same calibration (source human), and a takeover during autonomy marks every row until autonomy resumes
    (``intervention``: the human's correction). ``drives``: a model is driving (record-only runs have
    no interventions)."""

    best_effort = False  # a recording that cannot be written fails the step (neutral first)

    def __init__(self, writer: RunWriter, config: VehicleConfig, drives: bool) -> None:
        self.writer = writer
        self._channels = config.channels
        self._drives = drives
        self._was_engaged = False
        self._intervening = False
        self._last_id = -1
        self._warned_no_rc = False

    def on_step(self, s: StepRecord) -> None:
        if s.frame is not None and s.frame.frame_id != self._last_id:
            self._record(s)
        self._was_engaged = bool(s.result.sent.engaged)

    def _human_controls(self, tel: Telemetry) -> Tuple[float, float, float]:
        ch = self._channels
        steer_pwm = tel.rc_pwm(ch.steering.channel)
        thr_pwm = tel.rc_pwm(ch.throttle.channel)
        steer = pwm_to_value(steer_pwm, ch.steering) if steer_pwm is not None else float("nan")
        thr = pwm_to_value(thr_pwm, ch.throttle) if thr_pwm is not None else float("nan")
        return steer, max(thr, 0.0) if math.isfinite(thr) else thr, max(-thr, 0.0) if math.isfinite(thr) else thr

    def _record(self, s: StepRecord) -> None:
        r, tel, frame = s.result, s.telemetry, s.frame
        assert frame is not None
        driving = bool(r.sent.engaged)
        if driving:
            self._intervening = False
            label = (r.sent.steer, max(r.sent.throttle, 0.0), max(-r.sent.throttle, 0.0))
            source = "policy"
        else:
            if self._was_engaged and self._drives:
                self._intervening = True
            label = self._human_controls(tel)
            source = "human"
        if not all(math.isfinite(v) for v in label):
            if not self._warned_no_rc:
                self._warned_no_rc = True
                log.warning("recording: no RC input readback for ch%d/ch%d yet: frames are skipped until it "
                            "arrives (is RC_CHANNELS streamed?)", self._channels.steering.channel,
                            self._channels.throttle.channel)
            return  # an unlabelled frame is worse than none
        fix = tel.has_fix
        row = LabelRow(t_s=(frame.t_mono_ns - s.t0_ns) / 1e9, steer=label[0], throttle=label[1], brake=label[2],
                       speed_mps=tel.ground_speed_mps if math.isfinite(tel.ground_speed_mps) else 0.0,
                       command=int(r.command.code) if r.command is not None and r.command.valid else None,
                       lat_deg=tel.lat_deg if fix else float("nan"), lon_deg=tel.lon_deg if fix else float("nan"),
                       course_deg=tel.course_deg, source=source, intervention=self._intervening and not driving)
        if frame.encoded is not None:  # an MJPEG stream's JPEG: kept as it came, no second lossy encode
            self.writer.write_jpeg(frame.encoded, row)
        else:
            self.writer.write(frame.image, row)
        self._last_id = frame.frame_id

    def close(self) -> None:
        self.writer.close()


class GroundStation:
    """The drive's values to the ground station (NAMED_VALUE_FLOAT, names of at most 10 characters): a snapshot
    every ``GCS_PERIOD_S``, sent ``GCS_SENDS_PER_STEP`` messages a step. Best effort: a failing send drops
    the rest of that snapshot, never the step."""

    best_effort = True

    def __init__(self, link: ControlLink) -> None:
        self.link = link
        self._next_ns = 0
        self._pending: List[Tuple[str, float]] = []
        self._said = ""  # the kind of not-driving reason last told, "" while driving
        self._said_ns = -(1 << 62)

    def on_step(self, s: StepRecord) -> None:
        self._why(s)
        now = s.result.t_mono_ns
        if now >= self._next_ns and not self._pending:  # a slow loop: every snapshot goes out whole
            self._next_ns = now + int(GCS_PERIOD_S * 1e9)
            self._pending = self._snapshot(s)
        if self._pending:
            self._send()

    def _why(self, s: StepRecord) -> None:
        """STATUSTEXT "companion not driving: REASON" when the kind of reason changes (its words before the
        numbers: "stale frame (0.52 s)" and "stale frame (0.61 s)" are one kind)."""
        r = s.result
        driving = r.sent.engaged and r.policy_ran  # a route stop holds the truck engaged: not driving either
        kind = "" if driving else reason_kind(r.reason)
        now = r.t_mono_ns
        if kind == self._said or (kind and now - self._said_ns < GCS_REASON_MIN_S * 1e9):
            return
        self._said = kind
        if kind:
            self._said_ns = now
            try:
                self.link.statustext("companion not driving: " + r.reason, 5)  # MAV_SEVERITY_NOTICE
            except Exception:  # noqa: BLE001 - best effort, as every ground-station value
                log.debug("statustext failed", exc_info=True)

    @staticmethod
    def _snapshot(s: StepRecord) -> List[Tuple[str, float]]:
        r = s.result
        values = [("bp_steer", r.sent.steer), ("bp_thr", r.sent.throttle), ("bp_eng", float(r.sent.engaged)),
                  ("bp_lat_ms", 1e3 * s.timings["latency"].pct(50)),
                  ("bp_inf_ms", 1e3 * s.timings["inference"].pct(50)), ("bp_ovr", float(s.overruns))]
        if r.command is not None:
            values.extend(command_gcs_values(r.command))
        # Reversed: pop() from the end sends them in the order above.
        return [(name, float(value)) for name, value in reversed(values) if math.isfinite(value)]

    def _send(self) -> None:
        try:
            for _ in range(GCS_SENDS_PER_STEP):
                if not self._pending:
                    break
                name, value = self._pending.pop()
                self.link.send_named_float(name, value)
        except Exception:  # noqa: BLE001 - telemetry to the GCS is best effort, never stops the truck
            self._pending = []
            log.debug("send_named_float failed", exc_info=True)

    def close(self) -> None:
        self._pending = []


def reason_kind(reason: str) -> str:
    """The words of a not-driving reason without its numbers: what it is, not how much."""
    return reason.split(" (")[0].split(":")[0].strip() if reason else "not driving"


def status_text(s: StepRecord, speed_mps: float) -> str:
    """The status line for step ``s``: counters, command, speed, rate, what was sent and, when not driving,
    why (always, without -v), then the per-stage timing percentiles."""
    def ms(k: str) -> str:
        p50, p99 = s.timings[k].pcts(50, 99)
        return f"{k} {1e3 * p50:.1f}/{1e3 * p99:.1f}"

    r = s.result
    parts = [f"step {s.step}", f"overruns {s.overruns}",
             "cmd %s" % (describe_command(r.command) if r.command is not None else "-"),
             "%.1f m/s" % speed_mps if math.isfinite(speed_mps) else "speed -",
             "%.1f Hz" % s.loop_rate_hz,
             "sent {} steer {:+.2f} thr {:+.2f}".format("ENGAGED" if r.sent.engaged else "released",
                                                     r.sent.steer, r.sent.throttle)]
    if r.reason:
        parts.append(f"({r.reason})")
    parts.append("ms p50/p99: " + ", ".join(ms(k) for k in ("latency", "frame_age", "preprocess", "inference",
                                                            "step")))
    return " | ".join(parts)


class StatusLine:
    """``status_text`` every ``period_s`` (the first after one period), to ``emit``."""

    best_effort = True

    def __init__(self, emit: Callable[[str], None], period_s: float) -> None:
        self.emit = emit
        self.period_ns = int(period_s * 1e9)
        self._next_ns = 0

    def on_step(self, s: StepRecord) -> None:
        now = s.result.t_mono_ns
        if now >= self._next_ns:
            if self._next_ns:
                speed = s.telemetry.ground_speed_mps
                self.emit(status_text(s, float(speed) if math.isfinite(speed) else math.nan))
            self._next_ns = now + self.period_ns

    def close(self) -> None:
        """Nothing held."""


def standard_observers(config: VehicleConfig, link: ControlLink, *, drives: bool,
                       recorder: Optional[RunWriter] = None, run_log: Optional[TextIO] = None,
                       status: Optional[Callable[[str], None]] = None) -> List[Any]:
    """The observers every drive has: the run log (``run_log``, else ``config.loop.run_log`` opened here),
    the recording (when given), the ground station and the status line."""
    out: List[Any] = []
    if run_log is not None:
        out.append(RunLog(run_log))
    elif config.loop.run_log:
        out.append(RunLog(open(config.loop.run_log, "a", encoding="utf-8"), own=True))
    if recorder is not None:
        out.append(Recorder(recorder, config, drives))
    out.append(GroundStation(link))
    out.append(StatusLine(status or (lambda line: log.info("%s", line)), config.loop.status_period_s))
    return out
