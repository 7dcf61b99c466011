"""Shadow mode in the simulator (issue 32): the expert drives by radio, the bundled model shadows; the report
has per-command agreement, and a NaN model and a badly offset one are flagged. No override leaves."""
import dataclasses
from pathlib import Path

import pytest

from inference.config import load_vehicle_config
from inference.policy import Policy
from sitl.shadow_sim import shadow_episode
from sitl.tasks import make_tasks
from sitl.weather import get_weather
from sitl.world import load_town

ROOT = Path(__file__).resolve().parents[2]
BUNDLED = ROOT / "models" / "zoo" / "cil_sim.onnx"
NAN = ROOT / "tests" / "data" / "probe_nan_always.onnx"


class Offset:
    """A model whose steering is off by ``by`` everywhere (a camera mounted askew, a trim baked in)."""

    def __init__(self, policy, by):
        self.policy, self.by, self.meta = policy, by, policy.meta

    def predict(self, image, speed_mps, command):
        p = self.policy.predict(image, speed_mps, command)
        return dataclasses.replace(p, steer=max(-1.0, min(1.0, p.steer + self.by)))


@pytest.fixture(scope="module")
def world():
    if not BUNDLED.is_file():
        pytest.skip("models/zoo/cil_sim.onnx missing")
    cfg = load_vehicle_config("sim", ['policy.providers=["CPUExecutionProvider"]', "policy.warmup_runs=1"])
    town = load_town("town1")
    task = next(t for t in make_tasks(town, "corl2017", per_task=3) if t.name == "one_turn")
    return cfg, town, get_weather("clear_noon"), task


def _run(world, tmp_path, policy, name):
    cfg, town, weather, task = world
    return shadow_episode(town, weather, task, policy, cfg, tmp_path / name, model_name=name)


def test_the_bundled_model_shadowing_the_expert_agrees_and_nothing_is_sent(world, tmp_path):
    cfg = world[0]
    doc = _run(world, tmp_path, Policy(BUNDLED, cfg.policy), "bundled")
    assert doc["outcome"] == "goal"  # the expert drove it there by radio
    assert doc["steps_with_an_override"] == 0  # the autopilot never held an override from the companion
    assert doc["compared"] > 100 and set(doc["per_command"]) >= {"FOLLOW"}
    turn = [c for c in doc["per_command"] if c in ("LEFT", "RIGHT")]
    assert turn, doc["per_command"]  # a one_turn route: the turn's branch is measured too
    for name, c in doc["per_command"].items():
        if c["steps"] >= 20:
            assert c["steer_agreement"] >= 0.7 and abs(c["steer_bias"]) < 0.1, (name, c)
    assert doc["faults"] == {} and doc["ready"], doc["verdict"]
    assert (tmp_path / "bundled" / "report.html").is_file() and (tmp_path / "bundled" / "summary.json").is_file()


def test_a_nan_model_is_flagged(world, tmp_path):
    if not NAN.is_file():
        pytest.skip("probe model missing")
    doc = _run(world, tmp_path, Policy(NAN, world[0].policy), "nan")
    assert doc["outcome"] == "goal" and doc["faults"].get("non-finite output", 0) > 100
    assert not doc["ready"] and any("do not engage" in v for v in doc["verdict"])


def test_a_badly_offset_model_is_flagged(world, tmp_path):
    doc = _run(world, tmp_path, Offset(Policy(BUNDLED, world[0].policy), 0.35), "offset")
    assert doc["outcome"] == "goal" and not doc["ready"]
    assert any("further right than the human" in v for v in doc["verdict"]), doc["verdict"]
