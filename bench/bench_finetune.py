"""Fine-tuning cost on this CPU: 700 frames x 10 epochs with the full-width ``cil`` (issue 8 target <= 3 min,
the thesis's 700 hand-labelled real frames, section 8.2), and training throughput in frames/s.

  .venv/bin/python -m bench.run --only finetune
  BENCH_FINETUNE_ROWS=scratch,fp32 .venv/bin/python -m bench.run --only finetune   # some rows only

Heavy (minutes): run it alone. Synthetic runs (7 x 100 frames of 320x240, written with RunWriter) go
through the real data path (JPEG decode, preprocess, uint8 store, augmentation) and the real training
loop (branch-masked loss, Adam, per-epoch validation on 100 held-out frames, no early stop). Rows (the
BENCH_FINETUNE_ROWS key in brackets):

- ``scratch_cil_700x10`` [scratch]: the whole job from --arch cil with the defaults (data load + 10 epochs +
  validation, export excluded): --precision auto (bf16 on an AMX-BF16 CPU), --threads 0 (all cores),
- ``scratch_cil_700x10_fp32`` [fp32]: the same with --precision fp32, same data and seed: the speed-up of
  bf16 and whether it trains as well (``val_loss_after`` of both rows),
- ``scratch_cil_700x10_threads_auto`` [auto]: the defaults with --threads auto (for a shared machine),
- ``finetune_frozen_perception_700x10`` [finetune]: from the scratch row's model with --freeze perception
  (conv stack and image FCs fixed) and the fine-tuning defaults (batch 32); needs the scratch row,
- ``export_onnx_with_parity`` [export]: the ONNX export + parity check of that model, on its own.

``cpu_s`` is process CPU time: on a shared machine, wall time alone says little; ``load_avg`` is the
1-minute load average when the row started and ended (2 cores here). ``load_s``, ``step_s``, ``wait_s``
(waiting for augmented batches) and ``eval_s`` (validation, fp32) split the wall time; ``threads`` says how
many training steps ran at each thread count.
"""
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Dict, List

import numpy as np

FRAMES = 700
EPOCHS = 10
TARGET_S = 180.0  # issue 8: 700 frames x 10 epochs in at most 3 minutes


def _write_runs(root: Path, n_runs: int, per_run: int, seed: int) -> None:
    from inference.recording import LabelRow, RunWriter

    rng = np.random.default_rng(seed)
    codes = [2, 3, 2, 4, 5]
    for r in range(n_runs):
        with RunWriter(root / ("run_%02d" % r), {"width": 320, "height": 240, "crop_top": 40, "crop_bottom": 20},
                       "bench") as w:
            for i in range(per_run):
                cmd = codes[(i * len(codes)) // per_run]
                steer = {3: -0.5, 4: 0.5}.get(cmd, 0.0) + float(rng.normal(0, 0.05))
                img = (rng.random((240, 320, 3)) * 60).astype(np.uint8)
                x = int((steer + 1) * 140)
                img[:, x:x + 40] = 200
                w.write(img, LabelRow(t_s=i * 0.05, steer=float(np.clip(steer, -1, 1)), throttle=0.4,
                                      speed_mps=1.5, command=cmd, source="expert"))


ROWS = ("scratch", "fp32", "auto", "finetune", "export")


def _row(name: str, report: Dict, wall_s: float, cpu_s: float, load: float) -> Dict:
    t = report["timing_s"]
    return {"name": name, "frames": report["train_summary"]["frames"], "epochs": report["epochs_run"],
            "precision": report["config"]["precision"],
            "threads": " ".join("%sx%d" % kv for kv in report["threads"]["steps_per_threads"].items() if kv[1]),
            "wall_s": round(wall_s, 1), "train_s": round(report["train_s"], 1), "cpu_s": round(cpu_s, 1),
            "load_s": round(t["load_s"], 1), "step_s": round(t["step_s"], 1), "wait_s": round(t["batch_wait_s"], 1),
            "eval_s": round(t["eval_s"], 1), "train_frames_per_s": round(report["train_frames_per_s"], 1),
            "target_s": TARGET_S, "met": wall_s <= TARGET_S,
            "load_avg": "%.2f-%.2f" % (load, os.getloadavg()[0]), "cores": os.cpu_count(),
            "val_loss_before": round(report["before"]["loss"], 4), "val_loss_after": round(report["after"]["loss"], 4)}


def _selected() -> List[str]:
    text = os.environ.get("BENCH_FINETUNE_ROWS", "").strip()
    if not text:
        return list(ROWS)
    rows = [r.strip() for r in text.split(",") if r.strip()]
    bad = [r for r in rows if r not in ROWS]
    if bad:
        raise ValueError("BENCH_FINETUNE_ROWS: unknown row(s) %s: use a comma list of %s" % (", ".join(bad),
                                                                                           ", ".join(ROWS)))
    if ("finetune" in rows or "export" in rows) and "scratch" not in rows:
        raise ValueError("BENCH_FINETUNE_ROWS: finetune and export start from the scratch row's model: add scratch")
    return rows


def run() -> List[Dict]:
    from finetune.train import TrainConfig, train

    selected = _selected()
    rows = []
    tmp = Path(tempfile.mkdtemp(prefix="bench_finetune_"))
    try:
        _write_runs(tmp / "train", 7, FRAMES // 7, seed=0)
        _write_runs(tmp / "val", 1, 100, seed=1)
        common = dict(data=(str(tmp / "train"),), val_data=(str(tmp / "val"),), epochs=EPOCHS, patience=EPOCHS,
                      balance="none", progress=False, export=False, seed=0)
        scratch = dict(arch="cil", batch_size=120, **common)
        jobs = [("scratch", "scratch_cil_700x10", dict(out=str(tmp / "scratch"), **scratch)),
                ("fp32", "scratch_cil_700x10_fp32", dict(out=str(tmp / "fp32"), precision="fp32", **scratch)),
                ("auto", "scratch_cil_700x10_threads_auto", dict(out=str(tmp / "auto"), threads=-1, **scratch)),
                ("finetune", "finetune_frozen_perception_700x10",
                 dict(out=str(tmp / "ft"), init=str(tmp / "scratch" / "ckpt.pt"), freeze="perception", **common))]
        for key, name, kw in jobs:
            if key not in selected:
                continue
            load = os.getloadavg()[0]
            t0, c0 = time.perf_counter(), time.process_time()
            report = train(TrainConfig(**kw))
            rows.append(_row(name, report, time.perf_counter() - t0, time.process_time() - c0, load))

        if "export" in selected:
            from models.checkpoint import load_checkpoint
            from models.export import export_onnx

            module, _ = load_checkpoint(tmp / "scratch" / "ckpt.pt")
            t0 = time.perf_counter()
            export_onnx(module, tmp / "model.onnx", provenance={"bench": True})
            rows.append({"name": "export_onnx_with_parity", "wall_s": round(time.perf_counter() - t0, 1)})
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return rows
