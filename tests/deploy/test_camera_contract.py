"""The camera contract (deploy/camera_contract.py, the "camera contract" row of drive --check): the truck's
camera against the one in the model's metadata, judged by how far the road moves in the model input; the
bundled models carry sim.toml's camera and are flagged on sim_highcam.toml; sitl renders the vehicle's camera."""
import dataclasses
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from deploy import preflight as pf
from deploy.camera_contract import FAIL_PX, WARN_PX, View, displacement_px, judge
from inference.config import load_vehicle_config
from inference.metadata import ModelMetadata, TrainedCamera
from inference.policy import read_metadata

ROOT = Path(__file__).resolve().parents[2]
BUNDLED = ROOT / "models" / "zoo" / "cil_sim.onnx"
SIM = load_vehicle_config("sim").camera
HIGHCAM = load_vehicle_config("sim_highcam").camera
TRAINED_SIM = TrainedCamera.from_config(SIM)


def test_the_same_camera_passes():
    status, detail = judge(TRAINED_SIM, SIM, 200, 88)
    assert status == "PASS" and detail.startswith("the camera the model was trained for (320x240, hfov 100.0 deg")


def test_sim_highcam_fails_naming_each_difference_and_by_how_much():
    status, detail = judge(TRAINED_SIM, HIGHCAM, 200, 88)
    assert status == "FAIL", detail
    assert "hfov 85.0 deg (trained 100.0, -15.0)" in detail
    assert "height 0.40 m (trained 0.30, +0.10 (+33 %))" in detail
    assert "pitch -22.0 deg (trained -15.0, -7.0)" in detail
    assert "the horizon lands 19.3 px of the 200x88 input away from where the model learned it" in detail


@pytest.mark.parametrize("change, status", [
    (dict(pitch_deg=-16.0), "PASS"),  # 1 deg: 1.4 px
    (dict(mount_height_m=0.31), "PASS"),  # 1 cm: 0.7 px
    (dict(hfov_deg=98.0), "PASS"),
    (dict(pitch_deg=-19.0), "WARN"),  # 4 deg: 5.7 px
    (dict(mount_height_m=0.35), "WARN"),
    (dict(hfov_deg=90.0), "FAIL"),  # 10 deg narrower: 7.7 px
    (dict(pitch_deg=-25.0), "FAIL"),
])
def test_thresholds(change, status):
    got, detail = judge(TRAINED_SIM, dataclasses.replace(SIM, **change), 200, 88)
    assert got == status, detail
    name = next(iter(change)).split("_")[0].replace("mount", "height")
    assert name in detail


def test_another_resolution_with_the_same_view_is_the_same_camera():
    big = dataclasses.replace(SIM, width=640, height=480, crop_top=92, crop_bottom=72)
    assert displacement_px(View.of(TRAINED_SIM), View.of(big), 200, 88)[0] == pytest.approx(0.0, abs=1e-6)
    status, detail = judge(TRAINED_SIM, big, 200, 88)
    assert status == "PASS" and "640x480 (trained 320x240)" in detail and "crop" not in detail


def test_a_cropped_row_more_or_less_is_named():
    status, detail = judge(TRAINED_SIM, dataclasses.replace(SIM, crop_top=48), 200, 88)
    assert status == "PASS" and "crop_top 48 of 240 rows (trained 46 of 240)" in detail
    assert WARN_PX < FAIL_PX


def test_the_projection_is_the_renderers():
    render = pytest.importorskip("sitl.render")
    for cam in (SIM, HIGHCAM):
        params = render.CameraParams.from_config(cam)  # what sitl run, bench and collect render from
        assert (params.hfov_deg, params.height_m, params.pitch_deg) == (cam.hfov_deg, cam.mount_height_m,
                                                                        cam.pitch_deg)
        assert View.of(cam).project(math.inf, 0.0)[1] == pytest.approx(params.horizon_row)
        # a ground point straight ahead: the row tests/sitl/test_render.py checks the renderer against
        for d in (1.0, 3.0, 10.0):
            row = (cam.height - 1) / 2.0 + params.fx * math.tan(math.atan(cam.mount_height_m / d)
                                                                 + math.radians(cam.pitch_deg))
            assert View.of(cam).project(d, 0.0)[1] == pytest.approx(row)


