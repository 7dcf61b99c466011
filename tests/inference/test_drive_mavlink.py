"""The drive loop against the real VehicleLink and a scripted MAVLink autopilot over memory_pair,
in lockstep on a fake clock: the RC override PWM on the wire follows the model's output."""
import math
import sys
from pathlib import Path

import pytest
from fakes import FakeCamera
from probe_models import DATA

from firmware_bridge.config import LinkConfig
from firmware_bridge.link import VehicleLink
from firmware_bridge.pwm import value_to_pwm
from firmware_bridge.safety import NeutralReason
from firmware_bridge.transport import memory_pair
from inference.config import PolicyConfig, load_vehicle_config
from inference.drive import DriveLoop, FixedCommand
from inference.policy import Policy

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "firmware_bridge"))
from fb_peer import FakeAutopilot, FakeClock  # noqa: E402 - the bridge tests' scripted autopilot

CPU = PolicyConfig(providers=("CPUExecutionProvider",), warmup_runs=1, intra_op_threads=1)
RATE_HZ = 20.0


class Clock(FakeClock):
    def sleep(self, s):
        self.advance(s)


def rig(model_name):
    p = DATA / (model_name + ".onnx")
    if not p.exists():
        pytest.skip(f"{p} missing")
    # speed tracking off: the probe models' speed head is not a driving speed (it would lift their gas)
    cfg = load_vehicle_config("sim", [f"loop.rate_hz={RATE_HZ:g}", "governor.enabled=false"])
    clock = Clock()
    a, b = memory_pair()
    ap = FakeAutopilot(b, clock=clock)
    ap.armed = True
    link = VehicleLink(LinkConfig(connection="memory"), cfg.channels, transport=a, clock=clock,
                       on_wait=lambda: (clock.advance(0.002), ap.step()))
    link.connect(timeout_s=3.0)
    for _ in range(30):
        clock.advance(0.01)
        ap.step()
        link.poll()
        link.tick()
    pol = Policy(p, CPU)
    pol.warmup()
    return cfg, clock, ap, link, pol


def lockstep(loop, clock, ap, link, n):
    """One loop step per 1/RATE_HZ of fake time; the autopilot reads what was sent right after."""
    overrides = []
    for _ in range(n):
        clock.advance(1.0 / RATE_HZ)
        ap.step()
        link.poll()
        link.tick()
        r = loop.step()
        ap.step()
        overrides.append((r, dict(ap.overrides)))
    return overrides


def level(i):
    return 0.5 + 0.2 * math.sin(2 * math.pi * i / 100.0)


def test_override_pwm_follows_the_model():
    cfg, clock, ap, link, pol = rig("probe_cil")
    cam = FakeCamera(clock, level)
    loop = DriveLoop(cam, pol, FixedCommand("FOLLOW"), link, clock, cfg)
    out = lockstep(loop, clock, ap, link, 300)
    st, th = cfg.channels.steering, cfg.channels.throttle
    engaged = [(i, r, ov) for i, (r, ov) in enumerate(out) if r.sent.engaged]
    assert len(engaged) >= 295, [r.reason for r, _ in out if not r.sent.engaged][:5]
    for i, _r, ov in engaged:
        assert abs(ov[st.channel] - value_to_pwm(2 * cam.levels[i] - 1, st)) <= 2
        assert ov[th.channel] == value_to_pwm(0.4, th)  # the probe's gas, under the sim's 0.6 cap
    pwms = [ov[st.channel] for _, _, ov in engaged]
    assert max(pwms) - min(pwms) > 250
    assert ap.messages("RC_CHANNELS_OVERRIDE")


def test_nan_model_and_stalled_camera_release_the_channels():
    cfg, clock, ap, link, pol = rig("probe_nan_bright")
    cam = FakeCamera(clock, lambda i: 0.3 if i < 20 or i >= 60 else 0.9)  # NaN for frames 20..59
    loop = DriveLoop(cam, pol, FixedCommand("FOLLOW"), link, clock, cfg)
    out = lockstep(loop, clock, ap, link, 60)
    assert all(r.sent.engaged for r, _ in out[2:20])
    for r, ov in out[20:60]:
        assert not r.sent.engaged and r.cause is NeutralReason.NON_FINITE
        assert ov.get(cfg.channels.steering.channel, 0) == 0  # released to the radio
    cam.level_fn = lambda i: 0.3
    out = lockstep(loop, clock, ap, link, 10)
    assert out[-1][0].sent.engaged
    cam.stall = True
    out = lockstep(loop, clock, ap, link, 10)
    for r, ov in out:
        assert not r.sent.engaged and r.reason == "camera stalled" and r.cause is NeutralReason.STALE_FRAME
        assert ov.get(cfg.channels.throttle.channel, 0) == 0


def test_autonomy_switch_off_releases():
    cfg, clock, ap, link, pol = rig("probe_cil")
    loop = DriveLoop(FakeCamera(clock, level), pol, FixedCommand("FOLLOW"), link, clock, cfg)
    assert lockstep(loop, clock, ap, link, 10)[-1][0].sent.engaged
    ap.rc[cfg.channels.autonomy_switch_channel - 1] = 1100
    out = lockstep(loop, clock, ap, link, 10)
    assert not out[-1][0].sent.engaged
    assert out[-1][1].get(cfg.channels.steering.channel, 0) == 0
