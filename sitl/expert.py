"""The expert driver of data collection: pure pursuit on the lane centre, varying speeds, noise injection.

Role: drive a planned ``Route`` with ``sitl/vehicle.py``'s ``BicycleModel`` directly (no MAVLink) and say,
at every control step, what a good driver would command: the *label*. Codevilla et al. 2017 (sec. 5.1,
"Noise injection") perturb the applied steering with triangular impulses and record the driver's
reaction to the drift, so the data shows how to recover from mistakes the policy will make; the
perturbed steps are flagged (``perturbed``) and their frames show the perturbed truck, their steer label
is the expert's correction computed from that perturbed pose.

Steering: pure pursuit (Coulter 1992) at the rear axle, look-ahead growing with speed. Speed: a cruise
speed redrawn every few seconds, capped by the curvature ahead (lateral acceleration limit) and by a
braking profile towards curves and the goal; throttle is a feed-forward of the ESC's speed per unit
throttle plus a proportional term; negative means brake.
"""
import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from inference.types import CommandCode
from sitl.traffic import speed_for_gap
from sitl.vehicle import BicycleModel, VehicleParams, VehicleState
from sitl.world import SAMPLE_STEP_M, Route

CREEP_MPS = 0.4  # slowest commanded speed before the goal: above the ESC's stiction, stops in 2 cm


@dataclass(frozen=True)
class ExpertConfig:
    # Pure pursuit look-ahead L = min + gain * v (clamped): 0.8 m is ~1.6 wheelbases, enough to stay
    # stable at 20 Hz control; 0.45 s of travel on top keeps ~1.9 m at 2.5 m/s.
    lookahead_min_m: float = 0.8
    lookahead_gain_s: float = 0.45
    lookahead_max_m: float = 2.5
    # Cruise speeds drawn per period: 1/5 scale of 20-50 km/h town driving is 1.1-2.8 m/s; the vehicle
    # config's speed limit (3 m/s) caps it.
    cruise_min_mps: float = 1.2
    cruise_max_mps: float = 2.8
    cruise_period_min_s: float = 4.0
    cruise_period_max_s: float = 12.0
    # Comfortable driving: 1.5 m/s^2 lateral (0.15 g) and braking.
    lateral_accel_mps2: float = 1.5
    decel_mps2: float = 1.5
    speed_kp: float = 0.5  # throttle per m/s of speed error
    # Noise injection (Codevilla 2017: triangular steering impulses of random duration and intensity).
    # Share of time perturbed, on average: our choice, enough recoveries to learn from (each perturbation is
    # followed by ~1 s of labelled correction) while four fifths of the data stay clean lane keeping.
    noise_fraction: float = 0.2
    # Durations and peaks: the largest that keep the truck's wheels off the kerb at 2.8 m/s (tests/sitl/
    # test_expert.py: lateral error stays < 0.45 m with the expert correcting).
    noise_duration_min_s: float = 0.4
    noise_duration_max_s: float = 1.2
    noise_peak_min: float = 0.10  # in normalised steer units (1 = full lock)
    noise_peak_max: float = 0.35
    # Stop a perturbation that has pushed the truck this far off the lane centre (the truck is 0.6 m
    # wide in a 1.2 m lane: 0.3 m more and a wheel is on the kerb).
    noise_abort_lateral_m: float = 0.35
    # Speed noise (issue 18, off by default): the steering noise's idea for the throttle. Now and then the
    # applied throttle is a brake of random strength for a random time, or until the truck is down to
    # speed_noise_floor_mps; the label stays the expert's gas, so the data holds what to do when the truck
    # is slower than it should be (a policy that copies its speed input never sees that otherwise).
    speed_noise_fraction: float = 0.0
    speed_noise_duration_min_s: float = 0.5
    speed_noise_duration_max_s: float = 2.0
    speed_noise_brake_min: float = 0.1
    speed_noise_brake_max: float = 0.5
    speed_noise_floor_mps: float = 0.2


