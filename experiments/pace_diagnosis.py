"""What limits the bundled model's speed (issue 18): the measurements of the model card, reproducible.

  python experiments/pace_diagnosis.py data MODEL.onnx RUN_FOLDER...   # gas vs the speed input, open loop
  python experiments/pace_diagnosis.py loop MODEL.onnx [--limit 90]    # drive --sim's route, closed loop
  python experiments/pace_diagnosis.py labels RUN_FOLDER...            # the data's gas labels by speed
  python experiments/pace_diagnosis.py follow MODEL.onnx [--town T --weather W --start A --goal B]
                                                                     # behind a car: brake vs the gap

``data``: on every 5th frame of the runs, the commanded branch's gas at the recorded speed and at speed
inputs 0, 0.5, 1, 2, 3 m/s (same image, same command), and the speed head. ``loop``: the lockstep
benchmark's episode on drive --sim's default route (town1, clear_noon); per step the model's gas, brake
and speed head, what the post-processing made of them (and which rules fired), and the expert's label at
the same state (cruise 2.0 m/s, no noise). ``follow``: one navigation_dynamic episode of the lockstep bench
(default the one the speed-tracked stage 5 model crashed in, town1 clear_noon JK_0 -> EF_0); per step the gap
to the car ahead in the truck's lane, the model's gas, brake and speed head, the applied throttle, and the
expert's label at the same state and gap, binned by the gap. ``labels``: share of slow frames and the gas labels per speed
bin. The sim's ESC holds 8 m/s x throttle (``sitl.vehicle.VehicleParams.max_speed_mps``), so holding a
speed v takes a gas of v / 8.
"""
import argparse
import csv
import glob
import os
import sys

import numpy as np

BINS = [(0.0, 0.3), (0.3, 0.6), (0.6, 1.0), (1.0, 1.5), (1.5, 2.0), (2.0, 2.5), (2.5, 3.5)]


def label_runs(folders):
    """Every recorded run (a folder with labels.csv) below the given folders, sorted per folder."""
    out = []
    for f in folders:
        out += sorted(os.path.dirname(p) for p in glob.glob(os.path.join(f, "**", "labels.csv"), recursive=True))
    return out


def cmd_labels(a):
    rows = []
    for r in label_runs(a.runs):
        rows += [(float(x["speed_mps"]), float(x["throttle"]), float(x["brake"])) for x in csv.DictReader(open(r + "/labels.csv"))]
    v = np.array(rows)
    print("frames %d; speed < 0.3 m/s: %.1f%%, < 0.8 m/s: %.1f%%; gas label 0: %.1f%%; brake > 0: %.1f%%" % (
        len(v), 100 * (v[:, 0] < 0.3).mean(), 100 * (v[:, 0] < 0.8).mean(), 100 * (v[:, 1] == 0).mean(),
        100 * (v[:, 2] > 0).mean()))
    print("speed bin m/s | frames | gas label mean | median | gas that holds the speed (v/8)")
    for lo, hi in BINS:
        m = (v[:, 0] >= lo) & (v[:, 0] < hi)
        if m.any():
            print("%.1f-%.1f | %d | %.3f | %.3f | %.3f" % (lo, hi, m.sum(), v[m, 1].mean(), np.median(v[m, 1]),
                                                        v[m, 0].mean() / 8))


def _policy(model, overrides=()):
    from inference.config import load_vehicle_config
    from inference.policy import Policy

    cfg = load_vehicle_config("sim", ['policy.providers=["CPUExecutionProvider"]'] + list(overrides))
    return cfg, Policy(model, cfg.policy)


class _Recorder:
    """A policy that drives as ``pol`` does and appends (speed in, gas, brake, speed head, branch) per step."""

    def __init__(self, pol, rec):
        self._pol, self._rec, self.meta = pol, rec, pol.meta

    def predict(self, x, v, c):
        p = self._pol.predict(x, v, c)
        self._rec.append((v, p.gas, p.brake, p.speed_pred_mps, p.branch))
        return p


