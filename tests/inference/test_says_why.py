"""Issue 32 item 5: whenever the companion is not driving, the status line (without -v) and the ground
station's messages (STATUSTEXT) say why in words. The real VehicleLink against the bridge tests' scripted
autopilot, in lockstep on a fake clock."""
import sys
from pathlib import Path

import pytest
from fakes import FakeCamera
from probe_models import DATA

from firmware_bridge.config import LinkConfig
from firmware_bridge.link import VehicleLink
from firmware_bridge.transport import memory_pair
from inference.config import PolicyConfig, load_vehicle_config
from inference.drive import DriveLoop
from inference.policy import Policy
from inference.types import Command, CommandCode

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "firmware_bridge"))
from fb_peer import FakeAutopilot, FakeClock  # noqa: E402 - the bridge tests' scripted autopilot

CPU = PolicyConfig(providers=("CPUExecutionProvider",), warmup_runs=1, intra_op_threads=1)


class Clock(FakeClock):
    def sleep(self, s):
        self.advance(s)


class Route:
    """A command source whose next command the test sets."""

    def __init__(self):
        self.cmd = None

    def command(self, telemetry, now_ns):
        return self.cmd or Command(code=CommandCode.FOLLOW, t_mono_ns=now_ns)


@pytest.fixture
def rig():
    p = DATA / "probe_cil.onnx"
    if not p.exists():
        pytest.skip(f"{p} missing")
    cfg = load_vehicle_config("sim", ["loop.rate_hz=20", "loop.status_period_s=0.1",
                                      "governor.enabled=false"])
    clock = Clock()
    a, b = memory_pair()
    ap = FakeAutopilot(b, clock=clock)
    ap.armed = True
    ap.rc[6] = 1900  # the autonomy switch on
    link = VehicleLink(LinkConfig(connection="memory"), cfg.channels, transport=a, clock=clock,
                       on_wait=lambda: (clock.advance(0.002), ap.step()))
    link.connect(timeout_s=3.0)
    pol = Policy(p, CPU)
    pol.warmup()
    lines = []
    cam = FakeCamera(clock, lambda i: 0.5)
    route = Route()
    loop = DriveLoop(cam, pol, route, link, clock, cfg, status=lines.append)

    def run(n=20):
        out = []
        for _ in range(n):
            clock.advance(0.05)
            ap.step()
            link.poll()
            link.tick()
            out.append(loop.step())
            ap.step()
        return out

    run(20)
    assert run(1)[0].sent.engaged  # driving before each fault
    return ap, cam, route, loop, lines, run


def _texts(ap):
    """The STATUSTEXTs the autopilot received, long ones joined from their MAVLink 2 chunks (same id)."""
    out, last_id = [], None
    for m in ap.messages("STATUSTEXT"):
        text = (m.text if isinstance(m.text, str) else m.text.decode()).rstrip("\x00")
        if m.id and m.id == last_id:
            out[-1] += text
        else:
            out.append(text)
        last_id = m.id or None
    return out


@pytest.mark.parametrize("fault, want", [
    ("disarm", "(not armed)"),
    ("hold", "(mode HOLD, not MANUAL)"),
    ("switch", "(autonomy switch off (ch7 1000 us))"),
    ("no_mission", "(the autopilot has no mission)"),
    ("no_fix", "(waiting for a GPS fix)"),
    ("camera", "(camera stalled)"),
])
def test_each_not_driving_reason_is_in_the_status_line_and_told_the_ground_station(rig, fault, want):
    ap, cam, route, loop, lines, run = rig
    if fault == "disarm":
        ap.armed = False
    elif fault == "hold":
        ap.custom_mode = 4
    elif fault == "switch":
        ap.rc[6] = 1000
    elif fault == "no_mission":
        route.cmd = Command(code=CommandCode.FOLLOW, stop=True, valid=False, reason="the autopilot has no mission")
    elif fault == "no_fix":
        route.cmd = Command(code=CommandCode.FOLLOW, valid=False, reason="waiting for a GPS fix")
    elif fault == "camera":
        cam.stall = True
    del lines[:]
    out = run(40)  # 2 s: the heartbeat (1 Hz) carries arm and mode
    assert not (out[-1].sent.engaged and out[-1].policy_ran)  # not driving
    # released, or (a route stop) held engaged at zero throttle: either way the line says why
    assert want.strip("()") in out[-1].reason and want in lines[-1], lines[-3:]
    told = [t for t in _texts(ap) if t.startswith("companion not driving") or t.startswith("companion off")]
    assert told and any(want.strip("()").split(" (")[0] in t for t in told), _texts(ap)[-5:]


def test_the_ground_station_is_told_once_per_kind_of_reason(rig):
    ap, cam, route, loop, lines, run = rig
    before = len(_texts(ap))
    cam.stall = True
    run(40)
    texts = _texts(ap)[before:]
    assert sum(t.startswith("companion not driving: camera stalled") for t in texts) == 1, texts
