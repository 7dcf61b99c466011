"""Post-processing, table-driven from the thesis rules (5.4, 5.8) and the CIL reference agent."""
import dataclasses
import math

import pytest

from firmware_bridge.config import LimitsConfig
from inference.config import GovernorConfig, PostprocessConfig
from inference.postprocess import PostProcessor
from inference.types import Prediction

PP = PostprocessConfig()  # brake 0.1, stall < 0.3 m/s vs > 0.8 m/s predicted, stall gas 0.3, lockout 0.2 m/s
LIM = LimitsConfig()  # speed limit 3 m/s, no reverse

# (why, steer, gas, brake, speed_pred, measured speed, pp overrides, limit overrides) -> (steer, throttle, rules fired)
CASES = [
    ("plain gas", 0.2, 0.5, 0.0, 2.0, 1.5, {}, {}, 0.2, 0.5, ()),
    ("brake below threshold is noise", 0.0, 0.0, 0.09, 2.0, 1.5, {}, {}, 0.0, 0.0, ("brake_threshold",)),
    ("brake at threshold is kept", 0.0, 0.0, 0.1, 0.0, 1.5, {}, {}, 0.0, -0.1, ()),
    ("threshold off", 0.0, 0.0, 0.09, 0.0, 1.5, {"brake_threshold": 0.0}, {}, 0.0, -0.09, ()),
    ("gas beats brake", 0.0, 0.6, 0.4, 2.0, 1.5, {}, {}, 0.0, 0.6, ("gas_beats_brake",)),
    ("brake beats gas", 0.0, 0.3, 0.5, 0.0, 1.5, {}, {}, 0.0, -0.2, ()),
    ("conflict rule off", 0.0, 0.6, 0.4, 2.0, 1.5, {"gas_beats_brake": False}, {}, 0.0, 0.2, ()),
    ("no gas above the limit", 0.1, 0.7, 0.0, 4.0, 3.2, {}, {}, 0.1, 0.0, ("speed_limit",)),
    ("at the limit gas is allowed", 0.1, 0.7, 0.0, 4.0, 3.0, {}, {}, 0.1, 0.7, ()),
    ("limit follows config", 0.1, 0.7, 0.0, 4.0, 2.5, {}, {"speed_limit_mps": 2.0}, 0.1, 0.0, ("speed_limit",)),
    ("limit off", 0.1, 0.7, 0.0, 4.0, 3.2, {"limit_speed": False}, {}, 0.1, 0.7, ()),
    ("anti-stall pushes", 0.0, 0.05, 0.0, 1.0, 0.1, {}, {}, 0.0, 0.35, ("anti_stall",)),
    ("anti-stall drops brake", 0.0, 0.0, 0.5, 1.0, 0.1, {}, {}, 0.0, 0.3, ("anti_stall",)),
    ("no push when the scene says stop", 0.0, 0.0, 0.5, 0.5, 0.1, {}, {}, 0.0, 0.0, ("reverse_lockout",)),
    ("no push when already moving", 0.0, 0.05, 0.0, 1.0, 0.5, {}, {}, 0.0, 0.05, ()),
    ("anti-stall off", 0.0, 0.05, 0.0, 1.0, 0.1, {"anti_stall": False}, {}, 0.0, 0.05, ()),
    ("brake while moving is ESC brake", 0.0, 0.0, 0.8, 0.0, 1.0, {}, {}, 0.0, -0.8, ()),
    ("no reverse from standstill", 0.0, 0.0, 0.8, 0.0, 0.1, {}, {}, 0.0, 0.0, ("reverse_lockout",)),
    ("reverse allowed", 0.0, 0.0, 0.8, 0.0, 0.1, {}, {"reverse_allowed": True}, 0.0, -0.8, ()),
    ("clamped to range", 1.7, 1.4, -0.2, 2.0, 1.0, {}, {}, 1.0, 1.0, ()),
    ("negative steer kept", -0.9, 0.2, 0.0, 2.0, 1.0, {}, {}, -0.9, 0.2, ()),
    # speed tracking: 0.125 x 2.0 + 0.5 x (2.0 - 1.0) = 0.75
    ("speed track lifts gas to the expert's law", 0.0, 0.1, 0.0, 2.0, 1.0, {"governor": True}, {}, 0.0, 0.75,
     ("speed_track",)),
    ("speed track holds the predicted speed", 0.0, 0.2, 0.0, 2.0, 2.0, {"governor": True}, {}, 0.0, 0.25,
     ("speed_track",)),
    ("speed track never lowers gas", 0.0, 0.5, 0.0, 1.0, 2.0, {"governor": True}, {}, 0.0, 0.5, ()),
    ("speed track yields to a brake", 0.0, 0.0, 0.5, 2.0, 1.0, {"governor": True}, {}, 0.0, -0.5, ()),
    ("speed track yields to a slow-down", 0.0, 0.1, 0.0, 2.0, 1.9, {"governor": True}, {}, 0.0, 0.1, ()),
    ("speed track lifts near-holding gas", 0.0, 0.2, 0.0, 2.0, 1.9, {"governor": True}, {}, 0.0, 0.3,
     ("speed_track",)),
    ("speed track starts from standstill", 0.0, 0.0, 0.0, 2.0, 0.0, {"governor": True, "anti_stall": False}, {},
     0.0, 1.0, ("speed_track",)),
    ("speed track off by default", 0.0, 0.1, 0.0, 2.0, 1.0, {}, {}, 0.0, 0.1, ()),
    ("speed limit still wins", 0.0, 0.35, 0.0, 4.0, 3.2, {"governor": True}, {}, 0.0, 0.0,
     ("speed_track", "speed_limit")),
]


