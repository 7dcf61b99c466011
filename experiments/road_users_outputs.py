"""Issue 31 phase B: what a model outputs where the expert slows and stands for a road user, open loop, on
held-out recorded frames (the validation runs of experiments/road_users_select.py).

  .venv/bin/python -m experiments.road_users_outputs /work/data/road_users/sel3/val.json \
      models/zoo/cil_sim.onnx /work/data/road_users/ft3/model.onnx

Frames by what the expert did (labels.csv): *standing* (speed < 0.05 m/s, brake > 0.3, after the first 1.5 s:
behind a stopped car or before a person), *braking* (brake > 0, speed >= 0.3 m/s), *cruise* (no brake,
speed > 1.0 m/s). For each model and kind: the mean raw gas, brake and speed head, and the mean throttle after
post-processing (inference/postprocess.py with deploy/vehicles/sim.toml, the measured speed given; negative
is braking) with the speed governor off and on, with the share of frames where anti-stall fired (governor
off). Each frame is fed the expert's measured speed: what the
model does at the expert's state, not in closed loop (sitl bench measures that).
"""
import argparse
import csv
import sys
from pathlib import Path
from typing import Dict, List

import cv2
import numpy as np

from finetune.selection import read_selection
from inference.config import PolicyConfig, load_vehicle_config
from inference.errors import UserError
from inference.policy import Policy
from inference.postprocess import PostProcessor
from inference.preprocess import Preprocessor
from inference.types import CommandCode

KINDS = ("standing", "braking", "cruise")


def kind_of(speed: float, brake: float, k: int) -> str:
    if k >= 15 and speed < 0.05 and brake > 0.3:
        return "standing"
    if brake > 0.0 and speed >= 0.3:
        return "braking"
    if brake == 0.0 and speed > 1.0:
        return "cruise"
    return ""


def measure(model: Path, sel_path: Path) -> Dict[str, Dict[str, float]]:
    cfg = load_vehicle_config("sim")
    policy = Policy(model, PolicyConfig(providers=("CPUExecutionProvider",), intra_op_threads=1))
    prep = Preprocessor(policy.meta, cfg.camera.crop_top, cfg.camera.crop_bottom)
    posts = {g: PostProcessor(cfg.postprocess, cfg.limits, cfg.governor.__class__(
        **{**cfg.governor.__dict__, "enabled": g})) for g in (False, True)}
    acc: Dict[str, List[List[float]]] = {k: [] for k in KINDS}  # gas, brake, speed head, thr off, on, stall
    for run, frames in read_selection(sel_path).runs:
        with open(run / "labels.csv", newline="") as f:
            rows = {int(r["frame"]): (k, r) for k, r in enumerate(csv.DictReader(f))}
        for fr in frames:
            k, r = rows[fr]
            speed, brake = float(r["speed_mps"]), float(r["brake"])
            kind = kind_of(speed, brake, k)
            if not kind:
                continue
            img = cv2.imread(str(run / "frames" / ("%06d.jpg" % fr)))
            if img is None:
                raise UserError("%s: frame %06d.jpg missing" % (run, fr))
            pred = policy.predict(prep(img), speed, CommandCode(int(r["command"])))
            thr: List[float] = []
            for g in (True, False):  # off last: its fired rules are read below
                posts[g].reset()
                thr.insert(0, posts[g].apply(pred, speed).throttle)
            stall = 1.0 if "anti_stall" in posts[False].fired else 0.0
            acc[kind].append([pred.gas, pred.brake, pred.speed_pred_mps, thr[0], thr[1], stall])
    out = {}
    for kind, vals in acc.items():
        a = np.array(vals) if vals else np.zeros((0, 6))
        out[kind] = {"frames": len(vals), **{name: float(a[:, i].mean()) if len(vals) else float("nan")
                                             for i, name in enumerate(("gas", "brake", "speed_pred", "throttle_nogov",
                                                                       "throttle_gov", "anti_stall"))}}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("selection", type=Path, help="held-out frames (experiments/road_users_select.py val.json)")
    ap.add_argument("models", type=Path, nargs="+")
    args = ap.parse_args(argv)
    try:
        print("| model | frames (expert) | n | gas | brake | speed head m/s | throttle, governor off | on "
              "| anti-stall fired (off) |")
        print("|---|---|---|---|---|---|---|---|---|")
        for m in args.models:
            for kind, v in measure(m, args.selection).items():
                print("| %s | %s | %d | %.3f | %.3f | %.2f | %+.3f | %+.3f | %.0f%% |"
                      % (m, kind, v["frames"], v["gas"], v["brake"], v["speed_pred"], v["throttle_nogov"],
                         v["throttle_gov"], 100 * v["anti_stall"]))
    except UserError as exc:
        print("road_users_outputs: %s" % exc, file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
