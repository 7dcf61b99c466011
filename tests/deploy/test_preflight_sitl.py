"""`drive --check`'s preflight against the simulated Pixhawk (sitl.autopilot, which loads
deploy/ardupilot/rover-companion.parm) over the real VehicleLink on an in-memory MAVLink pipe, with the
real ONNX policy (tests/data/tiny_cil.onnx) and a folder camera: the whole table PASSes, and each
autopilot-side FAIL (RC autonomy switch on, a wrong parameter, no GPS, no heartbeat) is caught.

The simulated autopilot runs in real time in a thread (as on the truck, the link's receive thread
reads it), so each run takes a few real seconds; every wait is bounded.
"""
import io
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from deploy import preflight as pf
from inference.config import load_vehicle_config

sitl_autopilot = pytest.importorskip("sitl.autopilot", reason="sitl not importable here")
link_mod = pytest.importorskip("firmware_bridge.link")
transport_mod = pytest.importorskip("firmware_bridge.transport")
cv2 = pytest.importorskip("cv2")

MODEL = Path(__file__).resolve().parents[1] / "data" / "tiny_cil.onnx"
# The whole loop period for inference: the test's CPUs are shared, and the budget check itself is
# covered exactly in test_preflight.py on a simulated clock.
SETTINGS = pf.PreflightSettings(camera_first_frame_s=3.0, camera_sample_s=1.0, telemetry_wait_s=3.0,
                                inference_runs=10, param_timeout_s=1.0, inference_budget_fraction=1.0)
SIM_STEP_S = 0.01  # SimAutopilot wants >= 100 Hz
SIM_MAX_S = 60.0  # the thread ends by itself even if a test forgets to stop it


class RunningSim:
    def __init__(self, tweak=None):
        from sitl.vehicle import BicycleModel

        self.ap = sitl_autopilot.SimAutopilot(BicycleModel(), 52.0, 4.0, use_default_parm=True)
        if tweak:
            tweak(self.ap)
        self.ap_side, self.companion_side = transport_mod.memory_pair()
        self.ap.add_link(self.ap_side)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        t_end = time.monotonic() + SIM_MAX_S
        while not self._stop.is_set() and time.monotonic() < t_end:
            self.ap.step(SIM_STEP_S)
            time.sleep(SIM_STEP_S)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(timeout=5.0)


@pytest.fixture
def frames(tmp_path):
    cfg = load_vehicle_config("sim")
    folder = tmp_path / "frames"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(int(cfg.camera.fps * 4)):  # 4 s of video at the configured rate
        img = rng.integers(0, 255, (cfg.camera.height, cfg.camera.width, 3), dtype=np.uint8)
        cv2.imwrite(str(folder / f"{i:06d}.jpg"), img)
    return folder


def preflight(frames, sim=None, overrides=(), model=MODEL):
    cfg = load_vehicle_config("sim", [f"camera.source={frames}"] + list(overrides))
    out = io.StringIO()

    def make_link(c):
        transport = sim.companion_side if sim is not None else transport_mod.memory_pair()[1]
        return link_mod.VehicleLink(c.link, c.channels, transport=transport)

    rc = pf.run_preflight(cfg, str(model), out, record_dir=str(frames), make_link=make_link, settings=SETTINGS)
    text = out.getvalue()
    rows = {}
    for line in text.splitlines()[1:-1]:
        name, rest = line[:line.index("  ")].strip(), line[line.index("  "):].split(None, 1)
        rows[name] = (rest[0], rest[1] if len(rest) > 1 else "")
    return rc, text, rows


def test_everything_passes_against_the_simulator(frames):
    with RunningSim() as sim:
        rc, text, rows = preflight(frames, sim)
    assert rc == 0, text
    for name in ("camera", "model", "model/config", "inference", "heartbeat", "param SYSID_MYGCS",
                 "param RC_OVERRIDE_TIME", "param FS_GCS_ENABLE", "param MODE_CH", "mode switch", "gps", "rc switch",
                 "disk"):
        assert rows[name][0] == "PASS", (name, text)
    assert "ArduPilot" in rows["heartbeat"][1]


AUTOPILOT_FAILS = {
    # case: (what is wrong on the simulated Pixhawk, the row that must FAIL, a phrase of its detail)
    "switch_on": (lambda ap: ap.rc.set(7, 1900), "rc switch", "is ON"),
    "override_time": (lambda ap: ap.params.set("RC_OVERRIDE_TIME", 3.0), "param RC_OVERRIDE_TIME", "in (0, 1.0]"),
    "radio_calibration": (lambda ap: ap.params.set("RC1_MAX", 2000), "param RC1_MAX", "= 1900 +-10"),
    "gcs_failsafe_off": (lambda ap: ap.params.set("FS_GCS_ENABLE", 0), "param FS_GCS_ENABLE", ">= 1"),
    "no_gps": (lambda ap: ap.params.set("SIM_GPS_DISABLE", 1), "gps", ""),
    # the bridge's handshake refuses a SYSID_MYGCS that is not ours: the heartbeat row says why
    "sysid": (lambda ap: ap.params.set("SYSID_MYGCS", 254), "heartbeat", "SYSID_MYGCS=254"),
}


@pytest.mark.parametrize("case", sorted(AUTOPILOT_FAILS))
def test_autopilot_side_fails_against_the_simulator(frames, case):
    tweak, row, needle = AUTOPILOT_FAILS[case]
    with RunningSim(tweak) as sim:
        rc, text, rows = preflight(frames, sim)
    assert rc == 1, text
    assert rows[row][0] == "FAIL" and needle in rows[row][1], text
    assert rows["camera"][0] == "PASS"
    failed = sorted(name for name, (status, _) in rows.items() if status == "FAIL")
    if case == "radio_calibration":  # the calibration also changes what reaches the servo: the echo names it
        assert failed == ["actuation echo", row] and "+1.00 arrives at SERVO1 as +0.80: RC1_MAX=2000" in \
            rows["actuation echo"][1], text
    else:
        assert failed == [row], text


def test_camera_and_model_fail_on_the_real_sources(frames):
    data = Path(__file__).resolve().parents[1] / "data"
    rc, text, rows = preflight(frames, None, ["camera.width=640", "camera.height=480", "link.connect_timeout_s=0.5"],
                               model=data / "probe_nan_always.onnx")
    assert rc == 1
    assert rows["camera"][0] == "FAIL" and "frames are 320x240, config says 640x480" in rows["camera"][1], text
    assert rows["model"][0] == "FAIL" and rows["inference"][0] == "SKIP", text


def test_no_autopilot_fails_the_heartbeat(frames):
    rc, text, rows = preflight(frames, None, ["link.connect_timeout_s=1.0"])
    assert rc == 1
    assert rows["heartbeat"][0] == "FAIL" and "no autopilot heartbeat" in rows["heartbeat"][1], text
    assert rows["camera"][0] == "PASS" and rows["inference"][0] == "PASS", text