def cmd_data(a):
    import cv2

    from inference.preprocess import preprocess
    from inference.types import CommandCode

    cfg, pol = _policy(a.model)
    sweep_v = (0.0, 0.5, 1.0, 2.0, 3.0)
    rows = []
    for r in label_runs(a.runs):
        lab = list(csv.DictReader(open(r + "/labels.csv")))
        for x in lab[::5]:
            img = cv2.imread("%s/frames/%06d.jpg" % (r, int(x["frame"])))
            t = preprocess(img, pol.meta, cfg.camera.crop_top, cfg.camera.crop_bottom)
            v, c = float(x["speed_mps"]), CommandCode(int(x["command"]))
            p = pol.predict(t, v, c)
            rows.append([v, float(x["throttle"]), p.gas, p.speed_pred_mps] + [pol.predict(t, s, c).gas for s in sweep_v])
    m = np.array(rows)
    print("frames %d (every 5th of %d runs); speed head mean %.2f m/s (labels' speed mean %.2f)" % (
        len(m), len(label_runs(a.runs)), m[:, 3].mean(), m[:, 0].mean()))
    print("gas at speed input " + ", ".join("%.1f" % s for s in sweep_v) + " m/s: "
          + ", ".join("%.3f" % g for g in m[:, 4:].mean(0)) + "; holding that speed takes "
          + ", ".join("%.3f" % (s / 8) for s in sweep_v))
    print("at the recorded speed: gas label mean %.3f, predicted %.3f, MAE %.3f" % (
        m[:, 1].mean(), m[:, 2].mean(), np.abs(m[:, 1] - m[:, 2]).mean()))


def cmd_loop(a):
    from inference.postprocess import PostProcessor
    from inference.types import Prediction
    from sitl.bench import LockstepEpisode, Task
    from sitl.cli import resolve_route
    from sitl.expert import Expert, ExpertConfig, reference_cruise_mps
    from sitl.weather import get_weather
    from sitl.world import load_town

    cfg, pol = _policy(a.model, a.set)
    town = load_town("town1")
    r = resolve_route(town, "default")
    rec = []

    task = Task("navigation", "town1", r.start.name, r.goal.name, r.length_m, ())
    ep = LockstepEpisode(town, get_weather("clear_noon"), task, _Recorder(pol, rec), cfg, time_limit_s=a.limit)
    cruise = reference_cruise_mps(cfg.limits.speed_limit_mps)
    ex = Expert(ep.route, ep.vehicle.params, ExpertConfig(noise_fraction=0.0, cruise_min_mps=cruise,
                                                          cruise_max_mps=cruise), noise=False)
    labels = []
    inner = ep.drive_step

    def step():
        labels.append(ex.act(ep.vehicle.state, 1.0 / cfg.loop_rate_hz).throttle_cmd)
        return inner()

    ep.drive_step = step
    res = ep.run()
    m = np.array(rec)
    lab = np.clip(np.array(labels[-len(m):]), -1.0, cfg.limits.throttle_cap)
    pp = PostProcessor(cfg.postprocess, cfg.limits)
    applied, fired = [], {}
    for v, g, b, s, br in m:
        ctl = pp.apply(Prediction(steer=0.0, gas=g, brake=b, speed_pred_mps=s, branch=int(br)), v)
        applied.append(min(ctl.throttle, cfg.limits.throttle_cap))
        for f in pp.fired:
            fired[f] = fired.get(f, 0) + 1
    applied = np.array(applied)
    print("%s: %s after %.1f s, %.1f of %.1f m, %.2f m/s; expert %.1f s, %.2f m/s; pace %s" % (
        a.model, res.outcome, res.sim_s, res.progress_m, res.route_length_m, res.mean_speed_mps, res.expert_time_s,
        res.expert_mean_speed_mps, "%.2f" % res.pace if res.pace is not None else "-"))
    print("%d steps: model gas mean %.3f, brake mean %.3f, speed head mean %.2f m/s (min %.2f); applied throttle "
          "%.3f; expert's label at the same states %.3f; post-processing rules fired: %s" % (
              len(m), m[:, 1].mean(), m[:, 2].mean(), m[:, 3].mean(), m[:, 3].min(), applied.mean(), lab.mean(),
              fired or "none"))
    print("speed bin m/s | steps | model gas | applied | expert label | speed head")
    for lo, hi in BINS:
        k = (m[:, 0] >= lo) & (m[:, 0] < hi)
        if k.any():
            print("%.1f-%.1f | %d | %.3f | %.3f | %.3f | %.2f" % (lo, hi, k.sum(), m[k, 1].mean(), applied[k].mean(),
                                                                lab[k].mean(), m[k, 3].mean()))


GAP_BINS = [(0.0, 1.5), (1.5, 2.0), (2.0, 2.5), (2.5, 3.0), (3.0, 4.0), (4.0, 6.0)]


