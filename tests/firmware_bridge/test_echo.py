"""The actuation echo (firmware_bridge/echo.py): the parameter chain against what ArduRover 4.7 SITL put on
its outputs, the naming of the parameter behind a mismatch, the live judge, and the link's read-back."""
import math

import pytest
from fb_peer import ARDUPILOT_CONNECT_PARAMS, Rig
from pymavlink.dialects.v20 import ardupilotmega as m

from firmware_bridge.config import ChannelConfig, ServoChannel
from firmware_bridge.echo import (
    STEERING,
    THROTTLE,
    AxisChain,
    EchoJudge,
    OutputCalibration,
    chain_mismatches,
    echo_value,
    expected_output_pwm,
    ideal_chain,
    pattern_values,
    read_chain,
    slew_lag_s,
)
from firmware_bridge.telemetry import TelemetryDecoder

# The harness's firmware (tests/conformance/real_firmware.py): ArduPilot's SITL defaults calibrate RC and
# SERVO 1000..1500..2000, and the companion's PWM here is sent with that calibration too.
SITL = ServoChannel(channel=1, pwm_min=1000, pwm_trim=1500, pwm_max=2000)
SITL_T = ServoChannel(channel=3, pwm_min=1000, pwm_trim=1500, pwm_max=2000)


def sitl_chain(axis, **kw):
    ch = 1 if axis == STEERING else 3
    base = dict(rc_min=1000, rc_trim=1500, rc_max=2000, servo_function=26 if axis == STEERING else 70,
                servo_min=1000, servo_trim=1500, servo_max=2000)
    if axis == THROTTLE:
        base["thr_max_pct"] = 50.0  # rover-companion.parm
    base.update(kw)
    return AxisChain(axis, ch, **base)


# (axis, chain parameters, RC override us sent, SERVO_OUTPUT_RAW us measured on ArduRover 4.7.0-dev SITL with
# an RC_CHANNELS_OVERRIDE from the companion's system id, armed in MANUAL, MOT_SLEWRATE 0; docs/ardupilot.md)
MEASURED = [
    (STEERING, dict(rc_dz=30), 1380, 1405),
    (STEERING, dict(rc_dz=30), 1531, 1501),
    (STEERING, dict(rc_dz=30), 1600, 1574),
    (STEERING, dict(rc_dz=30), 2000, 2000),
    (STEERING, dict(servo_reversed=True), 1380, 1620),
    (STEERING, dict(servo_min=1100, servo_max=1900), 1380, 1404),
    (STEERING, {}, 1700, 1700),
    (THROTTLE, {}, 1900, 1750),  # MOT_THR_MAX 50 clamps
    (THROTTLE, {}, 1600, 1600),
    (THROTTLE, dict(thr_min_pct=10), 1600, 1640),
    (THROTTLE, dict(thr_min_pct=10), 1520, 1568),
    (THROTTLE, dict(thr_min_pct=10), 1505, 1554),
    (THROTTLE, dict(thr_min_pct=10), 1500, 1500),
    (THROTTLE, dict(rc_dz=30), 1620, 1595),
    (THROTTLE, dict(rc_dz=30), 1700, 1680),
]


@pytest.mark.parametrize("axis, params, sent_us, measured_us", MEASURED)
def test_the_chain_predicts_what_the_firmware_put_on_its_outputs(axis, params, sent_us, measured_us):
    cal = SITL if axis == STEERING else SITL_T
    value = (sent_us - 1500) / 500.0
    # ArduPilot truncates where we round: 1 us apart at most
    assert abs(expected_output_pwm(value, cal, sitl_chain(axis, **params)) - measured_us) <= 1


def test_an_ideal_chain_echoes_exactly_what_was_sent():
    for axis, sc in ((STEERING, ServoChannel(channel=1)), (THROTTLE, ServoChannel(channel=3))):
        chain = ideal_chain(axis, sc)
        assert chain_mismatches(chain, sc, [x / 20.0 for x in range(-20, 21)]) == []


SIM = ChannelConfig()
STEER_VALUES = pattern_values(STEERING, 0.5, False)
THROTTLE_VALUES = pattern_values(THROTTLE, 0.5, False)


