"""Regenerate docs/results.md from the stored benchmark reports (``make results``).

  .venv/bin/python -m experiments.results              # writes docs/results.md
  .venv/bin/python -m experiments.results --check      # exit 1 when docs/results.md is not what it would write

Every table on the page is computed here from ``sitl bench`` reports (bench.json) stored under
``experiments/reports/``; the page is never edited by hand. Each section names the command that produced
its reports. Success rates carry their 95 % Wilson interval (``sitl.stats.wilson``): 3 episodes a cell
cannot rank two models, and the intervals say so. A section whose reports are absent says what to run.
"""
import argparse
import glob
import json
import sys
from collections import OrderedDict
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from sitl.stats import wilson  # noqa: E402
from sitl.weather import TEST_WEATHERS  # noqa: E402

REPORTS = ROOT / "experiments" / "reports"
PAGE = ROOT / "docs" / "results.md"
TASKS = ("straight", "one_turn", "navigation", "navigation_dynamic")


def load(paths: Iterable[Path]) -> List[Dict]:
    """The episodes of every report in ``paths``, each tagged with its file."""
    out = []
    for p in paths:
        doc = json.loads(Path(p).read_text())
        for e in doc["episodes"]:
            out.append(dict(e, _file=str(Path(p).relative_to(ROOT))))
    return out


def rate(k: int, n: int) -> str:
    if n == 0:
        return "-"
    lo, hi = wilson(k, n)
    return "%d/%d (%.0f-%.0f %%)" % (k, n, 100 * lo, 100 * hi)


def _pace(eps: Sequence[Dict]) -> str:
    paces = [e["pace"] for e in eps if e.get("pace") is not None]
    return "%.2f" % (sum(paces) / len(paces)) if paces else "-"


def split_of(weather: str) -> str:
    return "test weathers" if weather in TEST_WEATHERS else "training weathers"


def town_group(town: str) -> str:
    """The column a town's episodes go to: the generated held-out towns are one column, each hand-made town its own."""
    return "held-out generated towns" if town.startswith("gen:") else town


def cell_table(episodes: Sequence[Dict], rows: Sequence[str] = TASKS, row_key: str = "task") -> str:
    """Rows = tasks, columns = (town, weather split): successes with the interval, then mean pace over the
    successes, collisions; a last row over every task; the expert on the same episodes below."""
    cols: OrderedDict[Tuple[str, str], List[Dict]] = OrderedDict()
    order = lambda e: (e["town"].startswith("gen:"), town_group(e["town"]),  # noqa: E731
                       split_of(e["weather"]) != "training weathers")
    for e in sorted(episodes, key=order):
        cols.setdefault((town_group(e["town"]), split_of(e["weather"])), []).append(e)
    head = "| %s | %s |" % (row_key, " | ".join("%s, %s" % c for c in cols))
    lines = [head, "|" + "---|" * (len(cols) + 1)]

    def cell(eps: List[Dict]) -> str:
        k = sum(1 for e in eps if e["outcome"] == "success")
        coll = sum(1 for e in eps if e["outcome"] == "collision")
        return "%s · pace %s%s" % (rate(k, len(eps)), _pace(eps), " · %d coll." % coll if coll else "")

    for r in list(rows) + ["all"]:
        cells = [cell([e for e in eps if r == "all" or e[row_key] == r]) for eps in cols.values()]
        lines.append("| %s | %s |" % ("**all**" if r == "all" else r, " | ".join(cells)))
    expert = []
    for eps in cols.values():
        k = sum(1 for e in eps if e.get("expert_outcome") == "success")
        coll = sum(1 for e in eps if e.get("expert_outcome") == "collision")
        expert.append("%s%s" % (rate(k, len(eps)), " · %d coll." % coll if coll else ""))
    lines.append("| the expert | %s |" % " | ".join(expert))
    return "\n".join(lines)


