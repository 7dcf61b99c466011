"""The actuation echo: what the Pixhawk puts on its servo outputs for what the companion sends (pure logic).

The companion commands a value v in [-1, 1] (+ = right / forward). On the way to the servo, ArduPilot Rover
turns the RC override (or the MANUAL_CONTROL axis) into an input value with the radio calibration
``RCn_MIN/TRIM/MAX``, the dead zone ``RCn_DZ`` and ``RCn_REVERSED``, shapes the throttle with ``MOT_THR_MIN``,
``MOT_THR_MAX`` and ``MOT_SLEWRATE``, and writes the output whose ``SERVOn_FUNCTION`` is GroundSteering (26)
or Throttle (70) through ``SERVOn_MIN/TRIM/MAX/REVERSED``. SERVO_OUTPUT_RAW reports that output.

``AxisChain`` holds one axis's parameters; ``expected_output_pwm`` predicts the output for a commanded value;
``echo_value`` reads an output back as the value the companion would have had to mean, through the servo's
end points and the direction the vehicle config declares (``ServoChannel.output_reversed``), so an ideal chain echoes
exactly what was sent. ``chain_mismatches`` judges a test pattern through the parameters and names the
parameter that makes the difference (``drive --check``); ``EchoJudge`` judges a live stream of (sent,
echoed) pairs and says when a mismatch is sustained (``drive``: inference/monitors.py).

The input and output mappings below are the ones measured on ArduRover 4.7.0-dev SITL (docs/ardupilot.md,
"The actuation echo"): a dead zone is cut out of each half range and the rest rescaled to full range (RC1_DZ
30 with RC1 1000..2000: 1380 us in, 1405 us out), the output is trim plus the value times the half range
on its side, MOT_THR_MIN lifts a non-zero throttle to MOT_THR_MIN + |v| (100 - MOT_THR_MIN) percent and
MOT_THR_MAX clamps it.
"""
import math
from collections import deque
from dataclasses import dataclass, replace
from typing import Any, Callable, Deque, Dict, List, Optional, Sequence, Tuple

from firmware_bridge.config import ServoChannel
from firmware_bridge.pwm import value_to_pwm

STEERING, THROTTLE = "steering", "throttle"
SERVO_FUNCTIONS = {STEERING: 26, THROTTLE: 70}  # ArduPilot SERVOn_FUNCTION GroundSteering, Throttle
# An echo this close to what was sent agrees: 20 us of a 400 us half range. The preflight accepts the RC
# calibration 10 us off the vehicle config (param_rules.PWM_TOLERANCE_US), which alone moves the echo by
# 0.025; twice that is still well under what a default dead zone does (RCn_DZ 30: +0.30 arrives as +0.24).
ECHO_TOLERANCE = 0.05
# The autopilot applies an override within its 50 Hz loop and reports it in the next SERVO_OUTPUT_RAW
# (measured on ArduRover 4.7 SITL: within one 20 Hz sample, <= 60 ms). An echo is judged against every
# command sent in the ECHO_LATENCY_S before it (the 10 Hz stream's period, the loop, the link and the
# receive thread, twice over) and ECHO_AHEAD_S after it (the loop stamps a command when it records it,
# up to a period after it left).
ECHO_LATENCY_S = 0.3
ECHO_AHEAD_S = 0.1
# A mismatch counts once every echo for this long disagreed (5-6 samples of the 10 Hz stream): longer than
# any one late sample, shorter than the 1.5 m a truck covers in it at 3 m/s.
ECHO_SUSTAIN_S = 0.5
# How far back a lagging echo is looked for (a slew limit catching up with an older command).
ECHO_HISTORY_S = 2.0


