"""Issue 27, second fault round, the items that can move a real truck (1-5) and the drive loop's smaller ones,
in lockstep on a fake clock (the drive loop with the fakes of tests/inference, or the real VehicleLink against
the bridge tests' scripted autopilot). The real-time rows of the same faults are in test_fault_matrix.py."""
import dataclasses
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "inference"))
sys.path.insert(1, str(HERE.parent / "firmware_bridge"))
from fakes import FakeCamera, FakeClock, FakeLink  # noqa: E402 - the drive-loop tests' fakes
from fb_peer import ARDUPILOT_CONNECT_PARAMS, Rig  # noqa: E402 - the bridge tests' lockstep rig
from pymavlink.dialects.v20 import ardupilotmega as mav  # noqa: E402

from firmware_bridge import mavlink_helpers as mh  # noqa: E402
from firmware_bridge.errors import UserError  # noqa: E402
from firmware_bridge.param_rules import FAIL, PASS, WARN, check_switch_calibration, param_rules  # noqa: E402
from firmware_bridge.safety import NeutralReason  # noqa: E402
from firmware_bridge.types import Controls, Telemetry  # noqa: E402
from inference.config import PolicyConfig, load_vehicle_config  # noqa: E402
from inference.drive import DriveLoop, FixedCommand  # noqa: E402
from inference.metadata import ModelMetadata  # noqa: E402
from inference.types import Prediction  # noqa: E402

RATE_HZ = 20.0
CPU = PolicyConfig(providers=("CPUExecutionProvider",), warmup_runs=1, intra_op_threads=1)


class ScriptedPolicy:
    """A DrivePolicy whose outputs and cost the test sets: ``cost_s`` of the loop's (fake) clock per call."""

    def __init__(self, clock: FakeClock, cost_s: float = 0.0, steer: float = 0.1, gas: float = 0.4) -> None:
        self.meta = ModelMetadata(architecture="cil", arch_config={}, input_height=88, input_width=200)
        self.clock = clock
        self.cost_s = cost_s
        self.steer, self.gas, self.brake, self.speed = steer, gas, 0.0, 2.0
        self.calls = 0

    def predict(self, image, speed_mps, command) -> Prediction:
        self.calls += 1
        self.clock.advance(self.cost_s)  # the inference takes this long on the loop's clock
        return Prediction(steer=self.steer, gas=self.gas, brake=self.brake, speed_pred_mps=self.speed,
                          branch=0, t_mono_ns=self.clock(), inference_s=self.cost_s)


def make_loop(policy_cost_s=0.0, link_cls=FakeLink, **policy_kw):
    cfg = load_vehicle_config("sim", ["loop.rate_hz=%g" % RATE_HZ, "governor.enabled=false",
                                      "postprocess.anti_stall=false"])
    clock = FakeClock()
    cam = FakeCamera(clock, lambda i: 0.5)
    link = link_cls(clock, cfg.channels)
    pol = ScriptedPolicy(clock, policy_cost_s, **policy_kw)
    loop = DriveLoop(cam, pol, FixedCommand("FOLLOW"), link, clock, cfg, status=lambda line: None)
    return loop, pol, link, clock


def steps(loop, clock, n, dt_s=1.0 / RATE_HZ):
    """``n`` steps started every ``dt_s`` as run() paces them (a step that took longer starts the next at once)."""
    out = []
    for _ in range(n):
        due = getattr(clock, "next_step", clock() + int(dt_s * 1e9))
        clock.advance(max(0, due - clock()) / 1e9)
        clock.next_step = max(due + int(dt_s * 1e9), clock())
        out.append(loop.step())
    return out


# ------------------------------------------------------------------ 1. a slow model drives blind