def shipped(axis, **kw):
    """The chain of the shipped parm file on a Pixhawk calibrated as the sim vehicle config says."""
    sc = SIM.steering if axis == STEERING else SIM.throttle
    base = ideal_chain(axis, sc)
    fields = dict(vars(base))
    fields["thr_max_pct"] = 50.0 if axis == THROTTLE else 100.0
    fields.update(kw)
    return AxisChain(**fields)


@pytest.mark.parametrize("axis, change, named", [
    (STEERING, dict(rc_dz=30), "RC1_DZ=30"),
    (THROTTLE, dict(rc_dz=30), "RC3_DZ=30"),
    (STEERING, dict(servo_reversed=True), "SERVO1_REVERSED=1"),
    (STEERING, dict(rc_reversed=True), "RC1_REVERSED=1"),
    (STEERING, dict(rc_max=2000), "RC1_MAX=2000"),
    (THROTTLE, dict(thr_min_pct=10), "MOT_THR_MIN=10"),
    (THROTTLE, dict(thr_max_pct=30), "MOT_THR_MAX=30"),
    (STEERING, dict(servo_function=0), "SERVO1_FUNCTION=0"),
])
def test_a_mismatch_names_the_parameter_behind_it(axis, change, named):
    sc = SIM.steering if axis == STEERING else SIM.throttle
    values = STEER_VALUES if axis == STEERING else THROTTLE_VALUES
    bad = chain_mismatches(shipped(axis, **change), sc, values)
    assert bad and all(b.params == (named,) for b in bad), bad
    assert chain_mismatches(shipped(axis), sc, values) == []


def test_the_dead_zone_is_the_bug_found_by_hand():
    # Issue 32: with RC1_DZ at ArduPilot's default 30 us a 0.3 steering override came out as 0.24.
    bad = {b.sent: b for b in chain_mismatches(shipped(STEERING, rc_dz=30), SIM.steering, STEER_VALUES)}
    assert bad[0.3].echo == pytest.approx(0.24, abs=0.005)
    assert bad[0.1].echo == pytest.approx(0.03, abs=0.005)
    assert -1.0 not in bad and 1.0 not in bad  # the ends are rescaled back to full range
    assert bad[0.3].describe(1) == "steering +0.30 arrives at SERVO1 as +0.24: RC1_DZ=30"


def test_a_declared_mirrored_output_is_not_a_mismatch():
    sc = ServoChannel(channel=1, output_reversed=True)
    assert chain_mismatches(AxisChain(**dict(vars(ideal_chain(STEERING, sc)))), sc, STEER_VALUES) == []
    # ... and an undeclared one named against the declaration
    bad = chain_mismatches(shipped(STEERING, servo_reversed=False), sc, STEER_VALUES)
    assert bad and bad[0].params == ("SERVO1_REVERSED=0",)


def test_read_chain_names_what_the_autopilot_did_not_answer():
    params = {"RC1_MIN": 1100, "RC1_TRIM": 1500, "RC1_MAX": 1900, "RC1_DZ": 0, "RC1_REVERSED": 0,
              "SERVO1_FUNCTION": 26, "SERVO1_MIN": 1100, "SERVO1_MAX": 1900}
    chain, missing = read_chain(params.get, STEERING, 1)
    assert chain is None and missing == ["SERVO1_TRIM", "SERVO1_REVERSED"]
    params.update(SERVO1_TRIM=1500, SERVO1_REVERSED=1)
    chain, missing = read_chain(params.get, STEERING, 1)
    assert missing == [] and chain.servo_reversed is True and chain.servo_function == 26
    # Rover without MOT_SLEWRATE: no slew limit rather than a failure
    tparams = {k.replace("1", "3"): v for k, v in params.items()}
    tparams.update(SERVO3_FUNCTION=70, MOT_THR_MIN=0, MOT_THR_MAX=50)
    chain, missing = read_chain(tparams.get, THROTTLE, 3)
    assert missing == [] and chain.slew_pct_per_s == 0.0


def test_slew_lag_is_the_time_to_reach_a_step():
    assert slew_lag_s(shipped(THROTTLE, slew_pct_per_s=100.0), 0.5) == pytest.approx(0.5)
    assert slew_lag_s(shipped(THROTTLE), 0.5) == 0.0
    assert slew_lag_s(shipped(STEERING, slew_pct_per_s=100.0), 0.5) == 0.0


