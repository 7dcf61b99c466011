"""``finetune --check-sim``: a short closed-loop ``sitl bench`` of the model before and after fine-tuning.

finetune may not import sitl (ARCHITECTURE.md), so the bench runs as a child process
(``python -m sitl bench``) and its ``bench.json`` is read back. It drives the vehicle config the new data
was recorded with (its runs' ``meta.json`` "vehicle"), in the towns and weathers of that data, and, when the
original data was recorded with another vehicle config (the rehearsal set says which), that one too: the
first shows whether the fine-tune helped, the second whether it forgot.
"""
import json
import logging
import subprocess
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from inference.errors import UserError

log = logging.getLogger(__name__)

DEFAULT_EPISODES = 1  # per task, town and weather: 4 tasks x weathers episodes, a few minutes
# The child-process runner (subprocess.run); tests put a stand-in here.
run_process = subprocess.run


@dataclass(frozen=True)
class SimPlan:
    vehicles: List[str]  # first: the new data's
    towns: List[str]
    weathers: List[str]
    episodes_per_task: int


def data_conditions(run_dirs: Sequence[str]) -> Dict[str, List[str]]:
    """The most common vehicle, and every town / weather, in the runs' meta.json files."""
    vehicles: Counter = Counter()
    towns, weathers = [], []
    for d in run_dirs:
        try:
            meta = json.loads((Path(d) / "meta.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        if meta.get("vehicle"):
            vehicles[str(meta["vehicle"])] += 1
        for key, acc in (("town", towns), ("weather", weathers)):
            v = meta.get(key)
            if isinstance(v, str) and v and v not in acc:
                acc.append(v)
    return {"vehicle": [vehicles.most_common(1)[0][0]] if vehicles else [], "town": towns, "weather": weathers}


def plan(run_dirs: Sequence[str], old_vehicle: str = "", vehicle: str = "", weathers: str = "",
         episodes: int = DEFAULT_EPISODES) -> SimPlan:
    cond = data_conditions(run_dirs)
    first = vehicle or (cond["vehicle"][0] if cond["vehicle"] else "sim")
    vehicles = [first]
    if old_vehicle and old_vehicle != first:
        if known_vehicle(old_vehicle):
            vehicles.append(old_vehicle)
        else:
            log.warning("check-sim: the original data's vehicle %r is no vehicle config here: not benched", old_vehicle)
    towns = cond["town"] or ["town1"]
    wx = [w.strip() for w in weathers.split(",") if w.strip()] if weathers else (cond["weather"] or ["clear_noon"])
    if episodes < 1:
        raise UserError("--check-sim-episodes %d: give at least 1" % episodes)
    return SimPlan(vehicles, towns, wx, int(episodes))


def known_vehicle(name: str) -> bool:
    from inference.config import resolve_vehicle

    return resolve_vehicle(name).is_file()


def bench_command(model: Path, vehicle: str, p: SimPlan, out: Path) -> List[str]:
    return [sys.executable, "-m", "sitl", "bench", "--model", str(model), "--vehicle", vehicle,
            "--towns", ",".join(p.towns), "--weathers", ",".join(p.weathers),
            "--episodes-per-task", str(p.episodes_per_task), "--out", str(out)]


def run_bench(model: Path, vehicle: str, p: SimPlan, out: Path, runner=None) -> Dict[str, Any]:
    """Run one bench; returns {"vehicle", "success", "episodes", "rate", "per_task", "wall_s", "command"}."""
    cmd = bench_command(model, vehicle, p, out)
    t0 = time.perf_counter()
    log.info("check-sim: %s", " ".join(cmd[1:]))
    proc = (runner or run_process)(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        tail = (proc.stdout or "").strip().splitlines()[-1:] or ["no output"]
        raise UserError("--check-sim: sitl bench of %s failed (exit %d: %s): run the command in the report by "
                        "hand, or drop --check-sim" % (model, proc.returncode, tail[0]))
    doc = json.loads((out / "bench.json").read_text(encoding="utf-8"))
    return summarize_bench(doc, vehicle, wall, cmd)


def summarize_bench(doc: Dict[str, Any], vehicle: str, wall_s: float, cmd: Sequence[str]) -> Dict[str, Any]:
    per_task: Dict[str, List[int]] = {}
    for row in doc.get("table", []):
        acc = per_task.setdefault(row["task"], [0, 0])
        acc[0] += int(row["success"])
        acc[1] += int(row["episodes"])
    success = sum(v[0] for v in per_task.values())
    episodes = sum(v[1] for v in per_task.values())
    return {"vehicle": vehicle, "success": success, "episodes": episodes,
            "rate": success / episodes if episodes else 0.0, "per_task": per_task, "wall_s": round(wall_s, 1),
            "command": "sitl " + " ".join(cmd[3:])}


def check(before_model: Optional[Path], after_model: Path, p: SimPlan, out: Path,
          runner=None) -> Dict[str, Any]:
    """Bench both models on every planned vehicle; results under ``out/sim_{before,after}_{vehicle}``."""
    results: Dict[str, Any] = {"plan": {"vehicles": p.vehicles, "towns": p.towns, "weathers": p.weathers,
                                        "episodes_per_task": p.episodes_per_task}, "runs": []}
    for vehicle in p.vehicles:
        tag = Path(vehicle).stem
        row: Dict[str, Any] = {"vehicle": vehicle}
        for when, model in (("before", before_model), ("after", after_model)):
            try:
                row[when] = None if model is None else run_bench(model, vehicle, p,
                                                                 out / ("sim_%s_%s" % (when, tag)), runner)
            except UserError as exc:  # reported with the rest; train() exits non-zero after writing the report
                row[when] = {"error": str(exc)}
        results["runs"].append(row)
    return results


def report_lines(sim: Dict[str, Any]) -> List[str]:
    def cell(r: Optional[Dict[str, Any]]) -> str:
        if r is None:
            return "not run"
        if "error" in r:
            return "failed"
        return "%.0f%% (%d/%d)" % (100 * r["rate"], r["success"], r["episodes"])

    p = sim["plan"]
    lines = ["", "## Closed loop (--check-sim)", "",
             "`sitl bench`, %s, %s, %d episode(s) per task:" % (",".join(p["towns"]), ",".join(p["weathers"]),
                                                                p["episodes_per_task"]), "",
             "| vehicle | before | after |", "|---|---|---|"]
    for row in sim["runs"]:
        lines.append("| %s | %s | %s |" % (row["vehicle"], cell(row["before"]), cell(row["after"])))
    lines.append("")
    for row in sim["runs"]:
        for when in ("before", "after"):
            if row[when] is not None and "error" in row[when]:
                lines.append("- %s, %s: %s" % (row["vehicle"], when, row[when]["error"]))
            elif row[when] is not None:
                lines.append("- %s, %s (%.0f s): `%s`" % (row["vehicle"], when, row[when]["wall_s"],
                                                         row[when]["command"]))
    return lines


def warnings(sim: Optional[Dict[str, Any]]) -> List[str]:
    """The failed benches, then one line per vehicle where the fine-tuned model succeeded in fewer episodes
    than the initial one."""
    return errors(sim) + worse(sim)


def worse(sim: Optional[Dict[str, Any]]) -> List[str]:
    """One line per vehicle where the fine-tuned model succeeded in fewer episodes than the initial one
    (the closed-loop half of finetune's gate)."""
    out = []
    for row in (sim or {}).get("runs", []):
        b, a = row["before"], row["after"]
        if b is not None and a is not None and "error" not in b and "error" not in a and a["success"] < b["success"]:
            out.append("closed loop got worse on %s: %d/%d -> %d/%d episodes" % (
                row["vehicle"], b["success"], b["episodes"], a["success"], a["episodes"]))
    return out


def errors(sim: Optional[Dict[str, Any]]) -> List[str]:
    return [r["error"] for row in (sim or {}).get("runs", []) for r in (row["before"], row["after"])
            if r is not None and "error" in r]
