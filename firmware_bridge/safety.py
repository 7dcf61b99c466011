"""The safety layers owned by the bridge, as pure functions (no I/O, no clock, no state).

Layer 2, the actuator limits (``safe_controls``): called once per drive-loop step (camera rate, 20-30 Hz).
Whatever comes in, what goes out is finite, inside the configured limits, and neutral (``NEUTRAL``: engaged
False, so the link releases the channels to the human's radio) whenever an input is invalid or stale or the
link is down. Why it went neutral is a ``NeutralReason``; ``reason_text`` words it for logs and the GCS.
The limits themselves and the origin of their numbers live in ``LimitsConfig``.

Layer 3, the engagement gate (``engagement_gate``): whether the link may send controls at all (connected,
link alive, armed, an allowed mode, RC input fresh and the autonomy switch on). ``VehicleLink`` feeds it
its newest state on every ``send_controls``.
"""
import enum
import math
from typing import NamedTuple, Optional, Sequence, Tuple

from firmware_bridge.config import LimitsConfig
from firmware_bridge.types import NEUTRAL, Controls


class NeutralReason(enum.Enum):
    """Why layer 2 returned neutral. The value is the text for humans (``reason_text`` adds the age)."""

    NOT_ENGAGED = "not engaged"
    LINK_LOST = "link lost"
    NON_FINITE = "non-finite controls"
    INVALID_TIMING = "invalid timing"
    STALE_FRAME = "stale frame"
    STALE_TELEMETRY = "stale telemetry"
    # Judged at the send, after inference: what leaves must be as fresh as what the loop started from.
    STALE_AT_SEND = "stale at send"
    OVERRUN = "loop overrun"
    MODEL_OUTPUT = "model output out of range"
    MOVING_BACKWARDS = "moving backwards under forward throttle"
    # The servo outputs do not follow what was sent (firmware_bridge/echo.py, inference/monitors.py).
    ACTUATION_ECHO = "actuation echo mismatch"


class SafetyInputs(NamedTuple):
    """What layer 2 judges a request against, besides the request itself and the previous output.
    Immutable (a NamedTuple: built every step, several times cheaper than a frozen dataclass).

    Ages in seconds (``math.inf`` = never received); ``dt_s`` = time since the previous step;
    ``loop_period_s`` = the drive loop's nominal period (the stale-frame limit is a number of them).
    """

    frame_age_s: float
    telemetry_age_s: float
    link_alive: bool
    limits: LimitsConfig
    dt_s: float
    loop_period_s: float


def _finite(*xs: float) -> bool:
    try:
        return all(math.isfinite(x) for x in xs)
    except TypeError:
        return False


def frame_stale(frame_age_s: float, limits: LimitsConfig, loop_period_s: float) -> bool:
    """The one stale-frame rule: older than ``stale_frame_periods`` loop periods, or from the future.

    Every camera source stamps a frame on the drive loop's own clock when it publishes it, before the loop
    can read it (inference/camera.py, sitl/mjpeg.py; a source's own clock goes to ``Frame.t_source_ns``,
    never into the age), so in normal operation the age is >= 0 exactly: no skew is tolerated. A negative
    age means the frame and the loop disagree on the clock (a source stamping on another one); its age,
    and so its freshness, is unknown, so it is held neutral like a stale one.
    """
    return frame_age_s < 0 or frame_age_s > limits.stale_frame_periods * loop_period_s


def stale_at_send(frame_age_s: float, telemetry_age_s: float, limits: LimitsConfig, loop_period_s: float) -> bool:
    """The freshness rule judged when the command leaves (issue 27): the frame it was computed from and the
    telemetry it used, aged by everything the step did since (inference above all), must still pass the
    rules the step started with. A model slower than the loop's stale limit never drives, however fresh
    its frame was when inference began."""
    if not _finite(frame_age_s, telemetry_age_s):
        return True
    return frame_stale(frame_age_s, limits, loop_period_s) or not 0.0 <= telemetry_age_s <= limits.telemetry_timeout_s


