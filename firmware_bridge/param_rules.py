"""ArduPilot parameter rules: what the bridge needs the autopilot's parameters to be for a vehicle config
(deploy/ardupilot/rover-companion.parm sets them), and the check of the values read back.

Beside the .parm parser (parm.py) because both are the bridge's knowledge of ArduPilot; pure (the
parameter reader is injected), so ``drive --check`` (deploy/preflight.py) and the conformance tests
against the real firmware share them.
"""
import math
from dataclasses import dataclass, field
from typing import Callable, Iterable, List, Optional, Protocol, Tuple

from firmware_bridge.config import ChannelConfig, LimitsConfig, LinkConfig, switch_threshold_problem
from firmware_bridge.echo import (
    ECHO_TOLERANCE,
    STEERING,
    THROTTLE,
    Mismatch,
    chain_mismatches,
    pattern_values,
    read_chain,
    slew_lag_s,
)
from firmware_bridge.mavlink_helpers import ROVER_MODES

PASS, WARN, FAIL, SKIP = "PASS", "WARN", "FAIL", "SKIP"


@dataclass(frozen=True)
class CheckResult:
    name: str
    status: str  # PASS, WARN, FAIL or SKIP
    detail: str = ""

    @property
    def failed(self) -> bool:
        return self.status == FAIL


class BridgeConfig(Protocol):
    """The parts of a vehicle config the rules read (``inference.config.VehicleConfig`` has them), read-only
    (a frozen dataclass satisfies it)."""

    @property
    def link(self) -> LinkConfig: ...

    @property
    def channels(self) -> ChannelConfig: ...

    @property
    def limits(self) -> LimitsConfig: ...


@dataclass(frozen=True)
class ParamRule:
    """One autopilot parameter the stack relies on."""

    name: str
    ok: Callable[[float], bool] = field(repr=False)
    expect: str  # what is required, for the table: "= 255", "in (0, 1]"
    fix: str  # what to do when it is not
    alternatives: Tuple[str, ...] = ()  # other names of the same parameter (renames across versions)
    severity: str = FAIL  # WARN for "works, but not as intended"


# The longest RC_OVERRIDE_TIME accepted: a hung companion must hand the truck back within a second
# (3 m at the 3 m/s speed limit); rover-companion.parm sets 0.5 s.
MAX_OVERRIDE_TIME_S = 1.0
# RC calibration ends may differ from the vehicle config by this much: the jitter of a radio
# calibration's recorded extremes; more and "full lock" commanded is not full lock.
PWM_TOLERANCE_US = 10
SERVO_FUNCTION_STEERING = 26  # ArduPilot SERVOn_FUNCTION GroundSteering
SERVO_FUNCTION_THROTTLE = 70  # ArduPilot SERVOn_FUNCTION Throttle
RC_OPTIONS_IGNORE_OVERRIDES = 1 << 1  # RC_OPTIONS bit 1 "Ignore MAVLink Overrides"


def _eq(v: float) -> Callable[[float], bool]:
    return lambda x: abs(x - v) < 1e-3