def test_echo_value_reads_an_output_back():
    assert echo_value(1620, 1100, 1500, 1900, False) == pytest.approx(0.3)
    assert echo_value(1620, 1100, 1500, 1900, True) == pytest.approx(-0.3)
    assert echo_value(1250, 1000, 1500, 2000, False) == pytest.approx(-0.5)
    assert math.isnan(echo_value(0, 1100, 1500, 1900, False))  # MOT_SAFE_DISARM: output off
    cal = OutputCalibration(3, 1100, 1500, 1900, False)
    assert cal.value((1500, 0, 1700)) == pytest.approx(0.5) and math.isnan(cal.value((1500,)))


# --------------------------------------------------------------------------- the live judge

DT_NS = 50_000_000  # 20 Hz drive loop
ECHO_EVERY = 2  # 10 Hz SERVO_OUTPUT_RAW


def run_judge(echo_of, steps=40, steer=0.3, throttle=0.2, judge=None):
    """Feed the judge 20 Hz commands and a 10 Hz echo ``echo_of(step, steer, throttle)``; (verdict, at step)."""
    judge = judge or EchoJudge(1, 3)
    for i in range(steps):
        t = 1_000_000_000 + i * DT_NS
        judge.sent(t, steer, throttle, True)
        if i % ECHO_EVERY == 1:
            verdict = judge.echoed(t, *echo_of(i, steer, throttle))
            if verdict is not None:
                return verdict, i
    return None, None


def test_an_echo_that_agrees_is_never_a_mismatch():
    assert run_judge(lambda i, s, t: (s + 0.01, t - 0.02)) == (None, None)


def test_a_reversed_steering_is_sustained_after_half_a_second_and_named():
    verdict, at = run_judge(lambda i, s, t: (-s, t))
    assert verdict is not None and verdict.kind == "reversed" and verdict.axis == STEERING
    # judged from 0.3 s (the latency window) on, sustained 0.5 s later: not before step 16
    assert 16 <= at <= 18, at
    assert verdict.duration_s >= 0.5
    assert "steering output -0.30 (SERVO1) for +0.30 sent" in verdict.reason()
    assert "SERVO1_REVERSED against channels.steering.output_reversed" in verdict.reason()


def test_a_dead_zone_reads_as_smaller_than_sent():
    verdict, _ = run_judge(lambda i, s, t: (0.24, t))
    assert verdict.kind == "smaller" and "RC1_DZ" in verdict.reason()


def test_one_stray_sample_is_not_sustained():
    assert run_judge(lambda i, s, t: (-s, t) if i in (9, 11, 13) else (s, t)) == (None, None)


def test_outputs_held_at_trim_are_the_autopilot_holding_not_a_mismatch():
    # HOLD or a failsafe: both outputs at trim until the next heartbeat tells the engagement gate
    assert run_judge(lambda i, s, t: (0.0, 0.0)) == (None, None)


def test_nothing_is_judged_before_the_companion_was_engaged_for_the_latency_window():
    judge = EchoJudge(1, 3)
    t0 = 1_000_000_000
    judge.sent(t0, 0.3, 0.2, True)
    assert judge.echoed(t0 + DT_NS, -0.3, 0.2) is None and judge.judged == 0
    judge.sent(t0 + 2 * DT_NS, 0.0, 0.0, False)  # released: the radio's sticks echo now
    judge.sent(t0 + 3 * DT_NS, 0.3, 0.2, True)
    assert judge.echoed(t0 + 4 * DT_NS, -0.9, 0.0) is None and judge.judged == 0


def test_a_slewed_throttle_catching_up_is_not_a_mismatch_but_a_slow_one_lags():
    def ramp(rate_per_s):
        state = {"out": 0.0}

        def echo(i, s, t):
            state["out"] = min(t, state["out"] + rate_per_s * ECHO_EVERY * DT_NS / 1e9)
            return s, state["out"]
        return echo

    assert run_judge(ramp(1.0), throttle=0.45) == (None, None)  # 100 %/s: 0.45 s, inside the window
    verdict, _ = run_judge(ramp(0.2), steps=60, throttle=0.45)  # 20 %/s: 2.25 s behind
    assert verdict is not None and verdict.axis == THROTTLE and verdict.kind == "smaller"