@pytest.mark.parametrize("why,steer,gas,brake,pred_v,v,ppo,limo,out_steer,out_throttle,fired", CASES,
                         ids=[c[0] for c in CASES])
def test_rules(why, steer, gas, brake, pred_v, v, ppo, limo, out_steer, out_throttle, fired):
    ppo = dict(ppo)
    gov = GovernorConfig(enabled=ppo.pop("governor", False))
    p = PostProcessor(dataclasses.replace(PP, **ppo), dataclasses.replace(LIM, **limo), gov)
    c = p.apply(Prediction(steer=steer, gas=gas, brake=brake, speed_pred_mps=pred_v, t_mono_ns=7), v)
    assert c.steer == pytest.approx(out_steer)
    assert c.throttle == pytest.approx(out_throttle)
    assert c.engaged and c.t_mono_ns == 7
    assert p.fired == fired


def test_nonfinite_prediction_stays_nonfinite_for_the_safety_layer():
    p = PostProcessor(dataclasses.replace(PP, steer_lowpass_alpha=0.5), LIM)
    for bad in (Prediction(steer=float("nan")), Prediction(gas=float("inf")), Prediction(brake=float("nan"))):
        c = p.apply(bad, 1.0)
        assert math.isnan(c.steer) and math.isnan(c.throttle) and p.fired == ("nonfinite",)
    # The filter was not poisoned: the next good value starts it fresh.
    assert p.apply(Prediction(steer=0.4), 1.0).steer == pytest.approx(0.4)


def test_unknown_speed_is_treated_as_standing():
    p = PostProcessor(PP, LIM)
    c = p.apply(Prediction(gas=0.0, brake=0.8, speed_pred_mps=0.0), float("nan"))
    assert c.throttle == 0.0 and "speed_unknown" in p.fired and "reverse_lockout" in p.fired


def test_steer_lowpass():
    p = PostProcessor(dataclasses.replace(PP, steer_lowpass_alpha=0.25), LIM)
    outs = [p.apply(Prediction(steer=s, gas=0.2), 1.0).steer for s in (0.0, 1.0, 1.0, 1.0)]
    assert outs == pytest.approx([0.0, 0.25, 0.4375, 0.578125])
    p.reset()
    assert p.apply(Prediction(steer=-0.5), 1.0).steer == pytest.approx(-0.5)
    unfiltered = PostProcessor(PP, LIM)
    assert [unfiltered.apply(Prediction(steer=s), 1.0).steer for s in (0.0, 1.0)] == [0.0, 1.0]