def test_a_model_slower_than_the_stale_limit_never_sends_an_engaged_command():
    # Today's main: 1.1 s per call stayed engaged on every step (the frame's age was judged before inference).
    loop, pol, link, clock = make_loop(policy_cost_s=1.1)
    results = steps(loop, clock, 10)
    assert pol.calls == 10
    assert not any(r.sent.engaged for r in results) and all(p is None for p in link.pwm)
    # Each command is 1.1 s old when it would leave: stale at the send from the first step; once half the
    # window overran, the sustained overrun is the reason given.
    for r in results[:9]:
        assert r.cause is NeutralReason.STALE_AT_SEND, r.reason
        assert r.reason.startswith("stale at send: frame 1.1") and "too slow for 20 Hz" in r.reason
    assert results[9].cause is NeutralReason.OVERRUN and "step work p50 1100 ms" in results[9].reason


def test_a_model_just_inside_the_limit_drives():
    loop, pol, link, clock = make_loop(policy_cost_s=0.03)  # 30 ms of a 50 ms period
    results = steps(loop, clock, 40)
    assert all(r.sent.engaged for r in results[1:]), [r.reason for r in results if not r.sent.engaged]


def test_a_sustained_overrun_releases_and_says_why_then_recovers():
    # 70 ms per call at 20 Hz: each frame is still fresh at the send (75 ms < 150 ms), but the loop runs at
    # 14 Hz, not 20. Half a window of overruns releases; a nearly clean window drives again.
    loop, pol, link, clock = make_loop(policy_cost_s=0.07)
    results = steps(loop, clock, 30)
    assert all(r.sent.engaged for r in results[:9])
    held = [r for r in results if r.cause is NeutralReason.OVERRUN]
    assert held and all(not r.sent.engaged for r in held)
    first = results.index(held[0])
    assert first == 9  # the 10th overrun of the window
    assert held[0].reason.startswith("loop overrun: 10 of the last 10 steps overran the 50 ms period "
                                     "(step work p50 70 ms)")
    assert "lower loop.rate_hz" in loop.status_line(held[0])  # the status line carries it, without -v
    pol.cost_s = 0.005
    after = steps(loop, clock, 30)
    back = next(i for i, r in enumerate(after) if r.sent.engaged)
    assert 10 <= back <= 20 and all(r.sent.engaged for r in after[back:])


def test_a_loop_starved_outside_its_steps_is_an_overrun_too():
    # Quick steps, but started every 100 ms at a 20 Hz rate (the thread starved between them): 10 Hz is
    # not the rate the model drives at.
    loop, pol, link, clock = make_loop(policy_cost_s=0.005)
    results = steps(loop, clock, 30, dt_s=0.1)
    assert any(r.cause is NeutralReason.OVERRUN for r in results)
    assert not any(r.sent.engaged for r in results[12:])


def test_one_slow_step_costs_nothing():
    loop, pol, link, clock = make_loop(policy_cost_s=0.005)
    steps(loop, clock, 5)
    pol.cost_s = 0.12  # one 120 ms GC pause: its own frame is 125 ms old at the send, still fresh
    r = steps(loop, clock, 1)[0]
    pol.cost_s = 0.005
    rest = steps(loop, clock, 10)
    assert r.sent.engaged and all(x.sent.engaged for x in rest)


# ------------------------------------------------------------------ 2. a config that defeats the switch

@pytest.mark.parametrize("value", [800, 1000, 1199, 1801, 2200])
def test_switch_threshold_outside_every_radios_travel_is_refused_at_load(value):
    # Today's main accepted 800: a switch at 1000 us (off) read as on and the truck drove at +0.50.
    with pytest.raises(UserError, match="channels.autonomy_switch_threshold_pwm"):
        load_vehicle_config("sim", ["channels.autonomy_switch_threshold_pwm=%d" % value])


