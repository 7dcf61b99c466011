"""The live view's server side (inference/web.py): what it serves from a real DriveLoop's steps, that it is
read-only, that it encodes frames only when asked, and that all four branches reach it. Runs on the
vehicle's Python 3.8 (no browser here: tests/web drives the page in Chromium)."""
import json
import math
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from fakes import StillCamera

from inference.config import load_vehicle_config
from inference.drive import DriveLoop, DryRunLink, FixedCommand
from inference.errors import UserError
from inference.policy import Policy
from inference.types import Command, CommandCode
from inference.web import LiveView, parse_address

DATA = Path(__file__).resolve().parent.parent / "data"


def _get(url):
    with urllib.request.urlopen(url, timeout=5) as r:
        return r.status, r.headers.get("Content-Type"), r.read()


def test_parse_address():
    assert parse_address("8080") == ("127.0.0.1", 8080)  # localhost unless told otherwise
    assert parse_address("0.0.0.0:0") == ("0.0.0.0", 0)
    assert parse_address("[::1]:9000") == ("::1", 9000)
    for bad in ("http", "1:2:x", "70000", "-1"):
        with pytest.raises(UserError, match="--web"):
            parse_address(bad)


def test_policy_exposes_all_four_branches_and_the_selected_one_matches():
    cfg = load_vehicle_config("sim", [])
    pol = Policy(DATA / "tiny_cil.onnx", cfg.policy)
    assert pol.has_branches
    x = np.random.default_rng(0).random(pol.meta.image_shape, dtype=np.float32)
    preds = {c: pol.predict(x, 1.0, c) for c in CommandCode}
    for code, p in preds.items():
        assert p.branches.shape == (4, 3)
        assert np.allclose(p.branches[code.branch], [p.steer, p.gas, p.brake], atol=1e-6)
        # the branches do not depend on which command selects one
        assert np.allclose(p.branches, preds[CommandCode.FOLLOW].branches, atol=1e-6)


def test_policy_without_a_branches_output_still_drives(monkeypatch):
    cfg = load_vehicle_config("sim", [])
    pol = Policy(DATA / "tiny_cil.onnx", cfg.policy)
    pol.has_branches = False
    pol._out_names = ["controls", "speed_pred"]  # as a model whose graph lacks the output
    p = pol.predict(np.zeros(pol.meta.image_shape, np.float32), 0.0, CommandCode.LEFT)
    assert p.branches is None and math.isfinite(p.steer)


def test_live_view_serves_the_loops_state_read_only_and_encodes_only_when_watched():
    cfg = load_vehicle_config("sim", [])
    pol = Policy(DATA / "tiny_cil.onnx", cfg.policy)
    cam = StillCamera()
    clock = [10 ** 9]
    link = DryRunLink(cfg, clock=lambda: clock[0], speed_mps=1.5)
    view = LiveView(cfg, None, host="127.0.0.1", port=0)
    loop = DriveLoop(cam, pol, FixedCommand("LEFT"), link, clock=lambda: clock[0], config=cfg,
                     status=lambda line: None, observers=[view])
    view.start()
    try:
        for i in range(30):
            clock[0] += 50_000_000
            cam.n, cam.t = i, clock[0] - 5_000_000
            loop.step()
        view.aggregate()
        assert view.frames_encoded == 0 and view.states_built == 0  # nobody watching: no work
        status, ctype, body = _get(view.url + "state.json")
        s = json.loads(body)
        assert ctype == "application/json" and s["steps"] == 30
        assert s["command"]["name"] == "LEFT" and s["step"]["frame_id"] == 29
        assert [b["name"] for b in s["branches"]] == ["FOLLOW", "LEFT", "RIGHT", "STRAIGHT"]
        active = [b for b in s["branches"] if b["active"]]
        assert [b["name"] for b in active] == ["LEFT"] and active[0]["steer"] == s["raw"]["steer"]
        assert s["controls"]["sent"]["steer"] == pytest.approx(link.sent[-1].steer, abs=1e-4)
        assert s["speed"]["measured_mps"] == 1.5 and s["speed"]["predicted_mps"] is not None
        assert s["engagement"]["armed"] is True and s["engagement"]["mode"] == link.telemetry().mode
        assert len(s["timing"]["rate_hz"]["spark"]) == 29 and s["timing"]["rate_hz"]["p50"] == pytest.approx(20.0)
        # the pieced-together serialisation is the document itself
        assert json.loads(view._state_json()) == json.loads(json.dumps(view.state()))
        status, ctype, jpg = _get(view.url + "frame.jpg")
        assert ctype == "image/jpeg" and jpg[:2] == b"\xff\xd8"
        _get(view.url + "frame.jpg")
        assert view.frames_encoded == 1  # the same frame twice: one encode
        status, ctype, page = _get(view.url)
        assert b"branchpilot" in page and ctype.startswith("text/html")
        for method in ("POST", "PUT", "DELETE"):
            req = urllib.request.Request(view.url + "state.json", data=b"{}", method=method)
            with pytest.raises(urllib.error.HTTPError) as err:
                urllib.request.urlopen(req, timeout=5)
            assert err.value.code == 405
    finally:
        view.close()
    loop.step()  # the view closed: the loop goes on, the view takes a step into its inbox and nothing else
    loop.finish()  # closes its observers again: the view's close is idempotent