def failures(episodes: Sequence[Dict]) -> str:
    """The failed episodes by name; held-out ones only counted (docs/heldout.md: looking into a held-out
    episode's failure is the first step of a decision, and spends its seed)."""
    held = [e for e in episodes if e["town"].startswith("gen:")]
    out = []
    if held:
        routes = OrderedDict()  # the same start/goal pair runs in every weather: how many distinct routes
        for e in held:
            routes.setdefault((e["town"], e["task"], e["start"], e["goal"]), []).append(e["outcome"] == "success")
        counts = OrderedDict()
        for e in held:
            if e["outcome"] != "success":
                counts[e["outcome"]] = counts.get(e["outcome"], 0) + 1
        out.append(
            "Held-out generated towns: %d of %d episodes failed (%s), not listed here (looking into them would "
            "spend their seeds). The %d episodes are %d start/goal pairs, each in every weather: %d pairs "
            "succeeded in every weather, %d failed in every weather, so the weathers are far from independent "
            "draws and the column's interval is narrower than its %d distinct routes justify; "
            "by pairs, %s succeed in every weather." % (
                sum(counts.values()), len(held), ", ".join("%s %d" % kv for kv in counts.items()) or "none",
                len(held), len(routes), sum(all(v) for v in routes.values()),
                sum(not any(v) for v in routes.values()), len(routes),
                rate(sum(all(v) for v in routes.values()), len(routes))))
    bad = [e for e in episodes if e["outcome"] != "success" and not e["town"].startswith("gen:")]
    if not bad:
        return " ".join(out + ["No failed episode%s." % (" elsewhere" if held else "")])
    return " ".join(out) + (" " if out else "") + "Failed: " + "; ".join("%s %s %s %s -> %s (%s at %.0f of %.0f m)" % (
        e["town"], e["weather"], e["task"], e["start"], e["goal"], e["outcome"], e.get("progress_m", 0.0),
        e.get("route_length_m", 0.0)) for e in bad) + "."


def walls(paths: Sequence[Path]) -> str:
    """How long each report took here, as it recorded (wall s, --jobs, --batch)."""
    got = []
    for p in paths:
        doc = json.loads(Path(p).read_text())
        if doc.get("elapsed_s"):
            run = doc.get("run") or {}
            got.append("%.0f s" % doc["elapsed_s"] + (" (--jobs %s --batch %s)" % (run["jobs"], run["batch"])
                                                       if "jobs" in run else ""))
    return ", taking %s wall" % ", ".join(got) if got else ""


def sources(paths: Sequence[Path]) -> str:
    return ", ".join("`%s`" % Path(p).relative_to(ROOT) for p in paths)


def section(title: str, paths: Sequence[Path], command: str, intro: str = "", rows: Sequence[str] = TASKS,
            missing: str = "") -> str:
    out = ["## " + title, ""]
    if intro:
        out += [intro, ""]
    if not paths:
        out += [missing or "No report stored yet. Run `%s`." % command, ""]
        return "\n".join(out)
    eps = load(paths)
    out += ["Command: `%s`. Reports: %s (%d episodes)%s." % (command, sources(paths), len(eps), walls(paths)), "",
            cell_table(eps, rows), "", failures(eps), ""]
    return "\n".join(out)


def files(*patterns: str) -> List[Path]:
    got: List[Path] = []
    for pat in patterns:
        got += [Path(p) for p in sorted(glob.glob(str(REPORTS / pat)))]
    return got


def models_table(groups: "OrderedDict[str, List[Path]]", weathers: Sequence[str] = ()) -> str:
    """Table 10-1's shape: a row per model, a column per (town, weather split), the success with its interval;
    only ``weathers`` where given (the episodes every model ran)."""
    per_model = OrderedDict((m, [e for e in load(ps) if not weathers or e["weather"] in weathers])
                            for m, ps in groups.items() if ps)
    if not per_model:
        return ""
    cols = sorted({(e["town"], split_of(e["weather"])) for eps in per_model.values() for e in eps},
                  key=lambda c: (c[0], c[1] != "training weathers"))
    lines = ["| model | %s |" % " | ".join("%s, %s" % c for c in cols), "|" + "---|" * (len(cols) + 1)]
    for m, eps in per_model.items():
        cells = []
        for c in cols:
            cell = [e for e in eps if (e["town"], split_of(e["weather"])) == c]
            k = sum(1 for e in cell if e["outcome"] == "success")
            cells.append("%s · pace %s" % (rate(k, len(cell)), _pace(cell)) if cell else "-")
        lines.append("| %s | %s |" % (m, " | ".join(cells)))
    return "\n".join(lines)


