"""Why a fine-tune on the new camera (deploy/vehicles/sim_highcam.toml) leaves the road: the README's
700-frame experiment (issue 19), reproducible.

  python experiments/highcam_diagnosis.py frames MODEL.onnx... --runs RUN_FOLDER...   # open loop, per command
  python experiments/highcam_diagnosis.py episode MODEL.onnx --task navigation --start CG_1 --goal BF_1 \
      [--vehicle sim_highcam] [--weather clear_noon]                                # one bench episode, traced
  python experiments/highcam_diagnosis.py commands RUN_FOLDER... [--max-frames 700]   # the frames' command mix

``frames``: on every frame of the runs (with the runs' vehicle crop), each model's commanded branch
against the expert's label, per command: steer MAE, mean signed steer (label and model), gas, and the
speed head against the recorded speed. ``episode``: the lockstep benchmark's episode (same task list,
seed and traffic as ``sitl bench --episodes-per-task 3``), with per step the command, the progress
along the route, the lateral offset, the speed, the speed head and the steer the model asked for and
sent, and the expert's steer label at the same state (no noise, the reference cruise; the gap to the car
ahead with traffic); it prints the steps around each intersection and where the episode ended. ``commands``: how
many frames of each command the first ``--max-frames`` frames (in ``finetune``'s reading order) hold.
"""
import argparse
import csv
import json
import os
import sys

import numpy as np
from pace_diagnosis import label_runs as _runs  # the sibling script (experiments/ is on sys.path when run)

NAMES = {2: "FOLLOW", 3: "LEFT", 4: "RIGHT", 5: "STRAIGHT"}


def cmd_commands(a):
    total = {k: 0 for k in NAMES}
    left = a.max_frames
    for r in _runs(a.runs):
        lab = list(csv.DictReader(open(os.path.join(r, "labels.csv"))))
        take = lab if left is None else lab[:max(0, left)]
        if left is not None:
            left -= len(take)
        c = {k: sum(1 for x in take if int(x["command"]) == k) for k in NAMES}
        for k in NAMES:
            total[k] += c[k]
        route = json.load(open(os.path.join(r, "meta.json"))).get("route", {}).get("commands", [])
        print("%s: %d of %d frames, route %s: %s" % (os.path.basename(r), len(take), len(lab), "/".join(route),
                                                     ", ".join("%s %d" % (NAMES[k], c[k]) for k in NAMES if c[k])))
    print("all: %d frames: %s" % (sum(total.values()), ", ".join("%s %d" % (NAMES[k], v) for k, v in total.items())))


def _vehicle_cfg(name):
    from inference.config import load_vehicle_config

    return load_vehicle_config(name, ['policy.providers=["CPUExecutionProvider"]'])


def cmd_frames(a):
    import cv2

    from inference.policy import Policy
    from inference.preprocess import preprocess
    from inference.types import CommandCode

    runs = _runs(a.runs)
    vehicle = json.load(open(os.path.join(runs[0], "meta.json"))).get("vehicle", "sim")
    cfg = _vehicle_cfg(vehicle)
    frames = []
    for r in runs:
        for x in csv.DictReader(open(os.path.join(r, "labels.csv"))):
            frames.append((r, x))
    print("%d frames of %d runs (vehicle %s)" % (len(frames), len(runs), vehicle))
    for model in a.models:
        pol = Policy(model, cfg.policy)
        rows = []
        for r, x in frames:
            img = cv2.imread("%s/frames/%06d.jpg" % (r, int(x["frame"])))
            t = preprocess(img, pol.meta, cfg.camera.crop_top, cfg.camera.crop_bottom)
            c = int(x["command"])
            p = pol.predict(t, float(x["speed_mps"]), CommandCode(c))
            rows.append((c, float(x["steer"]), p.steer, float(x["throttle"]), p.gas, float(x["speed_mps"]),
                         p.speed_pred_mps))
        m = np.array(rows)
        print("\n%s" % model)
        print("command | frames | steer MAE | label steer mean | model steer mean | gas label | gas model | "
              "speed | speed head")
        for k in list(NAMES) + [0]:
            sel = m[:, 0] == k if k else np.ones(len(m), bool)
            if not sel.any():
                continue
            s = m[sel]
            print("%s | %d | %.4f | %+.3f | %+.3f | %.3f | %.3f | %.2f | %.2f" % (
                NAMES.get(k, "all"), len(s), np.abs(s[:, 1] - s[:, 2]).mean(), s[:, 1].mean(), s[:, 2].mean(),
                s[:, 3].mean(), s[:, 4].mean(), s[:, 5].mean(), s[:, 6].mean()))


def add_episode_args(p, task_default=None):
    """The arguments that name one benchmark episode (``--task`` is required without a default)."""
    p.add_argument("model")
    p.add_argument("--task", required=task_default is None, default=task_default)
    p.add_argument("--start", required=True)
    p.add_argument("--goal", required=True)
    p.add_argument("--town", default="town1")
    p.add_argument("--weather", default="clear_noon")
    p.add_argument("--episodes-per-task", type=int, default=3)


