"""Drive-loop benchmark: preprocess cost, bare inference, the loop's overhead over it, capture -> MAVLink latency.

Set-up (what runs where):
  * the policy: full-width ``cil`` built from the models registry and exported with ``export_onnx`` (CPU
    onnxruntime here; the truck uses TensorRT fp16, so only the *overhead* figures carry over);
  * the camera: a capture thread (``inference.camera.CameraSource``) delivering 640x480 BGR frames at 30 Hz;
  * the autopilot: ``sitl``'s SimAutopilot in a separate process (so its Python does not share our GIL,
    as the Pixhawk does not share the TX2's CPU), MAVLink over UDP loopback to the real ``VehicleLink``;
  * the loop: ``DriveLoop`` paced on camera frames (loop.rate_hz = 0 = camera rate), maxx crop rows, with
    the JSONL run log of every step written (as ``drive --record`` / ``--run-log`` do) and the ground-station
    values sent; the maxx config's ``loop.realtime_priority`` (SCHED_FIFO 10, set before the model session
    and the threads start, as ``drive`` does; normal scheduling where not permitted: see the row; the
    autopilot process puts itself back on normal scheduling).

Figures: ``overhead`` = whole ``step()`` wall time minus the ONNX run inside it (freshness, route,
post-processing, safety, MAVLink encode + send, run log, ground-station values, timing bookkeeping, and
preprocess unless the capture thread did it: ``loop.preprocess_in_capture``, the default), per step;
``latency`` = frame capture time -> ``send_controls`` returned (bytes handed to the socket);
``added_latency`` = latency minus the ONNX run of the same step: everything between the camera and the
socket that is not the model, wherever it runs (capture-thread preprocess, waking the drive thread, the
step's own work up to the send). Targets from issue 5: overhead p50 <= 1 ms, p99 <= 3 ms, zero overruns
at 30 Hz; preprocess well under 1 ms at 640x480.

  .venv/bin/python -m bench.run --only inference                 # 120 s loop (the issue's 2 minutes)
  BENCH_INFERENCE_DURATION_S=20 .venv/bin/python -m bench.run --only inference   # a quick look
  BENCH_INFERENCE_SET="policy.intra_op_threads=1" ...                            # config overrides (A/B)
  BENCH_INFERENCE_SET="loop.realtime_priority=0 loop.preprocess_in_capture=false" ...  # the old loop
"""
import os
import socket
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path
from typing import Dict, List

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_DURATION_S = 120.0
CAMERA_FPS = 30.0

_AUTOPILOT = textwrap.dedent("""
    import sys, time
    from inference.realtime import normal_scheduling
    normal_scheduling()  # the drive side's realtime priority is inherited; the Pixhawk is other hardware
    from firmware_bridge.transport import open_transport
    from sitl.autopilot import SimAutopilot
    from sitl.vehicle import BicycleModel
    t = open_transport(sys.argv[1])
    ap = SimAutopilot(BicycleModel(), -35.3632610, 149.1652300)
    ap.add_link(t)
    ap.rc.set(7, 1900)  # autonomy switch on
    end = time.monotonic() + float(sys.argv[2])
    nxt = time.monotonic()
    armed = False
    while time.monotonic() < end:
        ap.step(0.01)
        if not armed and time.monotonic() > end - float(sys.argv[2]) + 0.5:
            armed = ap.arm(True, force=True)[0]
        nxt += 0.01
        d = nxt - time.monotonic()
        if d > 0:
            time.sleep(d)
        else:
            nxt = time.monotonic()
""")


def _pcts(xs_s: List[float]) -> Dict[str, float]:
    a = np.asarray(xs_s, float) * 1e3
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(a.max()), "n": int(a.size)}


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _export_cil(out_dir: Path) -> Path:
    import torch

    from models.export import export_onnx
    from models.registry import build_model

    torch.manual_seed(0)
    module = build_model("cil").eval()
    return export_onnx(module, out_dir / "cil_full.onnx", provenance={"created": "bench_inference"})


def _synthetic_camera(cfg, prepare=None):
    from inference.camera import CameraSource

    class Synthetic(CameraSource):
        """640x480 frames at ``cfg.fps`` from a capture thread: a V4L2 read without the device."""

        def _open(self):
            rng = np.random.default_rng(0)
            base = rng.integers(0, 256, (cfg.height, cfg.width + 64, 3), dtype=np.uint8)
            self._images = [np.ascontiguousarray(base[:, k:k + cfg.width]) for k in range(64)]
            self._k = 0
            self._next = time.monotonic()

        def _read(self):
            self._next += 1.0 / cfg.fps
            delay = self._next - time.monotonic()
            if delay > 0:
                self._closed.wait(delay)
            else:
                self._next = time.monotonic()
            self._k += 1
            # A new array per read, written now, as VideoCapture.read() returns one (decoded or converted from
            # the driver's buffer): the consumer gets a frame fresh in cache, not one evicted long ago.
            return self._images[self._k % len(self._images)].copy(), 0

        def _release(self):
            pass

    return Synthetic(f"synthetic:640x480@{cfg.fps:g}", cfg, prepare=prepare)