# The camera-adaptation experiment (issue 30 item 4, experiments/reports/highcam/report.md): its stored reports
# are highcam/bench_SET_MODEL_VEHICLE.json, MODEL = untuned or the fine-tune made for that camera change.
ADAPT_SETS = (
    ("issue", "issue bench: town1, 3 pairs per task"),
    ("heldout", "held out when measured, spent since (heldout_spent.json): gen:1000100-1000105, 1 pair per task"),
    ("dev", "dev (the recipe's decisions): gen:900001-900003, 2 pairs per task"),
)
ADAPT_CAMERAS = (
    ("sim_highcam", "ft_highcam", "sim_highcam (0.40 m high, 22° down, 85° FOV), the camera the recipe was judged on"),
    ("sim_lowwide", "ft_lowwide", "sim_lowwide (0.22 m high, 10° down, 115° FOV), chosen before its runs and "
                                  "never tuned on"),
)
ADAPT_COMMANDS = """\
sitl collect --vehicle V --town town1 --weathers clear_noon,wet_noon --episodes 40 --fps 10 --cover \\
    --skip-bench-routes 3 --seed 31 --out rec/town1_cover
sitl collect --vehicle V --town town1 --weathers clear_noon,wet_noon --episodes 16 --fps 10 --traffic 6 \\
    --lead-cars 0.3 --skip-bench-routes 3 --seed 32 --out rec/town1_traffic
sitl collect --policy cil_sim.onnx --vehicle V --town town1 --weathers clear_noon,wet_noon --episodes 12 \\
    --cover --skip-bench-routes 3 --seed 35 --out rec/dagger_untuned
finetune select rec/town1_cover rec/town1_traffic rec/dagger_untuned --frames 700 --out sel.json
finetune --data sel.json --init cil_sim.onnx --out ft
sitl bench --model M --vehicle V --towns town1 --weathers clear_noon,wet_noon --episodes-per-task 3 \\
    --jobs 2 --batch 6
sitl bench --model M --vehicle V --towns gen:1000100,...,gen:1000105 --weathers clear_noon,wet_noon \\
    --episodes-per-task 1 --jobs 2 --batch 6"""


def _adapt_cell(eps: Optional[List[Dict]]) -> str:
    if eps is None:
        return "not run"
    k = sum(1 for e in eps if e["outcome"] == "success")
    return "%s · pace %s" % (rate(k, len(eps)), _pace(eps))


