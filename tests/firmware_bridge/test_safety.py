"""The safety layer: each limit swept across its boundary, and random/invalid inputs spammed."""
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_bridge.config import LimitsConfig
from firmware_bridge.safety import (
    NeutralReason,
    SafetyInputs,
    apply_safety,
    judge,
    neutral_cause,
    neutral_reason,
    safe_controls,
)
from firmware_bridge.types import NEUTRAL, Controls

LIM = LimitsConfig(throttle_cap=0.5, steer_rate_per_s=4.0, reverse_allowed=False,
                   stale_frame_periods=3.0, telemetry_timeout_s=0.5)
PERIOD = 1 / 30.0


def run(req, prev=None, **kw):
    args = dict(frame_age_s=0.01, telemetry_age_s=0.05, link_alive=True, limits=LIM, dt_s=PERIOD,
                loop_period_s=PERIOD)
    args.update(kw)
    return apply_safety(req, prev if prev is not None else Controls(engaged=True), **args)


def test_passes_a_valid_request_through():
    out = run(Controls(steer=0.1, throttle=0.3, engaged=True, t_mono_ns=7))
    assert out == Controls(steer=0.1, throttle=0.3, engaged=True, t_mono_ns=7)


@pytest.mark.parametrize("cap", [0.0, 0.2, 0.5, 1.0])
@pytest.mark.parametrize("delta", [-1e-6, 0.0, 1e-6, 0.3])
def test_throttle_cap_boundary(cap, delta):
    lim = LimitsConfig(throttle_cap=cap, reverse_allowed=True)
    want = cap + delta
    out = run(Controls(throttle=want, engaged=True), limits=lim)
    assert out.throttle == pytest.approx(min(max(want, -cap), cap))
    out = run(Controls(throttle=-want, engaged=True), limits=lim)
    assert out.throttle == pytest.approx(min(max(-want, -cap), cap))


@pytest.mark.parametrize("thr, want", [(-1.0, 0.0), (-1e-9, 0.0), (0.0, 0.0), (1e-9, 1e-9)])
def test_reverse_lockout(thr, want):
    assert run(Controls(throttle=thr, engaged=True)).throttle == want


@pytest.mark.parametrize("step_frac", [0.5, 0.999, 1.0, 1.001, 2.0, 50.0])
@pytest.mark.parametrize("sign", [1, -1])
def test_steer_rate_boundary(step_frac, sign):
    max_step = LIM.steer_rate_per_s * PERIOD
    prev = Controls(steer=0.2, engaged=True)
    target = max(-1.0, min(1.0, 0.2 + sign * step_frac * max_step))
    out = run(Controls(steer=target, engaged=True), prev)
    assert abs(out.steer - 0.2) <= max_step + 1e-12
    if step_frac <= 1.0:
        assert out.steer == pytest.approx(target)
    else:
        assert out.steer == pytest.approx(0.2 + sign * max_step)


def test_steer_rate_starts_from_zero_after_disengaged_step():
    out = run(Controls(steer=1.0, engaged=True), Controls(steer=0.9, engaged=False))
    assert out.steer == pytest.approx(LIM.steer_rate_per_s * PERIOD)


@pytest.mark.parametrize("mult, neutral", [(0.5, False), (2.999, False), (3.0, False), (3.001, True), (100, True)])
def test_stale_frame_boundary(mult, neutral):
    out = run(Controls(steer=0.0, throttle=0.2, engaged=True), frame_age_s=mult * PERIOD)
    assert (out == NEUTRAL) is neutral


@pytest.mark.parametrize("age, neutral", [(0.0, False), (0.4999, False), (0.5, False), (0.5001, True), (math.inf, True)])
def test_stale_telemetry_boundary(age, neutral):
    out = run(Controls(throttle=0.2, engaged=True), telemetry_age_s=age)
    assert (out == NEUTRAL) is neutral


