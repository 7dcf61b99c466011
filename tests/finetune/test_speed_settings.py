"""Training-speed settings: precision auto-detection, the thread-count tuner, --threads parsing, fused Adam."""
import argparse

import pytest

torch = pytest.importorskip("torch")
from finetune import train as train_mod  # noqa: E402
from finetune.cli import parse_threads  # noqa: E402
from finetune.train import ThreadTuner, make_adam, resolve_precision, thread_choices  # noqa: E402

pytestmark = pytest.mark.needs_torch


def test_auto_precision_is_bf16_only_with_amx(monkeypatch):
    monkeypatch.setattr(train_mod, "cpu_has_amx_bf16", lambda: True)
    assert resolve_precision("auto") == ("bf16", "auto: the CPU has AMX-BF16")
    monkeypatch.setattr(train_mod, "cpu_has_amx_bf16", lambda: False)
    assert resolve_precision("auto")[0] == "fp32"
    # An explicit choice is kept whatever the CPU.
    assert resolve_precision("bf16") == ("bf16", "requested")
    assert resolve_precision("fp32") == ("fp32", "requested")
    cfg = train_mod.TrainConfig(data=("x",), out="o", arch="cil").resolved()
    assert cfg.precision == "fp32"


def test_amx_probe_answers_a_bool():
    assert isinstance(train_mod.cpu_has_amx_bf16(), bool)


def _drive(tuner, cost, steps):
    """Run ``steps`` steps where a step at n threads costs cost(step, n) seconds per frame."""
    picked = []
    for i in range(steps):
        n = tuner.next()
        picked.append(n)
        tuner.record(n, cost(i, n))
    return picked


def test_tuner_settles_on_the_faster_count_and_probes_less_and_less():
    t = ThreadTuner([2, 1])
    picked = _drive(t, lambda i, n: {2: 3.0, 1: 1.0}[n], 60)
    assert picked[:4] == [2, 2, 1, 1]  # each count: a warm-up step (dropped), then a timed one
    assert t.best() == 1
    probes = [i for i, n in enumerate(picked) if i >= 4 and n == 2]
    gaps = [b - a for a, b in zip(probes, probes[1:])]
    assert probes and all(g2 > g1 for g1, g2 in zip(gaps, gaps[1:]))  # exponential back-off
    assert picked.count(2) <= 2 + 5  # 60 steps: the warm-up pair and a handful of probes
    assert t.summary()["chosen"] == 1 and t.summary()["steps_per_threads"]["1"] == picked.count(1)


def test_tuner_follows_a_change_of_load():
    t = ThreadTuner([2, 1])
    # Loaded for 20 steps (1 thread faster), then quiet (2 threads twice as fast as 1).
    picked = _drive(t, lambda i, n: ({2: 3.0, 1: 1.0} if i < 20 else {2: 0.5, 1: 1.0})[n], 80)
    assert picked[-10:] == [2] * 10
    assert picked[10:20].count(1) >= 8


def test_tuner_with_one_choice_never_changes():
    t = ThreadTuner([1])
    assert set(_drive(t, lambda i, n: 1.0, 10)) == {1}


def test_thread_choices_and_cli_parsing(monkeypatch):
    monkeypatch.setattr(train_mod.os, "cpu_count", lambda: 8)
    assert thread_choices(3, 1) == [3]
    assert thread_choices(0, 1) == [8] and thread_choices(0, 2) == [4]
    assert thread_choices(-1, 1) == [8, 4, 1] and thread_choices(-1, 8) == [1]
    assert parse_threads("auto") == -1 and parse_threads("0") == 0 and parse_threads("2") == 2
    for bad in ("-2", "two"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_threads(bad)


def test_fused_adam_takes_the_same_steps_as_the_loop_adam():
    torch.manual_seed(0)
    a = [torch.nn.Parameter(torch.randn(50, 20)), torch.nn.Parameter(torch.randn(20))]
    b = [torch.nn.Parameter(p.detach().clone()) for p in a]
    oa, ob = make_adam(a, 1e-2), torch.optim.Adam(b, lr=1e-2)
    for _ in range(5):
        for params, opt in ((a, oa), (b, ob)):
            opt.zero_grad()
            (params[0].sum(1) ** 2).sum().add(params[1].pow(3).sum()).backward()
            opt.step()
    for pa, pb in zip(a, b):
        torch.testing.assert_close(pa, pb, rtol=1e-5, atol=1e-6)