@dataclass(frozen=True)
class AxisChain:
    """One axis (steering or throttle) from the RC input the companion overrides to the servo output."""

    axis: str  # STEERING or THROTTLE
    rc_channel: int  # the RC input the companion overrides = the SERVO output it expects (param_rules)
    rc_min: float = 1100.0
    rc_trim: float = 1500.0
    rc_max: float = 1900.0
    rc_dz: float = 0.0
    rc_reversed: bool = False
    servo_function: int = 0
    servo_min: float = 1100.0
    servo_trim: float = 1500.0
    servo_max: float = 1900.0
    servo_reversed: bool = False
    thr_min_pct: float = 0.0  # MOT_THR_MIN (throttle only)
    thr_max_pct: float = 100.0  # MOT_THR_MAX (throttle only)
    slew_pct_per_s: float = 0.0  # MOT_SLEWRATE (throttle only), 0 = no limit

    @property
    def servo_channel(self) -> int:
        return self.rc_channel


def chain_param_names(axis: str, channel: int) -> Dict[str, str]:
    """AxisChain field -> the ArduPilot parameter that sets it, for ``channel`` (1-based)."""
    names = {"rc_min": "RC%d_MIN", "rc_trim": "RC%d_TRIM", "rc_max": "RC%d_MAX", "rc_dz": "RC%d_DZ",
             "rc_reversed": "RC%d_REVERSED", "servo_function": "SERVO%d_FUNCTION", "servo_min": "SERVO%d_MIN",
             "servo_trim": "SERVO%d_TRIM", "servo_max": "SERVO%d_MAX", "servo_reversed": "SERVO%d_REVERSED"}
    out = {k: v % channel for k, v in names.items()}
    if axis == THROTTLE:
        out.update(thr_min_pct="MOT_THR_MIN", thr_max_pct="MOT_THR_MAX", slew_pct_per_s="MOT_SLEWRATE")
    return out


def read_chain(read_param: Callable[[str], Optional[float]], axis: str,
               channel: int) -> Tuple[Optional[AxisChain], List[str]]:
    """(the chain of ``axis`` on ``channel`` from the autopilot's parameters, the names it did not answer)."""
    values: Dict[str, float] = {}
    missing = []
    for fld, name in chain_param_names(axis, channel).items():
        v = read_param(name)
        if v is None or not math.isfinite(v):
            if fld == "slew_pct_per_s":
                continue  # Rover before 4.0 has no MOT_SLEWRATE: no slew limit
            missing.append(name)
        else:
            values[fld] = float(v)
    if missing:
        return None, missing
    default = AxisChain(axis=axis, rc_channel=channel)  # the throttle-only fields of a steering chain
    return AxisChain(
        axis=axis, rc_channel=channel, rc_min=values["rc_min"], rc_trim=values["rc_trim"], rc_max=values["rc_max"],
        rc_dz=values["rc_dz"], rc_reversed=bool(int(round(values["rc_reversed"]))),
        servo_function=int(round(values["servo_function"])), servo_min=values["servo_min"],
        servo_trim=values["servo_trim"], servo_max=values["servo_max"],
        servo_reversed=bool(int(round(values["servo_reversed"]))),
        thr_min_pct=values.get("thr_min_pct", default.thr_min_pct),
        thr_max_pct=values.get("thr_max_pct", default.thr_max_pct),
        slew_pct_per_s=values.get("slew_pct_per_s", default.slew_pct_per_s)), []


def ideal_chain(axis: str, sent: ServoChannel) -> AxisChain:
    """The chain under which the output is exactly what the companion sends: the radio calibration is the
    vehicle config's, no dead zone, no throttle shaping, the output on the same channel number."""
    return AxisChain(axis=axis, rc_channel=sent.channel, rc_min=sent.pwm_min, rc_trim=sent.pwm_trim,
                     rc_max=sent.pwm_max, rc_dz=0.0, rc_reversed=sent.reversed,
                     servo_function=SERVO_FUNCTIONS[axis], servo_reversed=sent.output_reversed)


# --------------------------------------------------------------------------- the mappings

