"""The full protocol (issue 29): 25 pairs per task in every town (town2 included), ``--jobs N`` and
``--batch N`` giving the report ``--jobs 1`` gives, the batched policy's turn-taking, and progress lines that
a log file can hold."""
import io
import threading
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from firmware_bridge.errors import UserError
from inference.config import load_vehicle_config
from inference.policy import Policy
from inference.types import CommandCode
from sitl.batch import BatchedPolicy, rows_exact, run_batched
from sitl.bench import (
    SUITES,
    EpisodeSpec,
    Task,
    episode_groups,
    make_tasks,
    plan_episodes,
    run_bench,
    run_groups,
)
from sitl.cli import StatusLine, main, progress_text
from sitl.world import load_town

TINY = str(Path(__file__).resolve().parents[1] / "data" / "tiny_cil.onnx")
TIMING = ("wall_s", "cpu_s", "stage_ms")


def test_every_town_has_25_pairs_of_every_task_and_smaller_runs_keep_their_pairs():
    for name in ("town1", "town2", "town3", "town4"):
        town = load_town(name)
        tasks = make_tasks(town, "corl2017", 25, 0)
        assert {t: sum(x.name == t for x in tasks) for t in SUITES["corl2017"]} == {t: 25 for t in SUITES["corl2017"]}
        assert len({(t.name, t.start, t.goal) for t in tasks}) == 100
        for per_task in (1, 3, 5):  # the runs of record: pairs from the places a third and two thirds along
            assert not any(t.start.endswith("_h") or t.goal.endswith("_h") for t in make_tasks(town, "corl2017", per_task))
    town2 = [t for t in make_tasks(load_town("town2"), "corl2017", 25, 0) if t.name == "navigation_dynamic"]
    assert any(t.start.endswith("_h") or t.goal.endswith("_h") for t in town2)  # its spare places were needed


def test_groups_keep_a_tasks_weathers_together_whatever_the_jobs():
    task = [Task("straight", "t", "A%d" % i, "B%d" % i, 20.0, ()) for i in range(3)]
    plan = [EpisodeSpec(k, "t", w, task[i], 10 + i) for k, (w, i) in
            enumerate([(w, i) for w in ("w1", "w2") for i in range(3)])]  # report order: weather by weather
    groups = episode_groups(plan, 1)
    assert [[e.index for e in g] for g in groups] == [[0, 3], [1, 4], [2, 5]]  # one task, both weathers
    assert [[e.index for e in g] for g in episode_groups(plan, 4)] == [[0, 3, 1, 4], [2, 5]]
    assert sorted(e.index for g in groups for e in g) == list(range(6))


def test_jobs_and_batch_give_the_report_of_one_process():
    kw = dict(towns=["gen:3"], weathers=["clear_noon", "wet_cloudy_noon"], episodes_per_task=1, time_limit_s=4.0)
    seen, status = [], []
    one = run_bench(TINY, **kw, progress=seen.append, status=status.append)
    two = run_bench(TINY, **kw, jobs=2, batch=3)
    assert len(one.episodes) == 8 and len(seen) == 8
    assert [s.done for s in status] == list(range(1, 9)) and status[-1].total == 8 and status[-1].eta_s == pytest.approx(0.0, abs=1e-6)
    for a, b in zip(one.episodes, two.episodes):
        da, db = asdict(a), asdict(b)
        assert {k: v for k, v in da.items() if k not in TIMING} == {k: v for k, v in db.items() if k not in TIMING}
    assert one.traces == two.traces  # every step of every episode
    assert two.run["jobs"] == 2 and two.run["batch"] == 3 and two.run["batch_rows_exact"] is True
    assert one.towns == two.towns and one.towns["gen:3"]["split"] == "training"
    assert two.elapsed_s > 0 and two.drive_wall_s > 0
    assert "8 episodes in" in two.to_markdown() and "towns: gen:3 (training)" in two.to_markdown()


def test_the_report_says_which_vehicle_and_settings_it_ran_with():
    """A governor-off run shows from its own files that the governor was off (bench.json's run, bench.md)."""
    rep = run_bench(TINY, towns=["gen:3"], tasks=["straight"], episodes_per_task=1, time_limit_s=4.0,
                    overrides=["governor.enabled=false"])
    assert rep.run["vehicle"] == "sim" and rep.run["overrides"] == ["governor.enabled=false"]
    assert rep.run["tasks"] == ["straight"] and rep.run["time_limit_s"] == 4.0
    assert "vehicle `sim`; --set `governor.enabled=false`" in rep.to_markdown()
    assert rep.to_json()["run"]["overrides"] == ["governor.enabled=false"]


