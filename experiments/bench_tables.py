"""Merge ``sitl bench`` reports of one model (runs split by town or weather) and print the README's table.

  .venv/bin/python experiments/bench_tables.py --out PREFIX a/bench.json b/bench.json ...   # PREFIX.{json,md}
  .venv/bin/python experiments/bench_tables.py a/bench.json ...                          # the table only

The merged report is ``sitl.bench.BenchReport``'s (the same bench.json/bench.md a single run writes, without
the per-episode trajectory pages); its ``created`` is the earliest of the parts'. The table has a row per
condition (town x training / held-out weathers) and a column per task; a cell is the success rate
(successes/episodes) and the mean pace of the successful episodes (expert time / policy time).
"""
import argparse
import json
import sys
from dataclasses import fields
from pathlib import Path
from typing import Dict, List

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sitl.bench import BenchReport, EpisodeResult  # noqa: E402
from sitl.weather import TEST_WEATHERS, TRAIN_WEATHERS  # noqa: E402

TASKS = ("straight", "one_turn", "navigation", "navigation_dynamic")
TOWN_NAMES = {"town1": "training town (town1)", "town2": "new town (town2)", "town3": "new town (town3)"}


def merge(paths: List[str]) -> BenchReport:
    parts = [json.loads(Path(p).read_text(encoding="utf-8")) for p in paths]
    if len({p["model"] for p in parts}) != 1 or len({p["suite"] for p in parts}) != 1:
        raise SystemExit("bench_tables: the reports are of different models or suites: %s" % ", ".join(paths))
    names = {f.name for f in fields(EpisodeResult)}
    rep = BenchReport(model=parts[0]["model"], suite=parts[0]["suite"], autopilot=parts[0].get("autopilot", ""),
                      created=min(p["created"] for p in parts))
    for p in parts:
        rep.episodes += [EpisodeResult(**{k: v for k, v in e.items() if k in names}) for e in p["episodes"]]
    return rep


def condition_table(rep: BenchReport) -> str:
    rows: Dict[tuple, List[EpisodeResult]] = {}
    for e in rep.episodes:
        split = "training weathers" if e.weather in TRAIN_WEATHERS else "new weathers" if e.weather in TEST_WEATHERS \
            else e.weather
        rows.setdefault((e.town, split), []).append(e)
    out = ["| condition | " + " | ".join(TASKS) + " |", "|---|" + "---|" * len(TASKS)]
    for town, split in sorted(rows, key=lambda k: (k[0], k[1] != "training weathers")):
        cells = []
        for task in TASKS:
            eps = [e for e in rows[(town, split)] if e.task == task]
            ok = [e for e in eps if e.success]
            paces = [e.pace for e in ok if e.pace is not None]
            cells.append("-" if not eps else "%.0f%% (%d/%d), pace %s" % (
                100.0 * len(ok) / len(eps), len(ok), len(eps), "%.2f" % (sum(paces) / len(paces)) if paces else "-"))
        out.append("| %s, %s | %s |" % (TOWN_NAMES.get(town, town), split, " | ".join(cells)))
    eps = rep.episodes
    outcomes = {o: sum(e.outcome == o for e in eps) for o in ("success", "offroad", "collision", "timeout", "stopped")}
    paces = [e.pace for e in eps if e.success and e.pace is not None]
    expert_col = sum(e.expert_outcome == "collision" for e in eps)
    expert_ok = sum(e.expert_outcome == "success" for e in eps)
    speed = sum(e.mean_speed_mps for e in eps) / max(1, len(eps))
    expert_speed = [e.expert_mean_speed_mps for e in eps if e.expert_mean_speed_mps]
    out += ["", "%d episodes: %s; mean pace %s (min %s); speed %.2f m/s vs the expert's %s m/s; the expert: "
            "%d success, %d collision" % (
                len(eps), ", ".join("%d %s" % (n, o) for o, n in outcomes.items()),
                "%.2f" % (sum(paces) / len(paces)) if paces else "-", "%.2f" % min(paces) if paces else "-", speed,
                "%.2f" % (sum(expert_speed) / len(expert_speed)) if expert_speed else "-", expert_ok, expert_col)]
    return "\n".join(out)


def main(argv: List[str] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("reports", nargs="+", help="bench.json files of one model")
    p.add_argument("--out", help="write the merged report to OUT.json and OUT.md")
    a = p.parse_args(argv)
    rep = merge(a.reports)
    if a.out:
        out = Path(a.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_name(out.name + ".json").write_text(json.dumps(rep.to_json(), indent=2) + "\n", encoding="utf-8")
        out.with_name(out.name + ".md").write_text(rep.to_markdown(), encoding="utf-8")
    print(condition_table(rep))
    return 0


if __name__ == "__main__":
    sys.exit(main())
