"""``sitl collect --policy MODEL``: on-policy data, the states the model drives into, labelled by the expert.

Behaviour cloning trains on the expert's own states; a model that turns a little late at cruise speed drifts
into states the expert never visits (wider in the turn, later, faster), and nothing in its data says what to
do there. DAgger (Ross, Gordon and Bagnell 2011, "A reduction of imitation learning and structured prediction
to no-regret online learning") collects where the *policy* drives and asks the expert what it would have
done: train on the union, repeat.

Here the model drives the lockstep benchmark's closed loop (``sitl.bench.LockstepEpisode``: the simulated
autopilot over MAVLink, the drive loop with its pre- and post-processing and safety layer, exactly as
``sitl bench`` runs it), and at every step the policy runs, the frame it saw is written with the label
``sitl.expert.Expert`` gives for the truck's state at that frame (no noise; the data's cruise range; the
gap to the car ahead with traffic). Two ways the expert takes the wheel, both recorded in the labels'
``intervention`` column:

* ``--takeover-lateral M``: the truck is more than M off the lane centre: the expert drives until it is back
  within a third of that, so the episode goes on through the turns after a mistake instead of ending
  off the road (the frames before the take-over, where the policy went wrong, are the ones that matter);
* ``--expert-share B``: DAgger's mixing (its beta): for a random B of the time, in spells of 1-3 s, the
  expert drives, which moves the data between the expert's states (B = 1) and the policy's (B = 0).

The expert's label is what it would command from the state the frame shows; the runs are ordinary recorded
runs (``labels.csv`` source ``expert``) that ``finetune`` trains on with the expert's data.
"""
import hashlib
import logging
import math
import random
from dataclasses import replace
from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np

from inference.config import VehicleConfig
from inference.recording import LabelRow, RunWriter
from inference.types import CommandCode, Prediction
from sitl.expert import Expert, ExpertConfig
from sitl.traffic import add_lead_car
from sitl.vehicle import VehicleParams

log = logging.getLogger(__name__)

SPELL_S = (1.0, 3.0)  # --expert-share: length of one spell in which the expert (or the policy) drives
BACK_FRACTION = 1.0 / 3.0  # --takeover-lateral: hand back once within this share of the take-over offset


class _RecordingRenderer:
    """The town's renderer, keeping the last image and the truck's state at the moment it was rendered."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.state_fn = None  # set once the episode (and its vehicle) exists
        self.last = None  # (image, VehicleState)

    def render(self, x_m: float, y_m: float, yaw_rad: float, t_s: float = 0.0, others=None):
        img = (self.inner.render(x_m, y_m, yaw_rad, t_s=t_s) if others is None
               else self.inner.render(x_m, y_m, yaw_rad, t_s=t_s, others=others))
        self.last = (img, self.state_fn() if self.state_fn is not None else None)
        return img


class _TakeoverRule:
    """Who drives this step: the policy, or the expert (``--expert-share`` spells, ``--takeover-lateral``)."""

    def __init__(self, expert_share: float, takeover_m: float, rng: random.Random) -> None:
        self.share, self.takeover_m, self.rng = expert_share, takeover_m, rng
        self._spell_expert = False
        self._spell_until = -1.0
        self._recovering = False
        self.takeovers = 0  # --takeover-lateral events

    def expert_drives(self, t_s: float, lateral_m: float) -> bool:
        if self.takeover_m > 0.0:
            if not self._recovering and abs(lateral_m) > self.takeover_m:
                self._recovering = True
                self.takeovers += 1
            elif self._recovering and abs(lateral_m) < BACK_FRACTION * self.takeover_m:
                self._recovering = False
        if self.share > 0.0 and t_s >= self._spell_until:
            self._spell_expert = self.rng.random() < self.share
            self._spell_until = t_s + self.rng.uniform(*SPELL_S)
        return self._recovering or (self.share > 0.0 and self._spell_expert)


class DaggerPolicy:
    """Drives as ``policy`` does (or as the expert, when the take-over rule says so) and writes every
    frame the policy saw with the expert's label (an ``inference.interfaces.DrivePolicy``)."""

    def __init__(self, policy, expert: Expert, writer: RunWriter, renderer: _RecordingRenderer, town,
                 rule: _TakeoverRule, dt_s: float, traffic=None) -> None:
        self._policy, self._expert, self._writer = policy, expert, writer
        self._renderer, self._town, self._rule, self._dt_s = renderer, town, rule, dt_s
        self.traffic = traffic
        self.meta = policy.meta
        self.frames = self.expert_frames = self.car_ahead = 0
        self.steer_err: List[float] = []  # |policy steer - expert label| on the steps the policy drove

    def predict(self, image: np.ndarray, speed_mps: float, command: CommandCode) -> Prediction:
        pred = self._policy.predict(image, speed_mps, command)
        if self._renderer.last is None:
            return pred
        frame, st = self._renderer.last
        gap = (self.traffic.gap_ahead_m((st.x_m, st.y_m, st.yaw_rad)) if self.traffic is not None else None)
        act = self._expert.act(st, self._dt_s, gap_ahead_m=gap)
        expert = self._rule.expert_drives(st.t_s, act.lateral_m)
        lat, lon = self._town.to_geodetic(st.x_m, st.y_m)
        self._writer.write(frame, LabelRow(t_s=st.t_s, steer=act.steer, throttle=act.throttle, brake=act.brake,
                                           speed_mps=st.speed_mps, command=int(act.command), lat_deg=lat,
                                           lon_deg=lon, course_deg=st.heading_deg, source="expert",
                                           intervention=expert))
        self.frames += 1
        self.car_ahead += gap is not None
        if not expert:
            self.steer_err.append(abs(pred.steer - act.steer))
            return pred
        self.expert_frames += 1
        return Prediction(steer=act.steer, gas=act.throttle, brake=act.brake, speed_pred_mps=act.target_speed_mps,
                          branch=int(act.command) - 2, t_mono_ns=pred.t_mono_ns, inference_s=pred.inference_s)