@dataclass(frozen=True)
class ExpertAction:
    steer: float  # label: the expert's steering, [-1, 1] +right
    throttle: float  # label: gas [0, 1]
    brake: float  # label: [0, 1]
    steer_applied: float  # what goes to the vehicle (steer + noise)
    throttle_cmd: float  # [-1, 1] to the vehicle (gas - brake)
    perturbed: bool
    command: CommandCode  # ground truth at the truck's position
    s_m: float  # progress along the route
    lateral_m: float  # + = left of the lane centre
    target_speed_mps: float
    throttle_applied: float = float("nan")  # what goes to the vehicle: throttle_cmd, or the speed noise's brake


class Expert:
    """Drives one route; call ``act(state, dt_s)`` once per control step."""

    def __init__(self, route: Route, params: VehicleParams, cfg: Optional[ExpertConfig] = None,
                 rng: Optional[np.random.Generator] = None, speed_limit_mps: float = 3.0,
                 noise: bool = True) -> None:
        self.route, self.params = route, params
        self.cfg = cfg = cfg or ExpertConfig()
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.noise = noise
        self.speed_limit_mps = speed_limit_mps
        self.s_m = 0.0
        self._t_s = 0.0
        self._cruise = self._draw_cruise()
        self._cruise_until = self._t_s + self.rng.uniform(cfg.cruise_period_min_s, cfg.cruise_period_max_s)
        self._noise_t0: Optional[float] = None
        self._noise_len = 0.0
        self._noise_peak = 0.0
        mean_len = 0.5 * (cfg.noise_duration_min_s + cfg.noise_duration_max_s)
        frac = min(max(cfg.noise_fraction, 0.0), 0.9)
        self._noise_rate_hz = frac / (mean_len * (1.0 - frac)) if frac > 0 else 0.0
        self.v_profile = self._speed_profile()
        self._snoise_until: Optional[float] = None
        self._snoise_brake = 0.0
        smean = 0.5 * (cfg.speed_noise_duration_min_s + cfg.speed_noise_duration_max_s)
        sfrac = min(max(cfg.speed_noise_fraction, 0.0), 0.9)
        self._snoise_rate_hz = sfrac / (smean * (1.0 - sfrac)) if sfrac > 0 else 0.0

    def _draw_cruise(self) -> float:
        c = self.cfg
        return float(min(self.rng.uniform(c.cruise_min_mps, c.cruise_max_mps), self.speed_limit_mps))

    def _speed_profile(self) -> np.ndarray:
        """Highest speed at each path sample: curvature limit, then braking feasibility backwards."""
        c = self.cfg
        k = np.abs(self.route.curvature)
        # Smooth over the wheelbase: the path's curvature between samples is noisy.
        n = max(1, int(round(self.params.wheelbase_m / SAMPLE_STEP_M)))
        k = np.convolve(k, np.ones(2 * n + 1) / (2 * n + 1), mode="same")
        v = np.sqrt(c.lateral_accel_mps2 / np.maximum(k, 1e-6))
        v = np.minimum(v, self.speed_limit_mps)
        v[-1] = 0.0
        ds = np.diff(self.route.s)
        for i in range(len(v) - 2, -1, -1):
            v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2.0 * c.decel_mps2 * ds[i]))
        return v

    @property
    def done(self) -> bool:
        return self.s_m >= self.route.length_m - 0.3

    def _noise(self, lateral_m: float, dt_s: float) -> float:
        c = self.cfg
        if not self.noise:
            return 0.0
        if self._noise_t0 is None:
            if self._noise_rate_hz > 0 and self.rng.random() < self._noise_rate_hz * dt_s:
                self._noise_t0 = self._t_s
                self._noise_len = float(self.rng.uniform(c.noise_duration_min_s, c.noise_duration_max_s))
                self._noise_peak = float(self.rng.uniform(c.noise_peak_min, c.noise_peak_max)
                                         * self.rng.choice((-1.0, 1.0)))
            else:
                return 0.0
        u = (self._t_s - self._noise_t0) / self._noise_len
        if u >= 1.0 or abs(lateral_m) > c.noise_abort_lateral_m:
            self._noise_t0 = None
            return 0.0
        return self._noise_peak * (1.0 - abs(2.0 * u - 1.0))  # triangle: 0 -> peak -> 0

    def _speed_noise(self, v_mps: float, dt_s: float) -> Optional[float]:
        """The perturbing throttle (a brake, < 0) while a speed perturbation runs, else None."""
        c = self.cfg
        if not self.noise or self._snoise_rate_hz <= 0.0:
            return None
        if self._snoise_until is None:
            if self.rng.random() >= self._snoise_rate_hz * dt_s:
                return None
            self._snoise_until = self._t_s + float(self.rng.uniform(c.speed_noise_duration_min_s,
                                                                    c.speed_noise_duration_max_s))
            self._snoise_brake = float(self.rng.uniform(c.speed_noise_brake_min, c.speed_noise_brake_max))
        if self._t_s >= self._snoise_until or v_mps < c.speed_noise_floor_mps:
            self._snoise_until = None
            return None
        return -self._snoise_brake

    def act(self, state: VehicleState, dt_s: float, gap_ahead_m: Optional[float] = None,
            speed_cap_mps: Optional[float] = None) -> ExpertAction:
        """The label and the applied action for this control step. ``gap_ahead_m``: distance to a car in
        the truck's lane ahead (``sitl.traffic``), which the expert slows down and stops for; ``speed_cap_mps``:
        the highest speed the road users ahead allow (``Traffic.speed_cap_mps``: a stopped car, a person)."""
        c, p, route = self.cfg, self.params, self.route
        self.s_m, lateral = route.project(state.x_m, state.y_m, s_hint_m=self.s_m)
        v = max(state.speed_mps, 0.0)
        # Pure pursuit: the goal point on the path L ahead of the rear axle's projection.
        look = min(max(c.lookahead_min_m + c.lookahead_gain_s * v, c.lookahead_min_m), c.lookahead_max_m)
        gx, gy, _ = route.pose_at(self.s_m + look)
        if self.s_m + look > route.length_m:  # past the goal: aim along the last heading
            ex, ey, eyaw = route.pose_at(route.length_m)
            extra = self.s_m + look - route.length_m
            gx, gy = ex + extra * math.cos(eyaw), ey + extra * math.sin(eyaw)
        alpha = math.atan2(gy - state.y_m, gx - state.x_m) - state.yaw_rad
        alpha = (alpha + math.pi) % (2 * math.pi) - math.pi
        ld = max(math.hypot(gx - state.x_m, gy - state.y_m), 1e-3)
        wheel = math.atan2(2.0 * p.wheelbase_m * math.sin(alpha), ld)  # + = left (ENU)
        steer = float(np.clip(-wheel / p.max_steer_rad, -1.0, 1.0)) + 0.0  # +right (+0.0: no -0 in the CSV)

        # Speed.
        if self._t_s >= self._cruise_until:
            self._cruise = self._draw_cruise()
            self._cruise_until = self._t_s + self.rng.uniform(c.cruise_period_min_s, c.cruise_period_max_s)
        # Look ahead by the ESC's lag: the speed asked for now is reached ~one time constant later.
        ahead = 0.3 + v * p.esc_time_constant_s
        i = int(np.clip(np.searchsorted(route.s, self.s_m + ahead), 0, len(route.s) - 1))
        # Creep the last metres at CREEP_MPS: the braking profile ends at zero exactly on the goal.
        target = min(self._cruise, max(float(self.v_profile[i]), CREEP_MPS))
        if gap_ahead_m is not None:
            target = min(target, speed_for_gap(self._cruise, gap_ahead_m))
        if speed_cap_mps is not None:
            target = min(target, speed_cap_mps if speed_cap_mps >= 0.05 else 0.0)
        if self.done:
            target = 0.0
        u = target / p.max_speed_mps + c.speed_kp * (target - v)
        u = float(np.clip(u, -1.0, 1.0))
        if target == 0.0 and v < 0.3:
            u = -0.5  # hold the truck at the goal
        noise = self._noise(lateral, dt_s)
        applied = float(np.clip(steer + noise, -1.0, 1.0))
        # Speed noise only where the expert itself wants to go on (not when braking or stopped for the goal).
        slow = self._speed_noise(v, dt_s) if target > CREEP_MPS and u > 0.0 else None
        self._t_s += dt_s
        return ExpertAction(steer=steer, throttle=max(u, 0.0), brake=max(-u, 0.0), steer_applied=applied,
                            throttle_cmd=u, perturbed=noise != 0.0 or slow is not None,
                            command=route.command_at(self.s_m), s_m=self.s_m, lateral_m=lateral,
                            target_speed_mps=target, throttle_applied=u if slow is None else slow)


