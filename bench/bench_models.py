"""Batch-1 policy latency on this CPU: PyTorch eager vs ONNX Runtime fp32 / fp16 / int8, for full-width
``cil`` and ``supercam_lstm_attn`` (T=4) with random weights, and fp32 vs int8 for the trained bundled
model (``models/zoo/cil_sim.onnx``, cil width 0.5); FLOPs; a roofline bound from a GEMM peak and a copy
bandwidth measured in the same run; the int8 deviation from fp32 on held-out frames. Targets (issue 3):
ORT fp32 >= 2x eager at p50; int8 >= 1.5x fp32 with steer mean abs deviation <= 0.02.

  .venv/bin/python -m bench.run --only models

Timing is fair between engines: the same thread count (torch.set_num_threads and ORT intra-op), WARMUP calls
each, then RUNS calls each, alternated in blocks of BLOCK calls whose order rotates from round to round,
so load from other users of the machine hits all engines alike (a block lasts well under a second)
while each engine runs warm, as the policy does in the drive loop (in strict turn, BLOCK = 1, each engine
would start every call with its weights evicted by the others'). On the shared 2-core machine the
fp32-vs-eager ratio still moves by +-0.3 between runs at load 4-5: read it with the load average. Eager runs under ``torch.inference_mode``
(its fastest stock mode); ORT at its default graph optimisation level (all, with the NCHWc layout pass).

Thread counts: every engine runs at one thread (the stable comparison on a shared machine, and the
fp16/int8 rows), and eager and ORT fp32 also at all cores (``ALL_THREADS``: what ``drive`` gives ORT,
``policy.intra_op_threads = 0``, and PyTorch's default). The fp32-vs-eager target row compares each
engine at its fastest thread count on this CPU (batch-1 eager is often *slower* on two threads: its
per-op parallel regions cost more than they save); the same-thread ratios are rows of their own.

The roofline bound is max(FLOPs / fp32 GEMM peak, fp32 weight bytes / copy bandwidth): the best an fp32
engine could do; int8 kernels (VNNI) have a higher peak and may beat it (frac_of_fp32_roofline > 1).
Rows name the weights they were measured with. Random weights (seeded): latency does not depend on them,
the int8 deviation does (a trained model's activations have other ranges); their deviation is on synthetic
road scenes (models.inputs), each run's tail held out. The bundled model's deviation is the one that
counts: calibrated on frames ``sitl collect`` renders here in town1 and evaluated on other episodes it
renders in town2, so the bench needs no recorded data.
"""
import argparse
import logging
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Callable, Dict, List

import numpy as np
import torch

log = logging.getLogger(__name__)

# The bench machine is shared (2 cores, several users): one thread for every engine gives stable,
# comparable figures; the TX2 runs the policy on its GPU anyway.
THREADS = 1
ALL_THREADS = max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))
RUNS = 500  # calls per engine after WARMUP (issue 3: >= 500)
BLOCK = 25  # consecutive calls of one engine before the next engine's block
WARMUP = 20
GEMM_N = 1024  # 2 GFLOP per product: long enough to time, short enough to repeat
CALIB_FRAMES = 60
BUNDLED = Path(__file__).resolve().parent.parent / "models" / "zoo" / "cil_sim.onnx"
# sitl collect for the bundled model: calibration in the training town, held-out frames from other
# episodes in the held-out town and test weathers (other seed and routes); 5 fps spreads frames over the route.
BUNDLED_CALIB = ["--town", "town1", "--weathers", "train", "--episodes", "2", "--seed", "101", "--fps", "5",
                 "--frames-per-episode", "150"]
BUNDLED_HELDOUT = ["--town", "town2", "--weathers", "test", "--episodes", "2", "--seed", "202", "--fps", "5",
                   "--frames-per-episode", "100"]


def _stats(times: List[float], runs: int) -> Dict[str, float]:
    times = sorted(times)
    return {"p50_ms": 1e3 * statistics.median(times), "p99_ms": 1e3 * times[min(len(times) - 1, int(0.99 * len(times)))],
            "runs": runs}


