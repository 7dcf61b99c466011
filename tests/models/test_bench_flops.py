import sys
from pathlib import Path

import pytest
import torch

# bench/ is not an installed package (pyproject lists the product packages only): import it from the
# checkout, as `python -m bench.run` does, so `.venv/bin/pytest` finds it too.
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from bench.bench_models import count_flops  # noqa: E402
from models.fixtures import build_tiny  # noqa: E402
from models.inputs import example_batch  # noqa: E402

pytestmark = pytest.mark.needs_torch


def test_flop_count_of_known_layers():
    lin = torch.nn.Linear(10, 4)
    assert count_flops(torch.nn.Sequential(lin), (torch.zeros(3, 10),)) == 2 * 10 * 4 * 3
    conv = torch.nn.Conv2d(3, 8, 3)  # 8x8 -> 6x6
    assert count_flops(conv, (torch.zeros(1, 3, 8, 8),)) == 2 * 27 * 8 * 36
    lstm = torch.nn.LSTM(5, 7, batch_first=True)
    assert count_flops(lstm, (torch.zeros(2, 4, 5),)) == 2 * 4 * 7 * (5 + 7) * 8


def test_flops_scale_with_sequence_length():
    m = build_tiny("supercam_lstm")
    f4 = count_flops(m, example_batch(4, 1, "random"))
    f1 = count_flops(build_tiny("cil"), example_batch(1, 1, "random"))
    assert 3 * f1 < f4 < 5 * f1  # four frames through the same conv stack


def test_engines_are_timed_alternately_in_rotating_order(monkeypatch):
    import bench.bench_models as bm

    monkeypatch.setattr(bm, "WARMUP", 1)
    calls = []
    fns = {k: (lambda k=k: calls.append(k)) for k in "abc"}
    stats = bm._interleaved(fns, runs=3, block=1)
    assert calls[:3] == list("abc")  # warm-up, one each
    assert calls[3:] == list("abc" "bca" "cab")  # each round every engine once, the first one rotating
    assert all(s["runs"] == 3 and s["p99_ms"] >= s["p50_ms"] >= 0 for s in stats.values())
    calls.clear()
    bm._interleaved(fns, runs=5, block=2)
    assert calls[3:] == list("aabbcc" "bbccaa" "cab")  # blocks of 2, the last round short: 5 calls each