def test_switch_threshold_against_the_autopilots_calibration():
    cfg = load_vehicle_config("sim", ["channels.autonomy_switch_threshold_pwm=1250"])
    values = dict(ARDUPILOT_CONNECT_PARAMS)  # RC7 1100..1900: 1250 is 150 us above "off", inside 20 % = 160
    row = check_switch_calibration(values.get, cfg)
    assert row.status == FAIL and "must lie in 1260..1740" in row.detail
    cfg = load_vehicle_config("sim")
    assert check_switch_calibration(values.get, cfg).status == PASS
    r = Rig(peer_kw=dict(params=dict(values, RC7_MIN=1000.0, RC7_MAX=1800.0)))
    with pytest.raises(UserError, match="autonomy_switch_threshold_pwm 1700 is not well inside"):
        r.link.connect(timeout_s=3.0)


# ------------------------------------------------------------------ 3. the reverse lockout and `reversed`

def test_drive_check_compares_rcn_reversed_with_the_config():
    cfg = load_vehicle_config("sim", ["channels.throttle.reversed=true"])
    rules = {r.name: r for r in param_rules(cfg)}
    assert not rules["RC3_REVERSED"].ok(0.0) and rules["RC3_REVERSED"].ok(1.0)
    assert "channels.throttle.reversed" in rules["RC3_REVERSED"].expect
    assert rules["RC1_REVERSED"].ok(0.0)
    assert rules["SERVO3_REVERSED"].severity == WARN and not rules["SERVO3_REVERSED"].ok(1.0)


def test_connect_refuses_a_reversed_flag_the_autopilot_does_not_have():
    cfg = load_vehicle_config("sim", ["channels.throttle.reversed=true"])
    r = Rig(channels=cfg.channels)
    with pytest.raises(UserError, match="RC3_REVERSED=0 but channels.throttle.reversed = true"):
        r.link.connect(timeout_s=3.0)


class BackwardsLink(FakeLink):
    """The truck answers forward throttle by rolling backwards (course = heading + 180) once ``reverse``."""

    reverse = False

    def telemetry(self) -> Telemetry:
        t = super().telemetry()
        moving = self.reverse and self.sent and self.sent[-1].engaged and self.sent[-1].throttle > 0
        return dataclasses.replace(t, ground_speed_mps=2.0 if moving else 0.0, heading_deg=10.0,
                                   course_deg=190.0 if moving else 10.0)


def test_moving_backwards_under_forward_throttle_latches_neutral():
    loop, pol, link, clock = make_loop(link_cls=BackwardsLink)
    assert all(r.sent.engaged for r in steps(loop, clock, 5))
    link.reverse = True
    results = steps(loop, clock, 40)
    held = [i for i, r in enumerate(results) if r.cause is NeutralReason.MOVING_BACKWARDS]
    assert held, [r.reason for r in results]
    # 2 m/s x 50 ms = 0.1 m a step: past 0.5 m on the 6th step backwards, and never again engaged
    assert held[0] <= 6 and all(not r.sent.engaged for r in results[held[0]:])
    assert "backwards under forward throttle +0.40" in results[held[0]].reason
    assert "channels.throttle.reversed = false against RC3_REVERSED" in results[held[0]].reason
    link.reverse = False  # standing still again: the latch holds (the direction is wrong, not the moment)
    assert not any(r.sent.engaged for r in steps(loop, clock, 20))


def test_reversing_with_no_forward_throttle_is_not_a_contradiction():
    loop, pol, link, clock = make_loop(link_cls=BackwardsLink, gas=0.0)
    link.reverse = True
    results = steps(loop, clock, 20)
    assert not any(r.cause is NeutralReason.MOVING_BACKWARDS for r in results)


# ------------------------------------------------------------------ 4. absurd finite outputs

@pytest.mark.parametrize("field, value", [("steer", 9.5e29), ("steer", -1.6), ("gas", 1.3), ("brake", -0.3),
                                          ("speed", 1e6), ("speed", -3.0)])
def test_outputs_far_outside_the_declared_range_are_a_fault_not_full_lock(field, value):
    # Today's main clamped 9.5e29 into full right lock at the throttle cap for 116 of 122 steps.
    loop, pol, link, clock = make_loop()
    setattr(pol, field, value)
    results = steps(loop, clock, 10)
    assert not any(r.sent.engaged for r in results) and all(p is None for p in link.pwm)
    assert all(r.cause is NeutralReason.MODEL_OUTPUT for r in results)
    assert results[0].reason.startswith("model output out of range: %s" % ("speed_pred_mps" if field == "speed" else field))