def test_sitl_renders_the_vehicles_camera():
    render = pytest.importorskip("sitl.render")
    from sitl.weather import WEATHERS
    from sitl.world import load_town

    town = load_town("town1")
    x, y, yaw = town.route("EF_0", "GH_1").pose_at(0.0)
    frames = {}
    for name, cam in (("sim", SIM), ("sim_highcam", HIGHCAM)):
        frames[name] = render.Renderer(town, WEATHERS["clear_noon"], render.CameraParams.from_config(cam)).render(x, y, yaw)
    # The sky ends at each camera's own horizon (sky above, road below, on the centre column)
    for name, cam in (("sim", SIM), ("sim_highcam", HIGHCAM)):
        horizon = View.of(cam).project(math.inf, 0.0)[1]
        img = frames[name].astype(np.int32)
        above, below = img[int(horizon) - 6, 160], img[int(horizon) + 6, 160]
        assert above[0] > below[0] + 20, (name, above, below)  # sky is brighter (BGR: blue channel)
    assert not np.array_equal(frames["sim"], frames["sim_highcam"])


# --------------------------------------------------------------------------- the preflight row

def test_the_bundled_models_carry_sim_tomls_camera():
    for path in sorted((ROOT / "models" / "zoo").glob("*.onnx")):
        assert read_metadata(path).camera == TRAINED_SIM, path


def test_the_row_flags_the_bundled_model_on_sim_highcam_and_passes_it_on_sim():
    meta = read_metadata(BUNDLED)
    row = pf.check_camera_contract(meta, load_vehicle_config("sim_highcam"))
    assert row.name == "camera contract" and row.status == pf.FAIL and "hfov 85.0 deg" in row.detail
    assert pf.check_camera_contract(meta, load_vehicle_config("sim")).status == pf.PASS


def test_a_model_without_a_camera_warns_unknown_camera():
    row = pf.check_camera_contract(ModelMetadata(architecture="cil", arch_config={}), load_vehicle_config("sim"))
    assert row.status == pf.WARN and row.detail.startswith("unknown camera") and "--set-camera" in row.detail


@pytest.mark.e2e
@pytest.mark.parametrize("vehicle, status", [("sim_highcam", "FAIL"), ("sim", "PASS")])
def test_drive_check_flags_a_model_trained_for_sim_on_sim_highcam(tmp_path, vehicle, status):
    """``drive --check`` as the operator runs it (no autopilot here: the heartbeat fails too, after 0.5 s)."""
    import socket

    import cv2

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:  # a port nobody sends on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rng = np.random.default_rng(0)
    for i in range(60):
        cv2.imwrite(str(tmp_path / ("%06d.jpg" % i)), rng.integers(0, 255, (240, 320, 3), dtype=np.uint8))
    proc = subprocess.run(
        [sys.executable, "-m", "branchpilot.drive", "--check", "--vehicle", vehicle, "--model", str(BUNDLED),
         "--set", "camera.source=%s" % tmp_path, "--set", "link.connection=udp:127.0.0.1:%d" % port,
         "--set", "link.connect_timeout_s=0.5", "--set", "loop.rate_hz=5", "--record", str(tmp_path)],
        cwd=str(ROOT), env=dict(os.environ, PYTHONUNBUFFERED="1"), capture_output=True, text=True, timeout=180)
    rows = {line[:22].strip(): line[22:].split(None, 1) for line in proc.stdout.splitlines()[1:-1]}
    assert rows["camera contract"][0] == status, proc.stdout + proc.stderr
    if status == "FAIL":
        assert "pitch -22.0 deg (trained -15.0, -7.0)" in rows["camera contract"][1]
    assert proc.returncode == 1  # no autopilot either way
