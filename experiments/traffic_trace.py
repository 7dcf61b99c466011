"""One benchmark episode with traffic, traced car by car: why the model did or did not slow for a car.

  python experiments/traffic_trace.py MODEL.onnx --town town1 --start JK_0 --goal EF_0 [--weather clear_noon] \
      [--suite corl2017 --task navigation_dynamic | --suite follow --task navigation_follow] [--tail 60] \
      [--set governor.slow_margin_mps=0]

The episode is the lockstep benchmark's (same task list, seed and traffic as ``sitl bench --episodes-per-task
3``, the sim vehicle config plus ``--set``). For each of the last ``--tail`` drive steps it prints the
simulated time, the command, the truck's speed, the model's steer / gas / brake and its speed head, the
nearest car (distance between centres, bearing and heading relative to the truck, its speed) and the gap the
expert brakes for (``Traffic.gap_ahead_m``: a car in the truck's corridor ahead, or "-").
"""
import argparse
import math
import sys

from highcam_diagnosis import (  # the sibling script (experiments/ is on sys.path when run)
    add_episode_args,
    find_task,
)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_episode_args(p, task_default="navigation_dynamic")
    p.add_argument("--suite", default="corl2017")
    p.add_argument("--tail", type=int, default=60, help="print the last N drive steps")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    a = p.parse_args(argv)

    from inference.config import load_vehicle_config
    from inference.policy import Policy
    from sitl.bench import LockstepEpisode
    from sitl.weather import get_weather
    from sitl.world import load_town

    cfg = load_vehicle_config("sim", ['policy.providers=["CPUExecutionProvider"]'] + a.set)
    pol = Policy(a.model, cfg.policy)
    town = load_town(a.town)
    i, task = find_task(town, a, a.suite)
    rec, held = [], {}

    class Recorder:
        meta = pol.meta

        def predict(self, x, v, c):
            pr = pol.predict(x, v, c)
            ep = held["ep"]
            st = ep.vehicle.state
            me = (st.x_m, st.y_m, st.yaw_rad)
            near = None
            for car in ep.traffic.cars if ep.traffic is not None else ():
                cx, cy, cyaw = car.pose()
                d = math.hypot(cx - me[0], cy - me[1])
                if near is None or d < near[0]:
                    bearing = (math.degrees(math.atan2(cy - me[1], cx - me[0]) - me[2]) + 180.0) % 360.0 - 180.0
                    heading = (math.degrees(cyaw - me[2]) + 180.0) % 360.0 - 180.0
                    near = (d, bearing, heading, car.speed_mps)
            gap = ep.traffic.gap_ahead_m(me) if ep.traffic is not None else None
            rec.append((ep.sim_s, int(c), st.speed_mps, pr.steer, pr.gas, pr.brake, pr.speed_pred_mps, near, gap))
            return pr

    ep = LockstepEpisode(town, get_weather(a.weather), task, Recorder(), cfg, seed=i)
    held["ep"] = ep
    res = ep.run()
    print("%s %s %s -> %s (%s): %s at %.1f of %.1f m after %.1f s; the expert: %s in %s s" % (
        a.model, a.task, a.start, a.goal, a.weather, res.outcome, res.progress_m, res.route_length_m, res.sim_s,
        res.expert_outcome, res.expert_time_s))
    print("t s | command | speed | steer | gas | brake | speed head | nearest car: m, bearing, heading, m/s | gap m")
    for t, c, v, steer, gas, brake, head, near, gap in rec[-a.tail:]:
        car = "%.2f %+.0f %+.0f %.2f" % near if near else "-"
        print("%.2f | %d | %.2f | %+.3f | %.3f | %.3f | %.2f | %s | %s" % (
            t, c, v, steer, gas, brake, head, car, "%.2f" % gap if gap is not None else "-"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
