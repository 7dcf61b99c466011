"""The thesis's full protocol for one town, timed: 25 start/goal pairs per CoRL 2017 task x 6 weathers = 600
episodes of the bundled model, ``--jobs 2 --batch 6``, against issue 29's target of 20 minutes here.

  python -m bench.run --only sitl_protocol        (the whole protocol: tens of minutes)

Rows: ``full_protocol`` = wall time of the run (setup, every process), seconds per episode, the workers' CPU
time per episode, the simulated driving time, and the time 600 episodes take at that rate against the
target; ``success`` = the run's success rate with its 95% Wilson interval (what the protocol is for). The
run's own report (bench.json and bench.md, no trajectory pages) goes to bench/results/protocol_<town>/.
The ``sitl bench`` command it runs is in the row (``command``), to repeat it by hand.
"""
import json
import resource
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BUNDLED = ROOT / "models" / "zoo" / "cil_sim.onnx"
TARGET_S_PER_600 = 1200.0  # issue 29: the full protocol for one town (600 episodes) in at most 20 minutes


def run(town: str = "town1", per_task: int = 25, weathers: str = "all", jobs: int = 2, batch: int = 6,
        model: Path = BUNDLED, out: Path = ROOT / "bench" / "results"):
    import logging

    from sitl.bench import run_bench
    from sitl.stats import fmt_rate
    from sitl.weather import parse_weathers

    logging.getLogger("firmware_bridge.link").setLevel(logging.ERROR)
    names = [w.name for w in parse_weathers(weathers)]
    command = ("sitl bench --model %s --towns %s --weathers %s --episodes-per-task %d --jobs %d --batch %d --out DIR"
               % (model.relative_to(ROOT) if model.is_relative_to(ROOT) else model, town, weathers, per_task, jobs,
                  batch))
    cpu0, kids0 = time.process_time(), resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    rep = run_bench(str(model), towns=[town], weathers=names, episodes_per_task=per_task, jobs=jobs, batch=batch)
    wall = time.perf_counter() - t0
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = time.process_time() - cpu0 + (kids.ru_utime - kids0.ru_utime) + (kids.ru_stime - kids0.ru_stime)
    n = len(rep.episodes)
    ok = sum(e.success for e in rep.episodes)
    folder = out / ("protocol_%s" % town.replace(":", "_"))
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "bench.json").write_text(json.dumps(rep.to_json(), indent=2) + "\n", encoding="utf-8")
    (folder / "bench.md").write_text(rep.to_markdown() + "\n`%s`, %.0f s wall\n" % (command, wall), encoding="utf-8")
    per_600 = wall * 600.0 / max(1, n)
    return [{"name": "full_protocol", "town": town, "episodes": n, "jobs": jobs, "batch": batch, "wall_s": wall,
             "s_per_episode": wall / max(1, n), "cpu_s_per_episode": cpu / max(1, n),
             "sim_s": sum(e.sim_s for e in rep.episodes), "seconds_per_600": per_600, "target": TARGET_S_PER_600,
             "met": per_600 <= TARGET_S_PER_600, "command": command},
            {"name": "full_protocol_success", "town": town, "episodes": n, "success": ok, "rate": fmt_rate(ok, n),
             "mean_pace": rep.mean_pace(), "report": str(folder.relative_to(ROOT) if folder.is_relative_to(ROOT)
                                                         else folder)}]