# Model outputs may leave their declared range by this fraction of its span before they count as a fault
# (a regression head trained on [-1, 1] labels overshoots by a few hundredths; 9.5e29 is not an overshoot).
OUTPUT_RANGE_MARGIN = 0.25


def out_of_range(value: float, lo: float, hi: float, margin: float = OUTPUT_RANGE_MARGIN) -> bool:
    """``value`` is non-finite, or outside [lo, hi] by more than ``margin`` x (hi - lo)."""
    if not _finite(value):
        return True
    slack = margin * (hi - lo)
    return value < lo - slack or value > hi + slack


# Course over ground this far from the heading means the truck moves backwards (a forward course is
# within a few degrees of it; GPS course noise at walking pace stays well inside 60 degrees).
BACKWARDS_ANGLE_DEG = 120.0
# Below this ground speed the GPS course is noise (u-blox M8/M9 course accuracy degrades under ~0.5 m/s).
BACKWARDS_MIN_SPEED_MPS = 0.5
# Forward throttle under which rolling backwards is not a contradiction (a slope, the ESC's deadband).
BACKWARDS_MIN_THROTTLE = 0.1


def moving_backwards(throttle_sent: float, ground_speed_mps: float, course_deg: float, heading_deg: float) -> bool:
    """The truck moves backwards while the companion sends forward throttle: the throttle's direction is
    wrong somewhere between the config and the ESC (channels.throttle.reversed against RCn_REVERSED,
    SERVOn_REVERSED, the ESC's own setting). Unknown course or heading is never a contradiction."""
    if not _finite(throttle_sent, ground_speed_mps, course_deg, heading_deg):
        return False
    if throttle_sent < BACKWARDS_MIN_THROTTLE or ground_speed_mps < BACKWARDS_MIN_SPEED_MPS:
        return False
    diff = abs((course_deg - heading_deg + 180.0) % 360.0 - 180.0)
    return diff > BACKWARDS_ANGLE_DEG


def _cause(requested: Controls, frame_age_s: float, telemetry_age_s: float, link_alive: bool, limits: LimitsConfig,
           dt_s: float, loop_period_s: float) -> Optional[NeutralReason]:
    # Positional (SafetyInputs' field order): this runs every step, and building no object keeps it cheap.
    if not requested.engaged:
        return NeutralReason.NOT_ENGAGED
    if not link_alive:
        return NeutralReason.LINK_LOST
    if not _finite(requested.steer, requested.throttle):
        return NeutralReason.NON_FINITE
    if not _finite(frame_age_s, telemetry_age_s, dt_s, loop_period_s) or dt_s < 0 or loop_period_s <= 0:
        return NeutralReason.INVALID_TIMING
    if frame_stale(frame_age_s, limits, loop_period_s):
        return NeutralReason.STALE_FRAME
    if telemetry_age_s < 0 or telemetry_age_s > limits.telemetry_timeout_s:
        return NeutralReason.STALE_TELEMETRY
    return None


def _limited(requested: Controls, previous: Controls, limits: LimitsConfig, dt_s: float) -> Controls:
    steer = max(-1.0, min(1.0, float(requested.steer)))
    prev_steer = float(previous.steer) if previous.engaged and _finite(previous.steer) else 0.0
    prev_steer = max(-1.0, min(1.0, prev_steer))
    max_step = limits.steer_rate_per_s * dt_s
    steer = max(prev_steer - max_step, min(prev_steer + max_step, steer))

    cap = max(0.0, min(1.0, limits.throttle_cap))
    low = -cap if limits.reverse_allowed else 0.0
    throttle = max(low, min(cap, float(requested.throttle)))
    return Controls(steer=steer, throttle=throttle, engaged=True, t_mono_ns=requested.t_mono_ns)


def neutral_cause(requested: Controls, inputs: SafetyInputs) -> Optional[NeutralReason]:
    """Why :func:`safe_controls` returns neutral for ``requested``, or None when it does not."""
    return _cause(requested, *inputs)


