"""Train or fine-tune a branched policy on recorded runs / CARLA files; export, check and report.

  finetune --data runs/ --arch cil --out out/                 # from scratch
  finetune --data real_runs/ --init model.onnx --out ft/      # fine-tune (lower LR, fewer epochs)
  torchrun --nproc_per_node 2 -m finetune --data ... --out ...   # DistributedDataParallel, gloo on CPU

  finetune --resume ft/                                       # go on from ft/resume.pt after a kill

The file reads top to bottom: the settings (``TrainConfig``, each default with its reason; the scratch and
fine-tuning defaults in finetune/options.py), the building blocks (distributed helpers, model loading and
freezing, the dataset, evaluation, outputs, the resume checkpoint), then ``train()``, which runs the job's
stages in order -- ``start_job`` (settings, --out, seeds), ``prepare_model``, ``prepare_data`` (split, load,
rehearsal, term mask), ``measure_before``, ``TrainingLoop`` (epochs, validation, best epoch, checkpoints)
and ``finish`` (export, --check-sim, report) -- each defined right after it in that order.

One process per rank under torchrun; each rank holds its share of the runs (all frames under a block
split) and trains on its shard of each epoch; validation sums are all-reduced so every rank takes the same
early-stopping decision; rank 0 writes the outputs.

Perturbed rows (noise injection, Codevilla et al. 2017 section 5.1): the recorder stores the expert's
*correction* as the steer label while the frame shows the car pushed off course by the injected noise. That
label is exactly what the policy must learn to recover, so by default those rows keep their steer loss
(``--perturbed keep``). ``drop-steer`` trains them on gas/brake/speed only (for recorders whose steer column
holds the noisy command instead), ``drop`` removes them from training. Validation always uses every row.
"""
import copy
import json
import logging
import math
import os
import random
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn

from finetune import rehearse as rehearsal
from finetune import simcheck
from finetune.augment import augment, build_augmenter
from finetune.data import DataSummary, FrameSet, combine_hashes, load_groups, scan_groups, split_refs
from finetune.loss import LOSS_KINDS, LossWeights, branch_masked_loss, select_branch, weights_named
from finetune.options import (
    FINETUNE,
    FREEZE_MODES,
    INTERVENTION_WEIGHT,
    PERTURBED_MODES,
    PRECISIONS,
    RECIPES,
    SCRATCH,
    TAKEOVER_WINDOW_S,
)
from finetune.progress import Progress
from finetune.sampling import (
    BATCHINGS,
    assign_shards,
    check_split,
    epoch_order,
    make_batches,
    shard,
    split_by_group,
    takeover_lead_in,
)
from finetune.stream import is_streamed, stream_order
from inference.errors import UserError
from inference.metadata import ModelMetadata, trained_camera_of_runs
from inference.types import CommandCode
from models.checkpoint import load_checkpoint, save_checkpoint
from models.registry import arch_of, build_model, config_of

log = logging.getLogger(__name__)

# Parameter-name prefixes of the image pathway of every architecture in models/ (cil: image, image_fc;
# supercam: image, image_fc, lstm, attn_*) and of the speed pathway (input embedding and speed head).
PERCEPTION_PREFIXES = ("image.", "image_fc.", "lstm.", "attn_")
CONV_PREFIXES = ("image.",)  # --freeze convs: the conv stack only (a sequence model started from a cil's convs)
SPEED_PREFIXES = ("speed_fc.", "speed_head.")

# --recipe thesis: the source thesis's options where they differ from coiltraine's. Adam at 1e-3 with batch
# 120 (7.2; from scratch only: the thesis gives no fine-tuning rate, so --init keeps FINETUNE's), its loss
# weights 0.45/0.45/0.45 (5.6), one command per batch (5.5), rain among the augmentations (6.6.4), and MSE
# for the SuperCam variants (7.2; the CIL of 5.6 keeps L1). Explicit options override any of them.
THESIS_SCRATCH = {"lr": 1e-3, "batch_size": 120}
SEQUENCE_ARCH_PREFIX = "supercam"


@dataclass(frozen=True)
class TrainConfig:
    data: Tuple[str, ...]
    out: str
    init: str = ""  # model.onnx or ckpt.pt to start from
    init_weights: str = ""  # with arch: copy every weight whose name and shape match from this model.onnx/ckpt.pt
    frame_spacing_s: Optional[float] = None  # sequence models: history spacing (s); None = the data's interval
    arch: str = ""  # or an architecture to train from scratch
    width: float = 1.0  # width multiplier for --arch
    arch_overrides: Tuple[Tuple[str, Any], ...] = ()  # further config overrides for --arch (tests: tiny FCs)
    val_data: Tuple[str, ...] = ()  # explicit validation runs instead of a split
    # runs of --data under these paths train the steer term only (finetune.loss: gas, brake, speed dropped)
    steer_only: Tuple[str, ...] = ()
    epochs: Optional[int] = None
    batch_size: Optional[int] = None
    lr: Optional[float] = None
    patience: int = 5  # epochs without a validation improvement before stopping
    loss_weights: str = ""  # a preset or weights; "" = the recipe's (coiltraine's, or thesis's)
    freeze: str = "none"
    balance: str = "upsample"
    augment: str = ""  # "" = the recipe's (default; thesis: default + rain)
    perturbed: str = "keep"
    val_fraction: float = 0.2
    split_block: int = 0  # >0: hold out contiguous blocks of this many frames (a single long run)
    seed: int = 0
    workers: int = 0  # DataLoader workers for augmentation; 0 = in the training process
    threads: int = 0  # torch intra-op threads; 0 = CPU cores / ranks; -1 = auto (ThreadTuner)
    max_frames: Optional[int] = None
    max_frames_by: str = "order"  # order: the first max_frames; command: a command-balanced pick (data.py)
    max_memory_mb: float = 4000.0
    # auto: preload the frames when they fit max_memory_mb, else stream them from disk (finetune/stream.py)
    loader: str = "auto"
    on_bad: str = "skip"
    crop: Optional[Tuple[int, int]] = None
    include_policy: bool = False
    progress: bool = True
    export: bool = True
    # "bf16": the training forward pass under CPU autocast to bfloat16 (weights, gradients, optimizer and
    # validation stay float32; the export is float32). "auto" (default): bf16 where the CPU has AMX-BF16
    # (oneDNN then runs the bf16 convs and GEMMs on the AMX tiles), fp32 elsewhere -- see resolve_precision.
    precision: str = "auto"
    recipe: str = "coiltraine"  # coiltraine | thesis (see THESIS_SCRATCH)
    loss: str = ""  # l1 | mse; "" = the recipe's
    batching: str = ""  # mixed | command (one command per batch); "" = the recipe's
    rehearse: str = "auto"  # auto | bundled | none | a rehearsal set or original data (finetune/rehearse.py)
    rehearse_ratio: float = rehearsal.DEFAULT_RATIO
    check_sim: bool = False  # sitl bench before and after (finetune/simcheck.py)
    check_sim_episodes: int = 1
    check_sim_weathers: str = ""  # "" = the weathers of the new data
    check_sim_vehicle: str = ""  # "" = the vehicle config of the new data
    # the resume checkpoint (OUT/resume.pt) is written at every epoch's end, and also every this many training
    # steps when > 0 (a long epoch killed midway then loses at most that many steps)
    checkpoint_every: int = 0
    # On-policy data: takeover frames and the takeover_window_s before each weigh intervention_weight in the
    # loss (the reasons for both defaults are in finetune/options.py).
    intervention_weight: float = INTERVENTION_WEIGHT
    takeover_window_s: float = TAKEOVER_WINDOW_S
    # A fine-tune worse than its init on held-out frames of the new data (a branch's or the overall loss up by
    # more than rehearse.WORSE_FRACTION, or --check-sim's closed loop down) is refused: the
    # candidate goes to OUT/rejected/ and the run exits non-zero. accept_worse keeps it anyway.
    accept_worse: bool = False

    @property
    def finetuning(self) -> bool:
        return bool(self.init)

    def resolved(self, arch_name: str = "") -> "TrainConfig":
        """Defaults filled in: scratch or fine-tuning, then the recipe; ``arch_name`` picks the thesis loss."""
        if self.recipe not in RECIPES:
            raise UserError("unknown --recipe %r: use one of %s" % (self.recipe, ", ".join(RECIPES)))
        thesis = self.recipe == "thesis"
        d = dict(FINETUNE if self.finetuning else SCRATCH)
        if thesis and not self.finetuning:
            d.update(THESIS_SCRATCH)
        sequence = (arch_name or self.arch).startswith(SEQUENCE_ARCH_PREFIX)
        return replace(self, lr=self.lr if self.lr is not None else d["lr"],
                       batch_size=self.batch_size if self.batch_size is not None else d["batch_size"],
                       epochs=self.epochs if self.epochs is not None else d["epochs"],
                       precision=resolve_precision(self.precision)[0],
                       loss_weights=self.loss_weights or ("thesis" if thesis else "coiltraine"),
                       augment=self.augment or ("thesis" if thesis else "default"),
                       loss=self.loss or ("mse" if thesis and sequence else "l1"),
                       batching=self.batching or ("command" if thesis else "mixed"))


def cpu_has_amx_bf16() -> bool:
    """True where oneDNN can run bf16 convolutions/GEMMs on AMX tiles (Sapphire Rapids and later Xeons)."""
    try:
        return bool(torch.cpu.get_capabilities().get("amx_bf16"))
    except AttributeError:  # torch without torch.cpu.get_capabilities: ask the older private probe
        probe = getattr(torch.cpu, "_is_amx_tile_supported", None)
        return bool(probe and probe())


def resolve_precision(requested: str) -> Tuple[str, str]:
    """(fp32|bf16, why). "auto" is bf16 only on AMX-BF16 CPUs. Measured on this Sapphire Rapids Xeon, one
    thread, channels_last: the full cil's 8 convs (forward + both backwards, batch 120) 1.71 s fp32 -> 0.44 s
    bf16; bench_finetune's whole 700 x 10 job 123-129 -> 50-55 CPU-seconds; validation loss after its 10
    epochs, seeds 0/1/2, fp32 0.055/0.065/0.041 vs bf16 0.070/0.043/0.040 (seed-to-seed noise, no bias).
    Without AMX, bf16 convs run on slower paths, so auto stays fp32; --precision bf16 forces it anyway."""
    if requested != "auto":
        return requested, "requested"
    if cpu_has_amx_bf16():
        return "bf16", "auto: the CPU has AMX-BF16"
    return "fp32", "auto: no AMX-BF16 on this CPU"


# -- distributed -----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Dist:
    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        return self.rank == 0

    def all_sum(self, t: torch.Tensor) -> torch.Tensor:
        if self.world > 1:
            import torch.distributed as dist

            dist.all_reduce(t, op=dist.ReduceOp.SUM)
        return t

    def all_min(self, value: int) -> int:
        if self.world <= 1:
            return value
        import torch.distributed as dist

        t = torch.tensor([value], dtype=torch.int64)
        dist.all_reduce(t, op=dist.ReduceOp.MIN)
        return int(t[0])

    def gather_hashes(self, hashes: Tuple[str, ...], sharded: bool) -> List[str]:
        """Every rank's group hashes (sharded data), or this rank's (every rank holds all)."""
        if self.world <= 1 or not sharded:
            return list(hashes)
        import torch.distributed as dist

        got: List[Any] = [None] * self.world
        dist.all_gather_object(got, list(hashes))
        return [h for part in got for h in part]

    def gather_objects(self, obj: Any) -> List[Any]:
        """Every rank's ``obj``, in rank order, on every rank (a collective: all ranks must call it)."""
        if self.world <= 1:
            return [obj]
        import torch.distributed as dist

        got: List[Any] = [None] * self.world
        dist.all_gather_object(got, obj)
        return got

    def barrier(self) -> None:
        if self.world > 1:
            import torch.distributed as dist

            dist.barrier()


