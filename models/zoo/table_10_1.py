"""Thesis Table 10-1 layout from ``sitl bench`` reports: one block of rows per model, a row per task, a column
per condition (T1 = town1, the training town; T2 = town2; T3 = town3, new geometry and looks; W1 = training
weathers, W2 = the held-out ones). A cell: success rate (successes/episodes), then the pace over the
successful episodes (expert time / policy time; "-" without a success) and the speed ratio over all of them
(policy route progress per second / the expert's mean speed on the same episodes).

  .venv/bin/python models/zoo/table_10_1.py cil_sim=bench_cil/bench.json supercam=bench_sc/bench.json [...]

Several reports of one model (e.g. one per town) are merged: ``supercam=a.json,b.json``.
"""
import json
import sys
from typing import Dict, List

from sitl.weather import TEST_WEATHERS, TRAIN_WEATHERS

TASKS = ("straight", "one_turn", "navigation", "navigation_dynamic")
CONDITIONS = (("T1W1", "town1", "train"), ("T1W2", "town1", "test"), ("T2W1", "town2", "train"),
              ("T2W2", "town2", "test"), ("T3W1", "town3", "train"), ("T3W2", "town3", "test"))


def _condition(town: str, weather: str) -> str:
    split = "train" if weather in TRAIN_WEATHERS else "test" if weather in TEST_WEATHERS else "?"
    return next((name for name, t, s in CONDITIONS if t == town and s == split), "")


def cell(eps: List[Dict]) -> str:
    if not eps:
        return ""
    ok = [e for e in eps if e["success"]]
    paces = [e["pace"] for e in ok if e.get("pace") is not None]
    ratios = [e["mean_speed_mps"] / e["expert_mean_speed_mps"] for e in eps
              if e.get("mean_speed_mps") is not None and e.get("expert_mean_speed_mps")]
    pace = "%.2f" % (sum(paces) / len(paces)) if paces else "-"
    ratio = "%.2f" % (sum(ratios) / len(ratios)) if ratios else "-"
    return "%d%% (%d/%d) · %s / %s" % (round(100.0 * len(ok) / len(eps)), len(ok), len(eps), pace, ratio)


def table(models: Dict[str, List[Dict]]) -> str:
    used = [c for c in CONDITIONS if any(_condition(e["town"], e["weather"]) == c[0]
                                         for eps in models.values() for e in eps)]
    lines = ["| model | task | " + " | ".join(c[0] for c in used) + " |",
             "|---|---|" + "---|" * len(used)]
    for name, eps in models.items():
        for task in TASKS:
            row = [cell([e for e in eps if e["task"] == task and _condition(e["town"], e["weather"]) == c[0]])
                   for c in used]
            lines.append("| %s | %s | %s |" % (name, task, " | ".join(row)))
    return "\n".join(lines)


def main(argv: List[str]) -> int:
    models: Dict[str, List[Dict]] = {}
    for arg in argv:
        name, _, paths = arg.partition("=")
        for path in paths.split(","):
            with open(path, encoding="utf-8") as f:
                models.setdefault(name, []).extend(json.load(f)["episodes"])
    print(table(models))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