def cmd_follow(a):
    from inference.postprocess import PostProcessor
    from inference.types import Prediction
    from sitl.bench import LockstepEpisode, Task, make_tasks
    from sitl.expert import Expert, ExpertConfig, reference_cruise_mps
    from sitl.weather import get_weather
    from sitl.world import load_town

    cfg, pol = _policy(a.model, a.set)
    town = load_town(a.town)
    r = town.route(a.start, a.goal, cfg.route)
    # The bench's traffic seed: the episode's index in its task list (sitl bench --episodes-per-task 3, seed 0).
    chosen = make_tasks(town, "corl2017", 3, 0)
    seed = next((i for i, t in enumerate(chosen) if t.name == "navigation_dynamic" and (t.start, t.goal) == (
        a.start, a.goal)), 0)
    rec = []

    task = Task("navigation_dynamic", a.town, a.start, a.goal, round(r.length_m, 2), ())
    ep = LockstepEpisode(town, get_weather(a.weather), task, _Recorder(pol, rec), cfg, seed=seed)
    cruise = reference_cruise_mps(cfg.limits.speed_limit_mps)
    ex = Expert(ep.route, ep.vehicle.params, ExpertConfig(noise_fraction=0.0, cruise_min_mps=cruise,
                                                          cruise_max_mps=cruise), noise=False)
    gaps, labels = [], []
    inner = ep.drive_step

    def step():
        st = ep.vehicle.state
        g = ep.traffic.gap_ahead_m((st.x_m, st.y_m, st.yaw_rad))
        gaps.append(np.nan if g is None else g)
        labels.append(ex.act(st, 1.0 / cfg.loop_rate_hz, gap_ahead_m=g).throttle_cmd)
        return inner()

    ep.drive_step = step
    res = ep.run()
    m = np.array(rec)
    n = len(m)
    gap = np.array(gaps[-n:])
    lab = np.clip(np.array(labels[-n:]), -1.0, cfg.limits.throttle_cap)
    pp = PostProcessor(cfg.postprocess, cfg.limits)
    applied = np.array([min(pp.apply(Prediction(steer=0.0, gas=g, brake=b, speed_pred_mps=s, branch=int(br)),
                                     v).throttle, cfg.limits.throttle_cap) for v, g, b, s, br in m])
    print("%s %s %s %s -> %s: %s after %.1f s, %.1f of %.1f m, %.2f m/s; expert %s in %s s; pace %s" % (
        a.model, a.town, a.weather, a.start, a.goal, res.outcome, res.sim_s, res.progress_m, res.route_length_m,
        res.mean_speed_mps, res.expert_outcome, "%.1f" % res.expert_time_s if res.expert_time_s else "-",
        "%.2f" % res.pace if res.pace is not None else "-"))
    print("%d steps, %d with a car within 6 m ahead; model brake > 0.1 on %d steps (%d of them within 3 m)" % (
        n, int((gap < 6).sum()), int((m[:, 2] > 0.1).sum()), int(((m[:, 2] > 0.1) & (gap < 3)).sum())))
    print("gap m | steps | speed m/s | model gas | model brake (max) | speed head | applied throttle | expert label")
    for lo, hi in GAP_BINS + [(np.inf, np.inf)]:
        k = (gap >= lo) & (gap < hi) if np.isfinite(lo) else np.isnan(gap)
        if k.any():
            print("%s | %d | %.2f | %.3f | %.3f (%.3f) | %.2f | %.3f | %.3f" % (
                "%.1f-%.1f" % (lo, hi) if np.isfinite(lo) else "none", k.sum(), m[k, 0].mean(), m[k, 1].mean(),
                m[k, 2].mean(), m[k, 2].max(), m[k, 3].mean(), applied[k].mean(), lab[k].mean()))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("data")
    d.add_argument("model")
    d.add_argument("runs", nargs="+")
    lo = sub.add_parser("loop")
    lo.add_argument("model")
    lo.add_argument("--limit", type=float, default=90.0, help="simulated seconds; default %(default)s")
    lo.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="vehicle config override, e.g. governor.enabled=false")
    la = sub.add_parser("labels")
    la.add_argument("runs", nargs="+")
    fo = sub.add_parser("follow")
    fo.add_argument("model")
    fo.add_argument("--town", default="town1")
    fo.add_argument("--weather", default="clear_noon")
    fo.add_argument("--start", default="JK_0")
    fo.add_argument("--goal", default="EF_0")
    fo.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="vehicle config override, e.g. governor.enabled=false")
    a = p.parse_args(argv)
    {"data": cmd_data, "loop": cmd_loop, "labels": cmd_labels, "follow": cmd_follow}[a.cmd](a)
    return 0


if __name__ == "__main__":
    sys.exit(main())