def _sha12(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:12]


def collect_on_policy(args, town, weathers, cfg: VehicleConfig, expert_cfg: ExpertConfig, out: Path,
                      pick_route, camera_meta: Dict, run_name) -> List[Tuple[str, Dict]]:
    """``sitl collect --policy``'s episodes; returns (run folder, summary) per episode."""
    from inference.policy import Policy
    from sitl.bench import LockstepEpisode, Task
    from sitl.render import CameraParams, Renderer

    # cfg: loaded with the CPU execution provider by main_collect, as sitl bench runs the model here
    policy = Policy(args.policy, cfg.policy)
    policy.warmup()
    sha = _sha12(args.policy)
    cam = CameraParams.from_config(cfg.camera)
    label_cfg = replace(expert_cfg, noise_fraction=0.0, speed_noise_fraction=0.0)  # labels only, no noise
    renderers: Dict[str, Renderer] = {}
    totals: List[Tuple[str, Dict]] = []
    dt = 1.0 / cfg.loop_rate_hz
    for ep_i in range(args.episodes):
        weather = weathers[ep_i % len(weathers)]
        if weather.name not in renderers:
            renderers[weather.name] = Renderer(town, weather, cam)
        route = pick_route()
        name = "navigation_dynamic" if args.traffic else "navigation"
        task = Task(name, town.name, route.start.name, route.goal.name, route.length_m,
                    tuple(m.command.name for m in route.manoeuvres))
        rec = _RecordingRenderer(renderers[weather.name])
        trng = random.Random("collect-policy/%d/%d" % (args.seed, ep_i))
        expert_seed = trng.randrange(1 << 30)
        lead = bool(args.traffic) and trng.random() < args.lead_cars  # a slower car ahead on the route
        meta = {"town": town.name, "weather": weather.name, "episode": ep_i, "seed": args.seed,
                "route": {"start": route.start.name, "goal": route.goal.name, "length_m": round(route.length_m, 2),
                          "commands": list(task.commands)},
                "expert": {"noise_fraction": 0.0, "fps": cfg.camera.fps, "cruise_mps": [expert_cfg.cruise_min_mps,
                                                                                         expert_cfg.cruise_max_mps]},
                "driver": {"policy": str(args.policy), "sha256_12": sha, "expert_share": args.expert_share,
                           "takeover_lateral_m": args.takeover_lateral,
                           "overrides": list(getattr(args, "overrides", []) or [])},
                "traffic": args.traffic, "lead_car": lead}
        with RunWriter(run_name(out, town.name, weather.name, args.seed, ep_i), camera=camera_meta,
                       vehicle=cfg.name, extra_meta=meta, jpeg_quality=args.jpeg_quality) as writer:
            expert = Expert(route, VehicleParams(), label_cfg, rng=np.random.default_rng(expert_seed),
                            speed_limit_mps=cfg.limits.speed_limit_mps, noise=False)
            rule = _TakeoverRule(args.expert_share, args.takeover_lateral, trng)
            dp = DaggerPolicy(policy, expert, writer, rec, town, rule, dt)
            limit = args.frames_per_episode / cfg.loop_rate_hz if args.frames_per_episode else None
            ep = LockstepEpisode(town, weather, task, dp, cfg, renderer=rec, seed=args.seed * 1000 + ep_i,
                                 expert=False, traffic_cars=args.traffic or None, time_limit_s=limit)
            rec.state_fn = lambda ep=ep: ep.vehicle.state
            dp.traffic = ep.traffic
            if ep.traffic is not None and lead:  # slower than the policy's cruise, 5-9 m ahead on its route
                add_lead_car(ep.traffic, ep.route, trng, ahead_m=(5.0, 9.0))
            res = ep.run()
            path = writer.path
        summary = {"frames": dp.frames, "expert_frames": dp.expert_frames, "takeovers": rule.takeovers,
                   "car_ahead": dp.car_ahead, "outcome": res.outcome, "route_m": route.length_m,
                   "progress_m": res.progress_m, "sim_s": res.sim_s,
                   "steer_mae": float(np.mean(dp.steer_err)) if dp.steer_err else float("nan")}
        totals.append((str(path), summary))
        log.info("episode %d %s %s -> %s: %s", ep_i, weather.name, route.start.name, route.goal.name, summary)
    return totals


def summary_line(totals: List[Tuple[str, Dict]], wall_s: float, out: Path) -> str:
    frames = sum(s["frames"] for _, s in totals)
    ex = sum(s["expert_frames"] for _, s in totals)
    outcomes: Dict[str, int] = {}
    for _, s in totals:
        outcomes[s["outcome"]] = outcomes.get(s["outcome"], 0) + 1
    errs = [s["steer_mae"] for _, s in totals if math.isfinite(s["steer_mae"])]
    return ("sitl collect --policy: %d episodes, %d frames (%.0f%% driven by the expert, %d take-overs, %d with a "
            "car ahead), outcomes %s, policy steer vs the expert's label MAE %.4f, %.1f s (%.0f frames/s) -> %s"
            % (len(totals), frames, 100.0 * ex / max(frames, 1), sum(s["takeovers"] for _, s in totals),
               sum(s["car_ahead"] for _, s in totals),
               " ".join("%s=%d" % kv for kv in sorted(outcomes.items())), float(np.mean(errs)) if errs else float("nan"),
               wall_s, frames / max(wall_s, 1e-9), out))