def input_value(pwm: float, c: AxisChain) -> float:
    """ArduPilot's input value in [-1, 1] for RC PWM ``pwm``: the dead zone cut out around trim, the rest of
    each half range rescaled to full; reversed when RCn_REVERSED."""
    hi, lo = c.rc_trim + c.rc_dz, c.rc_trim - c.rc_dz
    if pwm > hi:
        v = (pwm - hi) / max(1.0, c.rc_max - hi)
    elif pwm < lo:
        v = (pwm - lo) / max(1.0, lo - c.rc_min)
    else:
        v = 0.0
    v = max(-1.0, min(1.0, v))
    return -v if c.rc_reversed else v


def shaped_throttle(v: float, c: AxisChain) -> float:
    """MOT_THR_MIN and MOT_THR_MAX applied to a throttle in [-1, 1] (steering passes unchanged)."""
    if c.axis != THROTTLE or v == 0.0:
        return v
    mag = (c.thr_min_pct + abs(v) * (100.0 - c.thr_min_pct)) / 100.0
    mag = min(mag, max(0.0, c.thr_max_pct) / 100.0)
    return math.copysign(mag, v)


def output_pwm(v: float, c: AxisChain) -> int:
    """The servo PWM for autopilot value ``v``: trim plus the value times the half range on its side."""
    if c.servo_reversed:
        v = -v
    if v >= 0.0:
        pwm = c.servo_trim + v * (c.servo_max - c.servo_trim)
    else:
        pwm = c.servo_trim + v * (c.servo_trim - c.servo_min)
    return int(round(pwm))


def expected_output_pwm(value: float, sent: ServoChannel, c: AxisChain) -> Optional[int]:
    """The output PWM ``value`` leads to: the companion's PWM (the vehicle config's calibration), ArduPilot's
    input, the throttle shaping, the servo. None when the output carries something else (SERVOn_FUNCTION)."""
    if c.servo_function != SERVO_FUNCTIONS[c.axis]:
        return None
    return output_pwm(shaped_throttle(input_value(value_to_pwm(value, sent), c), c), c)


def echo_value(pwm: float, servo_min: float, servo_trim: float, servo_max: float, output_reversed: bool) -> float:
    """An output PWM read back as the companion's value: through the servo's end points, mirrored only where
    the vehicle config says the output is (``output_reversed``). NaN for an output that is off (0 us)."""
    if not pwm or not math.isfinite(pwm):
        return math.nan
    span = (servo_max - servo_trim) if pwm >= servo_trim else (servo_trim - servo_min)
    v = 0.0 if span <= 0 else (pwm - servo_trim) / float(span)
    v = max(-1.0, min(1.0, v))
    return -v if output_reversed else v


def chain_echo(value: float, sent: ServoChannel, c: AxisChain) -> float:
    """What the echo of ``value`` will read under chain ``c`` (NaN where the output is not this axis)."""
    pwm = expected_output_pwm(value, sent, c)
    if pwm is None:
        return math.nan
    return echo_value(pwm, c.servo_min, c.servo_trim, c.servo_max, sent.output_reversed)


@dataclass(frozen=True)
class OutputCalibration:
    """How one output is read back (``echo_value``): its channel, its end points and its declared direction."""

    channel: int
    servo_min: float
    servo_trim: float
    servo_max: float
    output_reversed: bool

    def value(self, outputs: Sequence[int]) -> float:
        """The echo of this output in SERVO_OUTPUT_RAW's ``outputs`` (index 0 = output 1); NaN when absent."""
        if not 1 <= self.channel <= len(outputs):
            return math.nan
        return echo_value(outputs[self.channel - 1], self.servo_min, self.servo_trim, self.servo_max,
                          self.output_reversed)


def calibration_param_names(channel: int) -> Tuple[str, ...]:
    """What the link reads to turn output ``channel`` back into a value: its function and end points."""
    return tuple("SERVO%d_%s" % (channel, p) for p in ("FUNCTION", "MIN", "TRIM", "MAX"))