def adaptation_section() -> str:
    """Untuned against fine-tuned, on each new camera and on the original one, per episode set; the new
    camera's row says how many episodes the change lost and how many the fine-tune won back."""
    out = ["## Adapting to a new camera: 700 labelled frames (issue 30)", "",
           "The bundled model as it was on 2026-12-25 (`cil_sim.onnx` sha256 678fcc65..., trained on `sim`'s "
           "camera) driving a camera it was not trained on, untuned and after the shipped fine-tuning recipe: "
           "the new camera recorded by the expert with noise and by the model with the expert taking over, "
           "`finetune select` choosing 700 frames, labelled by the expert (the simulator's stand-in for a "
           "person labelling), `finetune` with its defaults (rehearsal of the model's own set, takeovers "
           "weighted 3). The bench's routes are kept out of every recording. Plan, runs and wall times: "
           "[experiments/reports/highcam/report.md](../experiments/reports/highcam/report.md). Commands "
           "(V = the new camera's vehicle config; the fine-tuned model, a separate file from the bundled one, is "
           "benched on V and on `sim`; `experiments/finetune_highcam.sh V WORK_DIR` runs them all):", "",
           "```", ADAPT_COMMANDS, "```", ""]
    used: List[Path] = []
    for camera, tuned, label in ADAPT_CAMERAS:
        def get(set_name: str, model: str, vehicle: str) -> Optional[List[Dict]]:
            p = REPORTS / "highcam" / ("bench_%s_%s_%s.json" % (set_name, model, vehicle))
            if not p.is_file():
                return None
            used.append(p)
            return load([p])
        lines = ["| set | camera | untuned | fine-tuned | lost by the change, won back |", "|---|---|---|---|---|"]
        for set_name, set_label in ADAPT_SETS:
            got = {(m, v): get(set_name, m, v) for m in ("untuned", tuned) for v in (camera, "sim")}
            if got[("untuned", camera)] is None and got[(tuned, camera)] is None:
                continue
            wins = {key: sum(1 for e in eps if e["outcome"] == "success") for key, eps in got.items() if eps}
            back = "-"
            if len(wins) == 4:
                lost = wins[("untuned", "sim")] - wins[("untuned", camera)]
                back = "%d lost, %d won back" % (lost, wins[(tuned, camera)] - wins[("untuned", camera)])
            for v, note in ((camera, back), ("sim", "")):
                lines.append("| %s | %s | %s | %s | %s |" % (set_label, "**%s** (new)" % v if v == camera else
                                                            "%s (original)" % v, _adapt_cell(got[("untuned", v)]),
                                                            _adapt_cell(got[(tuned, v)]), note))
        out += ["### " + label, ""]
        out += ["\n".join(lines) if len(lines) > 2 else "No report stored yet (experiments/reports/highcam/report.md "
                "says what to run).", ""]
    if used:
        out += ["Reports: %s." % sources(sorted(set(used))), ""]
    return "\n".join(out)


ROAD_TASKS = ("follow_car", "stopped_car", "person_crossing")


def road_users_table(groups: Sequence[Tuple[str, str]]) -> str:
    """A row per (label, report): follow_car's successes; for the stopped car and the person, how often the truck
    stopped for them, collided, and reached the goal (each with its interval)."""
    head = ["| model (post-processing) | follow_car: success | stopped_car: stopped for | collision | success "
            "| person_crossing: stopped for | collision | success |", "|" + "---|" * 8]
    lines = []
    for label, name in groups:
        path = REPORTS / "road_users" / name
        if not path.is_file():
            continue
        eps = load([path])
        cells = []
        for task in ROAD_TASKS:
            te = [e for e in eps if e["task"] == task]
            ok = sum(1 for e in te if e["outcome"] == "success")
            if task != "follow_car":
                cells.append(rate(sum(1 for e in te if e.get("encounter") == "stopped"), len(te)))
                cells.append(rate(sum(1 for e in te if e["outcome"] == "collision"), len(te)))
            cells.append(rate(ok, len(te)))
        lines.append("| %s | %s |" % (label, " | ".join(cells)))
    return "\n".join(head + lines) if lines else ""


def road_users_section() -> str:
    out = ["## Road users: a car ahead, a stopped car, a person crossing (issue 31)", "",
           "`sitl bench --suite road_users` (docs/road_users.md): one road user on a 30-150 m route with a turn. "
           "*Stopped for* = the truck met the stopped car or the person and stood still without touching it. "
           "No model reacts yet: the bundled model and the SuperCam stop for nobody. The fine-tuned candidates "
           "(`experiments/road_users_finetune.sh`, report: "
           "[experiments/reports/road_users/report.md](../experiments/reports/road_users/report.md)) are a first "
           "try, none shipped. With the governor off, follow_car's successes are mostly crawling, not following "
           "(the bundled model, which reacts to nothing, reaches 6 of 8 goals at pace 0.55).", ""]
    base = road_users_table([
        ("cil_sim (governor on)", "baseline_bundled.json"),
        ("cil_sim (governor off)", "baseline_bundled_nogov.json"),
        ("supercam_lstm_attn_sim (governor on)", "baseline_supercam.json"),
    ])
    if base:
        out += ["Shipped models, town1-town4 and gen:1000000 (governor off: town1 and town2), clear_noon and "
                "wet_cloudy_noon, 3 episodes per task: `sitl bench --model M --suite road_users --towns "
                "town1,town2,town3,town4,gen:1000000 --weathers clear_noon,wet_cloudy_noon --episodes-per-task 3 "
                "[--set governor.enabled=false]`.", "", base, ""]
    dev = road_users_table([("cil_sim (governor on)", "dev_bundled_ru.json"),
                            ("cil_sim (governor off)", "dev_bundled_ru_nogov.json")]
                           + [("ft%d (governor %s)" % (n, g), "dev_ft%d_ru%s.json" % (n, suffix))
                              for n in range(2, 7) for g, suffix in (("on", ""), ("off", "_nogov"))])
    if dev:
        out += ["Candidates on training towns only (town1, town4; clear_noon, wet_noon; 2 episodes per task): "
                "`sitl bench --model M --suite road_users --towns town1,town4 --weathers clear_noon,wet_noon "
                "--episodes-per-task 2 [--set governor.enabled=false]`.", "", dev, ""]
    if not base and not dev:
        out += ["No report stored yet. Run `experiments/road_users_finetune.sh`.", ""]
    return "\n".join(out)


