"""Shadow mode (``drive --shadow``): the policy runs on the live camera and route while the human drives by
radio, and nothing is sent. ``ShadowReport`` compares what it would have commanded with the human's sticks.

It is an observer of the drive loop, run at the loop's rate. It reads the human's sticks from the autopilot's
RC_CHANNELS, through the same calibration the bridge sends with. The report, written at the end as
``shadow/summary.json`` and ``shadow/report.html`` in the run folder, has:

- agreement per command: mean steering error, the share of steps within ``STEER_AGREE``, the steering bias,
  and throttle agreement;
- where the policy would have braked and the human did not, and the other way round;
- the track: GPS points coloured by steering error;
- the steps where it disagreed most, with their frames;
- every step whose output was a fault (NaN, out of range);
- a verdict naming what to look at before engaging.

This is what a user reads before engaging for the first time. The run folder is also on-policy data for
fine-tuning: the recorded frames carry the human's labels, the replay log the policy's outputs.
"""
import html
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import cv2

from firmware_bridge.pwm import pwm_to_value
from firmware_bridge.safety import NeutralReason
from inference.config import VehicleConfig
from inference.observers import StepRecord
from inference.types import CommandCode

# Steering within this of the human's counts as agreeing: 0.15 of full lock is about 4 degrees of wheel on
# the Maxx (about 27 degrees at full lock), less than a driver's own step-to-step jitter on a straight.
STEER_AGREE = 0.15
# The verdict: before a first engagement, at least this share of the steps should agree in every command
# with data, and the mean steering bias stay under BIAS_MAX (a camera or calibration offset shows as bias).
AGREE_MIN = 0.7
BIAS_MAX = 0.1
# A brake the human did not make (or the other way round): throttle below this while the other's is >= 0.
BRAKE_THROTTLE = -0.05
# Steps kept (with their frames) where the steering disagreed most.
WORST_KEEP = 12
# Track points for the map: one every this many metres (a 20 Hz loop at 2 m/s moves 0.1 m a step).
TRACK_STEP_M = 0.5
# A command needs this many compared steps before the verdict judges it.
MIN_STEPS = 20


@dataclass
class _Cmd:
    n: int = 0
    agree: int = 0
    abs_err: float = 0.0
    err: float = 0.0  # signed: policy - human (+ = the policy steers more to the right)
    thr_abs_err: float = 0.0

    def add(self, d_steer: float, d_thr: float) -> None:
        self.n += 1
        self.agree += int(abs(d_steer) <= STEER_AGREE)
        self.abs_err += abs(d_steer)
        self.err += d_steer
        self.thr_abs_err += abs(d_thr)

    def summary(self) -> Dict[str, Any]:
        n = max(1, self.n)
        return {"steps": self.n, "steer_agreement": round(self.agree / n, 3),
                "steer_mae": round(self.abs_err / n, 4), "steer_bias": round(self.err / n, 4),
                "throttle_mae": round(self.thr_abs_err / n, 4)}


@dataclass
class _Worst:
    d_steer: float
    t_s: float
    command: str
    policy: Tuple[float, float]
    human: Tuple[float, float]
    lat_deg: float
    lon_deg: float
    frame: str = ""