def output_calibration(params: Dict[str, float], axis: str, sent: ServoChannel) -> Optional[OutputCalibration]:
    """The calibration of ``axis``'s output from the autopilot's ``params`` (NAME -> value), or None when one is
    missing or the output on the channel the companion expects carries something else (SERVOn_FUNCTION)."""
    names = calibration_param_names(sent.channel)
    if any(n not in params for n in names):
        return None
    if int(round(params[names[0]])) != SERVO_FUNCTIONS[axis]:
        return None
    return OutputCalibration(sent.channel, params[names[1]], params[names[2]], params[names[3]],
                             sent.output_reversed)


# --------------------------------------------------------------------------- the preflight's judgement

@dataclass(frozen=True)
class Mismatch:
    """A commanded value whose predicted or observed echo differs from it, and the parameters that explain it."""

    axis: str
    sent: float
    echo: float  # NaN: the output does not carry this axis
    params: Tuple[str, ...]  # "RC1_DZ=30", ... ; empty when no parameter explains it

    def describe(self, channel: int) -> str:
        got = "nothing (not this axis's output)" if not math.isfinite(self.echo) else "%+.2f" % self.echo
        why = ", ".join(self.params) if self.params else "no parameter explains it"
        return "%s %+.2f arrives at SERVO%d as %s: %s" % (self.axis, self.sent, channel, got, why)


def pattern_values(axis: str, throttle_cap: float, reverse_allowed: bool) -> Tuple[float, ...]:
    """The values each axis is judged at: small ones (where a dead zone shows most), mid and full range; the
    throttle only up to what the safety layer lets out (``limits.throttle_cap``, forward unless reversing is
    allowed)."""
    if axis == STEERING:
        return (-1.0, -0.3, -0.1, 0.1, 0.3, 1.0)
    cap = max(0.0, min(1.0, throttle_cap))
    fwd = tuple(v for v in (0.1, 0.3, cap) if 0.0 < v <= cap)
    return fwd + (tuple(-v for v in fwd) if reverse_allowed else ())


def _fmt(value: float) -> str:
    return "%d" % value if float(value).is_integer() else "%g" % value


def _explain(c: AxisChain, ideal: AxisChain, sent: ServoChannel, values: Sequence[float],
             bad: Callable[[AxisChain], bool]) -> Tuple[str, ...]:
    """The parameters of ``c`` that differ from ``ideal`` and whose ideal value alone removes (or, failing
    that, reduces) the mismatch, as NAME=VALUE."""
    names = chain_param_names(c.axis, c.rc_channel)
    # The servo's own end points are the servo's business (echo_value reads through them); the slew is
    # judged in time, not per value; MOT_THR_MAX only where the pattern reaches it.
    fields = ["rc_min", "rc_trim", "rc_max", "rc_dz", "rc_reversed", "servo_function", "servo_reversed"]
    if c.axis == THROTTLE:
        fields += ["thr_min_pct", "thr_max_pct"]

    def err(chain: AxisChain) -> float:
        return max(abs(chain_echo(v, sent, chain) - v) if chain.servo_function ==
                   SERVO_FUNCTIONS[chain.axis] else 2.0 for v in values)

    base = err(c)
    fixes, helps = [], []
    for f in fields:
        if getattr(c, f) == getattr(ideal, f) or (f == "thr_max_pct" and c.thr_max_pct >= 100.0):
            continue
        change: Dict[str, Any] = {f: getattr(ideal, f) if f != "thr_max_pct" else 100.0}  # f names a field
        fixed = replace(c, **change)
        shown = "%s=%s" % (names[f], _fmt(float(getattr(c, f))))
        if not bad(fixed):
            fixes.append(shown)
        elif err(fixed) < base - 1e-6:
            helps.append(shown)
    return tuple(fixes or helps)


