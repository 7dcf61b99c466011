"""Train the bundled LSTM + attention SuperCam (models/zoo/supercam_lstm_attn_sim.onnx) on 2 CPU cores.

The thesis's best camera model (ch. 7.4, Table 10-1) on the bundled cil's data (experiments/train_cil_sim.sh's
collections), history T = 4 frames 0.1 s apart (the thesis's data ran at 10 fps; the 20 fps collection is
sampled at the same spacing). A sequence model costs T conv stacks per sample, which 2 shared cores cannot
train in the time this was made in, so the recipe is:

1. every weight of the bundled cil that has a supercam_lstm_attn twin (same name and shape: the half-width conv
   stack, the image FCs, speed, join, branches, speed head) is copied in (finetune's --init-weights); only the
   LSTM and the attention start fresh;
2. the conv stack stays frozen (finetune --freeze convs), so its output per frame is computed once and cached
   (no augmentation: a cached feature cannot be re-augmented; the cil's convs were trained with it);
3. image FCs + LSTM + attention + heads train on the cached features with finetune's loss, turn upsampling and
   history picking (``finetune.train.Samples``' spacing), whole episodes held out for validation;
4. the full model (conv stack included) is exported by ``models.export.export_onnx`` with frame_spacing_s.

The run of record (models/zoo/README.md, SuperCam card): the bundled cil's collections plus issue 18's pace
data (/work/data/pace, the same data the cil's pace fix trains on), whole episodes held out:

  .venv/bin/python experiments/train_supercam_sim.py \
      --data data/zoo/town1_train data/zoo/town1_train_b data/zoo/town1_f data/zoo/town1_traffic \
             data/zoo/town1_fr_s26 data/zoo/town1_fr_s27 data/pace/cover data/pace/traffic \
      --episode-stride 1,1,1,1,2,2,1,1 --repeat 1,1,1,1,1,1,2,2 --cache data/supercam/features \
      --init models/zoo/cil_sim.onnx --epochs 3 --time-budget-min 24 --lr 2e-4 --batch-size 64 \
      --loss-weights steer=0.5,gas=0.3,brake=0.2 --val-fraction 0.1 --threads 2 --seed 1 --out data/supercam/train
  cp data/supercam/train/model.onnx models/zoo/supercam_lstm_attn_sim.onnx

(``--features-only`` fills the cache first, e.g. one process per folder group in parallel.)

``finetune --arch supercam_lstm_attn --init-weights models/zoo/cil_sim.onnx --freeze convs`` trains the same
model with augmentation, at about T x the cost per frame of a cil.
"""
import argparse
import copy
import dataclasses
import hashlib
import json
import logging
import math
import sys
import time
from pathlib import Path
from typing import Dict, List

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from finetune.data import FrameSet, load_groups, scan_groups  # noqa: E402
from finetune.loss import branch_masked_loss, select_branch, weights_named  # noqa: E402
from finetune.sampling import epoch_order, split_units  # noqa: E402
from finetune.train import Samples, Scaler, copy_matching_weights, make_adam, model_metadata  # noqa: E402
from models.export import export_onnx  # noqa: E402
from models.onnx_load import load_from_onnx  # noqa: E402
from models.registry import build_model  # noqa: E402

log = logging.getLogger("train_supercam_sim")


def conv_features(model, frames: FrameSet, scaler: Scaler, batch: int = 64) -> np.ndarray:
    """(N, F) float16 outputs of the (frozen, eval-mode) conv stack for every frame."""
    out = np.empty((len(frames), model.image.out_features), np.float16)
    with torch.no_grad():
        for a in range(0, len(frames), batch):
            x = scaler(torch.from_numpy(frames.images[a:a + batch]))
            out[a:a + batch] = model.image(x).numpy().astype(np.float16)
    return out


def forward_from_features(model, feats: torch.Tensor, speed: torch.Tensor, command: torch.Tensor):
    """SuperCamLSTMAttn.forward after its conv stack: feats (B, T, F) -> controls, branches, speed_pred."""
    b, t, f = feats.shape
    x = model.image_fc(feats.reshape(b * t, f))
    out, _ = model.lstm(x.reshape(b, t, -1))
    ctx = model.attention(out)[0]
    s = model.speed_fc(speed / model.config.speed_norm_mps)
    j = model.join(torch.cat([ctx, s], dim=1))
    controls, branches = model.branches(j, command)
    return controls, branches, model.speed_head(ctx) * model.config.speed_norm_mps


