"""Shadow mode in the simulator (``sitl shadow``): the expert drives by radio, the model shadows.

This is what ``drive --shadow`` does on the truck, with the expert as the human. Nothing else changes:
- the simulated autopilot runs in MANUAL, with the expert's sticks on its RC input (channels 1 and 3,
  through the vehicle's calibration);
- the real drive loop runs in shadow mode on the rendered camera and the route, over a read-only link that
  sends nothing (not even a release);
- its ``ShadowReport`` compares the model with those sticks.

A user can read the report a model would get on the truck before taking it there. The tests use it to show
that the report flags a broken (NaN) or badly offset model. The loop is the benchmark's lockstep one
(``sitl.bench.LockstepEpisode``), on one simulated clock.

  sitl shadow --model M.onnx --town town1 --task navigation --weather clear_noon --out DIR
"""
import math
from pathlib import Path
from typing import Any, Dict, Optional

from firmware_bridge.pwm import value_to_pwm
from inference.config import VehicleConfig
from inference.drive import DriveLoop
from inference.shadow import ShadowReport
from sitl.bench import GOAL_RADIUS_M, LockstepEpisode
from sitl.expert import Expert
from sitl.tasks import Task


def shadow_episode(town: Any, weather: Any, task: Task, policy: Any, cfg: VehicleConfig, out_dir: Path, *,
                   seed: int = 0, human_offset: float = 0.0, time_limit_s: Optional[float] = None,
                   model_name: str = "") -> Dict[str, Any]:
    """Drive ``task`` with the expert on the radio and ``policy`` shadowing; returns the report's summary
    (also written to ``out_dir``: summary.json, report.html, frames/). ``human_offset``: added to the
    expert's steering, a human who drives off the model's line (for tests of the report)."""
    ep = LockstepEpisode(town, weather, task, policy, cfg, seed=seed, expert=False, traffic_cars=0,
                         time_limit_s=time_limit_s if time_limit_s is not None else 4.0 * task.length_m / 1.0 + 20.0)
    report = ShadowReport(Path(out_dir), cfg, model=model_name)
    ep.loop = DriveLoop(ep.camera, policy, ep.follower, ep.link, clock=ep.clock, config=cfg, observers=[report],
                        shadow=True)
    ch = cfg.channels
    ep.ap.rc.set(ch.steering.channel, ch.steering.pwm_trim)
    ep.ap.rc.set(ch.throttle.channel, ch.throttle.pwm_trim)
    ep.prepare()  # connect, arm and MANUAL as a driver would; from here on the link only listens
    ep.link.read_only = True
    expert = Expert(ep.route, ep.vehicle.params, speed_limit_mps=cfg.limits.speed_limit_mps, noise=False)
    goal = ep.route.path[-1]
    start = ep.sim_s
    outcome = "timeout"
    overridden = 0  # steps on which the autopilot held an RC override from the companion (must stay 0)
    while ep.sim_s - start < ep.time_limit_s:
        action = expert.act(ep.vehicle.state, ep.drive_period_s)
        steer = max(-1.0, min(1.0, action.steer_applied + human_offset))
        throttle = max(-cfg.limits.throttle_cap, min(cfg.limits.throttle_cap, action.throttle_cmd))
        ep.ap.rc.set(ch.steering.channel, value_to_pwm(steer, ch.steering))
        ep.ap.rc.set(ch.throttle.channel, value_to_pwm(throttle, ch.throttle))
        ep.drive_step()
        overridden += int(bool(ep.ap.overrides))
        st = ep.vehicle.state
        if math.hypot(st.x_m - goal[0], st.y_m - goal[1]) <= GOAL_RADIUS_M:
            outcome = "goal"
            break
        if not ep.town.on_road(st.x_m, st.y_m):
            outcome = "offroad"
            break
    ep.loop.finish()  # closes the report: summary.json and report.html
    ep.link.close()
    doc = report.summary()
    doc["outcome"] = outcome
    doc["steps_with_an_override"] = overridden
    return doc
