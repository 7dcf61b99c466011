"""Shadow mode (issue 32 item 1): the policy runs while the human drives by radio; no override ever leaves
(not even a release); the report compares the policy with the human's sticks per command and flags a NaN
model and a badly offset one. The real VehicleLink (read-only) against the bridge tests' scripted autopilot,
in lockstep on a fake clock."""
import json
import math
import sys
from pathlib import Path

import pytest
from fakes import FakeCamera
from probe_models import DATA

from firmware_bridge.config import LinkConfig
from firmware_bridge.link import VehicleLink
from firmware_bridge.pwm import value_to_pwm
from firmware_bridge.transport import memory_pair
from firmware_bridge.types import Controls
from inference.config import PolicyConfig, load_vehicle_config
from inference.drive import DriveLoop
from inference.policy import Policy
from inference.shadow import ShadowReport
from inference.types import Command, CommandCode

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "firmware_bridge"))
from fb_peer import FakeAutopilot, FakeClock  # noqa: E402 - the bridge tests' scripted autopilot

CPU = PolicyConfig(providers=("CPUExecutionProvider",), warmup_runs=1, intra_op_threads=1)


def level(i):
    return 0.45 + 0.25 * math.sin(i / 15.0)


class Route:
    """FOLLOW for 100 steps, then LEFT (the probe adds 0.1 to its steering per command code above 2)."""

    def __init__(self):
        self.i = -1

    def command(self, telemetry, now_ns):
        self.i += 1
        return Command(code=CommandCode.FOLLOW if self.i < 100 else CommandCode.LEFT, t_mono_ns=now_ns)


def shadow_run(tmp_path, name="probe_cil", human_offset=0.0, steps=200):
    p = DATA / (name + ".onnx")
    if not p.exists():
        pytest.skip(f"{p} missing")
    cfg = load_vehicle_config("sim", ["loop.rate_hz=20", "governor.enabled=false",
                                      "postprocess.anti_stall=false"])
    clock = FakeClock()
    a, b = memory_pair()
    ap = FakeAutopilot(b, clock=clock)
    ap.armed = True
    ap.rc[6] = 1900  # the autonomy switch on: shadow mode must not engage all the same
    link = VehicleLink(LinkConfig(connection="memory"), cfg.channels, transport=a, clock=clock,
                       on_wait=lambda: (clock.advance(0.002), ap.step()), read_only=True)
    link.connect(timeout_s=3.0)
    pol = Policy(p, CPU)
    pol.warmup()
    cam = FakeCamera(clock, level)
    route = Route()
    report = ShadowReport(tmp_path / "shadow", cfg, model=name)
    loop = DriveLoop(cam, pol, route, link, clock, cfg, status=lambda line: None, observers=[report], shadow=True)
    results = []
    for i in range(steps):
        # The human drives as the probe model would (its steering from the frame's brightness), plus an offset.
        want = 2 * level(i) - 1 + (0.1 if i >= 100 else 0.0) + human_offset
        ap.rc[0] = value_to_pwm(max(-1.0, min(1.0, want)), cfg.channels.steering)
        ap.rc[2] = value_to_pwm(0.4, cfg.channels.throttle)
        clock.advance(0.05)
        ap.step()
        link.poll()
        link.tick()
        results.append(loop.step())
        ap.step()
    loop.finish()
    link.send_controls(Controls(steer=0.5, throttle=0.5, engaged=True))  # a read-only link refuses anything
    link.close()
    ap.step()
    return ap, results, json.loads((tmp_path / "shadow" / "summary.json").read_text()), tmp_path / "shadow"


def test_shadow_sends_no_override_and_agrees_with_a_human_who_drives_like_the_model(tmp_path):
    ap, results, doc, out = shadow_run(tmp_path)
    assert ap.messages("RC_CHANNELS_OVERRIDE") == [] and ap.messages("MANUAL_CONTROL") == []
    assert not any(r.sent.engaged for r in results)
    assert all(r.policy_ran for r in results[2:])
    assert set(doc["per_command"]) == {"FOLLOW", "LEFT"}
    for name, c in doc["per_command"].items():
        assert c["steps"] >= 90 and c["steer_agreement"] >= 0.95 and abs(c["steer_bias"]) < 0.02, (name, c)
    assert doc["ready"] and doc["verdict"] == [] and doc["faults"] == {}
    page = (out / "report.html").read_text()
    assert "Agreement per command" in page and "FOLLOW" in page and "LEFT" in page


def test_a_badly_offset_model_is_flagged(tmp_path):
    _, _, doc, out = shadow_run(tmp_path, human_offset=-0.4)  # the policy steers 0.4 right of the human
    assert not doc["ready"]
    assert any("steers 0.40 further right" in v for v in doc["verdict"]), doc["verdict"]
    assert any("agrees with the human on" in v for v in doc["verdict"])
    assert doc["worst"] and all(abs(w["d_steer"]) >= 0.35 for w in doc["worst"])
    assert all((out / w["frame"]).is_file() for w in doc["worst"])  # the frames of the worst steps


def test_a_nan_model_is_flagged(tmp_path):
    _, _, doc, _ = shadow_run(tmp_path, name="probe_nan_bright")  # NaN whenever the frame is bright
    assert doc["faults"].get("non-finite output", 0) > 20
    assert any("non-finite output" in v and "do not engage" in v for v in doc["verdict"])
