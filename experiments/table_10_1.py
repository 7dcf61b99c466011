"""Thesis Table 10-1 layout from ``sitl bench`` reports: one block of rows per model, a row per task, a column
per condition (T1 = town1, the training town; T2 = town2; T3 = town3, new geometry and looks; W1 = training
weathers, W2 = the held-out ones). A cell: success rate (successes/episodes), then the pace over the
successful episodes (expert time / policy time; "-" without a success) and the speed ratio over all of them
(policy route progress per second / the expert's mean speed on the same episodes).

  .venv/bin/python experiments/table_10_1.py cil_sim=bench_cil/bench.json supercam=bench_sc/bench.json [...]
  .venv/bin/python experiments/table_10_1.py --weathers clear_noon,wet_cloudy_noon \\
      cil_sim=experiments/reports/cil_sim/bench_corl2017.json,experiments/reports/cil_sim/bench_town3.json supercam=...
  .venv/bin/python experiments/table_10_1.py --out experiments/reports/supercam/table_10_1.md \\
      cil_sim='experiments/reports/supercam/bench/cil_*.json' supercam_lstm_attn_sim='experiments/reports/supercam/bench/sc_*.json'

Several reports of one model (e.g. one per town) are merged: ``supercam=a.json,b.json`` or a quoted glob. An
episode (task, town, weather, start, goal) that two reports of one model both hold counts once (the later one).
"""
import argparse
import glob
import json
import sys
from collections import OrderedDict
from typing import Dict, List

from sitl.weather import TEST_WEATHERS, TRAIN_WEATHERS

TASKS = ("straight", "one_turn", "navigation", "navigation_dynamic")
CONDITIONS = (("T1W1", "town1", "train"), ("T1W2", "town1", "test"), ("T2W1", "town2", "train"),
              ("T2W2", "town2", "test"), ("T3W1", "town3", "train"), ("T3W2", "town3", "test"))
HEADERS = {"T1W1": "T1W1 training town+weathers", "T1W2": "T1W2 new weathers", "T2W1": "T2W1 new town",
           "T2W2": "T2W2 new town+weathers", "T3W1": "T3W1 town3", "T3W2": "T3W2 town3+new weathers"}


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


def failures(eps: List[Dict]) -> str:
    """'2 collision, 1 offroad' over the episodes that did not succeed ('' when none failed)."""
    counts: Dict[str, int] = {}
    for e in eps:
        if not e["success"]:
            counts[e["outcome"]] = counts.get(e["outcome"], 0) + 1
    return ", ".join("%d %s" % (n, k) for k, n in sorted(counts.items()))


def table(models: Dict[str, List[Dict]]) -> str:
    used = [c for c in CONDITIONS if any(_condition(e["town"], e["weather"]) == c[0]
                                         for eps in models.values() for e in eps)]
    lines = ["| model | task | " + " | ".join(HEADERS[c[0]] for c in used) + " |",
             "|---|---|" + "---|" * len(used)]
    for name, eps in models.items():
        for task in list(TASKS) + ["all"]:
            row = [cell([e for e in eps if (task == "all" or e["task"] == task)
                         and _condition(e["town"], e["weather"]) == c[0]]) for c in used]
            lines.append("| %s | %s | %s |" % (name, "**all**" if task == "all" else task, " | ".join(row)))
    return "\n".join(lines)


def summary(models: Dict[str, List[Dict]]) -> str:
    """One line per model and condition: weathers, episodes, and how the failures ended."""
    out = []
    for name, eps in models.items():
        for c, _, _ in CONDITIONS:
            sel = [e for e in eps if _condition(e["town"], e["weather"]) == c]
            if sel:
                weathers = sorted({e["weather"] for e in sel})
                out.append("- %s %s (%s): %d episodes; failures: %s" % (name, c, ", ".join(weathers), len(sel),
                                                                        failures(sel) or "none"))
    return "\n".join(out)


def load(specs: List[str]) -> Dict[str, List[Dict]]:
    models: Dict[str, OrderedDict] = {}
    for arg in specs:
        name, sep, paths = arg.partition("=")
        if not sep or not name or not paths:
            raise SystemExit("table_10_1.py: %r is not NAME=REPORT.json[,REPORT2.json|GLOB]" % arg)
        files: List[str] = []
        for path in paths.split(","):
            found = sorted(glob.glob(path)) if any(ch in path for ch in "*?[") else [path]
            if not found:
                raise SystemExit("table_10_1.py: no bench report matches %r" % path)
            files += found
        eps = models.setdefault(name, OrderedDict())
        for path in files:
            try:
                with open(path, encoding="utf-8") as f:
                    report = json.load(f)
            except (OSError, ValueError) as exc:
                raise SystemExit("table_10_1.py: cannot read bench report %s: %s" % (path, exc)) from None
            for e in report["episodes"]:
                eps[(e["task"], e["town"], e["weather"], e["start"], e["goal"])] = e
    return {k: list(v.values()) for k, v in models.items()}


def main(argv: List[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("models", nargs="+", help="NAME=REPORT.json[,REPORT2.json] or NAME='GLOB'")
    p.add_argument("--out", help="also write the table (and the failure summary) to this markdown file")
    p.add_argument("--weathers", default="",
                   help="comma list: keep only these weathers' episodes (e.g. a full run of record's "
                        "clear_noon,wet_cloudy_noon); default all")
    args = p.parse_args(argv)
    models = load(args.models)
    keep = {w.strip() for w in args.weathers.split(",") if w.strip()}
    if keep:
        models = {k: [e for e in v if e["weather"] in keep] for k, v in models.items()}
    text = table(models) + "\n\n" + summary(models) + "\n"
    sys.stdout.write(text)
    if args.out:
        with open(args.out, "w", encoding="utf-8") as f:
            f.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
