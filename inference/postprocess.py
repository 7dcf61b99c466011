"""Control post-processing: the policy's raw (steer, gas, brake, speed head) -> requested ``Controls``.

The first safety layer (ARCHITECTURE "Safety, in layers"; source thesis sections 5.4 and 5.8 and the
CIL reference agent), run once per drive-loop step. Each rule is switchable in ``PostprocessConfig``:

1. clamp steer to [-1, 1], gas and brake to [0, 1];
2. brake below ``brake_threshold`` is zero ("fake braking", thesis 5.8.3);
3. gas > brake -> brake = 0 (acceleration/brake conflict, thesis 5.8.1);
4. the speed governor, where the vehicle config turns it on (``[governor]``, inference/governor.py: not the
   thesis's; it aims the expert's speed law at the speed head);
4c. anti-stall: measured speed below ``stall_speed_mps`` while the speed head predicts more than
   ``stall_pred_speed_mps`` -> add ``stall_gas`` and drop the brake (thesis 5.4 "fake stopping"; the CIL
   agent does this at < 2 m/s measured vs > 3 m/s predicted, scaled here for a 3 m/s truck);
5. no gas above ``limits.speed_limit_mps`` (thesis 5.8.2), after anti-stall so the limit always wins;
6. throttle = gas - brake (brake is ESC braking), and no negative throttle below
   ``reverse_lockout_speed_mps`` when ``limits.reverse_allowed`` is False (the ESC would reverse);
7. optional first-order low-pass on steering.

Non-finite predictions are passed on as NaN controls so the actuator safety layer (the one place that
decides) turns them into neutral; the filter state is not updated from them.
"""
import math
from typing import Mapping, Optional, Tuple

from firmware_bridge.config import LimitsConfig
from firmware_bridge.safety import OUTPUT_RANGE_MARGIN, out_of_range
from firmware_bridge.types import Controls
from inference.config import GovernorConfig, PostprocessConfig
from inference.governor import govern
from inference.types import Prediction

NAN = float("nan")


def output_fault(pred: Prediction, ranges: Mapping[str, Tuple[float, float]]) -> str:
    """Why ``pred`` is not a model's answer but a fault ("" when it is one): a finite output outside the range
    the model declares (``ModelMetadata.output_ranges``: steer, gas, brake, speed_pred_mps) by more than
    ``OUTPUT_RANGE_MARGIN`` of the span (9.5e29 is not steering). Non-finite values are the actuator
    layer's (NON_FINITE), as before; an absurd finite one is refused the same way, never clamped into full
    lock."""
    for name, value in (("steer", pred.steer), ("gas", pred.gas), ("brake", pred.brake),
                        ("speed_pred_mps", pred.speed_pred_mps)):
        lo, hi = ranges[name]
        v = float(value)
        if math.isfinite(v) and out_of_range(v, lo, hi):
            return (f"model output out of range: {name} {v:.4g} outside the declared [{lo:g}, {hi:g}] by more "
                    f"than {OUTPUT_RANGE_MARGIN:g} of the range (a broken or wrongly exported model)")
    return ""


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


class PostProcessor:
    def __init__(self, pp: PostprocessConfig, limits: LimitsConfig,
                 governor: GovernorConfig = GovernorConfig()) -> None:
        self.pp = pp
        self.limits = limits
        self.governor = governor
        self._steer_filtered: Optional[float] = None
        self.fired: Tuple[str, ...] = ()  # names of the rules that changed the last prediction (for the log)

    def reset(self) -> None:
        """Forget the steering filter (after a stall or a disengagement)."""
        self._steer_filtered = None

    def apply(self, pred: Prediction, speed_mps: float) -> Controls:
        pp, limits = self.pp, self.limits
        fired = []
        steer, gas, brake = float(pred.steer), float(pred.gas), float(pred.brake)
        if not (math.isfinite(steer) and math.isfinite(gas) and math.isfinite(brake)):
            self.fired = ("nonfinite",)
            return Controls(steer=NAN, throttle=NAN, engaged=True, t_mono_ns=pred.t_mono_ns)
        if not math.isfinite(speed_mps):
            speed_mps = 0.0  # unknown speed: assume standing (no anti-stall push, reverse stays locked)
            fired.append("speed_unknown")

        steer = _clamp(steer, -1.0, 1.0)
        gas = _clamp(gas, 0.0, 1.0)
        brake = _clamp(brake, 0.0, 1.0)
        if brake > 0.0 and brake < pp.brake_threshold:
            brake = 0.0
            fired.append("brake_threshold")
        if pp.gas_beats_brake and gas > brake and brake > 0.0:
            brake = 0.0
            fired.append("gas_beats_brake")
        pred_speed = float(pred.speed_pred_mps)
        if self.governor.enabled:
            gas, brake = govern(self.governor, gas, brake, pred_speed, pred.branch, speed_mps, fired)
        if (pp.anti_stall and math.isfinite(pred_speed) and speed_mps < pp.stall_speed_mps
                and pred_speed > pp.stall_pred_speed_mps):
            gas = min(1.0, gas + pp.stall_gas)
            brake = 0.0
            fired.append("anti_stall")
        if pp.limit_speed and speed_mps > limits.speed_limit_mps and gas > 0.0:
            gas = 0.0
            fired.append("speed_limit")

        throttle = gas - brake
        if not limits.reverse_allowed and throttle < 0.0 and speed_mps < pp.reverse_lockout_speed_mps:
            throttle = 0.0
            fired.append("reverse_lockout")

        alpha = pp.steer_lowpass_alpha
        if alpha < 1.0:
            if self._steer_filtered is None:
                self._steer_filtered = steer
            else:
                self._steer_filtered += alpha * (steer - self._steer_filtered)
            steer = self._steer_filtered
        self.fired = tuple(fired)
        return Controls(steer=steer, throttle=throttle, engaged=True, t_mono_ns=pred.t_mono_ns)