def page() -> str:
    parts = ["# Results", "",
             "Generated by `make results` (`experiments/results.py`) from the `sitl bench` reports stored under",
             "`experiments/reports/`: do not edit by hand. A cell reads `successes/episodes (95 % Wilson interval)`,",
             "then the mean pace over the successes (the expert's time over the model's, same route, same traffic),",
             "then collisions. What is held out, and which results are spent, is in [heldout.md](heldout.md).",
             "Speed and memory are in `make bench`'s [bench/results/latest.md](../bench/results/latest.md).", ""]
    ror = files("cil_sim/bench_corl2017.json", "cil_sim/bench_town3.json", "cil_sim/bench_heldout_gen.json")
    parts.append(section(
        "Run of record: the bundled model, CoRL 2017 tasks",
        ror, "experiments/bench_cil_sim.sh",
        "The bundled `models/zoo/cil_sim.onnx` with the shipped sim configuration (the speed governor on), all "
        "six weathers (four training, two test). town1: the training town, 3 start/goal pairs per task. "
        "town2 and town3: 3 pairs per task; both were held out, and both are spent, because decisions were made "
        "on them (docs/heldout.md). Held-out generated towns: seeds 1000000-1000019, 1 pair per task in each "
        "weather (24 episodes a town), never used for training or for a decision."))
    for town in ("town1", "town2"):
        parts.append(section(
            "The full protocol in %s: 25 pairs per task, 6 weathers" % town,
            files("protocol/%s.json" % town),
            "FULL=1 experiments/bench_cil_sim.sh (sitl bench --towns %s --weathers all --episodes-per-task 25 "
            "--jobs 2 --batch 6)" % town,
            "The thesis's protocol: 600 episodes in the town."))
    table = models_table(OrderedDict([
        ("cil_sim", files("cil_sim/bench_corl2017.json", "cil_sim/bench_town3.json")),
        ("supercam_lstm_attn_sim", files("supercam/bench_sc_t*.json")),
    ]), weathers=("clear_noon", "wet_cloudy_noon"))
    parts += ["## Table 10-1: camera models on the same episodes", "",
              "Command: `experiments/table_10_1.py` over `sitl bench` runs of each model (3 pairs per task, "
              "clear_noon and wet_cloudy_noon). Which differences are real: `sitl bench compare A.json B.json`.", "",
              table or "No report stored yet.", ""]
    parts.append(adaptation_section())
    parts.append(road_users_section())
    return "\n".join(parts).rstrip() + "\n"


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true", help="exit 1 when docs/results.md is out of date")
    ap.add_argument("--out", default=str(PAGE))
    args = ap.parse_args(argv)
    text = page()
    out = Path(args.out)
    if args.check:
        if not out.is_file() or out.read_text() != text:
            print("results: %s is out of date: run make results" % out, file=sys.stderr)
            return 1
        return 0
    out.write_text(text)
    print("wrote %s" % out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
