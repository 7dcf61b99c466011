"""Issue 31 phase B: wake the bundled model's brake output before fine-tuning on the road users.

  .venv/bin/python -m experiments.road_users_brake_init models/zoo/cil_sim.onnx /work/data/road_users/init_brake.onnx

Why: the brake of every branch is sigmoid(w . h + b) on the branch's last ReLU layer h >= 0, and in the bundled
model w is nearly all negative (|w| about 11, largest entry +0.1 to +0.24) with b about -1.4: the logit sits
far below zero on every frame, so the output is 0.000 and sigmoid's slope there is ~0. A fine-tune cannot move
it: the first road-user fine-tune (ft2, brake weight 0.2, 561 steps) left the brake MAE on its held-out frames
exactly where it was (0.0859 before and after, to the fourth digit), while gas and speed moved.

What it does: copies the ONNX file (metadata and every other weight unchanged) with each branch's brake row of
the last Linear set to w = 0, b = ``--bias`` (-3: sigmoid 0.047, under post-processing's brake threshold 0.1,
so the untrained output brakes nowhere), the usual prior initialisation of an output that has to be learnt
(as finetune/train.py init_output_biases does from scratch). Steer and gas rows are untouched.
"""
import argparse
import sys
from pathlib import Path

import numpy as np
import onnx
from onnx import numpy_helper

from inference.errors import UserError

BRAKE = 2  # row of (steer, gas, brake) in each branch's last Linear
BRANCHES = 4


def reinit_brake(src: Path, dst: Path, bias: float) -> None:
    model = onnx.load(str(src))
    inits = {i.name: i for i in model.graph.initializer}
    for b in range(BRANCHES):
        names = ("branches.heads.%d.1.weight" % b, "branches.heads.%d.1.bias" % b)
        if any(n not in inits for n in names):
            raise UserError("%s has no %s: give a cil model exported by branchpilot" % (src, " / ".join(names)))
        w, c = (numpy_helper.to_array(inits[n]).copy() for n in names)
        if w.ndim != 2 or w.shape[0] != 3 or c.shape != (3,):
            raise UserError("%s: %s has shape %s, not (3, N): not a cil branch output" % (src, names[0], w.shape))
        w[BRAKE, :] = 0.0
        c[BRAKE] = bias
        for name, arr in zip(names, (w, c)):
            inits[name].CopyFrom(numpy_helper.from_array(arr.astype(np.float32), name))
    onnx.save(model, str(dst))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model", type=Path, help="the cil model.onnx to start from")
    ap.add_argument("out", type=Path, help="new .onnx file")
    ap.add_argument("--bias", type=float, default=-3.0, help="brake logit bias (sigmoid(-3) = 0.047)")
    args = ap.parse_args(argv)
    try:
        if not args.model.is_file():
            raise UserError("%s: no such file: give the model.onnx to start from" % args.model)
        if args.out.exists():
            raise UserError("%s exists: give a new file" % args.out)
        reinit_brake(args.model, args.out, args.bias)
    except UserError as exc:
        print("road_users_brake_init: %s" % exc, file=sys.stderr)
        return 2
    print("wrote %s (brake rows: w = 0, b = %g)" % (args.out, args.bias))
    return 0


if __name__ == "__main__":
    sys.exit(main())
