"""Replay (issue 32 item 2): a run recorded through the drive loop's ReplayLog is re-run with no link and gives
back exactly its controls and release reasons with the same model; another model's differences are shown."""
import dataclasses
import json
import math

import pytest
from fakes import FakeCamera, FakeClock, FakeLink
from probe_models import DATA

from firmware_bridge.errors import UserError
from inference.config import PolicyConfig, load_vehicle_config
from inference.drive import DriveLoop
from inference.policy import Policy
from inference.replay import REPLAY_LOG, read_run, replay_run
from inference.types import Command, CommandCode

CPU = PolicyConfig(providers=("CPUExecutionProvider",), warmup_runs=1, intra_op_threads=1)


class Route:
    """FOLLOW, a stretch with no valid command, a stop, then LEFT."""

    def command(self, telemetry, now_ns):
        i = self.i = getattr(self, "i", -1) + 1
        if 30 <= i < 40:
            return Command(code=CommandCode.FOLLOW, t_mono_ns=now_ns, valid=False, reason="waiting for a GPS fix")
        if 40 <= i < 45:
            return Command(code=CommandCode.FOLLOW, t_mono_ns=now_ns, stop=True, valid=False,
                           reason="re-reading the autopilot's mission")
        return Command(code=CommandCode.LEFT if i >= 45 else CommandCode.FOLLOW, t_mono_ns=now_ns)


def model(name):
    p = DATA / (name + ".onnx")
    if not p.exists():
        pytest.skip(f"{p} missing: run .venv/bin/python tests/inference/probe_models.py")
    return p


def record(tmp_path, name="probe_cil", steps=120):
    """A recorded run: the probe model over a varying scene; the link refuses for a while, the camera stalls
    for a while, the route holds for a while; one step's inference is slow (stale at the send)."""
    from inference.replay import ReplayLog

    cfg = load_vehicle_config("sim", ["loop.rate_hz=20", "governor.enabled=false"])
    clock = FakeClock()
    cam = FakeCamera(clock, lambda i: 0.5 + 0.3 * math.sin(i / 7.0))
    link = FakeLink(clock, cfg.channels)
    pol = Policy(model(name), CPU)
    pol.warmup()
    run = tmp_path / "run"
    run.mkdir()
    rlog = ReplayLog(run, cfg, model=str(model(name)))
    loop = DriveLoop(cam, pol, Route(), link, clock, cfg, status=lambda line: None, observers=[rlog])
    recorded = []
    for i in range(steps):
        link.allowed = not (60 <= i < 70)
        cam.stall = 80 <= i < 85
        clock.advance(0.05)
        if i == 100:
            slow = pol.predict
            pol.predict = lambda *a, slow=slow: (clock.advance(0.3), slow(*a))[1]
        if i == 101:
            pol.predict = slow
        recorded.append(loop.step())
    loop.finish()
    return run, recorded


def test_replay_with_the_same_model_reproduces_every_step_exactly(tmp_path):
    run, recorded = record(tmp_path)
    reasons = {r.reason.split(":")[0].split(" (")[0] for r in recorded if r.reason}
    # the recording holds every kind of step the replay must reproduce
    assert {"waiting for a GPS fix", "route stop", "autonomy switch off", "camera stalled",
            "stale at send"} <= reasons, reasons
    report = replay_run(run)
    assert report.steps == len(recorded) and report.exact, report.text()
    assert report.engaged_recorded == report.engaged_replayed == sum(r.sent.engaged for r in recorded)
    assert report.max_steer_diff == 0.0


def test_replay_with_another_model_shows_where_they_differ(tmp_path):
    run, recorded = record(tmp_path)
    report = replay_run(run, str(model("probe_nan_bright")))  # NaN on bright frames: neutral where cil drove
    assert not report.exact and report.differences
    assert report.engaged_replayed < report.engaged_recorded
    text = report.text()
    assert "where they differ most" in text and "engaged True -> False" in text
    d = report.differences[0]
    assert d.engaged_differs and d.replayed["reason"] == "non-finite controls"


def test_a_run_killed_mid_write_replays_the_steps_before(tmp_path, caplog):
    run, _ = record(tmp_path, steps=30)
    log = run / REPLAY_LOG
    text = log.read_text()
    log.write_text(text[:-40])  # the last line cut short, as a SIGKILL leaves it
    rr = read_run(run)
    assert len(rr.steps) == 29 and "cut short" in caplog.text
    assert replay_run(run).exact


@pytest.mark.parametrize("damage, want", [
    (None, "no replay.jsonl: replay needs a run recorded with drive --record"),
    ("schema", "not a replay log this version reads"),
    ("middle", "not a replay log this version reads"),
])
def test_unreadable_runs_are_one_line(tmp_path, damage, want):
    if damage is None:
        with pytest.raises(UserError, match=want):
            read_run(tmp_path)
        return
    run, _ = record(tmp_path, steps=10)
    lines = (run / REPLAY_LOG).read_text().splitlines()
    if damage == "schema":
        head = json.loads(lines[0])
        head["schema"] = 99
        lines[0] = json.dumps(head)
    else:
        lines[3] = lines[3][:20]
    (run / REPLAY_LOG).write_text("\n".join(lines) + "\n")
    with pytest.raises(UserError, match=want):
        read_run(run)


def test_the_replay_never_writes_into_the_run(tmp_path):
    run, _ = record(tmp_path, steps=20)
    before = sorted((p.name, p.stat().st_size) for p in run.rglob("*"))
    replay_run(run)
    assert sorted((p.name, p.stat().st_size) for p in run.rglob("*")) == before


def test_the_recorded_config_round_trips(tmp_path):
    run, _ = record(tmp_path, steps=5)
    rr = read_run(run)
    want = load_vehicle_config("sim", ["loop.rate_hz=20", "governor.enabled=false"])
    assert dataclasses.asdict(rr.config) == dataclasses.asdict(want)