def test_another_sender_does_not_follow():
    verdict, _ = run_judge(lambda i, s, t: (0.8 if i % 4 == 1 else -0.6, t), steer=0.1)
    assert verdict is not None and verdict.kind == "does not follow"
    assert "another sender overriding RC1" in verdict.reason()


# --------------------------------------------------------------------------- decoding and the link

def servo_msg(*outs, port=0):
    pwm = list(outs) + [0] * (16 - len(outs))
    return m.MAVLink_servo_output_raw_message(123, port, *pwm)


def test_the_decoder_keeps_the_outputs_with_their_time_and_reads_the_echo_back():
    dec = TelemetryDecoder()
    dec.on_servo_output_raw(servo_msg(1620, 1500, 1700), 5)
    t = dec.snapshot(10, True, "ArduPilot", "GROUND_ROVER", 1)
    assert t.servo_outputs_pwm[:3] == (1620, 1500, 1700) and t.servo_t_ns == 5
    assert math.isnan(t.steer_echo)  # no calibration read yet: unknown, never a guess
    dec.echo_calibration = (OutputCalibration(1, 1100, 1500, 1900, False), OutputCalibration(3, 1100, 1500, 1900, False))
    dec.on_servo_output_raw(servo_msg(1620, 1500, 1700), 7)
    dec.on_servo_output_raw(servo_msg(1000, 1000, 1000, port=1), 8)  # outputs 9-16 numbered from 1: not ours
    t = dec.snapshot(10, True, "ArduPilot", "GROUND_ROVER", 1)
    assert t.servo_t_ns == 7 and t.steer_echo == pytest.approx(0.3) and t.throttle_echo == pytest.approx(0.5)


def test_the_link_asks_for_servo_output_raw_and_reads_the_outputs_calibration_without_waiting():
    params = dict(ARDUPILOT_CONNECT_PARAMS, SERVO1_FUNCTION=26, SERVO1_MIN=1000, SERVO1_TRIM=1500,
                  SERVO1_MAX=2000, SERVO3_FUNCTION=70, SERVO3_MIN=1100, SERVO3_TRIM=1500, SERVO3_MAX=1900)
    rig = Rig(peer_kw=dict(params=params)).connect()
    assert m.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW in rig.ap.intervals
    rig.ap.send(servo_msg(1750, 1500, 1600))
    rig.pump(0.05)
    t = rig.link.telemetry()
    assert t.steer_echo == pytest.approx(0.5) and t.throttle_echo == pytest.approx(0.25)


def test_without_the_calibration_the_echo_stays_unknown_and_connect_does_not_wait_for_it():
    rig = Rig()  # the fake answers only what connect itself reads
    t0 = rig.clock()
    rig.connect()
    assert (rig.clock() - t0) / 1e9 < 1.5  # connect's own reads; the echo's are asked for, not waited on
    rig.pump(4.0)  # the echo's reads are retried every second, three times, then given up
    asked = [msg.param_id for msg in rig.ap.messages("PARAM_REQUEST_READ") if msg.param_id == "SERVO1_MIN"]
    assert len(asked) == 3
    rig.ap.send(servo_msg(1750, 1500, 1600))
    rig.pump(0.05)
    assert math.isnan(rig.link.telemetry().steer_echo) and rig.link.telemetry().servo_outputs_pwm[0] == 1750


def test_the_echo_test_override_goes_out_only_while_disarmed():
    rig = Rig().connect()
    rig.ap.clear()
    assert rig.link.send_echo_test(0.3)
    rig.pump(0.05)
    ov = rig.ap.messages("RC_CHANNELS_OVERRIDE")[-1]
    assert (ov.chan1_raw, ov.chan3_raw) == (1620, 1500)
    rig.ap.armed = True
    rig.pump(1.1)  # the next heartbeat says armed
    rig.ap.clear()
    assert not rig.link.send_echo_test(0.3) and not rig.link.send_echo_test(float("nan"))
    rig.pump(0.05)
    assert not rig.ap.messages("RC_CHANNELS_OVERRIDE")