# --------------------------------------------------------------------------- the benchmark's reference


@dataclass(frozen=True)
class ReferenceRun:
    """The expert's drive of a benchmark episode: what the policy's pace is measured against."""

    outcome: str  # success | offroad | collision | timeout
    time_s: float  # simulated seconds from the start to the goal (or to the end of the run)
    progress_m: float  # along the route
    mean_speed_mps: float  # progress_m / time_s
    cruise_mps: float  # the fixed cruise speed it drove at


def reference_cruise_mps(speed_limit_mps: float, cfg: Optional[ExpertConfig] = None) -> float:
    """The reference expert's cruise: the middle of the cruise range the data was collected with (the
    expected cruise of the training data, 2.0 m/s with the defaults), capped by the speed limit."""
    c = cfg or ExpertConfig()
    return float(min(0.5 * (c.cruise_min_mps + c.cruise_max_mps), speed_limit_mps))


def drive_reference(town, route: Route, params: VehicleParams, *, speed_limit_mps: float,
                    throttle_cap: float = 1.0, traffic=None, control_dt_s: float = 0.05,
                    physics_dt_s: float = 0.02, goal_radius_m: float = 2.0, collision_m: float = 0.6,
                    time_limit_s: Optional[float] = None) -> ReferenceRun:
    """Drive ``route`` from standstill with the expert, no noise, at the fixed ``reference_cruise_mps``
    (a drawn cruise would make the reference a lottery), on ``sitl.vehicle``'s model directly: no camera,
    no MAVLink. The throttle is capped like the companion's (``throttle_cap``); the expert decides every
    ``control_dt_s`` (the drive loop's period), the vehicle and ``traffic`` step at ``physics_dt_s``.
    The run ends by the benchmark's rules: within ``goal_radius_m`` of the goal, off the road, a car
    closer than ``collision_m`` or a person touched (``Traffic.collision``), or ``time_limit_s`` (default: route
    at 0.3 m/s + 60 s)."""
    cruise = reference_cruise_mps(speed_limit_mps)
    cfg = ExpertConfig(noise_fraction=0.0, cruise_min_mps=cruise, cruise_max_mps=cruise)
    vehicle = BicycleModel(params)
    x, y, yaw = route.pose_at(0.0)
    vehicle.reset(x, y, yaw)
    expert = Expert(route, params, cfg, rng=np.random.default_rng(0), speed_limit_mps=speed_limit_mps, noise=False)
    limit = time_limit_s if time_limit_s is not None else route.length_m / 0.3 + 60.0
    gx, gy = route.path[-1][0], route.path[-1][1]
    substeps = max(1, int(round(control_dt_s / physics_dt_s)))
    h = control_dt_s / substeps
    cap = max(0.0, min(1.0, throttle_cap))
    t, outcome = 0.0, "timeout"
    while t < limit:
        st = vehicle.state
        if math.hypot(st.x_m - gx, st.y_m - gy) <= goal_radius_m:
            outcome = "success"
            break
        if not town.on_road(st.x_m, st.y_m):
            outcome = "offroad"
            break
        ego = (st.x_m, st.y_m, st.yaw_rad)
        if traffic is not None and traffic.collision(ego, collision_m):
            outcome = "collision"
            break
        gap = traffic.gap_ahead_m(ego) if traffic is not None else None
        allowed = traffic.speed_cap_mps(ego) if traffic is not None else None
        act = expert.act(st, control_dt_s, gap_ahead_m=gap, speed_cap_mps=allowed)
        u = max(-cap, min(cap, act.throttle_cmd))
        for _ in range(substeps):
            vehicle.step(act.steer_applied, u, h)
            if traffic is not None:
                s = vehicle.state
                traffic.step(h, ego=(s.x_m, s.y_m, s.yaw_rad), ego_speed_mps=s.speed_mps)
        t += control_dt_s
    t = round(t, 3)
    return ReferenceRun(outcome=outcome, time_s=t, progress_m=round(expert.s_m, 2),
                        mean_speed_mps=round(expert.s_m / t, 3) if t > 0 else 0.0, cruise_mps=cruise)