def _interleaved(fns: Dict[str, Callable[[], object]], runs: int = RUNS, block: int = BLOCK
                 ) -> Dict[str, Dict[str, float]]:
    """p50/p99 of each engine over ``runs`` calls; rounds of one ``block`` of calls per engine, the engine
    order rotating from round to round."""
    names = list(fns)
    for name in names:
        for _ in range(WARMUP):
            fns[name]()
    times: Dict[str, List[float]] = {n: [] for n in names}
    rounds = -(-runs // block)
    for r in range(rounds):
        k = r % len(names)
        for name in names[k:] + names[:k]:
            fn = fns[name]
            for _ in range(min(block, runs - r * block)):
                t0 = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - t0)
    return {n: _stats(times[n], runs) for n in names}


def gemm_peak_gflops() -> float:
    a = torch.rand(GEMM_N, GEMM_N)
    b = torch.rand(GEMM_N, GEMM_N)
    best = float("inf")
    for _ in range(10):
        t0 = time.perf_counter()
        torch.mm(a, b)
        best = min(best, time.perf_counter() - t0)
    return 2.0 * GEMM_N ** 3 / best / 1e9


def copy_bandwidth_gbs() -> float:
    src = np.ones(32 * 1024 * 1024 // 4, np.float32)  # 32 MiB, beyond the caches
    dst = np.empty_like(src)
    best = float("inf")
    for _ in range(10):
        t0 = time.perf_counter()
        np.copyto(dst, src)
        best = min(best, time.perf_counter() - t0)
    return 2.0 * src.nbytes / best / 1e9  # read + write


def count_flops(module: torch.nn.Module, inputs) -> int:
    """2 x multiply-accumulates of Conv, Linear and LSTM layers for one forward of ``inputs``."""
    total = [0]
    hooks = []

    def conv(m, _inp, out):
        k = int(np.prod(m.kernel_size)) * (m.in_channels // m.groups)
        total[0] += 2 * k * out.numel()

    def linear(m, inp, _out):
        total[0] += 2 * m.in_features * m.out_features * (inp[0].numel() // m.in_features)

    def lstm(m, inp, _out):
        x = inp[0]  # (B, T, F)
        steps = x.shape[0] * x.shape[1]
        total[0] += 2 * 4 * m.hidden_size * (m.input_size + m.hidden_size) * steps

    for m in module.modules():
        if isinstance(m, (torch.nn.Conv2d, torch.nn.Conv3d)):
            hooks.append(m.register_forward_hook(conv))
        elif isinstance(m, torch.nn.Linear):
            hooks.append(m.register_forward_hook(linear))
        elif isinstance(m, torch.nn.LSTM):
            hooks.append(m.register_forward_hook(lstm))
    with torch.no_grad():
        module(*inputs)
    for h in hooks:
        h.remove()
    return total[0]


def _calibration_run(root: Path) -> Path:
    from inference.recording import LabelRow, RunWriter
    from models.inputs import road_scene

    rng = np.random.default_rng(7)
    with RunWriter(root, {"name": "synthetic"}, "bench") as w:
        for i in range(CALIB_FRAMES):
            rgb = road_scene(rng, 240, 320).transpose(1, 2, 0)
            w.write(np.ascontiguousarray((rgb[:, :, ::-1] * 255).astype(np.uint8)),
                    LabelRow(t_s=i / 20.0, speed_mps=float(rng.uniform(0, 6)), command=2 + i % 4))
    return w.path


def _eager(m: torch.nn.Module, image, speed, command, threads: int = THREADS) -> Callable[[], object]:
    def fn():
        if torch.get_num_threads() != threads:  # engines at other thread counts run in between
            torch.set_num_threads(threads)
        with torch.inference_mode():
            m(image, speed, command)
    return fn


def _ort(sess, feeds) -> Callable[[], object]:
    return lambda: sess.run(None, feeds)


def _bench_arch(arch: str, tmp: Path, calib: Path, peak_gflops: float, bw_gbs: float) -> List[dict]:
    from models.export import export_onnx, ort_session
    from models.inputs import example_batch
    from models.quantize import quantize_int8
    from models.registry import build_model

    torch.manual_seed(0)
    m = build_model(arch).eval()
    image, speed, command = example_batch(m.sequence_length, 1, "road", seed=3)
    flops = count_flops(m, (image, speed, command))
    n_params = sum(p.numel() for p in m.parameters())
    weight_bytes = 4 * n_params
    p32 = export_onnx(m, tmp / (arch + ".onnx"))
    p16 = export_onnx(m, tmp / (arch + ".fp16.onnx"), fp16=True)
    rep = quantize_int8(p32, tmp / (arch + ".int8.onnx"), calib)
    feeds = {"image": image.numpy(), "speed": speed.numpy(), "command": command.numpy()}
    allt = "_%dthreads" % ALL_THREADS
    files = {"torch_eager": p32, "ort_fp32": p32, "ort_fp16": p16, "ort_int8": Path(rep.path),
             "torch_eager" + allt: p32, "ort_fp32" + allt: p32}
    threads = {name: ALL_THREADS if name.endswith(allt) else THREADS for name in files}
    engines = {
        "torch_eager": _eager(m, image, speed, command),
        "ort_fp32": _ort(ort_session(p32, threads=THREADS), feeds),
        "ort_fp16": _ort(ort_session(p16, fp16=True, threads=THREADS), feeds),
        "ort_int8": _ort(ort_session(rep.path, threads=THREADS), feeds),
    }
    if ALL_THREADS > THREADS:
        engines["torch_eager" + allt] = _eager(m, image, speed, command, ALL_THREADS)
        engines["ort_fp32" + allt] = _ort(ort_session(p32, threads=ALL_THREADS), feeds)
    roofline_ms = 1e3 * max(flops / (peak_gflops * 1e9), weight_bytes / (bw_gbs * 1e9))
    timed = _interleaved(engines)
    torch.set_num_threads(THREADS)
    rows, p50 = [], {}
    weights = "random (seed 0), full width"
    for name, r in timed.items():
        p50[name] = r["p50_ms"]
        # The roofline is one core's (the GEMM peak is measured on one thread): only one-thread rows get it.
        one = threads[name] == 1
        rows.append(dict(name="%s/%s" % (arch, name), **r, threads=threads[name], gflop=flops / 1e9,
                         params_m=n_params / 1e6, fp32_roofline_ms=roofline_ms if one else None,
                         frac_of_fp32_roofline=roofline_ms / r["p50_ms"] if one else None,
                         size_mb=files[name].stat().st_size / 1e6, weights=weights))
    s_int8 = p50["ort_fp32"] / p50["ort_int8"]
    best_eager = min((p50[n], threads[n]) for n in p50 if n.startswith("torch_eager"))
    best_ort = min((p50[n], threads[n]) for n in p50 if n.startswith("ort_fp32"))
    s_fp32 = best_eager[0] / best_ort[0]
    rows += [
        {"name": "%s/ort_fp32_vs_eager_p50" % arch, "ratio": s_fp32, "eager_threads": best_eager[1],
         "ort_threads": best_ort[1], "compared": "each engine at its fastest thread count",
         "target": ">= 2", "met": s_fp32 >= 2.0},
        {"name": "%s/ort_fp32_vs_eager_p50_1thread" % arch, "ratio": p50["torch_eager"] / p50["ort_fp32"]},
    ]
    if ALL_THREADS > THREADS:
        rows.append({"name": "%s/ort_fp32_vs_eager_p50%s" % (arch, allt),
                     "ratio": p50["torch_eager" + allt] / p50["ort_fp32" + allt]})
    rows += [
        {"name": "%s/ort_fp16_vs_fp32_p50" % arch, "ratio": p50["ort_fp32"] / p50["ort_fp16"]},
        {"name": "%s/ort_int8_vs_fp32_p50" % arch, "ratio": s_int8, "target": ">= 1.5", "met": s_int8 >= 1.5},
        {"name": "%s/int8_steer_mad_random_weights" % arch, "value": rep.steer_mad, "gas_mad": rep.gas_mad,
         "brake_mad": rep.brake_mad, "heldout_frames": rep.heldout_frames,
         "frames": "synthetic road scenes, tail held out", "target": "<= 0.02 (on a trained model: see cil_sim)",
         "met": rep.steer_mad <= 0.02},
    ]
    return rows


def _collect(out: Path, argv: List[str]) -> Path:
    from sitl.collect import add_collect_args, main_collect

    p = argparse.ArgumentParser()
    add_collect_args(p)
    main_collect(p.parse_args(argv + ["--out", str(out)]))
    return out


def _bench_bundled(tmp: Path) -> List[dict]:
    """fp32 vs int8 latency and the int8 deviation of the trained bundled model on sitl frames."""
    import onnx

    from models.export import get_metadata, ort_session
    from models.quantize import load_samples, quantize_int8

    if not BUNDLED.is_file():
        return [{"name": "cil_sim/int8", "error": "%s not found (the bundled model)" % BUNDLED}]
    meta = get_metadata(onnx.load(str(BUNDLED)), str(BUNDLED))
    t0 = time.perf_counter()
    calib = _collect(tmp / "sitl_calib", BUNDLED_CALIB)
    held = _collect(tmp / "sitl_heldout", BUNDLED_HELDOUT)
    log.info("cil_sim: sitl frames rendered in %.0f s", time.perf_counter() - t0)
    rep = quantize_int8(BUNDLED, tmp / "cil_sim.int8.onnx", calib, heldout_dir=held)
    sample = load_samples(held, meta)[0][0]
    feeds = {"image": sample[0][None].astype(np.float32), "speed": np.array([[sample[1]]], np.float32),
             "command": np.array([sample[2]], np.int64)}
    timed = _interleaved({"ort_fp32": _ort(ort_session(BUNDLED, threads=THREADS), feeds),
                          "ort_int8": _ort(ort_session(rep.path, threads=THREADS), feeds)})
    weights = "trained (models/zoo/cil_sim.onnx), cil width %s" % meta.arch_config.get("width")
    rows = [dict(name="cil_sim/%s" % name, **r, weights=weights,
                 size_mb=(BUNDLED if name == "ort_fp32" else Path(rep.path)).stat().st_size / 1e6)
            for name, r in timed.items()]
    s_int8 = timed["ort_fp32"]["p50_ms"] / timed["ort_int8"]["p50_ms"]
    rows += [
        {"name": "cil_sim/ort_int8_vs_fp32_p50", "ratio": s_int8, "target": ">= 1.5", "met": s_int8 >= 1.5},
        {"name": "cil_sim/int8_steer_mad_trained", "value": rep.steer_mad, "gas_mad": rep.gas_mad,
         "brake_mad": rep.brake_mad, "max_abs": rep.controls_max_abs, "calib_frames": rep.calib_frames,
         "heldout_frames": rep.heldout_frames,
         "frames": "sitl: calibrated on town1 train weathers (seed 101), evaluated on town2 test weathers (seed 202)",
         "scheme": "%s activations, %s, output layers and input conv fp32" % (rep.activations, rep.method),
         "target": "<= 0.02", "met": rep.steer_mad <= 0.02},
    ]
    return rows


def run() -> List[dict]:
    torch.set_num_threads(THREADS)
    peak = gemm_peak_gflops()
    bw = copy_bandwidth_gbs()
    rows = [{"name": "machine/gemm_peak", "gflops": peak, "threads": THREADS, "n": GEMM_N},
            {"name": "machine/copy_bandwidth", "gb_per_s": bw}]
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        calib = _calibration_run(tmp / "calib")
        for arch in ("cil", "supercam_lstm_attn"):
            t0 = time.perf_counter()
            rows += _bench_arch(arch, tmp, calib, peak, bw)
            log.info("%s benchmarked in %.0f s", arch, time.perf_counter() - t0)
        t0 = time.perf_counter()
        rows += _bench_bundled(tmp)
        log.info("cil_sim benchmarked in %.0f s", time.perf_counter() - t0)
    return rows