def main(argv: List[str] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", nargs="+", required=True)
    p.add_argument("--init", default="models/zoo/cil_sim.onnx", help="the cil whose weights are copied in")
    p.add_argument("--out", required=True)
    p.add_argument("--sequence-length", type=int, default=4)
    p.add_argument("--frame-spacing", type=float, default=0.1)
    p.add_argument("--epochs", type=int, default=3)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--loss-weights", default="steer=0.6,gas=0.35,brake=0.05")
    p.add_argument("--val-fraction", type=float, default=0.1)
    p.add_argument("--episode-stride", default="1",
                   help="use every Nth episode of each --data folder: one integer, or a comma list with one per "
                        "folder (the conv features of all 65k frames take ~40 min on 2 shared cores)")
    p.add_argument("--cache", help="folder for the per-folder conv features (.npy, keyed by folder, stride, data "
                                   "hash and the --init file's sha256), reused on a rerun")
    p.add_argument("--features-only", action="store_true", help="fill --cache and stop (no training)")
    p.add_argument("--time-budget-min", type=float, default=0.0,
                   help="stop training after this many minutes (mid-epoch: that epoch is validated and counts), "
                        "0 = no limit")
    p.add_argument("--max-samples", type=int, default=0,
                   help="stop training after this many samples (in all epochs; that epoch is validated and counts): "
                        "reproduces a --time-budget-min run exactly; 0 = no limit")
    p.add_argument("--loss", default="l1", choices=("l1", "mse"))
    p.add_argument("--repeat", help="comma list, one integer per --data folder: its training frames appear that many "
                                    "times per epoch (e.g. to give a smaller collection more weight)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=1)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=False)
    t_start = time.perf_counter()

    repeat = [1] * len(args.data)
    if args.repeat:
        try:
            repeat = [int(x) for x in args.repeat.split(",")]
        except ValueError:
            repeat = []
        if len(repeat) != len(args.data) or min(repeat) < 1:
            raise SystemExit("train_supercam_sim.py: --repeat %r: give one integer >= 1 per --data folder (%d)"
                             % (args.repeat, len(args.data)))
    try:
        strides = [int(x) for x in args.episode_stride.split(",")]
    except ValueError:
        strides = []
    if len(strides) == 1:
        strides *= len(args.data)
    if len(strides) != len(args.data) or min(strides) < 1:
        raise SystemExit("train_supercam_sim.py: --episode-stride %r: give one integer >= 1, or one per --data "
                         "folder (%d)" % (args.episode_stride, len(args.data)))
    if args.features_only and not args.cache:
        raise SystemExit("train_supercam_sim.py: --features-only needs --cache FOLDER")
    init_sha = hashlib.sha256(Path(args.init).read_bytes()).hexdigest()
    log.info("init %s sha256 %s", args.init, init_sha[:12])
    cil, _ = load_from_onnx(args.init)
    cfg = dataclasses.asdict(cil.config)
    cfg.update(sequence_length=args.sequence_length, frame_spacing_s=args.frame_spacing)
    model = build_model("supercam_lstm_attn", **cfg)
    init_desc = copy_matching_weights(model, args.init)
    meta = model_metadata(model)
    scaler = Scaler(meta)
    model.eval()

    # Features per --data folder (the frames of one folder at a time are in memory), whole episodes split.
    parts: Dict[str, list] = {k: [] for k in ("feat", "ctl", "spd", "cmd", "grp", "t", "pert", "rep")}
    group_names: List[str] = []
    t_feat = time.perf_counter()
    for item, stride in zip(args.data, strides):
        refs = scan_groups([item])[::stride]
        # Labels only (frames left on disk; the hash covers the labels and each JPEG's size): decoding 87k
        # frames again on every rerun would cost more than the training.
        fs = load_groups(refs, meta, stream="stream")
        cached = None
        if args.cache:
            Path(args.cache).mkdir(parents=True, exist_ok=True)
            cached = Path(args.cache) / ("%s_%s_every%d_%s_init%s.npy" % (
                Path(item).parent.name, Path(item).name, stride, fs.data_hash[:12], init_sha[:12]))
        if cached is not None and cached.is_file() and len(np.load(cached, mmap_mode="r")) == len(fs):
            log.info("%s: %d frames, %d episodes: conv features from %s", item, len(fs), len(fs.groups), cached)
            parts["feat"].append(np.load(cached))
        else:
            log.info("%s: %d frames, %d episodes: conv features ...", item, len(fs), len(fs.groups))
            pixels = load_groups(refs, meta)
            if len(pixels) != len(fs) or not np.array_equal(pixels.controls, fs.controls):
                raise SystemExit("train_supercam_sim.py: %s changed while it was read: rerun" % item)
            parts["feat"].append(conv_features(model, pixels, scaler))
            del pixels
            if cached is not None:
                tmp = cached.with_suffix(".tmp.npy")
                np.save(tmp, parts["feat"][-1])
                tmp.replace(cached)
            log.info("%s: conv features done at %.0f s", item, time.perf_counter() - t_feat)
        parts["ctl"].append(fs.controls)
        parts["spd"].append(fs.speed_mps)
        parts["cmd"].append(fs.command)
        parts["grp"].append(fs.group + len(group_names))
        parts["t"].append(fs.times())
        parts["pert"].append(fs.perturbed)
        parts["rep"].append(np.full(len(fs), repeat[len(parts["rep"])], np.int64))
        group_names += list(fs.groups)
        del fs
    feat_s = time.perf_counter() - t_feat
    if args.features_only:
        log.info("conv features of %d folders in %.0f s, in %s", len(args.data), feat_s, args.cache)
        return 0
    a = {k: np.concatenate(v) for k, v in parts.items()}
    n = len(a["cmd"])
    log.info("%d frames, %d episodes, conv features in %.0f s", n, len(group_names), feat_s)
    sizes = np.bincount(a["grp"], minlength=len(group_names))
    held = set(split_units(list(sizes), args.val_fraction, args.seed))
    is_val = np.array([g in held for g in a["grp"]])
    # History indices at the spacing, exactly as finetune's Samples picks them (a FrameSet without pixels).
    dummy = FrameSet(np.zeros((n, 1, 1, 3), np.uint8), a["ctl"], a["spd"], a["cmd"], a["pert"],
                     a["grp"].astype(np.int32), tuple(group_names), tuple("" for _ in group_names), None, a["t"])
    hist = Samples(dummy, args.sequence_length, spacing_s=args.frame_spacing).history  # (N, T)
    feats = torch.from_numpy(a["feat"])
    ctl, spd, cmd = torch.from_numpy(a["ctl"]), torch.from_numpy(a["spd"]), torch.from_numpy(a["cmd"])
    weights = weights_named(args.loss_weights)
    train_idx, val_idx = np.flatnonzero(~is_val), np.flatnonzero(is_val)
    train_idx = np.repeat(train_idx, a["rep"][train_idx])  # --repeat: a folder's frames k times per epoch
    log.info("%d training samples per epoch before turn upsampling (%d frames), %d validation frames of %d episodes",
             len(train_idx), int((~is_val).sum()), len(val_idx), len(held))

    for name, prm in model.named_parameters():
        prm.requires_grad_(not name.startswith("image."))
    trainable = [q for q in model.parameters() if q.requires_grad]
    opt = make_adam(trainable, args.lr)

    def batch_of(idx):
        ix = torch.from_numpy(hist[idx])
        return feats[ix].float(), ctl[idx], spd[idx], cmd[idx]

    def evaluate() -> Dict[str, float]:
        model.eval()
        tot, e = 0.0, torch.zeros(3, dtype=torch.float64)
        sp = 0.0
        preds = []
        with torch.no_grad():
            for s in range(0, len(val_idx), 512):
                f, c, v, k = batch_of(val_idx[s:s + 512])
                _, br, sp_pred = forward_from_features(model, f, v.view(-1, 1), k)
                lo = branch_masked_loss(br, sp_pred, c, v, k, weights, model.config.speed_norm_mps, kind=args.loss)
                tot += float(lo["loss"]) * len(k)
                pick = select_branch(br, k)
                preds.append(pick.numpy())
                e += (pick - c).abs().sum(0).double()
                sp += float((sp_pred.view(-1) - v).abs().sum())
        m = max(len(val_idx), 1)
        res = {"loss": tot / m, "steer_mae": float(e[0]) / m, "gas_mae": float(e[1]) / m,
               "brake_mae": float(e[2]) / m, "speed_mae_mps": sp / m}
        if preds:  # the pace problem in numbers: gas asked for vs the label, when slow
            pr = np.concatenate(preds)
            v, lab = a["spd"][val_idx], a["ctl"][val_idx]
            for lo_v, hi_v in ((0.3, 1.0), (1.0, 1.6)):
                sel = (v >= lo_v) & (v < hi_v)
                if sel.any():
                    res["gas_pred_%.1f_%.1f" % (lo_v, hi_v)] = float(pr[sel, 1].mean())
                    res["gas_label_%.1f_%.1f" % (lo_v, hi_v)] = float(lab[sel, 1].mean())
            braking = lab[:, 2] > 0.05
            if braking.any():
                res["brake_pred_where_label_brakes"] = float(pr[braking, 2].mean())
                res["brake_label_where_label_brakes"] = float(lab[braking, 2].mean())
        return res

    before = evaluate()
    log.info("validation before: %s", before)
    best = {"loss": math.inf, "epoch": 0, "state": None}
    history = []
    t_train = time.perf_counter()
    out_of_time = False
    seen = 0  # training samples over all epochs
    for epoch in range(1, args.epochs + 1):
        if out_of_time:
            break
        model.train()
        model.image.eval()  # frozen batch-norm statistics (features are cached from eval mode)
        order = train_idx[epoch_order(a["cmd"][train_idx], a["grp"][train_idx], "upsample", rng)]
        total, count, t0 = 0.0, 0, time.perf_counter()
        for s in range(0, len(order) - 1, args.batch_size):
            f, c, v, k = batch_of(order[s:s + args.batch_size])
            _, br, sp_pred = forward_from_features(model, f, v.view(-1, 1), k)
            lo = branch_masked_loss(br, sp_pred, c, v, k, weights, model.config.speed_norm_mps, kind=args.loss)
            opt.zero_grad(set_to_none=True)
            lo["loss"].backward()
            opt.step()
            total += float(lo["loss"].detach()) * len(k)
            count += len(k)
            if (s // args.batch_size) % 50 == 0:
                log.info("epoch %d: %d/%d frames, train loss %.4f", epoch, count, len(order), total / count)
            seen += len(k)
            if args.max_samples and seen >= args.max_samples:
                log.info("--max-samples %d reached in epoch %d at %d/%d frames", args.max_samples, epoch, count,
                         len(order))
                out_of_time = True
                break
            if args.time_budget_min and time.perf_counter() - t_train > 60.0 * args.time_budget_min:
                log.info("time budget of %.0f min reached in epoch %d at %d/%d frames", args.time_budget_min,
                         epoch, count, len(order))
                out_of_time = True
                break
        val = evaluate()
        history.append({"epoch": epoch, "train_loss": total / max(count, 1), "val": val,
                        "epoch_s": time.perf_counter() - t0, "frames": count, "epoch_frames": int(len(order))})
        log.info("epoch %d: train %.4f, validation %.4f (%.0f s)", epoch, total / max(count, 1), val["loss"],
                 time.perf_counter() - t0)
        if val["loss"] < best["loss"]:
            best = {"loss": val["loss"], "epoch": epoch, "state": copy.deepcopy(model.state_dict())}
    model.load_state_dict(best["state"])
    model.eval()
    after = history[-1]["val"] if best["epoch"] == len(history) else evaluate()  # the last epoch's, if best
    provenance = {"init_model": init_desc, "tool": "experiments/train_supercam_sim.py", "data": list(args.data),
                  "epochs": best["epoch"], "epochs_run": args.epochs, "frames": int(len(train_idx)),
                  "val_frames": int(len(val_idx)), "val_loss": after["loss"], "freeze": "convs (cached features)",
                  "augmentation": "none", "seed": args.seed, "init_sha256_12": init_sha[:12], "frame_spacing_s": args.frame_spacing}
    export_onnx(model, out / "model.onnx", provenance=provenance, check_parity=True)
    report = {"init": init_desc, "init_sha256": init_sha, "data": list(args.data), "frames": n, "train_frames": int(len(train_idx)),
              "val_frames": int(len(val_idx)), "val_episodes": sorted(group_names[g] for g in held),
              "sequence_length": args.sequence_length, "frame_spacing_s": args.frame_spacing,
              "before": before, "after": after, "best_epoch": best["epoch"], "history": history,
              "args": vars(args), "feature_s": feat_s, "train_s": time.perf_counter() - t_train,
              "wall_s": time.perf_counter() - t_start, "samples_trained": seen}
    (out / "report.json").write_text(json.dumps(report, indent=1), encoding="utf-8")
    log.info("best epoch %d: validation %.4f -> %.4f; wrote %s", best["epoch"], before["loss"], after["loss"],
             out / "model.onnx")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