def run(duration_s: float = None) -> List[dict]:
    from inference.config import load_vehicle_config
    from inference.realtime import enter_realtime

    if duration_s is None:
        duration_s = float(os.environ.get("BENCH_INFERENCE_DURATION_S", DEFAULT_DURATION_S))
    rows: List[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        model_path = _export_cil(Path(tmp))
        port = _free_udp_port()
        cfg = load_vehicle_config("maxx", [f"camera.fps={CAMERA_FPS:g}", "loop.rate_hz=0",
                                           f"link.connection=udp:127.0.0.1:{port}",
                                           f"loop.run_log={Path(tmp) / 'run.jsonl'}",
                                           'policy.providers=["CPUExecutionProvider"]']
                                  + [o for o in os.environ.get("BENCH_INFERENCE_SET", "").split() if o])
        # As `drive` does: the maxx config's realtime priority before the model session and the threads start
        # (the autopilot subprocess puts itself back on normal scheduling: it stands for the Pixhawk).
        sched = enter_realtime(cfg.loop.realtime_priority)
        try:
            rows.extend(_measure(cfg, model_path, port, duration_s, sched.active))
        finally:
            sched.restore()
    return rows


def _measure(cfg, model_path: Path, port: int, duration_s: float, realtime: bool) -> List[dict]:
    from firmware_bridge.link import VehicleLink
    from inference.drive import DriveLoop, FixedCommand, capture_preprocessor
    from inference.policy import Policy
    from inference.preprocess import preprocess
    from inference.types import CommandCode

    rows: List[dict] = []
    policy = Policy(model_path, cfg.policy)
    policy.warmup()

    # ---- preprocess at 640x480 with the maxx crop
    # (16 frames in turn, ~15 MB: the frame is not in the cache, as a new camera frame is not.)
    rng = np.random.default_rng(1)
    imgs = [rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) for _ in range(16)]
    x = np.empty((3, policy.meta.input_height, policy.meta.input_width), np.float32)
    pre = []
    for i in range(2000):
        t = time.perf_counter()
        preprocess(imgs[i % len(imgs)], policy.meta, cfg.camera.crop_top, cfg.camera.crop_bottom, out=x)
        pre.append(time.perf_counter() - t)
    p = _pcts(pre)
    rows.append(dict(name="preprocess_640x480", **p, target="p99 < 1 ms", met=p["p99_ms"] < 1.0))

    # ---- bare inference, back to back
    inf = []
    for i in range(300):
        inf.append(policy.predict(x, 1.0, CommandCode(2 + i % 4)).inference_s)
    rows.append(dict(name="inference_bare", **_pcts(inf), provider=policy.provider,
                     model="cil width 1.0 fp32"))

    # ---- the loop at 30 Hz against the simulated autopilot over UDP
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    ap = subprocess.Popen([sys.executable, "-c", _AUTOPILOT, f"udpout:127.0.0.1:{port}",
                           str(duration_s + 30.0)], env=env, stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL)
    link = VehicleLink(cfg.link, cfg.channels)
    camera = _synthetic_camera(cfg.camera, capture_preprocessor(policy, cfg))
    try:
        link.connect(15.0)
        link.start()
        deadline = time.monotonic() + 10
        while not link.telemetry().armed and time.monotonic() < deadline:
            time.sleep(0.05)
        camera.start()
        loop = DriveLoop(camera, policy, FixedCommand("FOLLOW"), link, config=cfg,
                         status=lambda line: None)
        samples = []
        inner = loop.step

        def timed_step():
            t = time.perf_counter()
            r = inner()
            samples.append((time.perf_counter() - t, r))
            return r

        loop.step = timed_step
        summary = loop.run(duration_s=duration_s)
    finally:
        camera.close()
        link.close()
        ap.terminate()
        ap.wait(10)
    # Steps where the model ran (a route-stop brake step carries a Prediction too, with no inference in it).
    driven = [(dt, r) for dt, r in samples if r.policy_ran]
    engaged = sum(1 for _, r in samples if r.sent.engaged)
    overhead = [dt - r.prediction.inference_s for dt, r in driven]
    latency = [r.timings_s["latency"] for _, r in driven if "latency" in r.timings_s]
    in_loop_inf = [r.prediction.inference_s for _, r in driven]
    o = _pcts(overhead)
    rows.append(dict(name="loop_overhead", **o, target="p50 <= 1 ms, p99 <= 3 ms",
                     met=o["p50_ms"] <= 1.0 and o["p99_ms"] <= 3.0))
    rows.append(dict(name="inference_in_loop", **_pcts(in_loop_inf)))
    rows.append(dict(name="latency_capture_to_mavlink", **_pcts(latency)))
    rows.append(dict(name="added_latency", **_pcts([r.timings_s["latency"] - r.prediction.inference_s
                                                    for _, r in driven if "latency" in r.timings_s]),
                     preprocess_in_capture=cfg.loop.preprocess_in_capture))
    rows.append(dict(name="frame_age_at_use", **_pcts([r.frame_age_s for _, r in driven])))
    for stage in ("preprocess", "post", "send"):  # where the overhead goes ("post" includes the safety layer)
        rows.append(dict(name=f"stage_{stage}_in_loop",
                         **_pcts([r.timings_s[stage] for _, r in driven if stage in r.timings_s])))
    rows.append(dict(name="loop_30hz", steps=summary.steps, driven=len(driven), engaged=engaged,
                     overruns=summary.overruns, duration_s=round(summary.duration_s, 1),
                     camera_dropped=summary.camera.get("dropped", 0), realtime_priority=cfg.loop.realtime_priority if realtime else 0,
                     target="0 overruns",
                     met=summary.overruns == 0))
    return rows


if __name__ == "__main__":
    for row in run(float(sys.argv[1]) if len(sys.argv) > 1 else None):
        print(row)
