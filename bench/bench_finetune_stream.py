"""Streaming vs preloaded training throughput (issue 19 item 4: streaming within 20% of preloading on data
that fits in memory), measured in one run on the same data, model, seed and thread count.

  .venv/bin/python -m bench.run --only finetune_stream
  BENCH_STREAM_FRAMES=600 BENCH_STREAM_EPOCHS=1 .venv/bin/python -m bench.run --only finetune_stream  # quicker

Two data sets of the same size: CARLA CoRL2017-layout HDF5 files (200 frames of 88x200 each) and recorded
runs of 320x240 JPEGs (crop + resize to 88x200 on every read). For each: ``preload`` (--loader preload, the
frames decoded once before training), ``stream`` (--loader stream, every sample read from disk in the
training process) and ``stream_w1`` (the same with one DataLoader worker reading ahead). The full-width
``cil`` at batch 120, --precision auto, --augment default, --balance upsample. ``frames_per_s`` is training
frames over the training loop's wall time (data waits included, the preload's decode excluded as it happens
before); ``ratio`` = that of the row / that of ``preload`` on the same data, with the target 0.8. The rows
alternate preload / stream so a change of load on a shared machine hits both; ``load_avg`` says how busy
the machine was (2 cores here). On a machine shared with other jobs the step time swings with the load and
dominates ``ratio``; ``wait_ms_per_frame`` (time the loop waited for its batch, per trained frame) is the
loader's own cost and the column to compare there.
"""
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Dict, List

import numpy as np

TARGET_RATIO = 0.8


def _write_carla(root: Path, frames: int, seed: int) -> None:
    import h5py

    root.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    codes = [2.0, 3.0, 2.0, 4.0, 5.0]
    for k in range(0, frames, 200):
        n = min(200, frames - k)
        rgb = (rng.random((n, 88, 200, 3)) * 60).astype(np.uint8)
        targets = np.zeros((n, 28), np.float32)
        cmd = np.array([codes[(i * len(codes)) // n] for i in range(n)], np.float32)
        steer = np.where(cmd == 3, -0.5, np.where(cmd == 4, 0.5, 0.0)) + rng.normal(0, 0.05, n)
        for i in range(n):
            x = int((steer[i] + 1) * 80)
            rgb[i, :, x:x + 30] = 200
        targets[:, 0], targets[:, 1], targets[:, 10], targets[:, 24] = steer, 0.4, 18.0, cmd
        targets[:, 8] = np.arange(n) * 0.5
        targets[:, 20] = np.arange(n) * 100.0  # each file its own episode
        with h5py.File(str(root / ("data_%05d.h5" % (k // 200))), "w") as f:
            f.create_dataset("rgb", data=rgb)
            f.create_dataset("targets", data=targets)


def run() -> List[Dict]:
    from bench.bench_finetune import _write_runs
    from finetune.train import TrainConfig, train

    frames = int(os.environ.get("BENCH_STREAM_FRAMES", "1200"))
    epochs = int(os.environ.get("BENCH_STREAM_EPOCHS", "2"))
    tmp = Path(tempfile.mkdtemp(prefix="bench_stream_"))
    rows: List[Dict] = []
    try:
        _write_carla(tmp / "carla", frames, 0)
        _write_carla(tmp / "carla_val", 200, 1)
        _write_runs(tmp / "runs", max(1, frames // 200), 200, seed=0)
        _write_runs(tmp / "runs_val", 1, 100, seed=1)
        for kind, data, val in (("carla_h5", "carla", "carla_val"), ("runs_jpeg", "runs", "runs_val")):
            base = None
            for name, loader, workers in (("preload", "preload", 0), ("stream", "stream", 0),
                                          ("stream_w1", "stream", 1)):
                load = os.getloadavg()[0]
                t0, c0 = time.perf_counter(), time.process_time()
                report = train(TrainConfig(data=(str(tmp / data),), val_data=(str(tmp / val),),
                                           out=str(tmp / ("out_%s_%s" % (kind, name))), arch="cil", epochs=epochs,
                                           patience=epochs, batch_size=120, loader=loader, workers=workers,
                                           progress=False, export=False, seed=0))
                fps = report["train_frames_per_s"]
                base = fps if name == "preload" else base
                t = report["timing_s"]
                rows.append({"name": "%s_%s" % (kind, name), "frames": report["train_summary"]["frames"],
                             "epochs": report["epochs_run"], "train_frames": report["train_frames"],
                             "frames_per_s": round(fps, 1), "ratio": round(fps / base, 3),
                             "target_ratio": TARGET_RATIO, "met": fps / base >= TARGET_RATIO or name == "preload",
                             "load_s": round(t["load_s"], 1), "wait_s": round(t["batch_wait_s"], 1),
                             "step_s": round(t["step_s"], 1),
                             # per trained frame: waiting for data (decode/augment/collate, or a worker) and
                             # the training step; the step is the same work in every row, the wait is the loader
                             "wait_ms_per_frame": round(1e3 * t["batch_wait_s"] / max(1, report["train_frames"]), 2),
                             "step_ms_per_frame": round(1e3 * t["step_s"] / max(1, report["train_frames"]), 2), "wall_s": round(time.perf_counter() - t0, 1),
                             "cpu_s": round(time.process_time() - c0, 1), "precision": report["config"]["precision"],
                             "load_avg": "%.2f-%.2f" % (load, os.getloadavg()[0]), "cores": os.cpu_count()})
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return rows