@pytest.mark.parametrize("field, value", [("steer", 1.2), ("gas", 1.2), ("brake", -0.2), ("speed", 12.0)])
def test_overshoot_within_the_margin_is_clamped_as_before(field, value):
    loop, pol, link, clock = make_loop()
    setattr(pol, field, value)
    assert all(r.sent.engaged for r in steps(loop, clock, 5))


# ------------------------------------------------------------------ 5. telemetry from another component

def _foreign(r, msg, compid=2):
    """``msg`` sent with the autopilot's system id from another component (valid CRC)."""
    codec = mh.new_codec(r.ap.t, r.ap.sysid, compid)
    codec.send(msg)


def test_vehicle_state_only_from_the_autopilot_component(caplog):
    r = Rig()
    r.ap.armed = True
    r.connect()
    before = r.link.telemetry()
    for _ in range(20):
        _foreign(r, mav.MAVLink_global_position_int_message(0, 100000000, 100000000, 0, 0, 500, 0, 0, 0))
        r.pump(0.05)
    t = r.link.telemetry()
    assert abs(t.lat_deg - 10.0) > 1 and abs(t.lat_deg - before.lat_deg) < 1e-3
    assert r.link.stats().foreign_component >= 20
    assert "dropping GLOBAL_POSITION_INT from component 2 of the autopilot's system 1" in caplog.text


def test_rc_from_another_component_never_reaches_the_switch():
    r = Rig()
    r.ap.armed = True
    r.ap.rc[6] = 1000  # the real switch is off
    r.connect()
    rc = [1500] * 18
    rc[6] = 1900  # the forger's "on"
    for _ in range(30):
        _foreign(r, mav.MAVLink_rc_channels_message(0, 18, *rc, 200))
        r.pump(0.05)
        sent = r.link.send_controls(Controls(steer=0.0, throttle=0.3, engaged=True))
        assert not sent.engaged
    assert "autonomy switch off" in r.link.engagement()[1]


# ------------------------------------------------------------------ 10. smaller: allowed modes

@pytest.mark.parametrize("modes, want", [("[]", "empty: the companion could never drive"),
                                         ('["BOGUS"]', "'BOGUS' is not a mode in which"),
                                         ('["MANUAL", "HOLD"]', "'HOLD' is not a mode in which")])
def test_allowed_modes_that_cannot_drive_are_refused(modes, want):
    with pytest.raises(UserError, match="link.allowed_modes: " + want):
        load_vehicle_config("sim", ["link.allowed_modes=" + modes])


def test_acro_is_still_allowed():
    assert load_vehicle_config("sim", ['link.allowed_modes=["MANUAL", "acro"]']).link.allowed_modes == ("MANUAL", "acro")



# ------------------------------------------------------------------ 8. a non-UTF-8 .parm given to sitl

def test_non_utf8_parm_is_one_line_naming_the_file_and_line(tmp_path, venv_bin):
    import subprocess

    bad = tmp_path / "mp.parm"
    bad.write_bytes(b"SYSID_MYGCS,255\n# caf\xe9 \xff\nRC_OVERRIDE_TIME,0.5\n")  # cp1252 comment, as Windows saves it
    p = subprocess.run([str(venv_bin / "sitl"), "run", "--params", str(bad), "--link", "udpout:127.0.0.1:9",
                        "--camera-port", "0", "--duration", "1"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert lines == ["sitl: error: %s:2: not a text parameter file (byte 0xe9 is not UTF-8): save it as plain "
                     "text (ASCII/UTF-8) from the ground station" % bad], p.stderr
    from firmware_bridge.parm import load_parm

    with pytest.raises(UserError, match="mp.parm:2: not a text parameter file"):
        load_parm(bad)
