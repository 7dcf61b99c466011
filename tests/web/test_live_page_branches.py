"""The live page's branches panel in a real headless Chromium, fed by a real DriveLoop stepped here (the
tiny test model, a dry-run link, a simulated clock): what it says on a route stop, where the policy does not
run, on a step the policy ran, and for a model without a branches output."""
from pathlib import Path

import pytest
from fakes import StillCamera  # tests/inference/fakes.py (tests/web/conftest.py puts it on the path)

from inference.config import load_vehicle_config
from inference.drive import DriveLoop, DryRunLink
from inference.policy import Policy
from inference.types import Command, CommandCode
from inference.web import LiveView

DATA = Path(__file__).resolve().parent.parent / "data"
STOP_REASON = "re-reading the autopilot's mission"  # what AutopilotRoute says while it re-reads the mission

# The panel, read in one script so the page cannot redraw between the reads.
PANEL = """const box = document.getElementById('branches');
           const note = document.getElementById('branches-note');
           return {steps: document.getElementById('steps').textContent, note: note ? note.textContent : null,
                   branches: [...box.querySelectorAll('.branch .name span')].map((e) => e.textContent),
                   active: [...box.querySelectorAll('.branch.active')].map((e) => e.id)};"""


class _StopThenLeft:
    """Route stops for the first ``stops`` steps (as while the mission is re-read), then LEFT."""

    def __init__(self, stops):
        self.stops = stops

    def command(self, telemetry, now_ns):
        if self.stops > 0:
            self.stops -= 1
            return Command(code=CommandCode.FOLLOW, t_mono_ns=now_ns, stop=True, reason=STOP_REASON)
        return Command(code=CommandCode.LEFT, t_mono_ns=now_ns)


@pytest.fixture
def drive(request):
    """(loop, view, step(n)): a drive loop with the live view serving it; ``step(n)`` runs n steps."""
    cfg = load_vehicle_config("sim", [])
    pol = Policy(DATA / "tiny_cil.onnx", cfg.policy)
    if not getattr(request, "param", True):  # as a model whose graph lacks the branches output
        pol.has_branches = False
        pol._out_names = ["controls", "speed_pred"]
    cam, clock = StillCamera(), [10 ** 9]
    view = LiveView(cfg, None, host="127.0.0.1", port=0, title="branches test")
    loop = DriveLoop(cam, pol, _StopThenLeft(3), DryRunLink(cfg, clock=lambda: clock[0], speed_mps=1.0),
                     clock=lambda: clock[0], config=cfg, status=lambda line: None, observers=[view])

    def step(n):
        for _ in range(n):
            clock[0] += 50_000_000
            cam.n, cam.t = cam.n + 1, clock[0] - 5_000_000
            loop.step()

    view.start()
    try:
        yield loop, view, step
    finally:
        view.close()


def _panel_at(browser, steps):
    browser.wait("return document.getElementById('steps').textContent === '%d'" % steps, 20)
    return browser.js(PANEL)


def test_route_stop_then_policy_step(browser, drive, artefacts):
    loop, view, step = drive
    step(3)  # three route stops
    browser.get(view.url)
    stop = _panel_at(browser, 3)
    browser.screenshot(artefacts / "live_route_stop.png")
    assert stop["note"] == "the policy did not run this step (route stop: %s)" % STOP_REASON
    assert stop["branches"] == []
    step(2)  # the route clears: the model runs
    ran = _panel_at(browser, 5)
    assert ran["note"] is None
    assert ran["branches"] == ["FOLLOW", "LEFT", "RIGHT", "STRAIGHT"] and ran["active"] == ["branch-LEFT"]


@pytest.mark.parametrize("drive", [False], indirect=True)
def test_model_without_branches_output(browser, drive):
    loop, view, step = drive
    step(3)
    browser.get(view.url)
    assert _panel_at(browser, 3)["note"].startswith("the policy did not run this step (route stop")
    step(2)
    ran = _panel_at(browser, 5)
    assert ran["note"] == "this model does not output its branches" and ran["branches"] == []
