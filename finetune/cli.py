"""``finetune``: train or fine-tune the policy on recorded, hand-labelled frames.

  finetune --data runs/ --arch cil --out out/                       train from scratch
  finetune --data real_runs/ --init model.onnx --out ft/            fine-tune (lower LR, 10 epochs), rehearsing
                                                                    the set beside the model (finetune/rehearse.py)
  finetune --data new/ --init model.onnx --rehearse OLD --check-sim --out ft/
                                                                    + original data in every batch, sitl bench
                                                                    before and after
  finetune --data runs/ --arch supercam3d --recipe thesis --out out/  the source thesis's training options
  finetune --data carla/ --arch cil --max-frames 20000 --out pre/   pretrain on CARLA CoRL2017 .h5 files
  torchrun --nproc_per_node 2 -m finetune --data ... --out ...      DistributedDataParallel (gloo)
  finetune label RUN_DIR --set LEFT 120:180 [--propose ROUTE] [--list-unlabelled] [--sheets]
  finetune label RUN_DIR --web 8090 [--propose ROUTE]                 label in the browser
  finetune select RUNS... --frames 700 --out sel.json             which frames to label (docs/finetuning.md)
  finetune label sel.json --web 8090                              label only those; then --data sel.json
  finetune import SRC --out runs/run_NNN [--csv F | --tlog F]  a Donkeycar tub, images + CSV, or a video
  finetune rehearsal-set --model M.onnx --data ORIGINAL... --out M/rehearsal   a compact rehearsal set
  finetune --resume OUT                                         continue a killed run from its last checkpoint

The output folder gets model.onnx (exported and parity-checked, with provenance), ckpt.pt (best epoch by
validation loss), report.md / report.json (before/after validation metrics per command) and curves.png.
A fine-tune worse than its --init on held-out frames of the new data (any branch, or with --check-sim in
closed loop) writes no model.onnx: the candidate and its report go to OUT/rejected/ and the command exits
non-zero, unless --accept-worse.
While the run trains it also holds resume.pt (written at each epoch's end and every --checkpoint-every
steps, removed at the end): `finetune --resume OUT` takes the run's whole configuration from it and ends
with the result an uninterrupted run would have had. Flags given with --resume must agree with the run's.
"""
import argparse
import logging
from pathlib import Path
from typing import Any, List, Optional, Sequence

from inference.cliutil import run_cli, setup_logging
from inference.errors import UserError

log = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    from finetune.augment import STRENGTHS
    from finetune.loss import LOSS_KINDS, PRESETS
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
    from finetune.rehearse import DEFAULT_RATIO
    from finetune.sampling import BALANCE_MODES, BATCHINGS

    p = argparse.ArgumentParser(prog="finetune", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", nargs="+", help="recorded-run folders (or folders of runs) and/or CARLA .h5 files/folders")
    p.add_argument("--val-data", nargs="+", default=[], help="validation runs (default: hold out whole runs of --data)")
    p.add_argument("--steer-only", nargs="+", default=[], metavar="PATH",
                   help="runs of --data under these folders train the steering alone: their gas, brake and speed "
                        "labels get no loss (junction geometry recorded under other traffic than the rest)")
    p.add_argument("--init", help="start from this model.onnx or ckpt.pt (fine-tuning)")
    p.add_argument("--arch", help="train this architecture from scratch instead of --init (cil, supercam3d, ...)")
    p.add_argument("--init-weights", metavar="MODEL",
                   help="with --arch: copy every weight whose name and shape match from this model.onnx/ckpt.pt "
                        "(e.g. a cil's into a supercam_lstm_attn: only the LSTM and attention start fresh)")
    p.add_argument("--frame-spacing", type=float, metavar="SECONDS",
                   help="sequence models: seconds between history frames (default: the training data's frame "
                        "interval, the longest of its runs'); exported as frame_spacing_s")
    p.add_argument("--width", type=float, default=1.0, help="conv width multiplier for --arch (default 1.0)")
    p.add_argument("--arch-set", action="append", default=[], metavar="KEY=VALUE",
                   help="architecture config override for --arch, e.g. image_fc=64,64; with --init only *_dropout (repeatable)")
    p.add_argument("--out", help="output folder; must be new or empty (outputs are never overwritten)")
    p.add_argument("--resume", metavar="OUT",
                   help="continue the interrupted run in folder OUT from its last checkpoint (its resume.pt), with "
                        "the run's own settings; other flags given must agree with them")
    p.add_argument("--checkpoint-every", type=int, default=0, metavar="STEPS",
                   help="also write the resume checkpoint every STEPS training steps (default 0: at each epoch's "
                        "end only)")
    p.add_argument("--epochs", type=int, help="default %d from scratch, %d fine-tuning" % (SCRATCH["epochs"], FINETUNE["epochs"]))
    p.add_argument("--batch-size", type=int, help="default %d / %d" % (SCRATCH["batch_size"], FINETUNE["batch_size"]))
    p.add_argument("--lr", type=float, help="Adam learning rate; default %g / %g" % (SCRATCH["lr"], FINETUNE["lr"]))
    p.add_argument("--patience", type=int, default=5, help="early stop after this many epochs without improvement")
    p.add_argument("--recipe", default="coiltraine", choices=RECIPES,
                   help="thesis: the source thesis's options (from scratch lr 1e-3 and batch 120, loss weights "
                        "thesis, one command per batch, rain augmentation, MSE for supercam*); explicit options "
                        "override it; default %(default)s")
    p.add_argument("--loss-weights", metavar="|".join(sorted(PRESETS)) + "|steer=W,gas=W,...",
                   help="a preset, or explicit weights such as steer=0.6,gas=0.35,brake=0.05; default coiltraine "
                        "(--recipe thesis: thesis)")
    p.add_argument("--loss", choices=LOSS_KINDS, help="error of the branch and speed terms; default l1 (--recipe "
                                                      "thesis: mse for supercam*)")
    p.add_argument("--batching", choices=BATCHINGS,
                   help="mixed: shuffled batches; command: one command per batch, in turn (thesis 5.5); default "
                        "mixed (--recipe thesis: command)")
    p.add_argument("--rehearse", default="auto", metavar="auto|bundled|none|PATH",
                   help="mix original data into every batch: auto (default) = the rehearsal set beside --init "
                        "(MODEL_DIR/<model name>/rehearsal), if any; bundled = the bundled model's set; PATH = a "
                        "rehearsal set or the original training data; none")
    p.add_argument("--rehearse-ratio", type=float, default=DEFAULT_RATIO,
                   help="share of each batch taken from the rehearsal data; default %(default)s")
    p.add_argument("--accept-worse", action="store_true",
                   help="keep a fine-tune that is worse than its --init (any branch on held-out frames of the new "
                        "data, or --check-sim's closed loop): without it such a result goes to OUT/rejected/, no "
                        "model.onnx is written and the command exits non-zero")
    p.add_argument("--intervention-weight", type=float, default=INTERVENTION_WEIGHT, metavar="W",
                   help="loss weight of takeover frames (labels.csv intervention) and of the frames in the "
                        "--takeover-window before each takeover; default %(default)s")
    p.add_argument("--takeover-window", type=float, default=TAKEOVER_WINDOW_S, metavar="SECONDS",
                   help="seconds before a takeover whose frames also weigh --intervention-weight (where the model "
                        "went wrong); default %(default)s")
    p.add_argument("--check-sim", action="store_true",
                   help="sitl bench before and after, on the new data's vehicle config (and the original data's, "
                        "when it differs); success rates in the report")
    p.add_argument("--check-sim-episodes", type=int, default=1, help="episodes per task for --check-sim; default 1")
    p.add_argument("--check-sim-weathers", default="", help="comma list; default the new data's weathers")
    p.add_argument("--check-sim-vehicle", default="", help="vehicle config to bench; default the new data's")
    p.add_argument("--freeze", default="none", choices=FREEZE_MODES,
                   help="keep these weights: convs, perception (the image pathway), perception+speed, or heads "
                        "(all but the image pathway: a new camera); default none")
    p.add_argument("--balance", default="upsample", choices=BALANCE_MODES,
                   help="upsample: repeat the last third of LEFT/RIGHT segments (thesis 6.6.3); sampler: "
                        "command-balanced sampling with replacement")
    p.add_argument("--augment", choices=STRENGTHS, help="default default (--recipe thesis: thesis = default + rain)")
    p.add_argument("--perturbed", default="keep", choices=PERTURBED_MODES,
                   help="noise-injected rows: keep (their steer is the expert's correction), drop-steer, drop")
    p.add_argument("--val-fraction", type=float, default=0.2, help="share of frames held out, as whole runs")
    p.add_argument("--split-block", type=int, default=0, metavar="FRAMES",
                   help="hold out contiguous blocks of FRAMES instead of whole runs (a single long run)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=0, help="DataLoader workers for augmentation (0 = in process)")
    p.add_argument("--threads", type=parse_threads, default=0, metavar="N|auto",
                   help="torch threads: 0 = cores / ranks (default); auto = time each step and use the faster of "
                        "cores, cores/2, 1 (for shared machines; results then vary in the last bits between reruns)")
    p.add_argument("--max-frames", type=int, help="use at most this many frames of --data")
    p.add_argument("--max-frames-by", default="order", choices=("order", "command"),
                   help="which frames --max-frames keeps: order = the first N (default); command = an equal "
                        "share of each command (all of a rarer one), evenly spaced within it: a labelling "
                        "budget spent on the turns")
    p.add_argument("--max-memory-mb", type=float, default=4000.0,
                   help="memory for frames: data that fits is preloaded, larger data is streamed from disk "
                        "(--loader auto); default %(default)s")
    p.add_argument("--loader", default="auto", choices=("auto", "preload", "stream"),
                   help="auto (default): preload when the frames fit --max-memory-mb, else stream; preload: "
                        "decode every frame first; stream: read frames on demand in the DataLoader workers")
    p.add_argument("--on-bad", default="skip", choices=("skip", "fatal"), help="bad rows/images: skip or stop")
    p.add_argument("--crop-top", type=int, help="override each run's meta.json camera crop_top")
    p.add_argument("--crop-bottom", type=int, help="override each run's meta.json camera crop_bottom")
    p.add_argument("--include-policy", action="store_true",
                   help="also train on rows the policy drove without intervention (normally skipped)")
    p.add_argument("--precision", default="auto", choices=PRECISIONS,
                   help="training forward pass: bf16 autocast or fp32; auto (default) = bf16 where the CPU has "
                        "AMX-BF16, else fp32. The exported model is fp32 either way")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("-v", "--verbose", action="count", default=1, help="-v is the default (INFO); -vv debug")
    p.add_argument("-q", "--quiet", action="store_true", help="warnings only")
    return p


def parse_threads(text: str) -> int:
    """--threads N (N >= 0) or auto (-1)."""
    if text.strip().lower() == "auto":
        return -1
    try:
        n = int(text)
    except ValueError:
        n = -1
    if n < 0:
        raise argparse.ArgumentTypeError("%r: give a thread count >= 0 (0 = cores / ranks) or auto" % text)
    return n


def parse_arch_sets(items: List[str]):
    """["image_fc=64,64", "join_fc=32"] -> (("image_fc", (64, 64)), ("join_fc", 32.0)); registry coerces types."""
    out = []
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise UserError("--arch-set %r: use KEY=VALUE, e.g. image_fc=64,64" % item)
        try:
            parsed = tuple(float(v) for v in value.split(",")) if "," in value else float(value)
        except ValueError:
            raise UserError("--arch-set %s: %r is not a number or a comma list of numbers" % (key, value)) from None
        out.append((key.strip(), parsed))
    return tuple(out)


def config_from_args(args: argparse.Namespace):
    """The TrainConfig the parsed command line asks for."""
    from finetune.train import TrainConfig

    crop = None
    if args.crop_top is not None or args.crop_bottom is not None:
        crop = (int(args.crop_top or 0), int(args.crop_bottom or 0))
    cfg = TrainConfig(
        data=tuple(args.data), out=args.out, init=args.init or "", arch=args.arch or "", width=args.width,
        init_weights=args.init_weights or "", frame_spacing_s=args.frame_spacing,
        arch_overrides=parse_arch_sets(args.arch_set),
        val_data=tuple(args.val_data), steer_only=tuple(args.steer_only), epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
        patience=args.patience, loss_weights=args.loss_weights or "", freeze=args.freeze, balance=args.balance,
        augment=args.augment or "", perturbed=args.perturbed, recipe=args.recipe, loss=args.loss or "",
        batching=args.batching or "", rehearse=args.rehearse, rehearse_ratio=args.rehearse_ratio,
        check_sim=args.check_sim, check_sim_episodes=args.check_sim_episodes,
        check_sim_weathers=args.check_sim_weathers, check_sim_vehicle=args.check_sim_vehicle, val_fraction=args.val_fraction,
        split_block=args.split_block, seed=args.seed, workers=args.workers, threads=args.threads,
        max_frames=args.max_frames, max_frames_by=args.max_frames_by, max_memory_mb=args.max_memory_mb,
        loader=args.loader, on_bad=args.on_bad,
        crop=crop, include_policy=args.include_policy, progress=not args.no_progress, precision=args.precision,
        checkpoint_every=args.checkpoint_every, intervention_weight=args.intervention_weight,
        takeover_window_s=args.takeover_window, accept_worse=args.accept_worse)
    return cfg


# --resume: flags whose TrainConfig field has another name; verbosity is no setting of the run.
FIELD_OF_FLAG = {"frame_spacing": "frame_spacing_s", "arch_set": "arch_overrides", "no_progress": "progress",
                 "takeover_window": "takeover_window_s",
                 "crop_top": "crop", "crop_bottom": "crop", "resume": None, "verbose": None, "quiet": None}


def given_flags(argv: Sequence[str]) -> List[str]:
    """The argparse dests the command line sets explicitly (defaults left out)."""
    p = build_parser()
    for action in p._actions:
        action.default = argparse.SUPPRESS
    return sorted(vars(p.parse_args(list(argv))))


def _flag(dest: str) -> str:
    return "--" + dest.replace("_", "-")


def resume_config(args: argparse.Namespace, argv: Sequence[str]):
    """(the interrupted run's TrainConfig, its checkpoint) for ``--resume OUT``; UserError naming the first
    given flag that contradicts the run's configuration."""
    from dataclasses import replace

    from finetune.train import RESUME_MAY_CHANGE, _comparable, load_resume, resumed_config

    out = args.resume
    doc = load_resume(out)
    stored = resumed_config(doc, out)
    if args.out and Path(args.out).expanduser().resolve() != Path(out).expanduser().resolve():
        raise UserError("--resume %s with --out %s: the run's outputs are in %s; drop --out" % (out, args.out, out))
    if not args.data:
        args.data = list(stored.data)
    given = config_from_args(args)
    changes = {}
    for dest in given_flags(argv):
        name = FIELD_OF_FLAG.get(dest, dest)
        if name is None or name == "out":
            continue
        if name in RESUME_MAY_CHANGE:
            changes[name] = getattr(given, name)
            continue
        mine: Any = getattr(given, name)
        theirs: Any = getattr(stored, name)
        if name == "crop":  # --crop-top and --crop-bottom each set half of it
            half = 0 if dest == "crop_top" else 1
            mine, theirs = getattr(args, dest), (theirs[half] if theirs else None)
        if _comparable(name, mine) != _comparable(name, theirs):
            raise UserError("--resume %s: %s %s contradicts the run's %s = %r: drop the flag to continue the run as "
                            "it started, or start a new run with another --out"
                            % (out, _flag(dest), _shown(getattr(args, dest)), name, theirs))
    return replace(stored, **changes), doc


def _shown(value: Any) -> str:
    if isinstance(value, (list, tuple)):
        return " ".join(str(v) for v in value)
    return str(value)


def _train_main(argv: List[str]) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(0 if args.quiet else args.verbose)
    from finetune.options import require_train_extra

    require_train_extra("finetune (training)")
    from finetune.loss import weights_named
    from finetune.train import train

    if args.checkpoint_every < 0:
        raise UserError("--checkpoint-every %d: give a number of steps >= 0 (0: at each epoch's end only)"
                        % args.checkpoint_every)
    resume = None
    if args.resume:
        cfg, resume = resume_config(args, argv)
    else:
        if not args.data:
            raise UserError("--data is required: give recorded-run folders or CARLA .h5 files")
        if not args.out:
            raise UserError("--out is required: give a new output folder")
        if args.loss_weights:
            weights_named(args.loss_weights)  # a bad --loss-weights fails now, not after loading the data
        cfg = config_from_args(args)
    report = train(cfg, resume=resume, command_line=["finetune"] + list(argv))
    if report:
        print("best epoch %d of %d: validation loss %.4f -> %.4f; wrote %s"
              % (report["best_epoch"], report["epochs_run"], report["before"]["loss"], report["after"]["loss"],
                 cfg.out))
    return 0


def _main(argv: List[str]) -> int:
    if argv and argv[0] == "label":
        from finetune.labelweb import main as label_main  # finetune.label's CLI, plus --web

        return label_main(argv[1:])
    if argv and argv[0] == "select":
        from finetune.selector import main as select_main

        return select_main(argv[1:])
    if argv and argv[0] == "import":
        from finetune.importer import main as import_main

        return import_main(argv[1:])
    if argv and argv[0] == "rehearsal-set":
        from finetune.rehearse import main as rehearsal_main

        return rehearsal_main(argv[1:])
    return _train_main(argv)


def main(argv: Optional[List[str]] = None) -> int:
    return run_cli("finetune", _main, argv)


if __name__ == "__main__":
    raise SystemExit(main())