class _StopThenGo:
    """A command source that stops the truck for its first ``stops`` steps, the way ``AutopilotRoute`` does
    while it re-reads the mission, then says LEFT."""

    def __init__(self, stops):
        self.stops = stops

    def command(self, telemetry, now_ns):
        if self.stops > 0:
            self.stops -= 1
            return Command(code=CommandCode.FOLLOW, t_mono_ns=now_ns, stop=True,
                           reason="re-reading the autopilot's mission")
        return Command(code=CommandCode.LEFT, t_mono_ns=now_ns)


def _snapshot_after(loop, view, cam, clock, steps):
    for _ in range(steps):
        clock[0] += 50_000_000
        cam.n, cam.t = cam.n + 1, clock[0] - 5_000_000
        loop.step()
    view.aggregate()
    return view.state()


@pytest.mark.parametrize("has_branches", [True, False])
def test_snapshot_says_whether_the_policy_ran_and_why_not(has_branches):
    cfg = load_vehicle_config("sim", [])
    pol = Policy(DATA / "tiny_cil.onnx", cfg.policy)
    if not has_branches:  # as a model whose graph lacks the output
        pol.has_branches = False
        pol._out_names = ["controls", "speed_pred"]
    cam = StillCamera()
    clock = [10 ** 9]
    link = DryRunLink(cfg, clock=lambda: clock[0], speed_mps=1.5)
    view = LiveView(cfg, None, host="127.0.0.1", port=0)
    loop = DriveLoop(cam, pol, _StopThenGo(2), link, clock=lambda: clock[0], config=cfg, status=lambda line: None,
                     observers=[view])
    try:
        # a route stop: the loop brakes through post-processing with a made-up Prediction, the model never runs
        s = _snapshot_after(loop, view, cam, clock, 2)
        assert loop.timings["inference"].count == 0
        assert s["policy"] == {"ran": False, "not_run_reason": "route stop: re-reading the autopilot's mission"}
        assert s["raw"] is None and s["branches"] is None and s["speed"]["predicted_mps"] is None
        assert s["controls"]["requested"]["throttle"] <= 0.0  # it did brake
        # the route clears: the model runs; its branches are there exactly when the model has that output
        s = _snapshot_after(loop, view, cam, clock, 2)
        assert loop.timings["inference"].count == 2
        assert s["policy"] == {"ran": True, "not_run_reason": None}
        assert s["raw"] is not None and s["raw"]["branch"] == CommandCode.LEFT.branch
        assert (s["branches"] is not None) == has_branches
    finally:
        view.close()


class _BrokenView:
    best_effort = True
    calls = 0

    def on_step(self, step):
        self.calls += 1
        raise RuntimeError("view broke")

    def close(self):
        pass


def test_a_failing_best_effort_observer_never_stops_the_loop():
    cfg = load_vehicle_config("sim", [])
    cam = StillCamera()
    view = _BrokenView()
    loop = DriveLoop(cam, None, FixedCommand("FOLLOW"), DryRunLink(cfg), config=cfg, status=lambda line: None,
                     observers=[view])
    loop.step()
    loop.step()
    assert loop.steps == 2 and view.calls == 1 and view not in loop.observers  # dropped after its failure


def test_a_failing_recording_fails_the_step_after_neutral():
    cfg = load_vehicle_config("sim", [])
    cam = StillCamera()
    link = DryRunLink(cfg)
    view = _BrokenView()
    view.best_effort = False
    loop = DriveLoop(cam, None, FixedCommand("FOLLOW"), link, config=cfg, status=lambda line: None,
                     observers=[view])
    with pytest.raises(RuntimeError, match="view broke"):
        loop.step()
    assert link.sent and not link.sent[-1].engaged  # fail_safe: neutral sent before the error went up


def test_busy_port_is_one_line():
    cfg = load_vehicle_config("sim", [])
    a = LiveView(cfg, None, port=0)
    try:
        port = int(a.url.rsplit(":", 1)[1].strip("/"))
        with pytest.raises(UserError, match="cannot listen"):
            LiveView(cfg, None, port=port)
    finally:
        a.close()