def chain_mismatches(c: AxisChain, sent: ServoChannel, values: Sequence[float],
                     tolerance: float = ECHO_TOLERANCE) -> List[Mismatch]:
    """Every value of ``values`` whose echo under ``c`` is off by more than ``tolerance``, each with the
    parameters that explain it."""
    ideal = ideal_chain(c.axis, sent)

    def off(chain: AxisChain, v: float) -> bool:
        e = chain_echo(v, sent, chain)
        return not (math.isfinite(e) and abs(e - v) <= tolerance)

    wrong = [v for v in values if off(c, v)]
    if not wrong:
        return []
    params = _explain(c, ideal, sent, wrong, lambda chain: any(off(chain, v) for v in wrong))
    return [Mismatch(c.axis, v, chain_echo(v, sent, c), params) for v in wrong]


def slew_lag_s(c: AxisChain, step: float) -> float:
    """Seconds MOT_SLEWRATE takes to move the throttle output by ``step`` (of [-1, 1]); 0 without a limit."""
    if c.axis != THROTTLE or c.slew_pct_per_s <= 0.0:
        return 0.0
    return abs(step) * 100.0 / c.slew_pct_per_s


# --------------------------------------------------------------------------- the live judge

@dataclass(frozen=True)
class EchoVerdict:
    """A sustained mismatch: which axis, for how long, what was sent and echoed, and what it looks like."""

    axis: str
    channel: int
    sent: float
    echo: float
    duration_s: float
    kind: str  # "reversed", "smaller", "larger", "lags", "does not follow"

    def reason(self) -> str:
        ch = self.channel
        causes = {
            "reversed": "reversed between the companion and the output (SERVO%d_REVERSED against channels.%s."
                        "output_reversed, or RC%d_REVERSED)" % (ch, self.axis, ch),
            "smaller": "smaller than sent (a dead zone RC%d_DZ, %sthe radio calibration)"
                       % (ch, "MOT_THR_MAX, a slew limit MOT_SLEWRATE, " if self.axis == THROTTLE else ""),
            "larger": "larger than sent (%sthe radio calibration)" % ("MOT_THR_MIN, " if self.axis == THROTTLE else ""),
            "lags": "lagging behind what was sent (a slew limit%s)" % (": MOT_SLEWRATE" if self.axis == THROTTLE else ""),
            "does not follow": "not following the companion (another sender overriding RC%d, e.g. a ground station "
                               "or a second companion with the GCS system id, or a mode the companion does not "
                               "drive in)" % ch,
        }
        return ("actuation echo: %s output %+.2f (SERVO%d) for %+.2f sent, %.1f s long: %s; held neutral for the rest "
                "of this run, run drive --check" % (self.axis, self.echo, ch, self.sent, self.duration_s,
                                                     causes[self.kind]))


