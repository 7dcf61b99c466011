"""Watchdogs of the drive loop that judge a run of steps, not one step: each is fed once per step and says
why the step must be neutral ("" when it need not). Run at the drive loop's rate; no I/O, no clock of
their own (the loop passes its times in), so tests drive them step by step.

``OverrunMonitor``: a loop that cannot keep its rate. Every step whose work (sense to send) took longer
than the loop period, or that started more than 1.5 periods after the previous one ended (time lost outside
the step: a blocked sleep, a starved thread; the previous step's own overrun is not counted twice), is an
overrun. When
``ENTER`` of the last ``WINDOW`` steps overran, the loop holds neutral (released) until no more than
``LEAVE`` of the last ``WINDOW`` did: a model too slow for the rate never drives on old frames, and one
slow step (a page fault, a GC) costs nothing.

``BackwardsMonitor``: the truck moves backwards while forward throttle goes out (issue 27: a mismatched
``channels.throttle.reversed`` drove it 12.8 m in reverse). The distance covered that way is integrated;
beyond ``BACKWARDS_LIMIT_M`` the monitor latches for the rest of the run: the throttle's direction is wrong
in the configuration or the wiring, and no step of this run may drive again.

``EchoMonitor``: what the Pixhawk puts on the servo outputs (SERVO_OUTPUT_RAW, read back as values by the
bridge: ``Telemetry.steer_echo``/``throttle_echo``) disagrees with what the companion sent, on every echo for
``ECHO_SUSTAIN_S`` (firmware_bridge/echo.py ``EchoJudge``: a dead zone, an undeclared SERVOn_REVERSED, a slew
limit, another sender). It latches for the rest of the run like the backwards monitor, and says what the
mismatch looks like and which parameters to look at. Without an echo (no SERVO_OUTPUT_RAW, the outputs'
calibration not read, a DryRunLink) it judges nothing.
"""
from collections import deque
from typing import Deque

from firmware_bridge.echo import EchoJudge
from firmware_bridge.safety import moving_backwards
from firmware_bridge.types import Controls, Telemetry

# 20 steps: one second at the 20 Hz the truck's loop runs at; enough to tell a slow model from one slow step.
WINDOW = 20
# Half the steps of the window overran: the loop runs at two thirds of its rate or less.
ENTER = 10
# Hysteresis: back to driving only once the window is nearly clean again (about a second of good steps).
LEAVE = 5
# A step starting this many periods after the previous one overran even when its own work was quick
# (the time went somewhere else: a blocked send, a starved thread).
LATE_START_PERIODS = 1.5
# Backwards under forward throttle: 0.5 m is half a truck length, reached in 0.25 s at 2 m/s; GPS course
# noise cannot accumulate it (BACKWARDS_MIN_SPEED_MPS in firmware_bridge.safety gates the noise).
BACKWARDS_LIMIT_M = 0.5
# One step's contribution is bounded: a gap in telemetry must not turn one reading into metres.
MAX_STEP_DT_S = 0.2


class OverrunMonitor:
    """See the module docstring. ``update(work_s, dt_s)`` once per step, before the step's send."""

    def __init__(self, period_s: float, window: int = WINDOW, enter: int = ENTER, leave: int = LEAVE) -> None:
        self.period_s = period_s
        self.enter = enter
        self.leave = leave
        self._recent: Deque[bool] = deque(maxlen=window)
        self._work: Deque[float] = deque(maxlen=window)
        self.holding = False
        self.total = 0  # overran steps in the whole run
        self._prev_work_s = 0.0

    def update(self, work_s: float, dt_s: float) -> str:
        """``work_s``: this step's work from sense to send; ``dt_s``: time since the previous step began
        (0 where a late start is not the loop's, at the camera's rate)."""
        outside_s = dt_s - self._prev_work_s
        self._prev_work_s = work_s
        over = work_s > self.period_s or outside_s > LATE_START_PERIODS * self.period_s
        self._recent.append(over)
        self._work.append(work_s)
        self.total += int(over)
        n = sum(self._recent)
        if not self.holding and n >= self.enter:
            self.holding = True
        elif self.holding and n <= self.leave:
            self.holding = False
        return self.reason() if self.holding else ""

    def reason(self) -> str:
        n = sum(self._recent)
        work = sorted(self._work)
        p50 = work[len(work) // 2] if work else 0.0
        return (f"loop overrun: {n} of the last {len(self._recent)} steps overran the "
                f"{1e3 * self.period_s:.0f} ms period (step work p50 {1e3 * p50:.0f} ms): "
                "lower loop.rate_hz or use a faster model (drive --check times it)")


class BackwardsMonitor:
    """See the module docstring. ``update(throttle_sent, speed, course, heading, dt_s)`` once per step with
    the throttle the previous step sent (what the truck is answering now)."""

    def __init__(self, throttle_channel: int, reversed_flag: bool, limit_m: float = BACKWARDS_LIMIT_M) -> None:
        self.limit_m = limit_m
        self.distance_m = 0.0
        self.latched = ""
        self._channel = throttle_channel
        self._reversed = reversed_flag

    def update(self, throttle_sent: float, ground_speed_mps: float, course_deg: float, heading_deg: float,
               dt_s: float) -> str:
        if self.latched:
            return self.latched
        if moving_backwards(throttle_sent, ground_speed_mps, course_deg, heading_deg):
            self.distance_m += ground_speed_mps * max(0.0, min(dt_s, MAX_STEP_DT_S))
        else:
            self.distance_m = 0.0
        if self.distance_m > self.limit_m:
            ch = self._channel
            self.latched = (f"{self.distance_m:.1f} m backwards under forward throttle {throttle_sent:+.2f}: the "
                            f"throttle direction is wrong (channels.throttle.reversed = "
                            f"{str(self._reversed).lower()} against RC{ch}_REVERSED, SERVO{ch}_REVERSED or the "
                            "ESC's own direction); held neutral for the rest of this run, run drive --check")
        return self.latched


class EchoMonitor:
    """See the module docstring. ``update(sent, telemetry, now_ns)`` once per step with what the previous step
    sent (engaged False: released) and this step's telemetry; "" while the echo agrees or is unknown."""

    def __init__(self, steering_channel: int, throttle_channel: int) -> None:
        self.judge = EchoJudge(steering_channel, throttle_channel)
        self.latched = ""
        self._last_echo_ns = 0

    def update(self, sent: Controls, tel: Telemetry, now_ns: int) -> str:
        if self.latched:
            return self.latched
        self.judge.sent(now_ns, sent.steer, sent.throttle, sent.engaged)
        if tel.servo_t_ns and tel.servo_t_ns != self._last_echo_ns:
            self._last_echo_ns = tel.servo_t_ns
            verdict = self.judge.echoed(tel.servo_t_ns, tel.steer_echo, tel.throttle_echo)
            if verdict is not None:
                self.latched = verdict.reason()
        return self.latched
