"""Branch-masked weighted L1 loss of the conditional-imitation policy.

A sample trains only the branch its command selects (branch = code - 2); the speed head trains on every
sample. Per sample:

    loss = w_branch * (w_steer |steer - steer*| + w_gas |gas - gas*| + w_brake |brake - brake*|)
         + w_speed * |speed_pred - speed*| / speed_norm_mps

An optional per-sample term mask (columns steer, gas, brake, speed; 1 = train that term, 0 = drop it, more
than 1 = weigh it more) drops terms for some samples: the steer term of perturbed rows (``--perturbed
drop-steer``), everything but steer for steer-only data (``--steer-only``: junction geometry recorded under
other traffic, whose gas, brake and speed labels would shift the speed behaviour), the speed term of frames
the model drove (their measured speed is its own); takeovers and the frames before them weigh
``--intervention-weight`` (finetune/train.py ``training_term_mask``).

Speed is compared in the model's normalised units (m/s / ``speed_norm_mps``, as coiltraine does with its
SPEED_FACTOR) so that a 1 m/s error does not outweigh the controls, which live in [-1, 1] / [0, 1].

``kind="mse"`` squares the errors instead (source thesis 7.2: the SuperCam variants were trained with an
MSE loss; its CIL section 5.6 keeps the absolute error), with the same weights and masking.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Dict, Optional

from inference.errors import UserError

if TYPE_CHECKING:  # the functions below take tensors but call no torch function: the presets and
    import torch  # weights_named import without torch (finetune --help without the train extra)


@dataclass(frozen=True)
class LossWeights:
    steer: float
    gas: float
    brake: float
    branch: float  # weight of the (masked) branch term
    speed: float  # weight of the speed-head term


# coiltraine (Codevilla et al. 2018/2019 configs): VARIABLE_WEIGHT Steer 0.5, Gas 0.45, Brake 0.05;
# BRANCH_LOSS_WEIGHT 0.95 for the branches, 0.05 for speed.
COILTRAINE = LossWeights(steer=0.5, gas=0.45, brake=0.05, branch=0.95, speed=0.05)
# Source thesis eq. in section 5.6: Loss = 0.95 (0.45 Steer + 0.45 Gas + 0.45 Brake) + 0.05 Speed.
THESIS = LossWeights(steer=0.45, gas=0.45, brake=0.45, branch=0.95, speed=0.05)
# Steering first: where the steer labels are small and mostly zero (lane keeping on gentle curves, as in the
# simulator: |steer| median 0.015), L1 pulls steer towards the median; a larger steer share counters that.
STEER = LossWeights(steer=0.8, gas=0.15, brake=0.05, branch=0.95, speed=0.05)
PRESETS: Dict[str, LossWeights] = {"coiltraine": COILTRAINE, "thesis": THESIS, "steer": STEER}
LOSS_KINDS = ("l1", "mse")


def weights_named(name: str) -> LossWeights:
    """A preset by name, or explicit weights ``steer=0.6,gas=0.35,brake=0.05`` (any of steer, gas, brake,
    branch, speed; the rest from coiltraine's)."""
    if name in PRESETS:
        return PRESETS[name]
    if "=" in name:
        values = asdict(COILTRAINE)
        for part in name.split(","):
            key, _, val = part.partition("=")
            key = key.strip()
            try:
                v = float(val)
            except ValueError:
                v = -1.0
            if key not in values or not (0.0 <= v <= 10.0):
                raise UserError("loss weights %r: %r is not NAME=VALUE with NAME one of %s and VALUE 0..10"
                                % (name, part, ", ".join(values)))
            values[key] = v
        return LossWeights(**values)
    raise UserError("unknown loss weights %r: use one of %s, or e.g. steer=0.6,gas=0.35,brake=0.05"
                    % (name, ", ".join(sorted(PRESETS))))


def select_branch(branches: torch.Tensor, command: torch.Tensor) -> torch.Tensor:
    """(B,4,3) all branches, (B,) CARLA codes 2..5 -> (B,3) the commanded branch's outputs."""
    idx = (command.long() - 2).view(-1, 1, 1).expand(-1, 1, branches.shape[2])
    return branches.gather(1, idx).squeeze(1)


def branch_masked_loss(branches: torch.Tensor, speed_pred: torch.Tensor, controls: torch.Tensor,
                       speed_mps: torch.Tensor, command: torch.Tensor, weights: LossWeights,
                       speed_norm_mps: float, term_mask: Optional[torch.Tensor] = None,
                       kind: str = "l1") -> Dict[str, torch.Tensor]:
    """Per-sample and mean loss terms.

    branches (B,4,3), speed_pred (B,1) m/s, controls (B,3) targets steer/gas/brake, speed_mps (B,),
    command (B,) codes, term_mask (B,4) per sample and term (steer, gas, brake, speed) its weight: 1 = train
    it, 0 = drop it (None = all 1), kind l1 | mse. Returns {"loss": scalar, "per_sample": (B,),
    "branch": scalar, "speed": scalar}.
    """
    if kind not in LOSS_KINDS:
        raise UserError("unknown loss %r: use one of %s" % (kind, ", ".join(LOSS_KINDS)))
    pred = select_branch(branches, command)  # (B,3)
    diff = pred - controls
    err = diff * diff if kind == "mse" else diff.abs()  # (B,3)
    sdiff = (speed_pred.view(-1) - speed_mps.view(-1)) / float(speed_norm_mps)  # (B,) normalised units
    speed_term = sdiff * sdiff if kind == "mse" else sdiff.abs()
    if term_mask is not None:
        if term_mask.shape != (err.shape[0], 4):
            raise ValueError("term_mask must be (B, 4), got %s" % (tuple(term_mask.shape),))
        err = err * term_mask[:, :3]
        speed_term = speed_term * term_mask[:, 3]
    branch_term = weights.steer * err[:, 0] + weights.gas * err[:, 1] + weights.brake * err[:, 2]  # (B,)
    per_sample = weights.branch * branch_term + weights.speed * speed_term
    return {"loss": per_sample.mean(), "per_sample": per_sample,
            "branch": branch_term.mean(), "speed": speed_term.mean()}