class EchoJudge:
    """Judges the echo of each axis against the commands sent (see the module docstring).

    ``sent(t_ns, steer, throttle, engaged)`` for every command the companion sent (engaged False: released);
    ``echoed(t_ns, steer, throttle)`` for every new SERVO_OUTPUT_RAW read back as values (``echo_value``;
    NaN = unknown) returns an ``EchoVerdict`` once the echo of one axis disagreed for ``sustain_s``, else None.
    An echo is judged only when the companion was engaged over the whole latency window before it, and not
    when both outputs sit at trim while something else was sent (the autopilot holding: HOLD, a failsafe,
    disarmed; the engagement gate learns it from the next heartbeat). Pure: times are passed in."""

    def __init__(self, steering_channel: int, throttle_channel: int, tolerance: float = ECHO_TOLERANCE,
                 latency_s: float = ECHO_LATENCY_S, ahead_s: float = ECHO_AHEAD_S,
                 sustain_s: float = ECHO_SUSTAIN_S, history_s: float = ECHO_HISTORY_S) -> None:
        self.channels = {STEERING: steering_channel, THROTTLE: throttle_channel}
        self.tolerance = tolerance
        self.latency_ns = int(latency_s * 1e9)
        self.ahead_ns = int(ahead_s * 1e9)
        self.sustain_ns = int(sustain_s * 1e9)
        self.history_ns = int(max(history_s, latency_s) * 1e9)
        self._sent: Deque[Tuple[int, float, float]] = deque()
        self._engaged_since_ns: Optional[int] = None
        self._bad_since_ns: Dict[str, Optional[int]] = {STEERING: None, THROTTLE: None}
        self._bad_kinds: Dict[str, List[str]] = {STEERING: [], THROTTLE: []}
        self.judged = 0  # echo samples judged (for tests and the run summary)

    def sent(self, t_ns: int, steer: float, throttle: float, engaged: bool) -> None:
        if not engaged:
            self._engaged_since_ns = None
            self._sent.clear()
            self._bad_since_ns = {STEERING: None, THROTTLE: None}
            self._bad_kinds = {STEERING: [], THROTTLE: []}
            return
        if self._engaged_since_ns is None:
            self._engaged_since_ns = t_ns
        self._sent.append((t_ns, float(steer), float(throttle)))
        while self._sent and self._sent[0][0] < t_ns - self.history_ns - self.ahead_ns:
            self._sent.popleft()

    def _window(self, lo_ns: int, hi_ns: int, index: int) -> List[float]:
        """The commands of one axis (1 steer, 2 throttle) in effect from ``lo_ns`` to ``hi_ns``: those sent in it
        and the last one before it."""
        before = [s for s in self._sent if s[0] < lo_ns]
        inside = [s[index] for s in self._sent if lo_ns <= s[0] <= hi_ns]
        return ([before[-1][index]] if before else []) + inside

    def echoed(self, t_ns: int, steer: float, throttle: float) -> Optional[EchoVerdict]:
        since = self._engaged_since_ns
        if since is None or t_ns - self.latency_ns < since or not self._sent:
            return None
        tol = self.tolerance
        window = {STEERING: self._window(t_ns - self.latency_ns, t_ns + self.ahead_ns, 1),
                  THROTTLE: self._window(t_ns - self.latency_ns, t_ns + self.ahead_ns, 2)}
        echo = {STEERING: steer, THROTTLE: throttle}
        if all(math.isfinite(e) and abs(e) <= tol for e in echo.values()) and any(
                abs(v) > tol for vs in window.values() for v in vs):
            return None  # held at trim by the autopilot itself
        self.judged += 1
        for axis in (STEERING, THROTTLE):
            e, vs = echo[axis], window[axis]
            if not math.isfinite(e) or not vs:
                continue
            if min(vs) - tol <= e <= max(vs) + tol:
                self._bad_since_ns[axis] = None
                self._bad_kinds[axis] = []
                continue
            self._bad_kinds[axis].append(self._kind(axis, e, vs[-1], t_ns))
            first = self._bad_since_ns[axis]
            if first is None:
                self._bad_since_ns[axis] = t_ns
            elif t_ns - first >= self.sustain_ns:
                kinds = set(self._bad_kinds[axis])
                kind = kinds.pop() if len(kinds) == 1 else "does not follow"
                return EchoVerdict(axis, self.channels[axis], vs[-1], e, (t_ns - first) / 1e9, kind)
        return None

    def _kind(self, axis: str, e: float, v: float, t_ns: int) -> str:
        """What one disagreeing echo ``e`` of the command ``v`` looks like; the verdict needs the same kind on
        every echo of the sustained run, else it is "does not follow"."""
        tol = self.tolerance
        if abs(v) > tol and abs(e + v) <= tol:
            return "reversed"
        if abs(v) > tol and e * v >= 0 and abs(e) < abs(v):
            return "smaller"
        if abs(v) > tol and e * v > 0:
            return "larger"
        older = self._window(t_ns - self.history_ns, t_ns, 1 if axis == STEERING else 2)
        if older and min(older) - tol <= e <= max(older) + tol:
            return "lags"
        return "does not follow"