def reason_text(reason: Optional[NeutralReason], inputs: SafetyInputs) -> str:
    """``reason`` for humans ("" for None); the stale ones carry the age that made them stale."""
    if reason is None:
        return ""
    if reason is NeutralReason.STALE_FRAME:
        if inputs.frame_age_s < 0:  # not old, but on another clock than the loop's (frame_stale)
            return f"{reason.value}: from the future ({inputs.frame_age_s:.3f} s, camera clock ahead of the loop's)"
        return f"{reason.value} ({inputs.frame_age_s:.3f} s)"
    if reason is NeutralReason.STALE_TELEMETRY:
        return f"{reason.value} ({inputs.telemetry_age_s:.3f} s)"
    return reason.value


def judge(requested: Controls, previous: Controls, inputs: SafetyInputs) -> Tuple[Controls, Optional[NeutralReason]]:
    """:func:`safe_controls` and :func:`neutral_cause` from one evaluation of the rules: (applied controls,
    why they are neutral or None). The drive loop calls this once per step."""
    cause = _cause(requested, *inputs)
    if cause is not None:
        return NEUTRAL, cause
    return _limited(requested, previous, inputs.limits, inputs.dt_s), None


def safe_controls(requested: Controls, previous: Controls, inputs: SafetyInputs) -> Controls:
    """Applied controls for this step.

    ``previous`` is what this function returned last step (the steer rate limit starts from it; from 0
    when the previous step was not engaged). Limits, in order: clamp to [-1, 1]; steer may move at most
    ``steer_rate_per_s * dt_s``; throttle magnitude at most ``throttle_cap``; no negative throttle unless
    ``reverse_allowed`` (the ESC would reverse from standstill, which the camera cannot see).
    """
    if _cause(requested, *inputs) is not None:
        return NEUTRAL
    return _limited(requested, previous, inputs.limits, inputs.dt_s)


# The keyword forms (the benchmarks and older callers); the same rules as the SafetyInputs forms.

def apply_safety(requested: Controls, previous: Controls, *, frame_age_s: float, telemetry_age_s: float,
                 link_alive: bool, limits: LimitsConfig, dt_s: float, loop_period_s: float) -> Controls:
    """:func:`safe_controls` with the inputs as keyword arguments."""
    if _cause(requested, frame_age_s, telemetry_age_s, link_alive, limits, dt_s, loop_period_s) is not None:
        return NEUTRAL
    return _limited(requested, previous, limits, dt_s)


def neutral_reason(requested: Controls, *, frame_age_s: float, telemetry_age_s: float, link_alive: bool,
                   limits: LimitsConfig, dt_s: float, loop_period_s: float) -> str:
    """Why :func:`apply_safety` would return neutral, as text ("" when it would not). For logs and the GCS."""
    inputs = SafetyInputs(frame_age_s, telemetry_age_s, link_alive, limits, dt_s, loop_period_s)
    return reason_text(_cause(requested, *inputs), inputs)


def engagement_gate(*, connected: bool, link_alive: bool, armed: bool, mode: str, allowed_modes: Sequence[str],
                    rc_t_ns: int, now_ns: int, rc_timeout_s: float, switch_channel: int,
                    switch: Tuple[bool, str]) -> Tuple[bool, str]:
    """(allowed, reason): controls may go out only when connected, the link alive, armed, in one of
    ``allowed_modes`` (any case), with RC input younger than ``rc_timeout_s`` (``rc_t_ns`` 0 = never) and
    the autonomy switch on. ``switch`` is ``SwitchFilter.state()``: range, off-at-once and on-only-when-held
    are firmware_bridge/rc.py's."""
    if not connected:
        return False, "not connected"
    if not link_alive:
        return False, "link lost"
    if not armed:
        return False, "not armed"
    allowed = tuple(m.upper() for m in allowed_modes)
    if mode.upper() not in allowed:
        return False, f"mode {mode or 'unknown'}, not {'/'.join(allowed)}"
    # RC input older than the timeout is as good as none (receiver or stream lost).
    if not (rc_t_ns and (now_ns - rc_t_ns) <= rc_timeout_s * 1e9):
        return False, f"no RC input on autonomy switch ch{switch_channel}"
    return switch