def test_plan_is_the_serial_order():
    plan = plan_episodes(["town1"], ["clear_noon", "wet_noon"], episodes_per_task=1)
    assert [(e.weather, e.task.name, e.seed) for e in plan][:5] == [
        ("clear_noon", "straight", 0), ("clear_noon", "one_turn", 1), ("clear_noon", "navigation", 2),
        ("clear_noon", "navigation_dynamic", 3), ("wet_noon", "straight", 0)]


class _Counter:
    running = 0
    most = 0
    lock = threading.Lock()


class _FakeEpisode:
    """Calls predict ``n`` times with its own images, with steps without a policy run in between."""

    def __init__(self, client, k: int, n: int, shape) -> None:
        self.client, self.k, self.n, self.shape = client, k, n, shape
        self.cpu_time = None

    def run(self):
        out = []
        rng = np.random.default_rng(self.k)
        for i in range(self.n):
            with _Counter.lock:
                _Counter.running += 1
                _Counter.most = max(_Counter.most, _Counter.running)
            x = rng.uniform(0, 1, self.shape).astype(np.float32)
            skip = i % 3 == 1  # a step where the drive loop does not run the policy (a stale frame)
            with _Counter.lock:
                _Counter.running -= 1
            if not skip:
                code = CommandCode(2 + (self.k + i) % 4)
                out.append((x, 0.5 * i, code, self.client.predict(x, 0.5 * i, code)))
        return out


def test_batched_episodes_take_turns_and_get_what_single_runs_give():
    cfg = load_vehicle_config("sim", ['policy.providers=["CPUExecutionProvider"]', "policy.intra_op_threads=1"])
    policy = Policy(TINY, cfg.policy)
    assert rows_exact(policy)
    lengths = [7, 2, 11, 5]  # they finish at different times: the batch shrinks
    done = run_batched(lambda client, k: _FakeEpisode(client, k, lengths[k], policy.meta.image_shape), 4, policy)
    assert _Counter.most == 1  # never two episodes running at once
    for ep, out in done:
        assert callable(ep.cpu_time) and ep.cpu_time() >= 0.0
        for x, speed, code, pred in out:
            want = policy.predict(x, speed, code)
            assert (pred.steer, pred.gas, pred.brake, pred.speed_pred_mps, pred.branch) == \
                (want.steer, want.gas, want.brake, want.speed_pred_mps, want.branch)
    bp = BatchedPolicy(policy)
    c = bp.client()
    with pytest.raises(ValueError, match="outside the CARLA codes"):
        c.predict(np.zeros(policy.meta.image_shape, np.float32), 0.0, 7)


def test_bad_jobs_batch_and_a_dead_worker_are_one_line(capsys):
    with pytest.raises(UserError, match="--jobs 0"):
        run_bench(TINY, jobs=0)
    with pytest.raises(UserError, match="one firmware runs at a time"):
        run_bench(TINY, ardupilot="/bin/false", jobs=2)
    group = plan_episodes(["town1"], ["clear_noon"], episodes_per_task=1, tasks=["straight"])
    with pytest.raises(UserError, match="no such vehicle config"):
        run_groups([group], 1, 1, dict(model_path=TINY, vehicle="no_such_vehicle"), lambda *a: None)
    assert main(["bench", "--model", TINY, "--jobs", "0", "--out", "/tmp/never"]) == 2
    assert "--jobs 0" in capsys.readouterr().err


def test_progress_is_plain_lines_off_a_terminal_and_redrawn_on_one():
    from sitl.bench import Progress

    log = io.StringIO()
    line = StatusLine(log)
    line.show(progress_text(Progress(3, 600, 75.0, 4000.0)))
    line.clear()
    line.show(progress_text(Progress(600, 600, 1190.0, 0.0)))
    assert log.getvalue() == ("sitl bench: 3/600 episodes (0%), 1m15s, ETA 1h06m\n"
                              "sitl bench: 600/600 episodes (100%), 19m50s, ETA 0m00s\n")

    class Tty(io.StringIO):
        def isatty(self):
            return True

    tty = Tty()
    line = StatusLine(tty)
    line.show("a")
    line.show("b")
    line.clear()
    assert tty.getvalue() == "\r\x1b[Ka\r\x1b[Kb\r\x1b[K"


def test_bench_cli_progress_lines_in_a_log(tmp_path, capsys):
    rc = main(["bench", "--model", TINY, "--towns", "town1", "--weathers", "clear_noon", "--tasks", "straight",
               "--episodes-per-task", "2", "--time-limit", "2", "--out", str(tmp_path / "b")])
    assert rc == 0
    err = capsys.readouterr().err
    assert "\r" not in err
    lines = [x for x in err.splitlines() if x.startswith("sitl bench: ")]
    assert [x.split(" episodes")[0] for x in lines] == ["sitl bench: 1/2", "sitl bench: 2/2"]
    assert "ETA" in lines[0]