@dataclass
class ShadowReport:
    """See the module docstring. ``out_dir``: where ``summary.json`` and ``report.html`` go."""

    out_dir: Path
    config: VehicleConfig
    model: str = ""
    best_effort = False  # the report is what shadow mode is for: a failure must be seen

    per_command: Dict[str, _Cmd] = field(default_factory=dict)
    steps: int = 0
    compared: int = 0
    no_human: int = 0  # steps without a readable stick (RC_CHANNELS missing)
    not_run: Dict[str, int] = field(default_factory=dict)  # why the policy did not run, counted
    faults: Dict[str, int] = field(default_factory=dict)  # NaN / out-of-range outputs
    would_brake: int = 0  # the policy brakes, the human does not
    missed_brake: int = 0  # the human brakes, the policy does not
    brake_points: List[Tuple[float, float, float]] = field(default_factory=list)  # lat, lon, t_s
    track: List[Tuple[float, float, float]] = field(default_factory=list)  # lat, lon, steer error
    worst: List[_Worst] = field(default_factory=list)
    _frames: Dict[int, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.out_dir = Path(self.out_dir)
        (self.out_dir / "frames").mkdir(parents=True, exist_ok=True)

    def _human(self, tel: Any) -> Optional[Tuple[float, float]]:
        ch = self.config.channels
        sp, tp = tel.rc_pwm(ch.steering.channel), tel.rc_pwm(ch.throttle.channel)
        if sp is None or tp is None:
            return None
        return pwm_to_value(sp, ch.steering), pwm_to_value(tp, ch.throttle)

    def on_step(self, s: StepRecord) -> None:
        r = s.result
        self.steps += 1
        if r.cause in (NeutralReason.NON_FINITE, NeutralReason.MODEL_OUTPUT):
            kind = "non-finite output" if r.cause is NeutralReason.NON_FINITE else "output out of range"
            self.faults[kind] = self.faults.get(kind, 0) + 1
            return
        if not r.policy_ran or not r.applied.engaged:
            key = (r.reason or "not run").split(" (")[0].split(":")[0]
            self.not_run[key] = self.not_run.get(key, 0) + 1
            return
        human = self._human(s.telemetry)
        if human is None:
            self.no_human += 1
            return
        tel = s.telemetry
        name = CommandCode(int(r.command.code)).name if r.command is not None else "FOLLOW"
        d_steer = r.applied.steer - human[0]
        d_thr = r.applied.throttle - human[1]
        self.per_command.setdefault(name, _Cmd()).add(d_steer, d_thr)
        self.compared += 1
        fix = tel.has_fix and math.isfinite(tel.lat_deg)
        if r.applied.throttle < BRAKE_THROTTLE <= human[1] or (r.prediction is not None and r.prediction.brake >=
                                                                  self.config.postprocess.brake_threshold
                                                                  and human[1] >= 0.0):
            self.would_brake += 1
            if fix:
                self.brake_points.append((tel.lat_deg, tel.lon_deg, round(s.t_s, 2)))
        elif human[1] < BRAKE_THROTTLE <= r.applied.throttle:
            self.missed_brake += 1
        if fix and (not self.track or _dist_m(self.track[-1][:2], (tel.lat_deg, tel.lon_deg)) >= TRACK_STEP_M):
            self.track.append((tel.lat_deg, tel.lon_deg, round(d_steer, 3)))
        self._keep_worst(s, name, d_steer, human, fix)

    def _keep_worst(self, s: StepRecord, name: str, d_steer: float, human: Tuple[float, float], fix: bool) -> None:
        if len(self.worst) >= WORST_KEEP and abs(d_steer) <= abs(self.worst[-1].d_steer):
            return
        r, tel = s.result, s.telemetry
        w = _Worst(d_steer, round(s.t_s, 2), name, (r.applied.steer, r.applied.throttle), human,
                   tel.lat_deg if fix else math.nan, tel.lon_deg if fix else math.nan)
        if s.frame is not None:
            w.frame = "frames/%06d.jpg" % s.frame.frame_id
            if s.frame.encoded is not None:
                (self.out_dir / w.frame).write_bytes(s.frame.encoded)
            else:
                cv2.imwrite(str(self.out_dir / w.frame), s.frame.image, [cv2.IMWRITE_JPEG_QUALITY, 90])
        self.worst.append(w)
        self.worst.sort(key=lambda x: -abs(x.d_steer))
        for dropped in self.worst[WORST_KEEP:]:
            if dropped.frame and not any(k.frame == dropped.frame for k in self.worst[:WORST_KEEP]):
                (self.out_dir / dropped.frame).unlink(missing_ok=True)
        del self.worst[WORST_KEEP:]

    # ------------------------------------------------------------------ the report
    def verdict(self) -> List[str]:
        """What to look at before engaging; empty when nothing stands out."""
        out = []
        for kind, n in sorted(self.faults.items()):
            out.append(f"{n} steps with a {kind}: the model is broken or wrongly exported; do not engage")
        if self.compared == 0:
            out.append("no step could be compared (no model output beside a readable stick): check RC_CHANNELS "
                       "and the camera")
        for name, c in sorted(self.per_command.items()):
            if c.n < MIN_STEPS:
                continue
            summ = c.summary()
            if summ["steer_agreement"] < AGREE_MIN:
                out.append(f"{name}: steering agrees with the human on {summ['steer_agreement']:.0%} of "
                           f"{c.n} steps (want {AGREE_MIN:.0%})")
            if abs(summ["steer_bias"]) > BIAS_MAX:
                side = "right" if summ["steer_bias"] > 0 else "left"
                out.append(f"{name}: the policy steers {abs(summ['steer_bias']):.2f} further {side} than the "
                           f"human on average: check the camera mount and the steering trim")
        return out

    def summary(self) -> Dict[str, Any]:
        return {"model": self.model, "steps": self.steps, "compared": self.compared,
                "no_human_input": self.no_human, "not_run": dict(sorted(self.not_run.items())),
                "faults": dict(sorted(self.faults.items())),
                "per_command": {k: v.summary() for k, v in sorted(self.per_command.items())},
                "would_brake": self.would_brake, "missed_brake": self.missed_brake,
                "brake_points": self.brake_points[:500], "track": self.track,
                "worst": [vars(w) for w in self.worst], "verdict": self.verdict(),
                "ready": not self.verdict(), "steer_agree_within": STEER_AGREE}

    def close(self) -> None:
        doc = _clean(self.summary())
        text = json.dumps(doc, indent=2, allow_nan=False)
        (self.out_dir / "summary.json").write_text(text + "\n", encoding="utf-8")
        (self.out_dir / "report.html").write_text(_page(doc), encoding="utf-8")


def _clean(x: Any) -> Any:
    """JSON without NaN: unknown numbers (no fix) become null."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


def _dist_m(a: Tuple[float, float], b: Tuple[float, float]) -> float:
    dn = (b[0] - a[0]) * 111320.0
    de = (b[1] - a[1]) * 111320.0 * math.cos(math.radians(a[0]))
    return math.hypot(dn, de)


def _page(doc: Dict[str, Any]) -> str:
    """The report page: a table per command, the verdict, the track as SVG, the worst steps with frames."""
    esc = html.escape
    rows = "".join(
        "<tr><td>%s</td><td>%d</td><td>%.0f %%</td><td>%.3f</td><td>%+.3f</td><td>%.3f</td></tr>"
        % (esc(k), v["steps"], 100 * v["steer_agreement"], v["steer_mae"], v["steer_bias"], v["throttle_mae"])
        for k, v in doc["per_command"].items())
    verdict = ("<p class=ok>Nothing stands out: the policy agrees with the human within the report's bounds.</p>"
               if doc["ready"] else "<ul class=bad>%s</ul>" % "".join("<li>%s</li>" % esc(v) for v in doc["verdict"]))
    track = doc["track"]
    svg = ""
    if len(track) >= 2:
        lats = [p[0] for p in track]
        lons = [p[1] for p in track]
        lat0, lon0 = min(lats), min(lons)
        span = max(max(lats) - lat0, (max(lons) - lon0) * math.cos(math.radians(lat0)), 1e-7)
        pts = []
        for lat, lon, err in track:
            x = 10 + 480 * (lon - lon0) * math.cos(math.radians(lat0)) / span
            y = 490 - 480 * (lat - lat0) / span
            red = min(255, int(255 * abs(err) / 0.5))
            pts.append('<circle cx="%.1f" cy="%.1f" r="3" fill="rgb(%d,%d,60)"/>' % (x, y, red, 200 - red * 200 // 255))
        svg = '<svg width="500" height="500" style="background:#f4f4f4">%s</svg>' % "".join(pts)
    worst = "".join(
        "<figure><img src=\"%s\" width=240><figcaption>t %.1f s, %s: policy steer %+.2f, human %+.2f</figcaption>"
        "</figure>" % (esc(w["frame"]), w["t_s"], esc(w["command"]), w["policy"][0], w["human"][0])
        for w in doc["worst"] if w["frame"])
    return ("<!doctype html><meta charset=utf-8><title>branchpilot shadow report</title>"
            "<style>body{font:14px sans-serif;margin:2em}td,th{padding:2px 10px}.bad{color:#a00}.ok{color:#070}"
            "figure{display:inline-block;margin:4px}</style>"
            "<h1>Shadow report</h1><p>model %s: %d steps, %d compared with the human's sticks; the policy would have "
            "braked where the human did not on %d steps, and not braked where the human did on %d.</p>%s"
            "<h2>Agreement per command</h2><table><tr><th>command</th><th>steps</th><th>steer within %.2f</th>"
            "<th>steer error</th><th>bias (+ right)</th><th>throttle error</th></tr>%s</table>"
            "<h2>Track (colour: steering disagreement)</h2>%s<h2>Where it disagreed most</h2>%s"
            % (esc(doc["model"]), doc["steps"], doc["compared"], doc["would_brake"], doc["missed_brake"], verdict,
               doc["steer_agree_within"], rows, svg or "<p>no GPS track</p>", worst or "<p>no frames</p>"))
