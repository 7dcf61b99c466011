"""Drive-loop overhead, A/B in one run: another git revision's drive stack (A, default ``main``) against this
working tree's (B), the same measurement, interleaved.

Each segment is ``bench_inference``'s 30 Hz loop (full-width ``cil`` on CPU, 640x480 capture thread, the
simulated autopilot in its own process over UDP, the run log written) for ``--segment-s`` seconds, in a
child process whose ``PYTHONPATH`` is the arm's tree: A is ``git archive REF`` unpacked in a temporary
folder, B is this tree. So each arm runs its own ``inference``, ``firmware_bridge`` and its own
``bench/bench_inference.py`` (how that tree builds the camera and the loop), on one ONNX file exported
once. Segments go A B, B A, A B ... so a drift in the machine's load falls on both arms alike.

Figures per arm: the median over its segments of the loop overhead's p50 and p99 (``step()`` wall time
minus the ONNX run inside it, as ``bench_inference`` reports it), overruns and steps summed; and the ratio
B / A of those medians (< 1: B is cheaper).

  python -m bench.ab_loop [--ref main] [--segments 6] [--segment-s 20] [--out bench/results/ab_loop.json]

Run it ``nice``d on a shared machine and say the load beside its figures.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path
from typing import Dict, List

ROOT = Path(__file__).resolve().parent.parent

# The child: bench_inference's set-up and measurement, from whichever tree is first on PYTHONPATH.
_CHILD = r"""
import json, sys
from pathlib import Path
from bench import bench_inference as bi
from inference.config import load_vehicle_config
from inference.realtime import enter_realtime

model, duration_s, tmp = Path(sys.argv[1]), float(sys.argv[2]), Path(sys.argv[3])
port = bi._free_udp_port()
cfg = load_vehicle_config("maxx", ["camera.fps=%g" % bi.CAMERA_FPS, "loop.rate_hz=0",
                                   "link.connection=udp:127.0.0.1:%d" % port, "loop.run_log=%s" % (tmp / "run.jsonl"),
                                   'policy.providers=["CPUExecutionProvider"]'])
sched = enter_realtime(cfg.loop.realtime_priority)
try:
    rows = bi._measure(cfg, model, port, duration_s, sched.active)
finally:
    sched.restore()
print("ROWS " + json.dumps(rows))
"""


def _tree_of(ref: str, dest: Path) -> Path:
    """``git archive ref`` unpacked under ``dest``."""
    tar = dest / "ref.tar"
    with open(tar, "wb") as f:
        subprocess.run(["git", "-C", str(ROOT), "archive", ref], stdout=f, check=True)
    tree = dest / "tree"
    tree.mkdir()
    with tarfile.open(tar) as t:
        t.extractall(tree)
    tar.unlink()
    return tree


def _segment(tree: Path, model: Path, seconds: float, tmp: Path) -> Dict[str, dict]:
    env = dict(os.environ, PYTHONPATH=str(tree))
    p = subprocess.run([sys.executable, "-c", _CHILD, str(model), str(seconds), str(tmp)], cwd=str(tree), env=env,
                       capture_output=True, text=True, timeout=seconds + 300)
    line = next((x for x in p.stdout.splitlines() if x.startswith("ROWS ")), None)
    if p.returncode != 0 or line is None:
        tail = (p.stderr.strip().splitlines() or ["exit %d" % p.returncode])[-1]
        raise RuntimeError("segment in %s failed: %s" % (tree, tail))
    return {r["name"]: r for r in json.loads(line[5:])}


def run_ab(ref: str = "main", segments: int = 6, segment_s: float = 20.0) -> List[dict]:
    from bench.bench_inference import _export_cil

    per_arm: Dict[str, List[Dict[str, dict]]] = {"A": [], "B": []}
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        model = _export_cil(tmp)
        trees = {"A": _tree_of(ref, tmp), "B": ROOT}
        for i in range(segments):
            for arm in ("AB" if i % 2 == 0 else "BA"):
                seg_tmp = tmp / ("%s%d" % (arm, i))
                seg_tmp.mkdir()
                t0 = time.monotonic()
                rows = _segment(trees[arm], model, segment_s, seg_tmp)
                per_arm[arm].append(rows)
                o = rows["loop_overhead"]
                print("segment %d %s: overhead p50 %.3f p99 %.3f ms, %d overruns (%.0f s)"
                      % (i, arm, o["p50_ms"], o["p99_ms"], rows["loop_30hz"]["overruns"], time.monotonic() - t0),
                      flush=True)
    out: List[dict] = []
    med = {}
    for arm, label in (("A", ref), ("B", "this tree")):
        segs = per_arm[arm]
        p50 = statistics.median(s["loop_overhead"]["p50_ms"] for s in segs)
        p99 = statistics.median(s["loop_overhead"]["p99_ms"] for s in segs)
        med[arm] = (p50, p99)
        out.append(dict(name="loop_overhead_%s" % arm, code=label, segments=len(segs), segment_s=segment_s,
                        p50_ms=round(p50, 4), p99_ms=round(p99, 4),
                        steps=sum(s["loop_30hz"]["steps"] for s in segs),
                        overruns=sum(s["loop_30hz"]["overruns"] for s in segs)))
    ratio50, ratio99 = med["B"][0] / med["A"][0], med["B"][1] / med["A"][1]
    out.append(dict(name="ratio_B_over_A", p50=round(ratio50, 3), p99=round(ratio99, 3),
                    target="B unchanged or better (p50 ratio <= 1.05)", met=ratio50 <= 1.05))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.ab_loop", description=__doc__.split("\n")[0])
    p.add_argument("--ref", default="main", help="git revision of arm A (default main)")
    p.add_argument("--segments", type=int, default=6, help="segments per arm (default 6)")
    p.add_argument("--segment-s", type=float, default=20.0, help="loop seconds per segment (default 20)")
    p.add_argument("--out", default=str(ROOT / "bench" / "results" / "ab_loop.json"))
    args = p.parse_args(argv)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    rows = run_ab(args.ref, args.segments, args.segment_s)
    doc = {"created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "load_avg_1min_at_start": round(load, 2),
           "command": "python -m bench.ab_loop --ref %s --segments %d --segment-s %g"
                      % (args.ref, args.segments, args.segment_s), "rows": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(doc, indent=2) + "\n")
    for r in rows:
        print(", ".join("%s=%s" % kv for kv in r.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
