"""Live view cost to the drive loop: A/B in one run, the same loop with and without ``drive --web`` watched.

Set-up as ``bench_inference`` (its synthetic 640x480 30 Hz capture thread, the simulated autopilot in its
own process over UDP, the maxx config, JSONL run log), with the bundled ``models/zoo/cil_sim.onnx`` (no
torch needed). The run alternates segments: A = no live view attached; B = ``LiveView`` attached and one
client in a separate process (as a browser on a laptop would be) polling ``/state.json`` at 10 Hz and
fetching ``/frame.jpg`` as fast as the page does (next frame 66 ms after the last arrived). Interleaving
spreads the shared machine's load spells over both arms.

Figure: the loop's per-step overhead (``step()`` wall time minus its ONNX run) in each arm; cost = B - A at
p50 and p99. Target (issue 20): <= 0.2 ms p50, <= 0.5 ms p99 with one client connected.

  .venv/bin/python -m bench.run --only web                 # 24 segments of 2.5 s
  BENCH_WEB_SEGMENT_S=2 .venv/bin/python -m bench.run --only web   # a quick look
"""
import os
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from pathlib import Path
from typing import Dict, List

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
MODEL = ROOT / "models" / "zoo" / "cil_sim.onnx"
SEGMENTS = 24  # A, B, A, B ... (short segments spread the shared machine's load spells over both arms)

_CLIENT = textwrap.dedent("""
    import os, sys, time, threading, urllib.request
    base, end, flag = sys.argv[1], time.monotonic() + float(sys.argv[2]), sys.argv[3]
    counts = {"state": 0, "frame": 0}
    def poll(path, pause, key):
        while time.monotonic() < end and not os.path.exists(flag + ".stop"):
            if not os.path.exists(flag):  # arm A: the page is closed
                time.sleep(0.02)
                continue
            try:
                urllib.request.urlopen(base + path, timeout=5).read()
                counts[key] += 1
            except OSError:
                pass
            time.sleep(pause)
    ts = [threading.Thread(target=poll, args=("state.json", 0.1, "state")),
          threading.Thread(target=poll, args=("frame.jpg", 0.066, "frame"))]
    [t.start() for t in ts]; [t.join() for t in ts]
    print(counts["state"], counts["frame"])
""")


