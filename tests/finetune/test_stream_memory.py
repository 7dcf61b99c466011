"""Done-when of issue 19 item 4: a CARLA-layout set larger than --max-memory-mb trains with the training
process's peak RSS under that limit (measured with getrusage in the child; the figure is printed)."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

# ~15,000 frames through a tiny model: minutes on a shared 2-core machine, hence slow (the default run keeps
# test_stream.py's bounded-buffer and equality tests).
pytestmark = [pytest.mark.needs_torch, pytest.mark.slow, pytest.mark.timeout(1800)]

LIMIT_MB = 1000.0
FRAME_MB = 88 * 200 * 3 / 1e6  # a preprocessed cil frame
FILES = int(LIMIT_MB * 1.15 / FRAME_MB / 200) + 1  # 200-frame CoRL2017 files: 15% more than the limit

CHILD = r"""
import resource, sys
from finetune.cli import main
rc = main(sys.argv[1:])
print("PEAK_RSS_MB %.1f" % (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0))
sys.exit(rc)
"""


def _write_corl(path: Path, n: int, seed: int, t0_ms: float) -> None:
    import h5py

    rng = np.random.default_rng(seed)
    targets = np.zeros((n, 28), np.float32)
    targets[:, 0] = rng.uniform(-0.5, 0.5, n)
    targets[:, 1] = 0.5
    targets[:, 10] = 20.0
    targets[:, 8] = np.arange(n) * 0.5
    targets[:, 20] = t0_ms + np.arange(n) * 100.0
    targets[:, 24] = rng.choice([2.0, 3.0, 4.0, 5.0], n, p=[0.6, 0.15, 0.15, 0.1])
    with h5py.File(str(path), "w") as f:
        f.create_dataset("rgb", data=rng.integers(0, 256, (n, 88, 200, 3), dtype=np.uint8))
        f.create_dataset("targets", data=targets)


def test_carla_set_larger_than_the_limit_trains_under_it(tmp_path):
    train, val = tmp_path / "SeqTrain", tmp_path / "SeqVal"
    train.mkdir()
    val.mkdir()
    for k in range(FILES):
        _write_corl(train / ("data_%05d.h5" % k), 200, k, t0_ms=0.0)  # each file its own episode
    _write_corl(val / "data_09000.h5", 200, 9000, t0_ms=0.0)
    on_disk_mb = sum(p.stat().st_size for p in train.iterdir()) / 1e6
    assert FILES * 200 * FRAME_MB > LIMIT_MB and on_disk_mb > LIMIT_MB
    out = tmp_path / "out"
    cmd = [sys.executable, "-c", CHILD, "--data", str(train), "--val-data", str(val), "--out", str(out),
           "--max-memory-mb", str(LIMIT_MB), "--epochs", "1", "--batch-size", "120", "--augment", "none",
           "--balance", "none", "--threads", "1", "--no-progress", "-q",
           "--arch", "cil", "--width", "0.125", "--arch-set", "image_fc=32,32", "--arch-set", "speed_fc=8,8",
           "--arch-set", "join_fc=32", "--arch-set", "branch_fc=16,16", "--arch-set", "speed_head_fc=16,16"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=1200, cwd=str(Path(__file__).parents[2]))
    assert r.returncode == 0, r.stderr[-3000:]
    peak = float(r.stdout.split("PEAK_RSS_MB")[1].split()[0])
    doc = json.loads((out / "report.json").read_text())
    print("data %.0f MB preprocessed (%.0f MB on disk), --max-memory-mb %.0f, peak RSS %.0f MB, %d frames trained"
          % (FILES * 200 * FRAME_MB, on_disk_mb, LIMIT_MB, peak, doc["train_frames"]))
    assert doc["train_summary"]["frames"] == FILES * 200  # every frame, not a cap
    assert doc["train_frames"] >= FILES * 200 - 120
    assert "(streamed)" in " ".join(doc["train_lines"])
    assert peak < LIMIT_MB