def _speed_rule(v, *, pred, **governor):
    """Throttle and fired rules of one step with the governor on (no anti-stall) and ``governor``'s settings."""
    p = PostProcessor(dataclasses.replace(PP, anti_stall=False), LIM, GovernorConfig(enabled=True, **governor))
    return p.apply(pred, v).throttle, p.fired


@pytest.mark.parametrize("branch,v,gas,throttle,fired", [
    # LEFT at 2 m/s, turn speed 1.2: the law 0.125 x 1.2 + 0.5 x (1.2 - 2.0) = -0.25, a brake
    (1, 2.0, 0.25, -0.25, ("turn_speed",)),
    # RIGHT just above the turn speed: the law's smaller gas, 0.15 + 0.5 x (1.2 - 1.4) = 0.05
    (2, 1.4, 0.25, 0.05, ("turn_speed",)),
    (0, 2.0, 0.25, 0.25, ()),  # FOLLOW: untouched
    (3, 2.0, 0.25, 0.25, ()),  # STRAIGHT through the junction: untouched
    # below the turn speed: the floor, aimed at the turn speed (0.15 + 0.5 x 0.2), not at the speed head's 2.0
    (1, 1.0, 0.14, 0.25, ("speed_track",)),
])
def test_turn_speed_aims_the_speed_law_at_the_turn_speed(branch, v, gas, throttle, fired):
    out, rules = _speed_rule(v, pred=Prediction(gas=gas, speed_pred_mps=2.0, branch=branch), turn_mps=1.2)
    assert out == pytest.approx(throttle)
    assert rules == fired


def test_turn_speed_is_off_without_the_governor_or_at_zero():
    for gov in (GovernorConfig(turn_mps=1.2), GovernorConfig(enabled=True, turn_mps=0.0)):
        p = PostProcessor(PP, LIM, gov)
        assert p.apply(Prediction(gas=0.25, speed_pred_mps=2.0, branch=1), 2.0).throttle == pytest.approx(0.25)
        assert "turn_speed" not in p.fired


@pytest.mark.parametrize("branch,v,pred_v,gas,brake,throttle,fired", [
    # a car ahead: 1.9 m/s measured, the speed head says 1.0: the law brakes, 0.125 + 0.5 x (1.0 - 1.9) = -0.325
    (0, 1.9, 1.0, 0.2, 0.0, -0.325, ("slow_down",)),
    # in any branch, STRAIGHT and RIGHT too
    (3, 1.9, 1.0, 0.2, 0.0, -0.325, ("slow_down",)),
    (2, 1.9, 1.0, 0.2, 0.0, -0.325, ("slow_down",)),
    # a small slow-down: the law's gas, 0.2 + 0.5 x (1.6 - 2.0) = 0.0, replaces the model's 0.25
    (0, 2.0, 1.6, 0.25, 0.0, 0.0, ("slow_down",)),
    # within the margin (0.3): untouched
    (0, 1.9, 1.7, 0.2, 0.0, 0.2, ()),
    # the model brakes harder than the law: its brake stays
    (0, 1.9, 1.0, 0.0, 0.6, -0.6, ()),
])
def test_slow_down_lets_the_speed_head_brake(branch, v, pred_v, gas, brake, throttle, fired):
    out, rules = _speed_rule(v, pred=Prediction(gas=gas, brake=brake, speed_pred_mps=pred_v, branch=branch),
                             slow_margin_mps=0.3)
    assert out == pytest.approx(throttle)
    assert rules == fired


def test_slow_down_is_off_without_the_governor_or_at_zero_margin():
    for gov in (GovernorConfig(slow_margin_mps=0.3), GovernorConfig(enabled=True, slow_margin_mps=0.0)):
        p = PostProcessor(PP, LIM, gov)
        assert p.apply(Prediction(gas=0.2, speed_pred_mps=1.0, branch=0), 1.9).throttle == pytest.approx(0.2)
        assert "slow_down" not in p.fired