@pytest.mark.parametrize(
    "req, kw, reason",
    [
        (Controls(throttle=0.2, engaged=False), {}, NeutralReason.NOT_ENGAGED),
        (Controls(throttle=0.2, engaged=True), {"link_alive": False}, NeutralReason.LINK_LOST),
        (Controls(steer=math.nan, engaged=True), {}, NeutralReason.NON_FINITE),
        (Controls(throttle=math.inf, engaged=True), {}, NeutralReason.NON_FINITE),
        (Controls(throttle=0.1, engaged=True), {"dt_s": math.nan}, NeutralReason.INVALID_TIMING),
        (Controls(throttle=0.1, engaged=True), {"dt_s": -0.1}, NeutralReason.INVALID_TIMING),
        (Controls(throttle=0.1, engaged=True), {"loop_period_s": 0.0}, NeutralReason.INVALID_TIMING),
        (Controls(throttle=0.1, engaged=True), {"frame_age_s": -1.0}, NeutralReason.STALE_FRAME),
        (Controls(throttle=0.1, engaged=True), {"telemetry_age_s": 0.6}, NeutralReason.STALE_TELEMETRY),
    ],
)
def test_neutral_on_invalid(req, kw, reason):
    assert run(req, **kw) == NEUTRAL
    args = dict(frame_age_s=0.01, telemetry_age_s=0.05, link_alive=True, limits=LIM, dt_s=PERIOD,
                loop_period_s=PERIOD)
    args.update(kw)
    inputs = SafetyInputs(**args)
    assert neutral_cause(req, inputs) is reason
    assert judge(req, Controls(engaged=True), inputs) == (NEUTRAL, reason)  # one evaluation, the same verdict
    assert neutral_reason(req, **args).startswith(reason.value)  # the text is derived from the enum


def test_judge_is_safe_controls_and_neutral_cause():
    inputs = SafetyInputs(0.01, 0.05, True, LIM, PERIOD, PERIOD)
    req, prev = Controls(steer=0.8, throttle=0.9, engaged=True), Controls(steer=0.0, engaged=True)
    assert judge(req, prev, inputs) == (safe_controls(req, prev, inputs), None)
    assert neutral_cause(req, inputs) is None


anyfloat = st.floats(allow_nan=True, allow_infinity=True)


@settings(max_examples=400, deadline=None)
@given(
    steer=anyfloat, throttle=anyfloat, engaged=st.booleans(),
    prev_steer=st.floats(-1, 1), prev_engaged=st.booleans(),
    frame_age=anyfloat, tel_age=anyfloat, link=st.booleans(), dt=anyfloat,
    cap=st.floats(0, 1), rate=st.floats(0.1, 100), reverse=st.booleans(),
)
def test_spam_output_always_safe(steer, throttle, engaged, prev_steer, prev_engaged, frame_age, tel_age,
                                 link, dt, cap, rate, reverse):
    lim = LimitsConfig(throttle_cap=cap, steer_rate_per_s=rate, reverse_allowed=reverse)
    prev = Controls(steer=prev_steer, engaged=prev_engaged)
    out = apply_safety(Controls(steer=steer, throttle=throttle, engaged=engaged), prev,
                       frame_age_s=frame_age, telemetry_age_s=tel_age, link_alive=link, limits=lim,
                       dt_s=dt, loop_period_s=PERIOD)
    assert math.isfinite(out.steer) and math.isfinite(out.throttle)
    assert -1.0 <= out.steer <= 1.0
    assert -cap <= out.throttle <= cap
    if not reverse:
        assert out.throttle >= 0.0
    invalid = (
        not engaged or not link
        or not all(math.isfinite(x) for x in (steer, throttle, frame_age, tel_age, dt))
        or dt < 0 or frame_age < 0 or tel_age < 0
        or frame_age > lim.stale_frame_periods * PERIOD or tel_age > lim.telemetry_timeout_s
    )
    if invalid:
        assert out == NEUTRAL
    else:
        assert out.engaged
        start = prev_steer if prev_engaged else 0.0
        assert abs(out.steer - start) <= rate * dt + 1e-9
