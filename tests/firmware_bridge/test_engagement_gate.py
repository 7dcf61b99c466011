"""Layer 3, the engagement gate, as a pure function: each condition swept across its boundary; the typed
safety inputs and reasons of layer 2; the telemetry decoder's typed state."""
import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as m

from firmware_bridge.config import LimitsConfig
from firmware_bridge.safety import (
    NeutralReason,
    SafetyInputs,
    apply_safety,
    engagement_gate,
    frame_stale,
    judge,
    neutral_cause,
    neutral_reason,
    reason_text,
    safe_controls,
)
from firmware_bridge.telemetry import TelemetryDecoder
from firmware_bridge.types import NEUTRAL, Controls

S = 1_000_000_000
NOW = 100 * S


def gate(**kw):
    args = dict(connected=True, link_alive=True, armed=True, mode="MANUAL", allowed_modes=("manual", "acro"),
                rc_t_ns=NOW - S // 10, now_ns=NOW, rc_timeout_s=1.0, switch_channel=7, switch=(True, "engaged"))
    args.update(kw)
    return engagement_gate(**args)


def test_all_conditions_met_engages():
    assert gate() == (True, "engaged")


@pytest.mark.parametrize("kw, reason", [
    ({"connected": False}, "not connected"),
    ({"connected": False, "link_alive": False, "armed": False}, "not connected"),
    ({"link_alive": False}, "link lost"),
    ({"link_alive": False, "armed": False}, "link lost"),
    ({"armed": False}, "not armed"),
    ({"armed": False, "mode": "HOLD"}, "not armed"),
    ({"mode": "HOLD"}, "mode HOLD, not MANUAL/ACRO"),
    ({"mode": ""}, "mode unknown, not MANUAL/ACRO"),
    ({"rc_t_ns": 0}, "no RC input on autonomy switch ch7"),
    ({"switch": (False, "autonomy switch off (ch7 1100 us)")}, "autonomy switch off (ch7 1100 us)"),
])
def test_each_condition_refuses_with_its_reason_in_order(kw, reason):
    assert gate(**kw) == (False, reason)


@pytest.mark.parametrize("mode", ["manual", "Manual", "MANUAL", "acro"])
def test_mode_is_case_insensitive(mode):
    assert gate(mode=mode)[0]


@pytest.mark.parametrize("age_ns, allowed", [(0, True), (S // 2, True), (S - 1, True), (S, True), (S + 1, False),
                                             (10 * S, False)])
def test_rc_age_boundary(age_ns, allowed):
    ok, why = gate(rc_t_ns=NOW - age_ns)
    assert ok is allowed
    if not allowed:
        assert why == "no RC input on autonomy switch ch7"


LIM = LimitsConfig(stale_frame_periods=3.0, telemetry_timeout_s=0.5)
P = 1 / 30.0


def inputs(**kw):
    args = dict(frame_age_s=0.01, telemetry_age_s=0.05, link_alive=True, limits=LIM, dt_s=P, loop_period_s=P)
    args.update(kw)
    return SafetyInputs(**args)


@pytest.mark.parametrize("req, kw, reason", [
    (Controls(engaged=False), {}, NeutralReason.NOT_ENGAGED),
    (Controls(engaged=True), {"link_alive": False}, NeutralReason.LINK_LOST),
    (Controls(steer=math.nan, engaged=True), {}, NeutralReason.NON_FINITE),
    (Controls(engaged=True), {"dt_s": -1.0}, NeutralReason.INVALID_TIMING),
    (Controls(engaged=True), {"frame_age_s": 3.001 * P}, NeutralReason.STALE_FRAME),
    (Controls(engaged=True), {"telemetry_age_s": 0.5001}, NeutralReason.STALE_TELEMETRY),
    (Controls(engaged=True), {}, None),
])
def test_neutral_cause_is_an_enum_and_the_keyword_forms_agree(req, kw, reason):
    inp = inputs(**kw)
    assert neutral_cause(req, inp) is reason
    kwargs = dict(frame_age_s=inp.frame_age_s, telemetry_age_s=inp.telemetry_age_s, link_alive=inp.link_alive,
                  limits=LIM, dt_s=inp.dt_s, loop_period_s=inp.loop_period_s)
    assert neutral_reason(req, **kwargs) == reason_text(reason, inp)
    prev = Controls(engaged=True)
    assert apply_safety(req, prev, **kwargs) == safe_controls(req, prev, inp)
    assert (safe_controls(req, prev, inp) == NEUTRAL) is (reason is not None)


def test_reason_text_carries_the_age():
    inp = inputs(frame_age_s=0.25)
    assert reason_text(NeutralReason.STALE_FRAME, inp) == "stale frame (0.250 s)"
    assert reason_text(None, inp) == ""


@pytest.mark.parametrize("mult, stale", [(-0.001, True), (0.0, False), (3.0, False), (3.001, True)])
def test_frame_stale_boundary(mult, stale):
    assert frame_stale(mult * P, LIM, P) is stale


@pytest.mark.parametrize("age_s", [-1e-9, -1e-6, -0.005, -10.0])
def test_a_frame_from_the_future_is_stale_with_no_skew_tolerated(age_s):
    # Every camera source stamps on the loop's clock, so a negative age is a clock disagreement, never
    # rounding: even 1 ns ahead is held neutral, and the text says which way the clocks disagree.
    assert frame_stale(age_s, LIM, P)
    inp = inputs(frame_age_s=age_s)
    assert judge(Controls(throttle=0.2, engaged=True), Controls(engaged=True), inp) == (NEUTRAL,
                                                                                       NeutralReason.STALE_FRAME)
    assert reason_text(NeutralReason.STALE_FRAME, inp).startswith("stale frame: from the future (-")


def test_decoder_state_is_typed_a_misspelt_name_raises():
    dec = TelemetryDecoder()
    with pytest.raises(AttributeError):
        dec.armd = True  # noqa: B010 - the point: no silent new key
    with pytest.raises(AttributeError):
        dec.lat_degs  # noqa: B018


def test_decoder_drops_implausible_values_and_names_them():
    dropped = []
    dec = TelemetryDecoder(lambda what, now: dropped.append(what))
    good = m.MAVLink_global_position_int_message(0, int(-35.3 * 1e7), int(149.1 * 1e7), 584000, 0, 100, 0, 0, 9000)
    dec.on_global_position_int(good, 5)
    bad = m.MAVLink_global_position_int_message(0, int(214 * 1e7), int(149.1 * 1e7), 0, 0, 46300, 0, 0, 0)
    dec.on_global_position_int(bad, 6)
    assert dropped == ["position", "ground speed"]
    snap = dec.snapshot(7, True, "ArduPilot", "GROUND_ROVER", 1)
    assert snap.lat_deg == pytest.approx(-35.3) and snap.position_t_ns == 5 and snap.velocity_t_ns == 5
    assert snap.ground_speed_mps == pytest.approx(1.0) and snap.course_deg == pytest.approx(0.0)
