"""The speed governor: an opt-in rule after the thesis's post-processing that steers the gas by the model's own
speed head (``[governor]`` in the vehicle config, off by default; ``sim.toml`` turns it on). Called by
``PostProcessor`` once per drive-loop step when enabled.

Why (issue 18): the speed head predicts from the image the speed the expert drove there; the gas branch of a
behaviour-cloned model follows its speed *input* instead (Codevilla 2019's inertia problem). The governor aims
the expert's own speed law at the speed head: ``gas_per_mps * target + kp * (target - measured)``.

1. floor: not braking, and the model's gas at least ``min_gas_ratio`` of what holds the measured speed (the
   model is not slowing down on purpose) -> gas at least the law's;
2. turns (``turn_mps`` > 0): in a LEFT/RIGHT branch the target is at most ``turn_mps``, and above it the law's
   gas (or brake) replaces a larger gas (the bundled model under-steers in turns at the expert's cruise);
3. slowing down (``slow_margin_mps`` > 0): measured speed more than the margin above the speed head (a car
   ahead, a curve) -> the law's gas or brake replaces a larger throttle, in any branch.

With the governor off, slowing for what is ahead must come from the model's gas and brake outputs alone.
"""
import math
from typing import List, Tuple

from inference.config import GovernorConfig

TURN_BRANCHES = (1, 2)  # LEFT, RIGHT (branch = command code - 2)


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def govern(g: GovernorConfig, gas: float, brake: float, pred_speed: float, branch: int,
           speed_mps: float, fired: List[str]) -> Tuple[float, float]:
    """(gas, brake) after the governor's rules (see the module docstring); the names of the rules that changed
    them are appended to ``fired``. ``speed_mps`` is finite (the caller's unknown speed is 0)."""
    target = pred_speed
    turn = g.turn_mps > 0.0 and branch in TURN_BRANCHES
    if turn:
        target = min(g.turn_mps, pred_speed) if math.isfinite(pred_speed) else g.turn_mps
    holding_gas = g.gas_per_mps * max(speed_mps, 0.0)
    if math.isfinite(target) and brake == 0.0 and gas >= g.min_gas_ratio * holding_gas:
        floor = _clamp(g.gas_per_mps * target + g.kp * (target - speed_mps), 0.0, 1.0)
        if floor > gas:
            gas = floor
            fired.append("speed_track")
    slow = g.slow_margin_mps > 0.0 and math.isfinite(target) and speed_mps > target + g.slow_margin_mps
    if (turn and speed_mps > target) or slow:
        u = g.gas_per_mps * target + g.kp * (target - speed_mps)
        if u < gas - brake:
            gas, brake = _clamp(u, 0.0, 1.0), _clamp(-u, 0.0, 1.0)
            fired.append("slow_down" if slow else "turn_speed")
    return gas, brake
