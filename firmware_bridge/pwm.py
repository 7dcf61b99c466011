"""Normalised actuator values <-> servo PWM, per the vehicle's calibration.

Piecewise linear around trim so that 0 is always exactly trim even when the calibration is
asymmetric (ESCs usually are: the Maxx's neutral is rarely mid-way between its end points).

The limit this module owns is the servo's calibrated end points: whatever value comes in (the drive
stack's controls, already inside [-1, 1] from the safety layer, or the simulated autopilot's own
navigation output), the PWM stays between ``pwm_min`` and ``pwm_max``. That is why ``value_to_pwm``
clamps its input; the control range itself is clamped once, in ``firmware_bridge.safety``.
"""
import math

from firmware_bridge.config import ServoChannel


def _clamp_unit(value: float) -> float:
    if not math.isfinite(value):
        return 0.0
    return max(-1.0, min(1.0, float(value)))


def value_to_pwm(value: float, ch: ServoChannel) -> int:
    """``value`` in [-1, 1] (clamped; NaN -> 0) to PWM: 0 -> trim, +1 -> max, -1 -> min (swapped when reversed).

    Whatever the calibration, the sign survives: a value >= 0 never lands on the -1 side of trim (below
    trim, above it when reversed), so the reverse lockout upstream holds at the PWM the autopilot gets.
    A half range that is inverted (an end point on the wrong side of trim) maps to trim. The config
    loader refuses such calibrations (``config.channel_problem``); this is the last line behind it.
    """
    v = _clamp_unit(value)
    if ch.reversed:
        v = -v
    if v >= 0.0:
        pwm = ch.pwm_trim + v * max(0, ch.pwm_max - ch.pwm_trim)
    else:
        pwm = ch.pwm_trim + v * max(0, ch.pwm_trim - ch.pwm_min)
    return int(round(pwm))


def pwm_to_value(pwm: int, ch: ServoChannel) -> float:
    """Inverse of :func:`value_to_pwm`, clamped to [-1, 1]; a degenerate half-range maps to 0."""
    if pwm >= ch.pwm_trim:
        span = ch.pwm_max - ch.pwm_trim
    else:
        span = ch.pwm_trim - ch.pwm_min
    v = 0.0 if span <= 0 else (pwm - ch.pwm_trim) / float(span)
    if ch.reversed:
        v = -v
    return max(-1.0, min(1.0, v))
