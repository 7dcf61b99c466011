"""Issue 31 phase B: which recorded frames the first reacting fine-tune trains on (selection files for
``finetune --data SEL.json``), concentrated on the encounters.

  .venv/bin/python -m experiments.road_users_select /work/data/road_users/town1_ru /work/data/road_users/town4_ru \
      --out /work/data/road_users/sel

An *encounter window* of a run is every frame from ``--before`` frames before the expert starts to slow
(brake > 0) or stands (speed < 0.15 m/s after its first 1.5 s) to ``--after`` frames after it: the approach
at speed, the braking, the standstill behind the car or before the person, and the pull-away from speed 0
(what Codevilla 2019's inertia problem needs: "standing, and now go" is seen only there). Slowing behind a
lead car or a random car counts too (the follow task). Within a window every ``--window-step``-th frame is
kept (10 fps frames a tenth of a second apart are near duplicates); outside windows every
``--normal-step``-th (normal driving, so that the cruise pace and the turns stay trained). In these
recordings (16 s episodes, the road user 5-15 m ahead, random traffic) the windows hold most frames of the
episodes with a stopped car or a person: the subsampling, not the window, sets the share.

With ``--go-step N`` every Nth frame that pulls away from standstill (below 0.5 m/s, gas, no brake: the
episode's start and each restart) is kept as well: the answer to a model that, once standing, stays.

Validation: whole runs, drawn with ``--seed`` among the runs that have a stopped car or a person, ``--val-runs``
of them (none of their frames is in the training file), every ``--val-step``-th frame. Writes OUT/train.json and OUT/val.json
(finetune's selection format) and prints the counts.
"""
import argparse
import csv
import json
import random
import sys
from pathlib import Path
from typing import Dict, List, Tuple

from finetune.selection import write_selection
from inference.errors import UserError

STAND_MPS = 0.15  # the expert "stands" below this (sitl/bench.py counts < 0.05 m/s as stopped)
START_FRAMES = 15  # 1.5 s at 10 fps: the start from standstill at frame 0 is no encounter


def encounter_mask(speed: List[float], brake: List[float], before: int, after: int) -> List[bool]:
    """True for frames within ``before`` frames ahead of / ``after`` frames behind a slowing or standing frame."""
    n = len(speed)
    events = [i for i in range(n) if brake[i] > 0.0 or (i >= START_FRAMES and speed[i] < STAND_MPS)]
    mask = [False] * n
    for i in events:
        for j in range(max(0, i - before), min(n, i + after + 1)):
            mask[j] = True
    return mask


GO_MPS = 0.5  # "going from standstill": below this speed with gas and no brake


def pick(run: Path, before: int, after: int, window_step: int, normal_step: int,
         go_step: int = 0) -> Tuple[List[int], int, int]:
    """(frame numbers, how many in windows, how many outside) of one run; with ``go_step``, every
    ``go_step``-th frame that pulls away from standstill is kept too (counted with the windows)."""
    with open(run / "labels.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    speed = [float(r["speed_mps"]) for r in rows]
    brake = [float(r["brake"]) for r in rows]
    mask = encounter_mask(speed, brake, before, after)
    frames, n_win, n_norm = [], 0, 0
    for k, r in enumerate(rows):
        going = go_step > 0 and speed[k] < GO_MPS and brake[k] == 0.0 and float(r["throttle"]) > 0.0
        if going and k % go_step == 0:
            frames.append(int(r["frame"]))
            n_win += 1
        elif mask[k] and k % window_step == 0:
            frames.append(int(r["frame"]))
            n_win += 1
        elif not mask[k] and k % normal_step == 0:
            frames.append(int(r["frame"]))
            n_norm += 1
    return frames, n_win, n_norm


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", nargs="+", type=Path, help="folders of recorded runs (sitl collect --out)")
    ap.add_argument("--out", type=Path, required=True, help="new folder for train.json and val.json")
    ap.add_argument("--before", type=int, default=25, help="frames before the slowing (2.5 s at 10 fps)")
    ap.add_argument("--after", type=int, default=20, help="frames after the last slow frame (the pull-away)")
    ap.add_argument("--window-step", type=int, default=7, help="keep every Nth frame in a window (training)")
    ap.add_argument("--normal-step", type=int, default=15, help="keep every Nth frame outside (training)")
    ap.add_argument("--val-step", type=int, default=3, help="keep every Nth frame of a validation run")
    ap.add_argument("--go-step", type=int, default=0,
                    help="also keep every Nth frame pulling away from standstill (speed < 0.5 m/s, gas, no brake; "
                         "training only; 0 = no)")
    ap.add_argument("--val-runs", type=int, default=8)
    ap.add_argument("--seed", type=int, default=31)
    args = ap.parse_args(argv)
    try:
        if args.out.exists():
            raise UserError("--out %s exists: give a new folder" % args.out)
        runs = sorted(p.parent for d in args.data for p in Path(d).glob("*/labels.csv"))
        if not runs:
            raise UserError("%s: no recorded runs (folders with labels.csv)" % ", ".join(map(str, args.data)))
        meta = {r: json.loads((r / "meta.json").read_text()) for r in runs}
        with_user = [r for r in runs if meta[r].get("stopped_car") or meta[r].get("person_crossing")]
        val = set(random.Random(args.seed).sample(with_user, min(args.val_runs, len(with_user) // 4)))
        sets: Dict[str, List[Tuple[Path, List[int]]]] = {"train": [], "val": []}
        counts = {k: [0, 0] for k in sets}
        for r in runs:
            key = "val" if r in val else "train"
            steps = ((args.val_step, args.val_step, 0) if key == "val"
                     else (args.window_step, args.normal_step, args.go_step))
            frames, n_win, n_norm = pick(r, args.before, args.after, *steps)
            sets[key].append((r, frames))
            counts[key][0] += n_win
            counts[key][1] += n_norm
        settings = {k: getattr(args, k) for k in ("before", "after", "window_step", "normal_step", "val_step",
                                                  "go_step", "val_runs", "seed")}
        for key, items in sets.items():
            summary = {"runs": len(items), "encounter_frames": counts[key][0], "normal_frames": counts[key][1]}
            write_selection(args.out / ("%s.json" % key), items,
                            {"command_line": sys.argv, "settings": settings, "summary": summary})
            print("%s: %d runs, %d frames in encounter windows, %d normal driving -> %s"
                  % (key, len(items), counts[key][0], counts[key][1], args.out / ("%s.json" % key)))
    except UserError as exc:
        print("road_users_select: %s" % exc, file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
