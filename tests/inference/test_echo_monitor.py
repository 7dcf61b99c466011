"""The drive loop's actuation echo monitor (inference/monitors.py EchoMonitor, hooked into _hold_reason): a
sustained difference between what was sent and what the servo outputs show releases the truck for the rest
of the run with the reason; an echo that agrees, or none at all, changes nothing. Lockstep on a fake clock
with the drive-loop fakes; the same against the real firmware is tests/conformance/test_echo_on_firmware.py."""
import dataclasses
import math

from fakes import FakeCamera, FakeClock, FakeLink

from firmware_bridge.echo import STEERING, chain_echo, ideal_chain
from firmware_bridge.safety import NeutralReason
from firmware_bridge.types import Controls, Telemetry
from inference.config import load_vehicle_config
from inference.drive import DriveLoop, FixedCommand
from inference.metadata import ModelMetadata
from inference.monitors import EchoMonitor
from inference.types import Prediction

RATE_HZ = 20.0


class Policy:
    def __init__(self, clock, steer=0.3, gas=0.3):
        self.meta = ModelMetadata(architecture="cil", arch_config={}, input_height=88, input_width=200)
        self.clock, self.steer, self.gas = clock, steer, gas

    def predict(self, image, speed_mps, command):
        return Prediction(steer=self.steer, gas=self.gas, brake=0.0, speed_pred_mps=2.0, branch=0,
                          t_mono_ns=self.clock(), inference_s=0.0)


class EchoLink(FakeLink):
    """SERVO_OUTPUT_RAW at 10 Hz, read back as values: ``transform(steer, throttle)`` of the last command sent
    (neutral when released), or no echo at all when ``transform`` is None."""

    transform = staticmethod(lambda s, t: (s, t))

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self._echo = (0, math.nan, math.nan)

    def telemetry(self) -> Telemetry:
        t = super().telemetry()
        if self.transform is None:
            return t
        now = self.clock()
        if now - self._echo[0] >= 100_000_000:
            last = self.sent[-1] if self.sent else Controls()
            s, th = self.transform(last.steer, last.throttle) if last.engaged else (0.0, 0.0)
            self._echo = (now, s, th)
        return dataclasses.replace(t, servo_t_ns=self._echo[0], steer_echo=self._echo[1], throttle_echo=self._echo[2])


def make_loop(transform, steer=0.3):
    cfg = load_vehicle_config("sim", ["loop.rate_hz=%g" % RATE_HZ, "postprocess.anti_stall=false",
                                      "limits.steer_rate_per_s=100"])
    clock = FakeClock()
    link = EchoLink(clock, cfg.channels)
    link.transform = transform
    loop = DriveLoop(FakeCamera(clock, lambda i: 0.5), Policy(clock, steer=steer), FixedCommand("FOLLOW"), link,
                     clock, cfg, status=lambda line: None)
    return loop, link, clock


def steps(loop, clock, n):
    out = []
    for _ in range(n):
        clock.advance(1.0 / RATE_HZ)
        out.append(loop.step())
    return out


def test_an_echo_that_agrees_drives_on():
    loop, link, clock = make_loop(lambda s, t: (s, t))
    results = steps(loop, clock, 60)
    assert all(r.sent.engaged for r in results[1:]), [r.reason for r in results]
    assert loop._echo.judge.judged > 20  # it really judged


def test_no_echo_at_all_judges_nothing():
    loop, link, clock = make_loop(None)
    assert all(r.sent.engaged for r in steps(loop, clock, 60)[1:])


def test_a_reversed_steering_output_releases_for_the_rest_of_the_run():
    loop, link, clock = make_loop(lambda s, t: (-s, t))
    results = steps(loop, clock, 40)
    held = [i for i, r in enumerate(results) if r.cause is NeutralReason.ACTUATION_ECHO]
    assert held, [r.reason for r in results]
    # 0.3 s before the first echo is judged, then 0.5 s of it: released within a second of driving
    assert 14 <= held[0] <= 20, held[0]
    assert all(r.sent.engaged for r in results[1:held[0]]) and not any(r.sent.engaged for r in results[held[0]:])
    reason = results[held[0]].reason
    assert reason.startswith("actuation echo: steering output -0.30 (SERVO1) for +0.30 sent")
    assert "SERVO1_REVERSED" in reason and "run drive --check" in reason
    link.transform = staticmethod(lambda s, t: (s, t))  # whatever the outputs do now: latched
    assert not any(r.sent.engaged for r in steps(loop, clock, 20))


def test_a_dead_zone_on_the_steering_releases_naming_it():
    # The outputs as ArduPilot's RC1_DZ = 30 makes them (firmware_bridge/echo.py, measured on the firmware)
    cal = load_vehicle_config("sim").channels.steering
    chain = dataclasses.replace(ideal_chain(STEERING, cal), rc_dz=30.0)
    loop, link, clock = make_loop(lambda s, t: (chain_echo(s, cal, chain), t))
    results = steps(loop, clock, 40)
    held = [r for r in results if r.cause is NeutralReason.ACTUATION_ECHO]
    assert held and held[0].reason.startswith("actuation echo: steering output +0.24 (SERVO1) for +0.30 sent")
    assert "smaller than sent (a dead zone RC1_DZ" in held[0].reason


def test_the_monitor_alone_needs_a_new_echo_to_judge():
    mon = EchoMonitor(1, 3)
    sent = Controls(steer=0.3, throttle=0.2, engaged=True)
    t = Telemetry(servo_t_ns=1, steer_echo=-0.3, throttle_echo=0.2)
    # the same SERVO_OUTPUT_RAW seen again by later steps is one sample, not many
    assert not any(mon.update(sent, t, 2_000_000_000 + i * 50_000_000) for i in range(40))
    assert mon.judge.judged == 0