def serial_baud_param(baud: int) -> int:
    """ArduPilot's SERIALn_BAUD encoding: baud / 1000 truncated (57600 -> 57, 921600 -> 921)."""
    return int(baud // 1000)


def is_telem2_uart(connection: str) -> bool:
    """The companion is on the Pixhawk's TELEM2 only over the TX2's UART (ttyTHS*), not over USB or IP."""
    return connection.startswith("/dev/ttyTHS") or connection.startswith("/dev/ttyS")


def param_rules(cfg: BridgeConfig) -> List[ParamRule]:
    """What the bridge needs from ArduPilot for this vehicle config (rover-companion.parm sets it)."""
    ch = cfg.channels
    steer, thr = ch.steering, ch.throttle
    rules = []  # type: List[ParamRule]
    if is_telem2_uart(cfg.link.connection):
        rules += [
            ParamRule("SERIAL2_PROTOCOL", _eq(2), "= 2 (MAVLink 2)", "set SERIAL2_PROTOCOL=2 and reboot"),
            ParamRule("SERIAL2_BAUD", _eq(serial_baud_param(cfg.link.baud)),
                      f"= {serial_baud_param(cfg.link.baud)} (link.baud {cfg.link.baud})",
                      "set SERIAL2_BAUD to match link.baud and reboot"),
        ]
    rules += [
        ParamRule("SYSID_MYGCS", _eq(cfg.link.source_system), f"= {cfg.link.source_system} (link.source_system)",
                  "ArduPilot ignores overrides from other ids: set SYSID_MYGCS (MAV_GCS_SYSID on 4.7+)",
                  alternatives=("MAV_GCS_SYSID",)),
        ParamRule("RC_OVERRIDE_TIME", lambda v: 0.0 < v <= MAX_OVERRIDE_TIME_S,
                  f"in (0, {MAX_OVERRIDE_TIME_S:.1f}] s", "set RC_OVERRIDE_TIME=0.5 so a hung companion stops the truck"),
        ParamRule("RC_OPTIONS", lambda v: not (int(v) & RC_OPTIONS_IGNORE_OVERRIDES), "bit 1 (ignore overrides) clear",
                  "clear RC_OPTIONS bit 1 or ArduPilot ignores the companion"),
        ParamRule("FS_GCS_ENABLE", lambda v: v >= 1, ">= 1", "set FS_GCS_ENABLE=1: a dead companion must trigger HOLD"),
        ParamRule("FS_ACTION", lambda v: v >= 1, "!= 0 (2 = Hold)", "set FS_ACTION=2 so failsafes stop the truck"),
        ParamRule("FS_THR_ENABLE", lambda v: v >= 1, ">= 1", "set FS_THR_ENABLE=1 so losing the radio stops the truck"),
        ParamRule("MODE_CH", _eq(ch.mode_channel), f"= {ch.mode_channel} (channels.mode_channel)",
                  "set MODE_CH or channels.mode_channel so they agree"),
        ParamRule(f"RC{ch.autonomy_switch_channel}_OPTION", _eq(0), "= 0 (autonomy switch has no autopilot function)",
                  f"set RC{ch.autonomy_switch_channel}_OPTION=0: the autonomy switch is read by the companion only"),
        ParamRule("RCMAP_ROLL", _eq(steer.channel), f"= {steer.channel} (channels.steering.channel)",
                  f"the companion overrides RC{steer.channel}: map steering input to it"),
        ParamRule("RCMAP_THROTTLE", _eq(thr.channel), f"= {thr.channel} (channels.throttle.channel)",
                  f"the companion overrides RC{thr.channel}: map throttle input to it"),
        ParamRule(f"SERVO{steer.channel}_FUNCTION", _eq(SERVO_FUNCTION_STEERING), "= 26 (GroundSteering)",
                  f"steering servo on output {steer.channel}: set SERVO{steer.channel}_FUNCTION=26"),
        ParamRule(f"SERVO{thr.channel}_FUNCTION", _eq(SERVO_FUNCTION_THROTTLE), "= 70 (Throttle)",
                  f"ESC on output {thr.channel}: set SERVO{thr.channel}_FUNCTION=70"),
    ]
    for what, sc in (("steering", steer), ("throttle", thr)):
        flag = int(sc.reversed)
        # The companion's override is RC input: ArduPilot applies RCn_REVERSED to it, so the config's flag
        # must be the autopilot's (issue 27: a mismatch sent +0.5 throttle as reverse).
        rules.append(ParamRule(
            f"RC{sc.channel}_REVERSED", _eq(flag), f"= {flag} (channels.{what}.reversed = {str(sc.reversed).lower()})",
            f"set channels.{what}.reversed to match RC{sc.channel}_REVERSED (the radio calibration)"))
        # The output's reversal is between the autopilot and the servo/ESC: right for some wiring, which the
        # config then declares (output_reversed), and forward on the radio must be checked to be forward on the
        # truck (drive latches neutral otherwise). The actuation echo row fails on an undeclared one.
        out = int(sc.output_reversed)
        rules.append(ParamRule(
            f"SERVO{sc.channel}_REVERSED", _eq(out),
            f"= {out} (channels.{what}.output_reversed = {str(sc.output_reversed).lower()})",
            f"SERVO{sc.channel}_REVERSED reverses the {what} output: check on the stand that forward/right on the "
            f"radio is forward/right on the truck and set channels.{what}.output_reversed to match", severity=WARN))
        for end, pwm in (("MIN", sc.pwm_min), ("TRIM", sc.pwm_trim), ("MAX", sc.pwm_max)):
            rules.append(ParamRule(
                f"RC{sc.channel}_{end}", (lambda want: lambda v: abs(v - want) <= PWM_TOLERANCE_US)(pwm),
                f"= {pwm} +-{PWM_TOLERANCE_US} us (channels.{what}.pwm_{end.lower()})",
                f"copy the radio calibration into channels.{what} (docs/hardware.md Calibration)"))
    cap_pct = cfg.limits.throttle_cap * 100.0
    rules += [
        ParamRule("MOT_THR_MAX", lambda v: v + 1e-6 >= cap_pct, f">= {cap_pct:.0f} % (limits.throttle_cap)",
                  "the autopilot cuts the companion's throttle below its cap: raise MOT_THR_MAX or lower the cap",
                  severity=WARN),
        ParamRule("CRUISE_SPEED", lambda v: v <= cfg.limits.speed_limit_mps + 1e-6,
                  f"<= {cfg.limits.speed_limit_mps:.1f} m/s (limits.speed_limit_mps)",
                  "AUTO/RTL would drive faster than the companion may: lower CRUISE_SPEED", severity=WARN),
    ]
    return rules


def check_params(read_param: Callable[[str], Optional[float]], rules: Iterable[ParamRule], *,
                 max_misses: int = 3) -> List[CheckResult]:
    """Read each rule's parameter (``read_param(name)`` -> value or None) and judge it; one row per rule."""
    results = []
    misses = 0
    for rule in rules:
        row = "param " + rule.name
        if misses >= max_misses:
            results.append(CheckResult(row, FAIL, f"not read: {misses} reads in a row went unanswered"))
            continue
        value, used = None, rule.name
        for name in (rule.name,) + rule.alternatives:
            value, used = read_param(name), name
            if value is not None:
                break
        if value is None:
            misses += 1
            names = "/".join((rule.name,) + rule.alternatives)
            results.append(CheckResult(row, FAIL, f"no answer for {names}: load deploy/ardupilot/rover-companion.parm"))
            continue
        misses = 0
        shown = f"{value:g}" + ("" if used == rule.name else f" (as {used})")
        if rule.ok(value):
            results.append(CheckResult(row, PASS, f"{shown}, want {rule.expect}"))
        else:
            results.append(CheckResult(row, rule.severity, f"{shown}, want {rule.expect}: {rule.fix}"))
    return results


# ArduPilot Rover's mode switch positions (MODE_CH PWM bands, Rover Parameters.cpp MODE1..MODE6).
MODE_SWITCH_POSITIONS = 6
ROVER_HOLD = 4


def check_mode_switch(read_param: Callable[[str], Optional[float]], cfg: BridgeConfig) -> CheckResult:
    """The mode switch must be able to select a mode the companion may drive in (else it never can)
    and HOLD (else the human cannot stop the truck from the switch: a WARN, the sticks still can)."""
    modes = []
    for i in range(1, MODE_SWITCH_POSITIONS + 1):
        value = read_param(f"MODE{i}")
        if value is None:
            return CheckResult("mode switch", FAIL, f"no answer for MODE{i}: load deploy/ardupilot/rover-companion.parm")
        modes.append(int(round(value)))
    names = [ROVER_MODES.get(m, str(m)) for m in modes]
    shown = "positions 1-6: " + ", ".join(names)
    allowed = set(cfg.link.allowed_modes)
    if not allowed.intersection(names):
        return CheckResult("mode switch", FAIL, f"{shown}: none is {'/'.join(sorted(allowed))} "
                           "(link.allowed_modes), so the companion can never drive: set MODE1 to it")
    if ROVER_HOLD not in modes:
        return CheckResult("mode switch", WARN, f"{shown}: no HOLD position to stop the truck from the switch")
    return CheckResult("mode switch", PASS, shown)


def check_switch_calibration(read_param: Callable[[str], Optional[float]], cfg: BridgeConfig) -> CheckResult:
    """The autonomy switch threshold against the switch's calibrated travel (RCn_MIN/RCn_MAX): the same
    rule ``VehicleLink.connect`` applies (firmware_bridge.config.switch_threshold_problem)."""
    ch = cfg.channels
    sw = ch.autonomy_switch_channel
    lo, hi = read_param(f"RC{sw}_MIN"), read_param(f"RC{sw}_MAX")
    name = "switch threshold"
    if lo is None or hi is None:
        return CheckResult(name, FAIL, f"no answer for RC{sw}_MIN/RC{sw}_MAX: calibrate the radio in the ground station")
    problem = switch_threshold_problem(ch.autonomy_switch_threshold_pwm, lo, hi, sw)
    if problem is not None:
        return CheckResult(name, FAIL, problem)
    return CheckResult(name, PASS, f"{ch.autonomy_switch_threshold_pwm} us inside RC{sw} {lo:g}..{hi:g} us")


# What to do about each parameter the actuation echo names (by its name without the channel number).
_ECHO_FIX = {
    "DZ": "set {name}=0 (rover-companion.parm): the companion's commands are proportional",
    "REVERSED": "",  # RCn_ and SERVOn_ differ: see _echo_fix
    "MIN": "copy the radio calibration into channels.{what} (docs/hardware.md Calibration)",
    "TRIM": "copy the radio calibration into channels.{what} (docs/hardware.md Calibration)",
    "MAX": "copy the radio calibration into channels.{what} (docs/hardware.md Calibration)",
    "FUNCTION": "set {name}={function}",
    "MOT_THR_MIN": "set MOT_THR_MIN=0: it lifts every small throttle the companion sends",
    "MOT_THR_MAX": "raise MOT_THR_MAX to at least limits.throttle_cap x 100",
}


def _echo_fix(param: str, what: str, function: int, declared_reversed: bool) -> str:
    name = param.split("=", 1)[0]
    if name.startswith("SERVO") and name.endswith("_REVERSED"):
        flag = str(not declared_reversed).lower()
        mount = "straight" if declared_reversed else "mirrored"
        return (f"set {name}={int(declared_reversed)}, or, if this output is mounted {mount} and right/forward on "
                f"the radio is right/forward on the stand, channels.{what}.output_reversed = {flag}")
    if name.startswith("RC") and name.endswith("_REVERSED"):
        return f"set channels.{what}.reversed to match {name} (the radio calibration)"
    key = name if name.startswith("MOT_") else name.rsplit("_", 1)[-1]
    return _ECHO_FIX[key].format(name=name, what=what, function=function)


def check_actuation_echo(read_param: Callable[[str], Optional[float]], cfg: BridgeConfig,
                         max_lag_s: float) -> CheckResult:
    """The actuation echo predicted from the autopilot's parameters (firmware_bridge/echo.py): for a pattern of
    steering and throttle values the companion may send, does the output read back as what was sent? FAIL
    naming each parameter that makes a difference, by how much, and the fix. ``max_lag_s``: the longest the
    throttle output may take to reach a step of the pattern (MOT_SLEWRATE); the drive loop's stale-frame limit
    (a command the autopilot still ramps towards after that is one the loop would no longer send)."""
    name = "actuation echo"
    ch = cfg.channels
    problems: List[str] = []
    shown: List[str] = []
    for axis, sc in ((STEERING, ch.steering), (THROTTLE, ch.throttle)):
        chain, missing = read_chain(read_param, axis, sc.channel)
        if chain is None:
            return CheckResult(name, FAIL, "no answer for %s (every ArduPilot Rover has them): check that the "
                               "link carries parameters" % ", ".join(missing))
        values = pattern_values(axis, cfg.limits.throttle_cap, cfg.limits.reverse_allowed)
        bad: List[Mismatch] = chain_mismatches(chain, sc, values)
        if bad:
            def off(m: Mismatch) -> Tuple[float, float]:  # the worst first; of two alike, the positive one
                return (round(abs(m.echo - m.sent), 3) if math.isfinite(m.echo) else 2.0, m.sent)

            worst = max(bad, key=off)
            widest = max(bad, key=lambda m: (abs(m.sent), m.sent))
            also = "" if widest is worst or not math.isfinite(widest.echo) else \
                f"{widest.sent:+.2f} as {widest.echo:+.2f}; "
            fixes = "; ".join(_echo_fix(p, axis, 26 if axis == STEERING else 70, sc.output_reversed)
                              for p in worst.params) or \
                "check the output with a servo tester"
            head, _, why = worst.describe(sc.channel).partition(": ")
            problems.append(f"{head}: {why} ({also}{len(bad)} of {len(values)} test values off by more than "
                            f"{ECHO_TOLERANCE:g}): {fixes}")
        lag = slew_lag_s(chain, max(abs(v) for v in values)) if axis == THROTTLE else 0.0
        if lag > max_lag_s:
            need = max(abs(v) for v in values) * 100.0 / max_lag_s
            problems.append(f"throttle step 0 to {max(abs(v) for v in values):.2f} takes {lag:.2f} s at "
                            f"MOT_SLEWRATE={chain.slew_pct_per_s:g} %/s, longer than the loop's "
                            f"{max_lag_s:.2f} s stale limit (letting go of the gas would reach the ESC that late): "
                            "set MOT_SLEWRATE=0 "
                            f"(rover-companion.parm) or at least {need:.0f}")
        shown.append(f"{axis} RC{sc.channel}->SERVO{sc.channel} at {', '.join('%+.1f' % v for v in values)}")
    if problems:
        return CheckResult(name, FAIL, "; ".join(problems))
    return CheckResult(name, PASS, "; ".join(shown) + f" arrive as sent (within {ECHO_TOLERANCE:g})")