def find_task(town, a, suite="corl2017", seed=0):
    """(index, task) of ``a``'s task / start / goal in the benchmark's ``suite`` list for ``town``."""
    from sitl.bench import make_tasks

    tasks = make_tasks(town, suite, a.episodes_per_task, seed)
    idx = [i for i, t in enumerate(tasks) if (t.name, t.start, t.goal) == (a.task, a.start, a.goal)]
    if not idx:
        raise SystemExit("no %s task %s -> %s in the %s list: %s" % (
            a.task, a.start, a.goal, suite, ", ".join("%s %s->%s" % (t.name, t.start, t.goal) for t in tasks)))
    return idx[0], tasks[idx[0]]


def cmd_episode(a):
    from inference.policy import Policy
    from sitl.bench import LockstepEpisode
    from sitl.expert import Expert, ExpertConfig, reference_cruise_mps
    from sitl.weather import get_weather
    from sitl.world import load_town

    cfg = _vehicle_cfg(a.vehicle)
    pol = Policy(a.model, cfg.policy)
    town = load_town(a.town)
    i, task = find_task(town, a, seed=a.seed)
    rec = []
    held = {}  # the episode and the expert that labels its states (made below)

    class Recorder:
        meta = pol.meta

        def predict(self, x, v, c):
            p = pol.predict(x, v, c)
            ep, ex = held["ep"], held["expert"]
            st = ep.vehicle.state
            gap = ep.traffic.gap_ahead_m((st.x_m, st.y_m, st.yaw_rad)) if ep.traffic is not None else None
            label = ex.act(st, 1.0 / cfg.loop_rate_hz, gap_ahead_m=gap).steer
            rec.append((int(c), p.steer, p.gas, p.brake, p.speed_pred_mps, label))
            return p

    ep = LockstepEpisode(town, get_weather(a.weather), task, Recorder(), cfg, seed=a.seed + i)
    cruise = reference_cruise_mps(cfg.limits.speed_limit_mps)
    held["ep"] = ep
    held["expert"] = Expert(ep.route, ep.vehicle.params, ExpertConfig(noise_fraction=0.0, cruise_min_mps=cruise,
                                                                      cruise_max_mps=cruise), noise=False)
    res = ep.run()
    tr = ep.trace
    route = ep.route
    s_hint, prog, lat = 0.0, [], []
    for x, y in tr["path"]:
        s_hint, d = route.project(x, y, s_hint)
        prog.append(s_hint)
        lat.append(d)
    n = min(len(rec), len(prog))
    print("%s %s %s -> %s (%s), %s: %s at %.1f of %.1f m after %.1f s sim, %.2f m/s (expert %s s)" % (
        a.model, task.name, task.start, task.goal, "/".join(task.commands), a.vehicle, res.outcome, res.progress_m,
        res.route_length_m, res.sim_s, res.mean_speed_mps, res.expert_time_s))
    print("step | s m | lateral m | speed | command | model steer | sent steer | expert's label | gas | speed head")
    last = None
    for i in range(n):
        c = rec[i][0]
        near_end = i >= n - a.tail
        if c != 2 or near_end or c != last:
            if i % a.every == 0 or near_end or c != last:
                print("%d | %.1f | %+.2f | %.2f | %s | %+.3f | %+.3f | %+.3f | %.3f | %.2f" % (
                    i, prog[i], lat[i], tr["speed"][i], NAMES.get(c, c), rec[i][1], tr["steer"][i], rec[i][5],
                    rec[i][2], rec[i][4]))
        last = c
    turn = [i for i in range(n) if rec[i][0] in (3, 4, 5)]
    if turn:
        sp = np.array([tr["speed"][i] for i in turn])
        st = np.array([rec[i][1] for i in turn])
        print("intersection steps %d: speed mean %.2f max %.2f m/s; model steer mean %+.3f, max |steer| %.3f" % (
            len(turn), sp.mean(), sp.max(), st.mean(), np.abs(st).max()))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("frames")
    f.add_argument("models", nargs="+")
    f.add_argument("--runs", nargs="+", required=True)
    e = sub.add_parser("episode")
    add_episode_args(e)
    e.add_argument("--vehicle", default="sim_highcam")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--every", type=int, default=5, help="print every Nth step at an intersection")
    e.add_argument("--tail", type=int, default=20, help="print the last N steps")
    c = sub.add_parser("commands")
    c.add_argument("runs", nargs="+")
    c.add_argument("--max-frames", type=int)
    a = p.parse_args(argv)
    {"frames": cmd_frames, "episode": cmd_episode, "commands": cmd_commands}[a.cmd](a)
    return 0


if __name__ == "__main__":
    sys.exit(main())