def init_distributed() -> Dist:
    """torchrun sets WORLD_SIZE/RANK; gloo is the CPU backend."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("gloo")
    return Dist(dist.get_rank(), dist.get_world_size())


def global_summary(summary: DataSummary, dist_: Dist, sharded: bool) -> DataSummary:
    """Counts over every rank's shard (the same on all ranks); examples and sources are this rank's."""
    if not sharded or dist_.world <= 1:
        return summary
    keys = [("per_command", k) for k in summary.per_command] + [("issues", k) for k in summary.issues] + \
        [("skipped", k) for k in summary.skipped]
    vec = [summary.frames, summary.groups, summary.perturbed] + [getattr(summary, a)[k] for a, k in keys]
    tot = [int(v) for v in dist_.all_sum(torch.tensor(vec, dtype=torch.float64)).tolist()]
    parts: Dict[str, Dict[str, int]] = {"per_command": {}, "issues": {}, "skipped": {}}
    for (a, k), v in zip(keys, tot[3:]):
        parts[a][k] = v
    return replace(summary, frames=tot[0], groups=tot[1], perturbed=tot[2], **parts)


# -- model -----------------------------------------------------------------------------------------------------

def load_init(cfg: TrainConfig) -> Tuple[nn.Module, str, Optional[ModelMetadata]]:
    """(module, where its weights came from, the init file's own metadata when it is an ONNX model)."""
    if bool(cfg.init) == bool(cfg.arch):
        raise UserError("give exactly one of --init MODEL (.onnx or .pt) and --arch NAME")
    if cfg.arch:
        overrides = dict(cfg.arch_overrides)
        overrides.setdefault("width", cfg.width)
        module = build_model(cfg.arch, **overrides)
        desc = "scratch:%s(width=%g)" % (cfg.arch, overrides["width"])
        if cfg.init_weights:
            desc += "+" + copy_matching_weights(module, cfg.init_weights)
        return module, desc, None
    if cfg.init_weights:
        raise UserError("--init-weights goes with --arch (a new model started from another's weights); "
                        "with --init the model's own weights are used")
    path = Path(cfg.init).expanduser()
    if not path.is_file():
        raise UserError("--init %s: no such file: give a model.onnx or a ckpt.pt" % path)
    if path.suffix.lower() == ".onnx":
        from models.onnx_load import load_from_onnx

        module, meta = load_from_onnx(path)
        return with_regularisation(module, cfg.arch_overrides), str(path), meta
    if path.suffix.lower() in (".pt", ".pth"):
        module, _ = load_checkpoint(path)
        return with_regularisation(module, cfg.arch_overrides), str(path), None
    raise UserError("--init %s: expected a .onnx or .pt file" % path)


def copy_matching_weights(module: nn.Module, source: str) -> str:
    """Copy into ``module`` every weight of ``source`` (model.onnx or ckpt.pt) with the same name and shape: a
    supercam_lstm(_attn) takes all of a cil's (conv stack, image FCs, speed, join, branches, speed head: the LSTM
    keeps the cil's 512-wide features) and starts only its LSTM and attention fresh. Returns a description."""
    path = Path(source).expanduser()
    if not path.is_file():
        raise UserError("--init-weights %s: no such file: give a model.onnx or a ckpt.pt" % path)
    if path.suffix.lower() == ".onnx":
        from models.onnx_load import load_from_onnx

        donor = load_from_onnx(path)[0]
    elif path.suffix.lower() in (".pt", ".pth"):
        donor = load_checkpoint(path)[0]
    else:
        raise UserError("--init-weights %s: expected a .onnx or .pt file" % path)
    theirs = donor.state_dict()
    mine = module.state_dict()
    # Whole layers only: a layer (weight, bias, batch-norm statistics) is copied when all its tensors fit.
    layers: Dict[str, List[str]] = {}
    for k in mine:
        layers.setdefault(k.rsplit(".", 1)[0], []).append(k)
    take = {k: theirs[k] for keys in layers.values()
            if all(k in theirs and tuple(theirs[k].shape) == tuple(mine[k].shape) for k in keys) for k in keys}
    if not [k for k in take if not k.endswith("num_batches_tracked")]:
        raise UserError("--init-weights %s: no weight of its %s has a name and shape of this %s: give a model with "
                        "the same width" % (path, donor.arch, module.arch))
    mine.update(take)
    module.load_state_dict(mine)
    n_new = sum(1 for k in mine if k not in take and not k.endswith("num_batches_tracked"))
    log.info("--init-weights %s: copied %d tensors, %d start fresh", path, len(take), n_new)
    return "weights:%s(%d tensors copied, %d fresh)" % (path, len(take), n_new)


def resolve_spacing(module: nn.Module, frames: FrameSet, requested: Optional[float], finetuning: bool) -> float:
    """The history spacing (s) a sequence model trains at: --frame-spacing, else a fine-tuned model's own, else
    the training data's frame interval (the longest of its runs', so every run can provide it). 0 for T = 1."""
    if int(getattr(module, "sequence_length", 1)) == 1:
        if requested:
            raise UserError("--frame-spacing %g: %s takes one frame, it has no history to space" % (requested, module.arch))
        return 0.0
    own = float(getattr(module.config, "frame_spacing_s", 0.0))
    if requested is not None:
        if not 0 < requested < 10:
            raise UserError("--frame-spacing %g: give seconds between history frames, e.g. 0.1" % requested)
        if finetuning and own and abs(own - requested) > 1e-9:
            log.warning("--frame-spacing %g: the model was trained at %g s; it now learns the new spacing", requested, own)
        spacing = float(requested)
    elif finetuning and own:
        spacing = own
    else:
        spacing = frames.frame_interval_s()
        if not spacing > 0:
            raise UserError("the training data has no frame times (t_s) to take a sequence model's history spacing "
                            "from: pass --frame-spacing SECONDS")
        spacing = round(spacing, 4)
    module.config = replace(module.config, frame_spacing_s=spacing)  # exported in the metadata
    return spacing


def with_regularisation(module: nn.Module, overrides: Tuple[Tuple[str, Any], ...]) -> nn.Module:
    """``--arch-set`` with ``--init``: only dropout may change (the weights fix every shape); the module
    is rebuilt with the new dropout and the same weights."""
    if not overrides:
        return module
    bad = [k for k, _ in overrides if not k.endswith("dropout")]
    if bad:
        raise UserError("--arch-set %s with --init: only dropout settings can change when fine-tuning "
                        "(the weights fix the shapes); use --arch to train a new shape" % ", ".join(bad))
    config = dict(config_of(module))
    config.update(dict(overrides))
    rebuilt = build_model(module.arch, **config)
    rebuilt.load_state_dict(module.state_dict())
    return rebuilt


def model_metadata(module: nn.Module) -> ModelMetadata:
    """What the exported model will declare (scaling, channel order, T): the data is prepared for it."""
    from models.export import build_metadata

    return build_metadata(module)


def init_output_biases(module: nn.Module, frames: FrameSet, speed_norm_mps: float) -> Dict[str, float]:
    """From scratch: start each branch's steer/gas/brake and the speed head at the training data's means.

    With zero biases the sigmoid outputs start at 0.5, and brake, weighted 0.05 in the loss, would stay near
    0.5 for thousands of steps: a model trained briefly would brake all the time. Setting the output bias to
    the inverse activation of the mean (the usual prior initialisation) removes that start-up error.
    Returns the means used; {} when the module has no ``branches.heads`` / ``speed_head`` of Linear outputs.
    """
    heads = getattr(getattr(module, "branches", None), "heads", None)
    speed_head = getattr(module, "speed_head", None)
    if heads is None or len(frames) == 0:
        return {}
    eps = 1e-3
    steer = float(np.clip(frames.controls[:, 0].mean(), -1 + eps, 1 - eps))
    gas = float(np.clip(frames.controls[:, 1].mean(), eps, 1 - eps))
    brake = float(np.clip(frames.controls[:, 2].mean(), eps, 1 - eps))
    bias = torch.tensor([math.atanh(steer), math.log(gas / (1 - gas)), math.log(brake / (1 - brake))])
    with torch.no_grad():
        for head in heads:
            last = head[-1] if isinstance(head, nn.Sequential) else None
            if not isinstance(last, nn.Linear) or last.out_features != 3:
                return {}
            last.bias.copy_(bias)
        speed = float(frames.speed_mps.mean())
        last = speed_head[-1] if isinstance(speed_head, nn.Sequential) else None
        if isinstance(last, nn.Linear) and last.out_features == 1:
            last.bias.fill_(speed / float(speed_norm_mps))
    return {"steer": steer, "gas": gas, "brake": brake, "speed_mps": speed}


def apply_freeze(module: nn.Module, mode: str) -> List[str]:
    """Set requires_grad False on the frozen pathway; returns the frozen parameter names."""
    if mode not in FREEZE_MODES:
        raise UserError("unknown --freeze %r: use one of %s" % (mode, ", ".join(FREEZE_MODES)))
    # heads: everything but the image pathway (the speed input, join, branches, speed head), for a new camera
    # whose driving the model already knows: only what it sees is re-learnt.
    invert = mode == "heads"
    if mode == "convs":
        prefixes: Tuple[str, ...] = CONV_PREFIXES
    elif invert:
        prefixes = PERCEPTION_PREFIXES
    else:
        prefixes = () if mode == "none" else PERCEPTION_PREFIXES + (SPEED_PREFIXES if mode == "perception+speed" else ())
    frozen = []
    for name, p in module.named_parameters():
        if name.startswith(prefixes) != invert:
            p.requires_grad_(False)
            frozen.append(name)
    if mode != "none" and not frozen:
        raise UserError("--freeze %s matched no parameters of %s: use --freeze none" % (mode, type(module).__name__))
    return frozen


def frozen_modules(module: nn.Module) -> List[nn.Module]:
    """Submodules whose parameters are all frozen: kept in eval mode so batch-norm statistics stay put."""
    out = []
    for _, m in module.named_modules():
        params = list(m.parameters(recurse=True))
        if params and not any(p.requires_grad for p in params):
            out.append(m)
    return out


def conv2d_channels_last(module: nn.Module) -> int:
    """Put every Conv2d's weight in channels_last (NHWC) layout; returns how many. Conv3d (sequence models) and
    the rest stay as they are: channels_last is measured for the cil's 2-D stack only."""
    n = 0
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            m.to(memory_format=torch.channels_last)
            n += 1
    return n


def set_train(module: nn.Module, frozen: Sequence[nn.Module]) -> None:
    module.train()
    for m in frozen:
        m.eval()


# -- batches ---------------------------------------------------------------------------------------------------

def steer_only_runs(refs: Sequence[Any], paths: Sequence[str]) -> frozenset:
    """Names of the runs in ``refs`` that lie under one of ``paths`` (``--steer-only``); each path must hold
    at least one run of --data, so a typo cannot silently train everything on every term."""
    roots = [Path(p).expanduser().resolve() for p in paths]
    found = set()
    for root, text in zip(roots, paths):
        hit = {r.name for r in refs if r.kind == "run" and _is_under(Path(r.name).resolve(), root)}
        if not hit:
            raise UserError("--steer-only %s: no run of --data lies under it: give a folder that is also in --data"
                            % text)
        found |= hit
    return frozenset(found)


def _is_under(path: Path, root: Path) -> bool:
    return path == root or root in path.parents


def training_term_mask(frames: FrameSet, cfg: "TrainConfig", steer_only: frozenset = frozenset()) -> np.ndarray:
    """(N, 4) loss-term weights (steer, gas, brake, speed) of the training frames: perturbed rows lose their
    steer term under ``--perturbed drop-steer``; frames of ``steer_only`` runs keep only the steer term;
    frames the model drove lose the speed term (their measured speed is the model's own: the speed head
    would learn it back, as the first DAgger round's did); takeovers and the frames just before them weigh
    ``cfg.intervention_weight`` (``on_policy_frames``)."""
    mask = np.ones((len(frames), 4), np.float32)
    if cfg.perturbed == "drop-steer":
        mask[frames.perturbed, 0] = 0.0
    if steer_only:
        flagged = np.array([g in steer_only for g in frames.groups], bool)
        if flagged.size:
            mask[flagged[frames.group], 1:] = 0.0
    mask[frames.policy_driven(), 3] = 0.0
    takeover, lead_in = on_policy_frames(frames, cfg.takeover_window_s)
    mask[takeover | lead_in] *= np.float32(cfg.intervention_weight)
    return mask


def on_policy_frames(frames: FrameSet, window_s: float) -> Tuple[np.ndarray, np.ndarray]:
    """((N,) takeover frames, (N,) the frames in the ``window_s`` before each takeover)."""
    takeover = frames.interventions()
    return takeover, takeover_lead_in(frames.times(), takeover, frames.group, window_s, frames.policy_driven())


class Samples(torch.utils.data.Dataset):
    """Position -> (uint8 image (H,W,3) or (T,H,W,3), controls, speed, command, term mask (4,)), augmented.
    The term mask (steer, gas, brake, speed; finetune.loss) says which loss terms the frame trains."""

    def __init__(self, frames: FrameSet, sequence_length: int, augmenter=None, rgb: bool = True,
                 term_mask: Optional[np.ndarray] = None, spacing_s: float = 0.0):
        self.f = frames
        self.T = int(sequence_length)
        self.augmenter = augmenter
        self.rgb = rgb
        self.term_mask = np.ones((len(frames), 4), np.float32) if term_mask is None else term_mask
        # Index of each frame's group start: sequence history never crosses into another run; until T
        # frames exist the oldest is repeated, as inference.preprocess.FrameBuffer does on the truck.
        g = frames.group
        starts = np.zeros(len(g), np.int64)
        for i in range(1, len(g)):
            starts[i] = i if g[i] != g[i - 1] else starts[i - 1]
        self.starts = starts
        self.history = self._history(float(spacing_s)) if self.T > 1 else None

    def _history(self, spacing_s: float) -> np.ndarray:
        """(N, T) frame indices, oldest first, newest = the frame itself. With a spacing, slot k holds the
        group's frame nearest to t - (T-1-k) x spacing (what inference.preprocess.FrameBuffer picks on the
        truck), else the previous frames; before a group's first frame its first is repeated."""
        n, T = len(self.f), self.T
        lags = np.arange(T - 1, -1, -1)
        t = self.f.times()
        if not spacing_s > 0 or n == 0 or not np.all(np.isfinite(t)):
            return np.maximum(self.starts[:, None], np.arange(n)[:, None] - lags[None, :])
        out = np.empty((n, T), np.int64)
        bounds = np.unique(self.starts)  # each group's first index (groups are contiguous)
        ends = np.r_[bounds[1:], n]
        for a, b in zip(bounds, ends):
            tg = t[a:b]
            want = tg[:, None] - lags[None, :] * spacing_s  # (m, T)
            hi = np.clip(np.searchsorted(tg, want), 0, len(tg) - 1)
            lo = np.clip(hi - 1, 0, len(tg) - 1)
            pick = np.where(np.abs(tg[lo] - want) <= np.abs(tg[hi] - want), lo, hi)
            out[a:b] = a + np.minimum(pick, np.arange(len(tg))[:, None])  # never a frame after the newest
        return out

    def __len__(self) -> int:
        return len(self.f)

    def image(self, i: int) -> np.ndarray:
        if self.T == 1:
            img = self.f.images[i]
            if self.augmenter is None:
                return img
            return augment(self.augmenter, img if self.rgb else img[:, :, ::-1])[:, :, ::(1 if self.rgb else -1)]
        seq = self.f.images[self.history[i]]  # (T, H, W, 3)
        if self.augmenter is None:
            return seq
        seq = seq if self.rgb else seq[..., ::-1]
        out = np.asarray(self.augmenter(images=np.ascontiguousarray(seq))["images"], np.uint8)
        return out if self.rgb else out[..., ::-1]

    def __getitem__(self, i: int):
        i = int(i)
        return (torch.from_numpy(np.ascontiguousarray(self.image(i))), torch.from_numpy(self.f.controls[i]),
                torch.tensor(self.f.speed_mps[i]), torch.tensor(self.f.command[i]),
                torch.from_numpy(self.term_mask[i]))


class ThreadTuner:
    """Chooses torch's intra-op thread count while training, from the measured time per frame of each step.

    All cores win on an idle machine. When other jobs share the cores, every OpenMP parallel region waits
    for whichever of its threads was descheduled: on the 2 shared cores here (load 4-5) a bf16 step of the
    full cil took 3.7 s with 2 threads and 1.2 s with 1. Each candidate is timed on two steps (the first at a
    new count is dropped: oneDNN builds its kernels per thread count), then the fastest by the median of its
    last ``keep`` steps is used; the others are re-timed after 4, 8, 16 ... steps (back to 4 after a probe
    that beat the current choice), so a change of load is followed at a small cost. Results then depend on
    the chosen counts in their last bits (reductions split differently): --threads N reruns bit-identically."""

    def __init__(self, choices: Sequence[int], first_probe: int = 4, keep: int = 3):
        self.choices = list(dict.fromkeys(int(c) for c in choices))
        self.first_probe = first_probe
        self.keep = keep
        self.times: Dict[int, List[float]] = {c: [] for c in self.choices}
        self.seen: Dict[int, int] = {c: 0 for c in self.choices}
        self.used: Dict[int, int] = {c: 0 for c in self.choices}
        self.interval = first_probe
        self.since_probe = 0
        self.probing: Optional[int] = None

    def best(self) -> int:
        timed = [c for c in self.choices if self.times[c]]
        if not timed:
            return self.choices[0]
        return min(timed, key=lambda c: (float(np.median(self.times[c])), self.choices.index(c)))

    def next(self) -> int:
        """The thread count for the next step."""
        for c in self.choices:
            if self.seen[c] < 2:
                return c
        best = self.best()
        if len(self.choices) > 1 and self.since_probe >= self.interval:
            others = [c for c in self.choices if c != best]
            self.probing = min(others, key=lambda c: self.seen[c])
            return self.probing
        return best

    def record(self, threads: int, seconds_per_frame: float) -> None:
        self.used[threads] = self.used.get(threads, 0) + 1
        self.seen[threads] += 1
        if self.seen[threads] > 1:  # the first step at a count builds the kernels
            self.times[threads] = (self.times[threads] + [float(seconds_per_frame)])[-self.keep:]
        if self.probing is None:
            if all(n >= 2 for n in self.seen.values()):  # counted from the end of the first timings
                self.since_probe += 1
            return
        # A probe that beat the current choice (switching or not yet, by the median) is re-timed soon.
        others = [float(np.median(t)) for c, t in self.times.items() if c != threads and t]
        promising = self.best() == threads or (others and seconds_per_frame < min(others))
        self.interval = self.first_probe if promising else self.interval * 2
        self.since_probe, self.probing = 0, None

    def summary(self) -> Dict[str, Any]:
        return {"steps_per_threads": {str(c): n for c, n in self.used.items()},
                "median_ms_per_frame": {str(c): round(1e3 * float(np.median(t)), 2)
                                        for c, t in self.times.items() if t},
                "chosen": self.best()}


def _worker_init(worker_id: int) -> None:
    info = torch.utils.data.get_worker_info()
    aug = info.dataset.augmenter
    if aug is not None:  # each worker its own stream, derived from the loader's seeded base seed
        aug.set_random_seed(int(info.seed % (2 ** 31)))


class Scaler:
    """uint8 (B,[T,]H,W,3) -> float32 (B,[T,]3,H,W) with the metadata's scaling (preprocess's last step)."""

    def __init__(self, meta: ModelMetadata):
        gain = [float(meta.value_scale) / float(s) for s in meta.std]
        offset = [float(m) / float(s) for m, s in zip(meta.mean, meta.std)]
        self.gain = torch.tensor(gain).view(3, 1, 1)
        self.offset = torch.tensor(offset).view(3, 1, 1)

    def __call__(self, u8: torch.Tensor) -> torch.Tensor:
        x = u8.movedim(-1, -3).float()  # (..., 3, H, W)
        return x * self.gain - self.offset


# -- evaluation ------------------------------------------------------------------------------------------------

def evaluate(module: nn.Module, frames: FrameSet, meta: ModelMetadata, weights, batch_size: int,
             dist_: Dist = Dist(), sharded: bool = False, loss_kind: str = "l1",
             spacing_s: float = 0.0) -> Dict[str, Any]:
    """Validation loss and per-command MAE of steer/gas/brake (commanded branch), speed MAE; all ranks agree.

    ``sharded``: each rank holds its own validation frames; otherwise every rank holds all and takes a stride."""
    samples = Samples(frames, meta.sequence_length, spacing_s=spacing_s)
    scaler = Scaler(meta)
    mine = np.arange(len(frames)) if sharded else np.arange(dist_.rank, len(frames), dist_.world)
    # per command: n, loss, |steer|, |gas|, |brake|, |speed m/s|
    acc = torch.zeros(len(CommandCode), 6, dtype=torch.float64)
    was = module.training
    module.eval()
    with torch.no_grad():
        for start in range(0, len(mine), batch_size):
            idx = mine[start:start + batch_size]
            img, ctl, spd, cmd, _ = torch.utils.data.default_collate([samples[i] for i in idx])
            _, branches, speed_pred = module(scaler(img), spd.view(-1, 1), cmd)
            out = branch_masked_loss(branches, speed_pred, ctl, spd, cmd, weights, meta.speed_norm_mps, kind=loss_kind)
            err = (select_branch(branches, cmd) - ctl).abs()
            serr = (speed_pred.view(-1) - spd).abs()
            for b in range(len(CommandCode)):
                m = (cmd - 2) == b
                if bool(m.any()):
                    acc[b, 0] += int(m.sum())
                    acc[b, 1] += float(out["per_sample"][m].sum())
                    acc[b, 2:5] += err[m].sum(dim=0).double()
                    acc[b, 5] += float(serr[m].sum())
    module.train(was)
    acc = dist_.all_sum(acc)
    n = float(acc[:, 0].sum())
    per_command = {}
    for c in CommandCode:
        row = acc[c.branch]
        k = float(row[0])
        per_command[c.name] = {"n": int(k)} if k == 0 else {
            "n": int(k), "loss": float(row[1] / k), "steer_mae": float(row[2] / k), "gas_mae": float(row[3] / k),
            "brake_mae": float(row[4] / k), "speed_mae_mps": float(row[5] / k)}
    return {"n": int(n), "loss": float(acc[:, 1].sum() / max(n, 1)),
            "steer_mae": float(acc[:, 2].sum() / max(n, 1)), "gas_mae": float(acc[:, 3].sum() / max(n, 1)),
            "brake_mae": float(acc[:, 4].sum() / max(n, 1)), "speed_mae_mps": float(acc[:, 5].sum() / max(n, 1)),
            "per_command": per_command}


# -- outputs ---------------------------------------------------------------------------------------------------

def check_out_dir(cfg: TrainConfig, resuming: bool = False) -> Path:
    """--out must be new or empty (the interrupted run's own folder when ``resuming``), and neither inside an
    input nor containing one."""
    out = Path(cfg.out).expanduser()
    if not resuming and out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UserError("--out %s exists and is not empty: give a new folder (outputs are never overwritten)" % out)
    out_r = out.resolve()
    inputs = [Path(p).expanduser().resolve() for p in tuple(cfg.data) + tuple(cfg.val_data)]
    if cfg.init:
        inputs.append(Path(cfg.init).expanduser().resolve())
    for p in inputs:
        if out_r == p or p in out_r.parents or out_r in p.parents:
            raise UserError("--out %s overlaps the input %s: write the outputs to a separate folder" % (out, p))
    return out


def plot_curves(history: List[Dict[str, Any]], before: Dict[str, Any], path: Path) -> None:
    """Loss per epoch (validation from epoch 0 = the initial model) and validation steer MAE per command."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    epochs = [h["epoch"] for h in history]
    vals = [before] + [h["val"] for h in history]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    a.plot(epochs, [h["train_loss"] for h in history], label="train (dropout + augmentation on)")
    a.plot([0] + epochs, [v["loss"] for v in vals], marker="o", label="validation")
    a.set_xlabel("epoch (0 = initial model)")
    a.set_ylabel("weighted L1 loss")
    a.legend()
    for c in CommandCode:
        ys = [v["per_command"][c.name].get("steer_mae", math.nan) for v in vals]
        if any(math.isfinite(y) for y in ys):
            b.plot([0] + epochs, ys, marker=".", label=c.name)
    b.set_xlabel("epoch (0 = initial model)")
    b.set_ylabel("validation steer MAE")
    b.legend()
    for ax in (a, b):
        ax.grid(alpha=0.3)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    fig.tight_layout()
    fig.savefig(str(path), dpi=100)
    plt.close(fig)


def _metrics_table(before: Dict[str, Any], after: Dict[str, Any]) -> List[str]:
    lines = ["| command | frames | loss before | loss after | steer MAE before | after | gas MAE before | after "
             "| brake MAE before | after |", "|---|---|---|---|---|---|---|---|---|---|"]

    def f(d, k):
        return "%.4f" % d[k] if k in d else "-"

    for name in [c.name for c in CommandCode] + ["all"]:
        b = before if name == "all" else before["per_command"][name]
        a = after if name == "all" else after["per_command"][name]
        lines.append("| %s | %d | %s | %s | %s | %s | %s | %s | %s | %s |" % (
            name, a["n"], f(b, "loss"), f(a, "loss"), f(b, "steer_mae"), f(a, "steer_mae"), f(b, "gas_mae"),
            f(a, "gas_mae"), f(b, "brake_mae"), f(a, "brake_mae")))
    return lines


def write_report(out: Path, report: Dict[str, Any]) -> None:
    (out / "report.json").write_text(json.dumps(report, indent=2, sort_keys=True, default=str) + "\n")
    r = report
    lines = ["# finetune report", "",
             "- init: `%s`" % r["init"], "- data: %s (hash `%s`)" % (", ".join(r["data"]), r["data_hash"][:16]),
             "- train: %d frames from %d runs/episodes; validation: %d frames from %d (%s)" % (
                 r["train_summary"]["frames"], r["train_summary"]["groups"], r["val_summary"]["frames"],
                 r["val_summary"]["groups"], r["split"]),
             "- epochs run: %d, best epoch %d (validation loss %.4f), stopped: %s" % (
                 r["epochs_run"], r["best_epoch"], r["after"]["loss"], r["stop_reason"]),
             "- %s training (%s), lr %g, batch %d, freeze %s, balance %s, augment %s, perturbed %s, "
             "loss weights %s, seed %d" % (
                 r["config"]["precision"], r["precision"]["why"], r["config"]["lr"], r["config"]["batch_size"],
                 r["config"]["freeze"], r["config"]["balance"],
                 r["config"]["augment"], r["config"]["perturbed"], r["config"]["loss_weights"], r["config"]["seed"]),
             "- wall %.1f s, training throughput %.1f frames/s on %d rank(s); data load %.1f s, training steps "
             "%.1f s, waiting for batches %.1f s, validation %.1f s, export %.1f s; threads %s" % (
                 r["wall_s"], r["train_frames_per_s"], r["world_size"], r["timing_s"]["load_s"],
                 r["timing_s"]["step_s"], r["timing_s"]["batch_wait_s"], r["timing_s"]["eval_s"],
                 r["timing_s"]["export_s"], ", ".join("%s for %d steps" % kv for kv in
                                                       r["threads"]["steps_per_threads"].items() if kv[1])),
             ] + _recipe_lines(r) + _on_policy_lines(r) + [""] + _gate_lines(r) + \
        ["**Warning:** %s" % w for w in r.get("warnings", [])] + [
             "", "## Validation before / after%s (commanded branch, MAE)" % (
                 " on the new data" if r.get("rehearsal") else ""), ""]
    lines += _metrics_table(r["before"], r["after"])
    lines += ["", "Speed MAE: %.3f m/s before, %.3f m/s after." % (r["before"]["speed_mae_mps"],
                                                                   r["after"]["speed_mae_mps"])]
    lines += _rehearsal_lines(r)
    if r.get("sim_check"):
        lines += simcheck.report_lines(r["sim_check"])
    lines += ["", "## Data", ""] + ["- train: " + x for x in r["train_lines"]] + \
        ["- validation: " + x for x in r["val_lines"]]
    if r.get("bad_data_examples"):
        lines += ["", "Bad data (first reports):", ""] + ["- `%s`" % e for e in r["bad_data_examples"]]
    lines += ["", "## Outputs", ""] + ["- `%s`" % k for k in r["outputs"]]
    lines += ["", "![training curves](curves.png)", ""]
    (out / "report.md").write_text("\n".join(lines))


def _gate_lines(r: Dict[str, Any]) -> List[str]:
    gate = r.get("gate")
    if not gate or not r["config"].get("init"):
        return []
    if not gate["reasons"]:
        return ["**Gate: passed** (no branch worse on held-out frames of the new data%s): model.onnx written." % (
            ", closed loop not worse" if r.get("sim_check") else ""), ""]
    head = ("**Gate: refused, kept by --accept-worse**" if gate["accepted"] else
            "**Gate: refused**: this candidate is in `rejected/`; OUT has no model.onnx (pass --accept-worse to "
            "keep a worse model)")
    return [head, ""] + ["- %s" % x for x in gate["reasons"]] + [""]


def _on_policy_lines(r: Dict[str, Any]) -> List[str]:
    op = r.get("on_policy") or {}
    if not op.get("takeover_frames") and not op.get("policy_drove_frames"):
        return []
    return ["- on-policy data: %d takeover frames and %d in the %g s before them, weight %g; %d frames the model "
            "drove train no speed" % (op["takeover_frames"], op["lead_in_frames"], op["window_s"], op["weight"],
                                      op["policy_drove_frames"])]


def _recipe_lines(r: Dict[str, Any]) -> List[str]:
    rec = r.get("recipe") or {}
    if not rec:
        return []
    reh = r.get("rehearsal")
    return ["- recipe %s: loss %s, batching %s; rehearsal: %s" % (
        rec["name"], rec["loss"], rec["batching"],
        "none" if not reh else "%s, %d of every %d frames of a batch" % (reh["source"], reh["per_batch"],
                                                                         r["config"]["batch_size"]))]


def _rehearsal_lines(r: Dict[str, Any]) -> List[str]:
    reh = r.get("rehearsal")
    if not reh:
        return []
    t = reh["train_summary"]
    lines = ["", "## Rehearsal", "", "- %s: %d frames rehearsed (%s)" % (
        reh["source"], t["frames"], ", ".join("%s %d" % kv for kv in t["per_command"].items()))]
    if reh.get("before") is None:
        return lines + ["- no held-out original data: forgetting is not measured (give a rehearsal set with "
                        "a val/ folder)"]
    lines += ["- held-out original data: %d frames from %d runs/episodes (never trained on)" % (
        reh["val_summary"]["frames"], reh["val_summary"]["groups"]),
        "", "### Validation before / after on held-out original data", ""]
    return lines + _metrics_table(reh["before"], reh["after"]) + [
        "", "Speed MAE: %.3f m/s before, %.3f m/s after." % (reh["before"]["speed_mae_mps"],
                                                            reh["after"]["speed_mae_mps"])]


# -- closed-loop check -------------------------------------------------------------------------------------------

def check_sim(cfg: TrainConfig, module: nn.Module, init_state, best_state, new_runs: Sequence[str], reh,
              out: Path) -> Dict[str, Any]:
    """``--check-sim``: ``sitl bench`` (a child process) of the initial and the fine-tuned model. The initial
    model is the --init file when it is ONNX, else its weights are exported to ``out/sim_init.onnx``."""
    old_vehicle = reh.manifest.get("vehicle", "") if reh is not None else ""
    plan = simcheck.plan([r for r in new_runs if Path(r).is_dir()], old_vehicle, cfg.check_sim_vehicle,
                         cfg.check_sim_weathers, cfg.check_sim_episodes)
    before: Optional[Path] = None
    if cfg.init and Path(cfg.init).suffix.lower() == ".onnx":
        before = Path(cfg.init).expanduser()
    elif init_state is not None:
        from models.export import export_onnx

        module.load_state_dict(init_state)
        before = export_onnx(module.eval(), out / "sim_init.onnx", provenance={"tool": "finetune --check-sim",
                                                                               "note": "the initial weights"})
        module.load_state_dict(best_state)
    return simcheck.check(before, out / "model.onnx", plan, out)


# -- resume ----------------------------------------------------------------------------------------------------
# OUT/resume.pt: everything the loop needs to go on as if it had never stopped -- the weights and the optimizer
# state, the epoch and step, every random stream (each rank's), the best epoch so far, the history, the
# validation before training, the data's hash and split, and the run's whole configuration (so `finetune
# --resume OUT` needs no other flag). Written atomically at each epoch's end and every --checkpoint-every
# steps; removed when the run has written its report. There is no LR scheduler (Adam at a constant rate):
# the optimizer state is all there is.

RESUME_FILE = "resume.pt"
RESUME_FORMAT = "branchpilot-finetune-resume"
RESUME_VERSION = 1
RESUME_KEYS = ("config", "resolved_config", "cwd", "world", "data_hash", "split", "epoch", "step_in_epoch",
               "global_step", "loop_done", "model", "optimizer", "best", "history", "bad_epochs", "stop_reason",
               "trained_frames", "train_time", "timing", "per_rank", "before", "old_before", "init_state",
               "bias_init", "resumes")
# Settings a resumed run may change: they do not touch the numbers it computes.
RESUME_MAY_CHANGE = ("out", "progress", "checkpoint_every", "accept_worse")
# Config fields that hold paths: compared resolved, and re-based onto the original working directory.
PATH_FIELDS = ("data", "val_data", "steer_only", "init", "init_weights")


def _augmenter_nodes(aug) -> List[Any]:
    """The augmenter and each of its transforms, depth first: every one holds its own random generators."""
    if aug is None:
        return []
    nodes = [aug]
    for t in getattr(aug, "transforms", []) or []:
        nodes += _augmenter_nodes(t)
    return [n for n in nodes if hasattr(n, "random_generator") and hasattr(n, "py_random")]


def loop_rng_state(rng: np.random.Generator, mixer, loader_gen: torch.Generator) -> Dict[str, Any]:
    """The streams that draw an epoch's order and batches (numpy order, rehearsal mixer, DataLoader seed)."""
    return {"numpy": rng.bit_generator.state, "loader": loader_gen.get_state(),
            "mixer": None if mixer is None else {"numpy": mixer.rng.bit_generator.state, "turn": mixer.turn,
                                                 "queue": {int(c): list(q) for c, q in mixer.queue.items()}}}


def set_loop_rng_state(state: Dict[str, Any], rng: np.random.Generator, mixer, loader_gen: torch.Generator) -> None:
    rng.bit_generator.state = state["numpy"]
    loader_gen.set_state(state["loader"])
    if mixer is not None and state["mixer"] is not None:
        mixer.rng.bit_generator.state = state["mixer"]["numpy"]
        mixer.turn = int(state["mixer"]["turn"])
        mixer.queue = {int(c): [int(i) for i in q] for c, q in state["mixer"]["queue"].items()}


def step_rng_state(augmenter) -> Dict[str, Any]:
    """The streams each step draws from: torch's (dropout), Python's, the in-process augmenter's."""
    return {"torch": torch.get_rng_state(), "python": random.getstate(),
            "augmenter": [(n.random_generator.bit_generator.state, n.py_random.getstate())
                          for n in _augmenter_nodes(augmenter)]}


def set_step_rng_state(state: Dict[str, Any], augmenter) -> None:
    torch.set_rng_state(state["torch"])
    random.setstate(state["python"])
    nodes = _augmenter_nodes(augmenter)
    if len(nodes) != len(state["augmenter"]):
        raise UserError("the checkpoint's augmentation has %d random streams, this run's %d: resume with the "
                        "branchpilot version that started the run" % (len(state["augmenter"]), len(nodes)))
    for n, (np_state, py_state) in zip(nodes, state["augmenter"]):
        n.random_generator.bit_generator.state = np_state
        n.py_random.setstate(py_state)


def write_resume(path: Path, doc: Dict[str, Any]) -> None:
    """torch.save to a temporary name, fsync, rename: a kill at any moment leaves the previous checkpoint or
    this one under ``path``, never a torn file."""
    tmp = path.with_name(path.name + ".tmp")
    with open(str(tmp), "wb") as f:
        torch.save(doc, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(str(tmp), str(path))
    try:
        fd = os.open(str(path.parent), os.O_RDONLY)
    except OSError:  # a platform without directory handles: the rename is still atomic
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def load_resume(out: str) -> Dict[str, Any]:
    """The resume checkpoint of the run in folder ``out``; one-line UserError when there is none to resume."""
    folder = Path(out).expanduser()
    path = folder / RESUME_FILE
    if not folder.is_dir():
        raise UserError("--resume %s: no such folder: give the --out folder of an interrupted finetune run" % folder)
    if not path.is_file():
        if (folder / "report.json").is_file():
            raise UserError("--resume %s: that run finished (report.json written): nothing to resume; start a new "
                            "run with another --out" % folder)
        raise UserError("--resume %s: no checkpoint (%s) in it: only a finetune run interrupted after its first "
                        "checkpoint can be resumed; start a new run with another --out" % (folder, RESUME_FILE))
    try:
        doc = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a damaged file
        raise UserError("--resume %s: %s cannot be read (%s): start a new run with another --out"
                        % (folder, RESUME_FILE, str(exc).strip().splitlines()[0][:120] if str(exc).strip() else
                           type(exc).__name__)) from None
    if not isinstance(doc, dict) or doc.get("format") != RESUME_FORMAT:
        raise UserError("--resume %s: %s is not a finetune resume checkpoint: start a new run with another --out"
                        % (folder, RESUME_FILE))
    if not isinstance(doc.get("version"), int) or doc["version"] > RESUME_VERSION:
        raise UserError("--resume %s: checkpoint version %r is newer than this finetune understands (%d): update "
                        "branchpilot" % (folder, doc.get("version"), RESUME_VERSION))
    lacking = [k for k in RESUME_KEYS if k not in doc]
    if lacking or not isinstance(doc["config"], dict) or not isinstance(doc["per_rank"], list):
        raise UserError("--resume %s: %s is incomplete (no %s): start a new run with another --out"
                        % (folder, RESUME_FILE, ", ".join(lacking) or "config"))
    return doc


def _rebased(value: Any, cwd: str) -> Any:
    """A stored path (or tuple of paths) made absolute against the working directory the run started in."""
    if isinstance(value, tuple):
        return tuple(_rebased(v, cwd) for v in value)
    if isinstance(value, str) and value and not os.path.isabs(os.path.expanduser(value)):
        return os.path.join(cwd, value)
    return value


def resumed_config(doc: Dict[str, Any], out: str) -> TrainConfig:
    """The interrupted run's own TrainConfig (paths re-based onto its working directory), writing to ``out``."""
    stored = dict(doc["config"])
    known = {f for f in TrainConfig.__dataclass_fields__}
    unknown = sorted(k for k in stored if k not in known)
    if unknown:
        raise UserError("--resume %s: the checkpoint's config has %s, which this finetune does not know: resume "
                        "with the branchpilot version that started the run" % (out, ", ".join(unknown)))
    cwd = str(doc.get("cwd") or os.getcwd())
    for name in PATH_FIELDS:
        stored[name] = _rebased(stored[name], cwd)
    if stored.get("rehearse") not in ("auto", "bundled", "none"):
        stored["rehearse"] = _rebased(stored["rehearse"], cwd)
    stored["out"] = out
    return TrainConfig(**stored)


def _comparable(name: str, value: Any) -> Any:
    if name in PATH_FIELDS or (name == "rehearse" and value not in ("auto", "bundled", "none")):
        if isinstance(value, tuple):
            return tuple(str(Path(v).expanduser().resolve()) for v in value)
        return str(Path(value).expanduser().resolve()) if value else value
    return value


def resume_conflicts(cfg: TrainConfig, doc: Dict[str, Any]) -> List[Tuple[str, Any, Any]]:
    """(field, this run's value, the checkpoint's) for every setting that differs (RESUME_MAY_CHANGE aside)."""
    stored = resumed_config(doc, cfg.out)
    out = []
    for name in TrainConfig.__dataclass_fields__:
        if name in RESUME_MAY_CHANGE:
            continue
        mine, theirs = _comparable(name, getattr(cfg, name)), _comparable(name, getattr(stored, name))
        if mine != theirs:
            out.append((name, getattr(cfg, name), getattr(stored, name)))
    return out


# -- threads and optimizer -----------------------------------------------------------------------------------

def thread_choices(threads: int, world: int) -> List[int]:
    """``--threads``: N > 0 fixed; 0 = the cores per rank; -1 (auto) = ThreadTuner over cores, cores/2, 1."""
    cores = max(1, (os.cpu_count() or 1) // world)
    if threads > 0:
        return [threads]
    if threads == 0:
        return [cores]
    return list(dict.fromkeys([cores, max(1, cores // 2), 1]))


def make_adam(params: List[nn.Parameter], lr: float) -> torch.optim.Optimizer:
    """Adam with the fused CPU kernel (torch >= 2.4): one pass over all parameters instead of ~10 tensor ops
    per parameter (torch.profiler, full cil, shared cores: the for-loop Adam 0.2-0.33 s a step, fused 17 ms)."""
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError, ValueError):  # an older torch without fused CPU Adam
        return torch.optim.Adam(params, lr=lr)


# -- training --------------------------------------------------------------------------------------------------
# train() is the job in five named stages, each a function below it in the order it runs: start (settings,
# output folder, seeds), model, data, the model before training, the loop, the outputs.

def train(cfg: TrainConfig, resume: Optional[Dict[str, Any]] = None,
          command_line: Sequence[str] = ()) -> Dict[str, Any]:
    """Run the whole job; returns the report dict (also written to ``cfg.out`` on rank 0).

    ``resume``: the run's checkpoint (``load_resume(cfg.out)``); training goes on from it exactly where it
    stopped, and ``cfg`` must be the run's own (``resumed_config``; RESUME_MAY_CHANGE aside). ``command_line``
    is recorded in the checkpoint beside the config."""
    job = start_job(cfg, resume, command_line)
    model = prepare_model(job)
    data = prepare_data(job, model, resume)
    base = measure_before(job, model, data, resume)
    loop = TrainingLoop(job, model, data, base)
    if resume is not None:
        loop.restore(resume)
    loop.run()
    report = finish(job, model, data, base, loop)
    job.dist.barrier()
    raise_verdict(report, job.out)
    return report


# ---- start: settings, output folder, seeds

@dataclass
class Job:
    """The run's settings and what every stage shares: the process group, the output folder, the seeded
    epoch-order stream, the thread tuner and the timing totals."""

    cfg: TrainConfig  # resolved: the recipe's defaults filled in (and the architecture's loss, see prepare_model)
    cfg_in: TrainConfig  # as given: what a resumed run is compared with and restarted from
    dist: Dist
    out: Path
    weights: LossWeights
    tuner: "ThreadTuner"
    rng: np.random.Generator  # each epoch's order (and the streamed reordering)
    precision_why: str
    command_line: Tuple[str, ...]
    t_start: float
    timing: Dict[str, float] = field(default_factory=lambda: {
        "load_s": 0.0, "batch_wait_s": 0.0, "step_s": 0.0, "eval_s": 0.0, "export_s": 0.0})


def start_job(cfg: TrainConfig, resume: Optional[Dict[str, Any]], command_line: Sequence[str]) -> Job:
    """Check the settings (and that a resumed run is resumed as it started), claim --out, seed torch."""
    t_start = time.perf_counter()
    precision_why = resolve_precision(cfg.precision)[1]
    cfg_in, cfg = cfg, cfg.resolved()
    dist_ = init_distributed()
    check_settings(cfg)
    if resume is not None:
        check_resumable(cfg_in, cfg, resume, dist_)
    out = check_out_dir(cfg, resuming=resume is not None)
    dist_.barrier()  # every rank has checked --out before rank 0 creates it
    weights = weights_named(cfg.loss_weights)
    tuner = ThreadTuner(thread_choices(cfg.threads, dist_.world))
    torch.set_num_threads(tuner.next())
    torch.manual_seed(cfg.seed)  # before the model is built: a scratch model's initial weights come from it
    return Job(cfg, cfg_in, dist_, out, weights, tuner, np.random.default_rng(cfg.seed), precision_why,
               tuple(command_line), t_start)


def check_settings(cfg: TrainConfig) -> None:
    for name, value, allowed in (("--perturbed", cfg.perturbed, PERTURBED_MODES),
                                 ("--freeze", cfg.freeze, FREEZE_MODES), ("--precision", cfg.precision, PRECISIONS),
                                 ("--loss", cfg.loss, LOSS_KINDS), ("--batching", cfg.batching, BATCHINGS)):
        if value not in allowed:
            raise UserError("unknown %s %r: use one of %s" % (name, value, ", ".join(allowed)))
    if not cfg.epochs >= 1 or not cfg.batch_size >= 1 or not cfg.lr > 0:
        raise UserError("--epochs, --batch-size and --lr must be positive")
    if not 0 < cfg.intervention_weight <= 100 or not 0 <= cfg.takeover_window_s <= 60:
        raise UserError("--intervention-weight %g / --takeover-window %g: give a weight in (0, 100] (1 = like any "
                        "frame) and seconds in [0, 60]" % (cfg.intervention_weight, cfg.takeover_window_s))


def check_resumable(cfg_in: TrainConfig, cfg: TrainConfig, resume: Dict[str, Any], dist_: Dist) -> None:
    """The resumed run has the interrupted run's settings, process count and (resolved) precision."""
    conflicts = resume_conflicts(cfg_in, resume)
    if conflicts:
        name, mine, theirs = conflicts[0]
        raise UserError("--resume %s: %s %r differs from the run's %r: resume with the run's own settings, or "
                        "start a new run with another --out" % (cfg.out, name, mine, theirs))
    if resume["world"] != dist_.world:
        raise UserError("--resume %s: the run trained on %d process(es), this is %d: resume it with the same "
                        "torchrun --nproc_per_node" % (cfg.out, resume["world"], dist_.world))
    if resume["resolved_config"]["precision"] != cfg.precision:
        raise UserError("--resume %s: the run trained in %s, --precision %s gives %s on this CPU: resume on a "
                        "machine like the first, or pass --precision %s when starting a run"
                        % (cfg.out, resume["resolved_config"]["precision"], cfg_in.precision, cfg.precision,
                           resume["resolved_config"]["precision"]))


# ---- model

@dataclass(frozen=True)
class ModelPart:
    module: nn.Module
    init_desc: str  # where its weights came from (provenance)
    meta: ModelMetadata  # what the exported model declares: the frames are prepared for it
    frozen_names: List[str]
    frozen: List[nn.Module]  # kept in eval mode while training (batch-norm statistics stay put)
    trainable: List[nn.Parameter]


def prepare_model(job: Job) -> ModelPart:
    """The model to train (``--init`` file or ``--arch``), frozen as asked, in channels_last. Sets the
    recipe's loss on ``job.cfg``, which depends on the architecture (thesis: MSE for SuperCam)."""
    module, init_desc, init_meta = load_init(job.cfg)
    if not job.cfg_in.loss:
        job.cfg = replace(job.cfg, loss=job.cfg_in.resolved(getattr(module, "arch", "")).loss)
    # Frames are prepared the way the model on the truck declares (its own metadata when it is a file).
    meta = init_meta or model_metadata(module)
    frozen_names = apply_freeze(module, job.cfg.freeze)
    frozen = frozen_modules(module)
    trainable = [p for p in module.parameters() if p.requires_grad]
    # NHWC activations and weights: oneDNN's direct (brgemm) convs, forward and backward, need no reorders
    # (fp32 conv time per step -37% measured, and the layout the AMX bf16 kernels take). The scaler's
    # movedim of the uint8 (B,H,W,3) batch already is a channels_last view. Back to NCHW before export.
    conv2d_channels_last(module)
    return ModelPart(module, init_desc, meta, frozen_names, frozen, trainable)


# ---- data

@dataclass(frozen=True)
class DataPart:
    """The training and validation frames, prepared for the model, and how they were chosen."""

    train_set: FrameSet  # the new data (positions < n_new), then the rehearsal frames, if any
    val_set: FrameSet
    train_summary: DataSummary  # of the new data, over every rank's shard
    val_summary: DataSummary
    split_desc: str
    data_hash: str
    sharded: bool  # each rank holds only its share of the runs
    n_new: int
    new_runs: List[str]
    reh: Optional[rehearsal.Rehearsal]
    mixer: Optional[rehearsal.Mixer]  # draws each batch's rehearsal frames (None without rehearsal)
    spacing: float  # sequence models' history spacing (s); 0 for single-frame models
    bias_init: Dict[str, float]
    steer_only: frozenset
    augmenter: Any
    samples: "Samples"
    scaler: "Scaler"


def prepare_data(job: Job, model: ModelPart, resume: Optional[Dict[str, Any]]) -> DataPart:
    """Scan, split and load the runs; then rehearsal, sequence spacing, output biases, the term mask."""
    cfg, dist_, meta = job.cfg, job.dist, model.meta
    t_data = time.perf_counter()
    refs = scan_groups(cfg.data, on_bad=cfg.on_bad)
    if not refs:
        raise UserError("no runs or CARLA files in %s: check --data" % ", ".join(cfg.data))
    steer_only = steer_only_runs(refs, cfg.steer_only) if cfg.steer_only else frozenset()
    if meta.sequence_length > 1 and any(r.frames is not None for r in refs):
        raise UserError("%s: a selection holds single frames and %s needs each frame's history: train it on the "
                        "runs themselves (the labels set through the selection are in their labels.csv)"
                        % (next(r.source for r in refs if r.frames is not None), meta.architecture))
    sharded = dist_.world > 1 and not cfg.split_block
    train_set, val_set, split_desc = load_split(cfg, refs, meta, dist_, sharded)
    data_hash = combine_hashes(dist_.gather_hashes(train_set.group_hashes + val_set.group_hashes, sharded))
    if resume is not None and (resume["data_hash"] != data_hash or resume["split"] != split_desc):
        raise UserError("--resume %s: the data differ from the run's (hash %s, split %s; now %s, %s): resume with "
                        "the same data, or start a new run with another --out"
                        % (cfg.out, resume["data_hash"][:12], resume["split"], data_hash[:12], split_desc))
    job.timing["load_s"] = time.perf_counter() - t_data
    train_summary = global_summary(train_set.summary, dist_, sharded)
    val_summary = global_summary(val_set.summary, dist_, sharded)
    check_split(train_summary.per_command, val_summary.per_command, split_desc, bool(cfg.val_data))
    if cfg.perturbed == "drop":
        train_set = train_set.subset(np.flatnonzero(~train_set.perturbed))
    n_new = len(train_set)
    new_runs = list(train_set.groups)
    reh, mixer = load_rehearsal(cfg, meta, train_set)
    if reh is not None:  # the original data's frames follow the new ones in one FrameSet (positions >= n_new)
        train_set = rehearsal.concat([train_set, reh.train])
    spacing = resolve_spacing(model.module, train_set, cfg.frame_spacing_s, cfg.finetuning)
    if spacing:
        log.info("sequence history: %d frames %.3f s apart (exported as frame_spacing_s)", meta.sequence_length,
                 spacing)
    bias_init: Dict[str, float] = {}
    if cfg.arch and not cfg.init_weights:
        # Under torchrun each rank computes them from its shard; DistributedDataParallel then broadcasts rank
        # 0's weights, so every rank starts from the same model.
        bias_init = init_output_biases(model.module, train_set, meta.speed_norm_mps)
        log.info("output biases initialised to the training means %s", bias_init)
    term_mask = training_term_mask(train_set, cfg, steer_only)
    log_on_policy(train_set, cfg)
    if steer_only:
        log.info("steer-only: %d runs, %d of %d training frames train the steer term alone (--steer-only %s)",
                 len(steer_only), int((term_mask[:, 1] == 0).sum()), len(term_mask), " ".join(cfg.steer_only))
    augmenter = build_augmenter(cfg.augment, seed=cfg.seed * 1000 + dist_.rank)
    samples = Samples(train_set, meta.sequence_length, augmenter, meta.channel_order == "RGB", term_mask, spacing)
    if dist_.main:
        for line in train_summary.lines():
            log.info("train: %s", line)
        log.info("validation: %d frames (%s)", val_summary.frames, split_desc)
    return DataPart(train_set, val_set, train_summary, val_summary, split_desc, data_hash, sharded, n_new,
                    new_runs, reh, mixer, spacing, bias_init, steer_only, augmenter, samples, Scaler(meta))


def log_on_policy(frames: FrameSet, cfg: TrainConfig) -> None:
    takeover, lead_in = on_policy_frames(frames, cfg.takeover_window_s)
    driven = frames.policy_driven()
    if takeover.any() or driven.any():
        log.info("on-policy data: %d takeover frames and %d in the %g s before them weigh %g; %d frames the model "
                 "drove train no speed", int(takeover.sum()), int(lead_in.sum()), cfg.takeover_window_s,
                 cfg.intervention_weight, int(driven.sum()))


def load_split(cfg: TrainConfig, refs: Sequence[Any], meta: ModelMetadata, dist_: Dist,
               sharded: bool) -> Tuple[FrameSet, FrameSet, str]:
    """(training frames, validation frames, how they were split).

    Whole runs/episodes are split first (from the row counts on disk, nothing decoded yet). Under torchrun
    each rank then decodes only its share of the training and validation runs, so memory scales with the
    ranks; a block split (one long run) needs the frames first, so there every rank holds all of them."""
    common = dict(on_bad=cfg.on_bad, crop=cfg.crop, include_policy=cfg.include_policy,
                  max_memory_mb=cfg.max_memory_mb, stream=cfg.loader)
    max_frames = cfg.max_frames // dist_.world if (cfg.max_frames and sharded) else cfg.max_frames
    if cfg.split_block and not cfg.val_data:
        frames = load_groups(refs, meta, max_frames=max_frames, max_frames_by=cfg.max_frames_by, **common)
        split = split_by_group(frames.group, frames.groups, cfg.val_fraction, cfg.seed,
                               block_frames=cfg.split_block, command=frames.command)
        split_desc = "held out %s%s" % (", ".join(split.val_units),
                                        "; %d guard frames unused" % split.dropped if split.dropped else "")
        return frames.subset(split.train), frames.subset(split.val), split_desc
    train_refs, val_refs, split_desc = split_runs(cfg, refs)
    if sharded:
        train_refs, val_refs = shard_runs(train_refs, val_refs, dist_)
    train_set = load_groups(train_refs, meta, max_frames=max_frames, max_frames_by=cfg.max_frames_by, **common)
    val_set = load_groups(val_refs, meta, allow_empty=sharded, **common)
    return train_set, val_set, split_desc


def split_runs(cfg: TrainConfig, refs: Sequence[Any]) -> Tuple[List[Any], List[Any], str]:
    """(training runs, validation runs, description): --val-data, or whole runs of --data held out."""
    if cfg.val_data:
        return list(refs), scan_groups(cfg.val_data, on_bad=cfg.on_bad), "--val-data %s" % ", ".join(cfg.val_data)
    train_refs, val_refs = split_refs(refs, cfg.val_fraction, cfg.seed, cfg.include_policy)
    return train_refs, val_refs, "held out %s" % ", ".join(r.name for r in val_refs)


def shard_runs(train_refs: List[Any], val_refs: List[Any], dist_: Dist) -> Tuple[List[Any], List[Any]]:
    """This rank's whole runs of each side, balanced by row count."""
    tshards = assign_shards([r.rows for r in train_refs], dist_.world)
    if any(not sh for sh in tshards):
        raise UserError("%d training runs/episodes for %d processes: use fewer processes (each trains on "
                        "whole runs)" % (len(train_refs), dist_.world))
    vshards = assign_shards([r.rows for r in val_refs], dist_.world)
    return [train_refs[i] for i in tshards[dist_.rank]], [val_refs[i] for i in vshards[dist_.rank]]


def load_rehearsal(cfg: TrainConfig, meta: ModelMetadata, new: FrameSet) -> Tuple[Optional[rehearsal.Rehearsal],
                                                                                  Optional[rehearsal.Mixer]]:
    """The original data to mix into every batch (``--rehearse``) and the mixer that draws it, or (None, None)."""
    reh_path = rehearsal.resolve(cfg.rehearse, cfg.init)
    if reh_path is None or not cfg.rehearse_ratio > 0:
        return None, None
    if is_streamed(new):
        # Rehearsal concatenates preloaded frame arrays; a streamed set has none in memory.
        if cfg.rehearse != "auto":
            raise UserError("--rehearse: the new data is streamed (larger than --max-memory-mb %d): rehearsal needs "
                            "it preloaded; raise --max-memory-mb or pass --loader preload, or --rehearse none"
                            % cfg.max_memory_mb)
        log.warning("rehearsal skipped: the new data is streamed (pass --loader preload to rehearse)")
        return None, None
    per_batch = rehearsal.rehearsal_count(cfg.batch_size, cfg.rehearse_ratio)
    reh = rehearsal.load(reh_path, meta, seed=cfg.seed, val_fraction=cfg.val_fraction, on_bad=cfg.on_bad,
                         max_memory_mb=cfg.max_memory_mb)
    if cfg.perturbed == "drop":
        reh = replace(reh, train=reh.train.subset(np.flatnonzero(~reh.train.perturbed)))
    mixer = rehearsal.Mixer(reh.train.command, len(new), per_batch, np.random.default_rng(cfg.seed + 7))
    log.info("rehearsing %s: %d of every %d frames per batch, %d frames (%s)%s", reh.source, per_batch,
             cfg.batch_size, len(reh.train), ", ".join("%s %d" % kv for kv in reh.train.summary.per_command.items()),
             "; held out %d" % len(reh.val) if reh.val is not None else "; no held-out original data")
    return reh, mixer


# ---- before: the initial model on the held-out frames

@dataclass(frozen=True)
class Baseline:
    before: Dict[str, Any]  # evaluate() of the initial model on the new validation frames
    old_before: Optional[Dict[str, Any]]  # ... on held-out original data (rehearsal with a val/ set)
    init_state: Optional[Dict[str, Any]]  # the initial weights, for --check-sim's "before" bench


def evaluate_on(job: Job, model: ModelPart, data: DataPart,
                original: bool) -> Tuple[Dict[str, Any], Optional[Dict[str, Any]]]:
    """(the model now on the new validation frames, on held-out original data when ``original``, else None)."""
    cfg, batch = job.cfg, max(job.cfg.batch_size, 64)
    t_eval = time.perf_counter()
    new = evaluate(model.module, data.val_set, model.meta, job.weights, batch, job.dist, data.sharded, cfg.loss,
                   data.spacing)
    old = None
    if original:
        old = evaluate(model.module, data.reh.val, model.meta, job.weights, batch, job.dist, False, cfg.loss,
                       data.spacing)
    job.timing["eval_s"] += time.perf_counter() - t_eval
    return new, old


def measure_before(job: Job, model: ModelPart, data: DataPart, resume: Optional[Dict[str, Any]]) -> Baseline:
    """The initial model's validation (a resumed run has it from its checkpoint: the initial model is gone)."""
    if resume is None:
        before, old_before = evaluate_on(job, model, data, data.reh is not None and data.reh.val is not None)
        base = Baseline(before, old_before, copy.deepcopy(model.module.state_dict()) if job.cfg.check_sim else None)
    else:
        base = Baseline(resume["before"], resume["old_before"], resume["init_state"])
    log.info("validation loss before: %.4f%s", base.before["loss"],
             "; on held-out original data %.4f" % base.old_before["loss"] if base.old_before else "")
    return base


# ---- loop

class TrainingLoop:
    """Epochs of Adam steps over the training frames, validation after each, the best epoch kept
    (``ckpt.pt``), the resume checkpoint written at each epoch's end (and every --checkpoint-every steps)."""

    def __init__(self, job: Job, model: ModelPart, data: DataPart, base: Baseline) -> None:
        self.job, self.model, self.data, self.base = job, model, data, base
        cfg, dist_ = job.cfg, job.dist
        self.net: nn.Module = model.module
        if dist_.world > 1:
            self.net = nn.parallel.DistributedDataParallel(model.module)
        self.opt = make_adam(model.trainable, cfg.lr)
        self.best: Dict[str, Any] = {"loss": math.inf, "epoch": 0, "state": copy.deepcopy(model.module.state_dict())}
        self.history: List[Dict[str, Any]] = []
        self.bad_epochs, self.stop_reason, self.trained_frames, self.train_time = 0, "epochs done", 0, 0.0
        self.loader_gen = torch.Generator()
        self.loader_gen.manual_seed(cfg.seed * 1000 + dist_.rank)
        if dist_.main:
            job.out.mkdir(parents=True, exist_ok=True)
        self.start_epoch, self.skip_steps, self.global_step = 1, 0, 0
        self.resumes: List[Dict[str, Any]] = []
        self.bias_init = data.bias_init
        self.mine: Dict[str, Any] = {}  # this rank's random streams from the resume checkpoint

    # -- resume

    def restore(self, resume: Dict[str, Any]) -> None:
        """Go on from the checkpoint: weights, optimizer, bookkeeping, and the random streams where the epoch
        (or the step within it) that comes next begins."""
        cfg, timing = self.job.cfg, self.job.timing
        self.model.module.load_state_dict(resume["model"])
        self.opt.load_state_dict(resume["optimizer"])
        self.best = dict(resume["best"])
        self.history, self.bad_epochs, self.stop_reason = (list(resume["history"]), resume["bad_epochs"],
                                                           resume["stop_reason"])
        self.trained_frames, self.train_time = resume["trained_frames"], resume["train_time"]
        self.global_step = resume["global_step"]
        timing.update({k: v for k, v in resume["timing"].items() if k != "load_s"})
        self.bias_init = resume["bias_init"]
        self.mine = resume["per_rank"][self.job.dist.rank]
        if resume["loop_done"]:
            self.start_epoch = cfg.epochs + 1
        elif resume["step_in_epoch"]:  # mid-epoch: redraw the epoch's batches, skip those already trained
            self.start_epoch, self.skip_steps = resume["epoch"], resume["step_in_epoch"]
        else:
            self.start_epoch = resume["epoch"] + 1
            set_loop_rng_state(self.mine["loop"], self.job.rng, self.data.mixer, self.loader_gen)
            set_step_rng_state(self.mine["step"], self.data.augmenter)
        self.resumes = list(resume["resumes"]) + [{"epoch": resume["epoch"], "step_in_epoch": resume["step_in_epoch"],
                                                   "global_step": self.global_step}]
        log.info("resuming %s from epoch %d%s (global step %d)", self.job.out, resume["epoch"],
                 ", step %d" % self.skip_steps if self.skip_steps else " (completed)", self.global_step)
        if self.skip_steps and cfg.workers:
            log.warning("resuming mid-epoch with --workers %d: the rest of epoch %d is augmented differently from "
                        "an uninterrupted run (the workers' random streams restart)", cfg.workers, self.start_epoch)

    def checkpoint(self, epoch: int, step_in_epoch: int, loop_done: bool, epoch_start: Optional[Dict[str, Any]],
                   partial: Optional[Dict[str, float]]) -> None:
        """OUT/resume.pt, after a completed epoch (step_in_epoch 0) or after step_in_epoch steps of ``epoch``."""
        job, data = self.job, self.data
        state = {"loop": loop_rng_state(job.rng, data.mixer, self.loader_gen), "step": step_rng_state(data.augmenter),
                 "epoch_start": epoch_start, "partial": partial}  # partial: this rank's sums of the epoch so far
        states = job.dist.gather_objects(state)
        if not job.dist.main:
            return
        module = self.model.module
        write_resume(job.out / RESUME_FILE, {
            "format": RESUME_FORMAT, "version": RESUME_VERSION, "arch": arch_of(module), "arch_config": config_of(module),
            "config": asdict(job.cfg_in), "resolved_config": asdict(job.cfg), "command_line": list(job.command_line),
            "cwd": os.getcwd(), "world": job.dist.world, "data_hash": data.data_hash, "split": data.split_desc,
            "train_groups": list(data.train_set.groups), "val_groups": list(data.val_set.groups),
            "epoch": epoch, "step_in_epoch": step_in_epoch, "global_step": self.global_step, "loop_done": loop_done,
            "model": module.state_dict(), "optimizer": self.opt.state_dict(), "lr_scheduler": None,
            "best": self.best, "history": self.history, "bad_epochs": self.bad_epochs,
            "stop_reason": self.stop_reason, "trained_frames": self.trained_frames, "train_time": self.train_time,
            "timing": dict(job.timing), "per_rank": states, "before": self.base.before,
            "old_before": self.base.old_before, "init_state": self.base.init_state, "bias_init": self.bias_init,
            "resumes": self.resumes, "written_unix_s": time.time()})

    # -- epochs

    def run(self) -> None:
        for epoch in range(self.start_epoch, self.job.cfg.epochs + 1):
            if self.run_epoch(epoch):
                break

    def epoch_batches(self) -> List[List[int]]:
        """The epoch's batches of positions into the training frames (this rank's, rehearsal frames added)."""
        cfg, data, rng = self.job.cfg, self.data, self.job.rng
        train_set, n_new = data.train_set, data.n_new
        order = epoch_order(train_set.command[:n_new], train_set.group[:n_new], cfg.balance, rng)
        if is_streamed(train_set):  # the same multiset, reordered so reads stay within a few files
            order = stream_order(order, train_set.images, rng)
        if not data.sharded:
            order = shard(order, self.job.dist.rank, self.job.dist.world)
        # batch norm cannot train on a single sample: make_batches drops a last batch of one
        new_per_batch = cfg.batch_size - (data.mixer.per_batch if data.mixer is not None else 0)
        batches = make_batches(order, train_set.command, new_per_batch, cfg.batching)
        if data.mixer is not None:
            batches = data.mixer.extend(batches, train_set.command if cfg.batching == "command" else None)
        # DDP needs the same number of steps on every rank (each step all-reduces the gradients).
        return batches[:self.job.dist.all_min(len(batches))]

    def run_epoch(self, epoch: int) -> bool:
        """Train one epoch, validate, keep it if it is the best; True when training stops here."""
        cfg, data, job = self.job.cfg, self.data, self.job
        t0 = time.perf_counter()
        resuming_here = bool(self.skip_steps) and epoch == self.start_epoch
        if resuming_here:
            set_loop_rng_state(self.mine["epoch_start"], job.rng, data.mixer, self.loader_gen)
        epoch_start = loop_rng_state(job.rng, data.mixer, self.loader_gen) if cfg.checkpoint_every else None
        batches = self.epoch_batches()
        sums = [0.0, 0]  # this rank's loss x frames, frames
        done_steps = 0
        if resuming_here:  # the batches trained before the checkpoint
            batches, done_steps = batches[self.skip_steps:], self.skip_steps
            set_step_rng_state(self.mine["step"], data.augmenter)
            part = self.mine["partial"]
            sums, t0 = [part["total"], int(part["count"])], t0 - part["epoch_s"]
        n_steps = done_steps + len(batches)
        loader = torch.utils.data.DataLoader(data.samples, batch_sampler=batches, num_workers=cfg.workers,
                                             worker_init_fn=_worker_init if cfg.workers else None,
                                             generator=self.loader_gen)
        set_train(self.model.module, self.model.frozen)
        bar = Progress(loader, len(batches), "epoch %d/%d" % (epoch, cfg.epochs), cfg.progress and job.dist.main,
                       unit="batch")  # a live bar on a terminal, plain lines in a log
        t_fetch = time.perf_counter()
        for img, ctl, spd, cmd, tmask in bar:
            t_step = time.perf_counter()
            job.timing["batch_wait_s"] += t_step - t_fetch
            threads = job.tuner.next()
            if threads != torch.get_num_threads():
                torch.set_num_threads(threads)
            loss = self.step(img, ctl, spd, cmd, tmask)
            sums = [sums[0] + loss * len(cmd), sums[1] + len(cmd)]
            t_fetch = time.perf_counter()
            job.timing["step_s"] += t_fetch - t_step
            job.tuner.record(threads, (t_fetch - t_step) / len(cmd))
            bar.set_postfix(loss="%.4f" % (sums[0] / max(sums[1], 1)))
            done_steps += 1
            self.global_step += 1
            if cfg.checkpoint_every and self.global_step % cfg.checkpoint_every == 0 and done_steps < n_steps:
                self.checkpoint(epoch, done_steps, False, epoch_start,
                                {"total": sums[0], "count": sums[1], "epoch_s": time.perf_counter() - t0})
        bar.close()
        self.train_time += time.perf_counter() - t0
        torch.set_num_threads(job.tuner.best())
        return self.end_epoch(epoch, t0, sums)

    def step(self, img: torch.Tensor, ctl: torch.Tensor, spd: torch.Tensor, cmd: torch.Tensor,
             tmask: torch.Tensor) -> float:
        """One Adam step on a batch: img (B,[T,]H,W,3) uint8, ctl (B,3), spd (B,), cmd (B,), tmask (B,4);
        returns the batch's mean loss."""
        job = self.job
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=job.cfg.precision == "bf16"):
            _, branches, speed_pred = self.net(self.data.scaler(img), spd.view(-1, 1), cmd)  # (B,3) (B,4,3) (B,1)
        out_l = branch_masked_loss(branches.float(), speed_pred.float(), ctl, spd, cmd, job.weights,
                                   self.model.meta.speed_norm_mps, tmask, job.cfg.loss)
        self.opt.zero_grad(set_to_none=True)
        out_l["loss"].backward()
        self.opt.step()
        return float(out_l["loss"].detach())

    def end_epoch(self, epoch: int, t0: float, sums: List[float]) -> bool:
        """Validation, the best epoch (ckpt.pt), early stopping and the epoch-end checkpoint."""
        cfg, job = self.job.cfg, self.job
        total = job.dist.all_sum(torch.tensor([sums[0], float(sums[1])], dtype=torch.float64))
        self.trained_frames += int(total[1])
        train_loss = float(total[0] / max(float(total[1]), 1.0))
        val, old_val = evaluate_on(job, self.model, self.data, self.base.old_before is not None)
        # Rehearsing with held-out original data, the kept epoch is the best on both (their mean loss).
        score = val["loss"] if old_val is None else 0.5 * (val["loss"] + old_val["loss"])
        improved = score < self.best["loss"]
        self.history.append({"epoch": epoch, "train_loss": train_loss, "val": val, "improved": improved,
                             "epoch_s": time.perf_counter() - t0, **({"val_original": old_val} if old_val else {})})
        log.info("epoch %d: train %.4f, validation %.4f%s%s", epoch, train_loss, val["loss"],
                 ", original %.4f" % old_val["loss"] if old_val else "", " (best)" if improved else "")
        if improved:
            self.best = {"loss": score, "epoch": epoch, "state": copy.deepcopy(self.model.module.state_dict())}
            self.bad_epochs = 0
            if job.dist.main:
                save_checkpoint(job.out / "ckpt.pt", self.model.module, {
                    "epoch": epoch, "val_loss": val["loss"], "data_hash": self.data.data_hash,
                    "init": self.model.init_desc, "config": asdict(cfg)})
        else:
            self.bad_epochs += 1
            if self.bad_epochs >= cfg.patience:
                self.stop_reason = "early stop: no validation improvement for %d epochs" % cfg.patience
        stop = self.bad_epochs >= cfg.patience
        self.checkpoint(epoch, 0, stop or epoch == cfg.epochs, None, None)
        return stop


# ---- after: the best epoch's weights, exported and reported

def finish(job: Job, model: ModelPart, data: DataPart, base: Baseline, loop: TrainingLoop) -> Dict[str, Any]:
    """Evaluate the best epoch's weights; on rank 0 export them, bench them (--check-sim), judge them against
    the initial model (``gate_reasons``) and write the report.

    Everything is written into OUT/.pending first. A result that passes the gate (or any result with
    --accept-worse, or from scratch) then moves into OUT, model.onnx last; a refused one moves, with
    ckpt.pt, to OUT/rejected/ and OUT gets no model.onnx. A run killed meanwhile leaves no model.onnx that
    the gate has not passed (its resume.pt is removed only after the move: --resume redoes this stage)."""
    module = model.module
    module.load_state_dict(loop.best["state"])
    after, old_after = evaluate_on(job, model, data, base.old_before is not None)
    module.to(memory_format=torch.contiguous_format)
    warnings = result_warnings(job.cfg, base, after, old_after)
    if not job.dist.main:
        return {}
    pending = fresh_folder(job.out / PENDING_DIR)
    outputs = ["ckpt.pt"]
    if job.cfg.export:
        export_model(job, model, data, loop, after, pending)
        outputs.append("model.onnx")
    sim = None
    if job.cfg.check_sim and job.cfg.export:
        sim = check_sim(job.cfg, module, base.init_state, loop.best["state"], data.new_runs, data.reh, pending)
        warnings += simcheck.warnings(sim)
        outputs += sorted(p.name for p in pending.glob("sim_*"))
    plot_curves(loop.history, base.before, pending / "curves.png")
    outputs += ["curves.png", "report.md", "report.json"]
    reasons = gate_reasons(job.cfg, base, after, sim)
    gate = {"accepted": not reasons or job.cfg.accept_worse, "reasons": reasons, "accept_worse": job.cfg.accept_worse,
            "folder": "." if not reasons or job.cfg.accept_worse else REJECTED_DIR}
    for r in reasons:
        log.warning("gate: %s", r)
    where = job.out if gate["accepted"] else job.out / REJECTED_DIR
    if sim is not None:  # the benches ran on the staged files: the report names where they end up
        sim = json.loads(json.dumps(sim).replace(json.dumps(str(pending))[1:-1], json.dumps(str(where))[1:-1]))
    report = build_report(job, model, data, base, loop, after, old_after, outputs, warnings, sim)
    report["gate"] = gate
    write_report(pending, report)
    place_outputs(job.out, pending, accepted=gate["accepted"])
    log.info("wrote %s", ", ".join(str(where / o) for o in outputs))
    (job.out / RESUME_FILE).unlink(missing_ok=True)  # finished: nothing left to resume
    return report


# Where finish() writes the outputs before the gate's verdict, and where a refused candidate goes.
PENDING_DIR = ".pending"
REJECTED_DIR = "rejected"


class Rejected(UserError):
    """The fine-tuned model is worse than its init: nothing was written as OUT/model.onnx."""

    def __init__(self, message: str, report: Dict[str, Any]) -> None:
        super().__init__(message)
        self.report = report


def raise_verdict(report: Dict[str, Any], out: Path) -> None:
    """After finish(): a refused candidate, or a closed-loop check that failed, ends the run non-zero."""
    gate = report.get("gate") or {}
    if not gate.get("accepted", True):
        reasons = gate["reasons"]
        raise Rejected("fine-tune rejected, worse than its init: %s%s: the candidate and its report are in %s; "
                       "pass --accept-worse to keep it anyway" % (
                           reasons[0], " (and %d more, in the report)" % (len(reasons) - 1) if len(reasons) > 1
                           else "", out / REJECTED_DIR), report)
    errors = simcheck.errors(report.get("sim_check"))
    if errors:  # the model and the report are written; the check itself failed
        raise UserError(errors[0])


def gate_reasons(cfg: TrainConfig, base: Baseline, after: Dict[str, Any], sim: Optional[Dict[str, Any]]) -> List[str]:
    """Why a fine-tune is worse than its init ([] when it is not, and always from scratch): a branch whose
    loss on held-out frames of the new data rose by more than rehearse.WORSE_FRACTION (the seed-to-seed
    noise of those losses), the overall loss there likewise, or (--check-sim) fewer closed-loop successes
    on a vehicle."""
    if not cfg.finetuning:
        return []
    reasons = rehearsal.worse_branches(base.before, after, "held-out frames of the new data")
    if after["loss"] > base.before["loss"] * (1.0 + rehearsal.WORSE_FRACTION):
        reasons.append("validation loss on held-out frames of the new data rose by more than %.0f%% (%.4f -> %.4f)"
                       % (100 * rehearsal.WORSE_FRACTION, base.before["loss"], after["loss"]))
    return reasons + simcheck.worse(sim)


def fresh_folder(path: Path) -> Path:
    """An empty folder at ``path`` (what a killed earlier attempt left there is removed)."""
    if path.exists():
        shutil.rmtree(str(path))
    path.mkdir(parents=True)
    return path


def place_outputs(out: Path, pending: Path, accepted: bool) -> None:
    """Accepted: every file of ``pending`` into ``out`` (model.onnx last), ``pending`` removed. Refused:
    ``pending`` becomes ``out/rejected`` and takes ckpt.pt along."""
    rejected = out / REJECTED_DIR
    if not (out / "ckpt.pt").exists() and (rejected / "ckpt.pt").exists():  # a resumed run killed after the move
        os.replace(str(rejected / "ckpt.pt"), str(out / "ckpt.pt"))
    if rejected.exists():
        shutil.rmtree(str(rejected))
    if not accepted:
        if (out / "ckpt.pt").exists():
            os.replace(str(out / "ckpt.pt"), str(pending / "ckpt.pt"))
        os.replace(str(pending), str(rejected))
        return
    for item in sorted(pending.iterdir(), key=lambda p: p.name == "model.onnx"):
        target = out / item.name
        if target.is_dir():
            shutil.rmtree(str(target))
        os.replace(str(item), str(target))
    pending.rmdir()


def result_warnings(cfg: TrainConfig, base: Baseline, after: Dict[str, Any],
                    old_after: Optional[Dict[str, Any]]) -> List[str]:
    """Branches that got worse (fine-tuning) and a validation loss that did not improve, each logged."""
    warnings = []
    if cfg.finetuning:
        warnings += rehearsal.worse_branches(base.before, after, "the new data")
        if base.old_before is not None:
            warnings += rehearsal.worse_branches(base.old_before, old_after, "held-out original data")
        for w in warnings:
            log.warning(w)
    if after["loss"] >= base.before["loss"]:
        warnings.append("validation loss did not improve on the initial model (%.4f -> %.4f): check the labels, "
                        "the learning rate and whether the validation runs are like the training runs"
                        % (base.before["loss"], after["loss"]))
        log.warning(warnings[-1])
    return warnings


def export_model(job: Job, model: ModelPart, data: DataPart, loop: TrainingLoop, after: Dict[str, Any],
                 folder: Path) -> None:
    """FOLDER/model.onnx with its provenance, parity-checked against the PyTorch model."""
    from models.export import export_onnx  # onnx and onnxscript: only when exporting

    cfg = job.cfg
    provenance = {"data_hash": data.data_hash, "init_model": model.init_desc, "epochs": loop.best["epoch"],
                  "epochs_run": len(loop.history), "frames": data.train_summary.frames,
                  "val_frames": data.val_summary.frames, "val_loss": after["loss"], "data": list(cfg.data),
                  "tool": "finetune", "freeze": cfg.freeze, "seed": cfg.seed, "training_precision": cfg.precision,
                  "rehearsal": data.reh.source if data.reh is not None else "none", "recipe": cfg.recipe,
                  "frame_spacing_s": data.spacing}
    t_export = time.perf_counter()
    # The camera the new runs were recorded with (their meta.json; unknown for CARLA data or mixed cameras)
    camera = trained_camera_of_runs(data.new_runs, cfg.crop)
    export_onnx(model.module.eval(), folder / "model.onnx", provenance=provenance, check_parity=True, camera=camera)
    job.timing["export_s"] = time.perf_counter() - t_export


def build_report(job: Job, model: ModelPart, data: DataPart, base: Baseline, loop: TrainingLoop,
                 after: Dict[str, Any], old_after: Optional[Dict[str, Any]], outputs: List[str], warnings: List[str],
                 sim: Optional[Dict[str, Any]]) -> Dict[str, Any]:
    cfg = job.cfg
    return {
        "init": model.init_desc, "data": list(cfg.data), "val_data": list(cfg.val_data), "data_hash": data.data_hash,
        "config": {k: v for k, v in asdict(cfg).items()}, "architecture": model.meta.architecture,
        "frozen_parameters": len(model.frozen_names), "split": data.split_desc, "frame_spacing_s": data.spacing,
        "train_summary": asdict(data.train_summary), "val_summary": asdict(data.val_summary),
        "train_lines": data.train_summary.lines(), "val_lines": data.val_summary.lines(),
        "bad_data_examples": list(data.train_set.summary.examples + data.val_set.summary.examples),
        "before": base.before, "after": after, "best_epoch": loop.best["epoch"], "epochs_run": len(loop.history),
        "stop_reason": loop.stop_reason, "history": loop.history, "world_size": job.dist.world,
        "wall_s": time.perf_counter() - job.t_start, "train_s": loop.train_time,
        "train_frames": loop.trained_frames, "train_frames_per_s": loop.trained_frames / max(loop.train_time, 1e-9),
        "outputs": outputs, "warnings": warnings, "output_bias_init": loop.bias_init,
        "precision": {"used": cfg.precision, "why": job.precision_why}, "threads": job.tuner.summary(),
        "timing_s": {k: round(v, 2) for k, v in job.timing.items()},
        "recipe": {"name": cfg.recipe, "loss": cfg.loss, "batching": cfg.batching, "augment": cfg.augment,
                   "loss_weights": cfg.loss_weights},
        "rehearsal": rehearsal_report(cfg, data, base, old_after),
        "sim_check": sim, "resumes": loop.resumes, "on_policy": on_policy_report(data.train_set, cfg),
    }


def on_policy_report(frames: FrameSet, cfg: TrainConfig) -> Dict[str, Any]:
    takeover, lead_in = on_policy_frames(frames, cfg.takeover_window_s)
    return {"takeover_frames": int(takeover.sum()), "lead_in_frames": int(lead_in.sum()),
            "policy_drove_frames": int(frames.policy_driven().sum()), "weight": cfg.intervention_weight,
            "window_s": cfg.takeover_window_s}


def rehearsal_report(cfg: TrainConfig, data: DataPart, base: Baseline,
                     old_after: Optional[Dict[str, Any]]) -> Optional[Dict[str, Any]]:
    reh = data.reh
    if reh is None or data.mixer is None:
        return None
    return {"source": reh.source, "ratio": cfg.rehearse_ratio, "per_batch": data.mixer.per_batch,
            "train_summary": asdict(reh.train.summary),
            "val_summary": asdict(reh.val.summary) if reh.val is not None else None,
            "before": base.old_before, "after": old_after, "vehicle": reh.manifest.get("vehicle", "")}