def run(segment_s: float = None) -> List[dict]:
    from bench.bench_inference import _AUTOPILOT, _free_udp_port, _pcts, _synthetic_camera
    from firmware_bridge.link import VehicleLink
    from inference.config import load_vehicle_config
    from inference.drive import DriveLoop, FixedCommand, capture_preprocessor
    from inference.policy import Policy
    from inference.web import LiveView

    seg = float(segment_s or os.environ.get("BENCH_WEB_SEGMENT_S", 2.5))
    rows: List[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        port = _free_udp_port()
        cfg = load_vehicle_config("maxx", ["camera.fps=30", "loop.rate_hz=0", f"link.connection=udp:127.0.0.1:{port}",
                                           f"loop.run_log={Path(tmp) / 'run.jsonl'}", "loop.realtime_priority=0",
                                           'policy.providers=["CPUExecutionProvider"]'])
        policy = Policy(MODEL, cfg.policy)
        policy.warmup()
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        total = SEGMENTS * seg + 30.0
        ap = subprocess.Popen([sys.executable, "-c", _AUTOPILOT, f"udpout:127.0.0.1:{port}", str(total)], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        link = VehicleLink(cfg.link, cfg.channels)
        camera = _synthetic_camera(cfg.camera, capture_preprocessor(policy, cfg))
        view = None
        arms = {"A": [], "B": []}
        per_segment: Dict[int, List[float]] = {}
        chunks: List[float] = []  # CPU s of each aggregation / request of the view, B arm
        served = [0, 0, 0.0]  # states, frames, view CPU s in the B arm
        try:
            link.connect(15.0)
            link.start()
            deadline = time.monotonic() + 10
            while not link.telemetry().armed and time.monotonic() < deadline:
                time.sleep(0.05)
            camera.start()
            loop = DriveLoop(camera, policy, FixedCommand("FOLLOW"), link, config=cfg, status=lambda line: None)
            view = LiveView(cfg, None).start()
            inner = loop.step
            current = {"arm": "A"}

            def timed_step():
                t = time.perf_counter()
                r = inner()
                if r.policy_ran:  # a route-stop brake step carries a Prediction too, with no inference in it
                    overhead = time.perf_counter() - t - r.prediction.inference_s
                    arms[current["arm"]].append(overhead)
                    per_segment.setdefault(current["seg"], []).append(overhead)
                return r

            loop.step = timed_step

            flag = Path(tmp) / "watch"
            client = subprocess.Popen([sys.executable, "-c", _CLIENT, view.url, str(SEGMENTS * seg + 30.0), str(flag)],
                                      stdout=subprocess.PIPE, text=True)

            def switcher():
                time.sleep(3.0)  # warm: first frames, caches, the client's start (kept out of both arms)
                for k in range(SEGMENTS):
                    arm = "AB"[k % 2]
                    if arm == "B":
                        busy0 = view.busy_s
                        loop.observers.append(view)  # the loop copies the list each step
                        flag.touch()
                    current["arm"], current["seg"] = arm, k
                    time.sleep(seg)
                    current["arm"] = "-"
                    if arm == "B":
                        flag.unlink()
                        loop.observers.remove(view)
                        time.sleep(0.15)  # let the last requests finish outside both arms
                        served[2] += view.busy_s - busy0
                        chunks.extend(view.chunks_s)
                        view.chunks_s.clear()
                Path(str(flag) + ".stop").touch()
                loop.stop("bench done")

            current["arm"], current["seg"] = "-", -1
            arms["-"] = []
            t = threading.Thread(target=switcher, daemon=True)
            t.start()
            loop.run(duration_s=SEGMENTS * seg + 60.0)
            t.join(5)
            out = client.communicate(timeout=30)[0].split()
            served[0], served[1] = (int(out[0]), int(out[1])) if len(out) > 1 else (0, 0)
        finally:
            if view is not None:
                view.close()
            camera.close()
            link.close()
            ap.terminate()
            ap.wait(10)
    a, b = _pcts(arms["A"]), _pcts(arms["B"])
    rows.append(dict(name="loop_overhead_no_view", **a))
    b_s = SEGMENTS // 2 * seg
    rows.append(dict(name="loop_overhead_view_1_client", **b, states_served=served[0], frames_served=served[1],
                     frames_encoded=view.frames_encoded if view else 0,
                     view_cpu_ms_per_s=round(1e3 * served[2] / b_s, 2)))
    if chunks:
        rows.append(dict(name="live_view_call_cpu", **_pcts(chunks),
                         note="CPU time of each aggregation / request in the view's threads: the longest bounds "
                              "a wait of the loop's thread for the interpreter lock (JPEG encode releases it)"))
    d50, d99 = b["p50_ms"] - a["p50_ms"], b["p99_ms"] - a["p99_ms"]
    # Paired: each B segment against the A segment before it (the same few seconds of the machine's load),
    # the median of those differences; less swayed by a load spell that hit one arm.
    pairs = [(per_segment.get(k - 1), per_segment.get(k)) for k in range(1, SEGMENTS, 2)]
    pairs = [(x, y) for x, y in pairs if x and y]
    paired = {q: float(np.median([_pcts(y)["p%d_ms" % q] - _pcts(x)["p%d_ms" % q] for x, y in pairs]))
              for q in (50, 99)} if pairs else {50: float("nan"), 99: float("nan")}
    rows.append(dict(name="live_view_cost", p50_ms=d50, p99_ms=d99, paired_p50_ms=paired[50],
                     paired_p99_ms=paired[99], segments=SEGMENTS, segment_s=seg,
                     view_encode_ms_per_s=round(1e3 * (view.encode_s if view else 0.0) / (SEGMENTS // 2 * seg), 2),
                     target="p50 <= 0.2 ms, p99 <= 0.5 ms", met=d50 <= 0.2 and d99 <= 0.5))
    return rows


if __name__ == "__main__":
    for row in run(float(sys.argv[1]) if len(sys.argv) > 1 else None):
        print(row)
