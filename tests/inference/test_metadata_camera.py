"""The model metadata's camera (inference/metadata.py): optional, strict when present, "unknown camera" when
absent; built from a vehicle config or a recorded run's meta.json camera (both spellings its producers write)."""
import json

import pytest

from firmware_bridge.errors import UserError
from inference.config import load_vehicle_config
from inference.metadata import (
    ModelMetadata,
    TrainedCamera,
    camera_state,
    trained_camera,
    trained_camera_of_runs,
)
from inference.recording import RunWriter

SIM = load_vehicle_config("sim").camera
CAM = TrainedCamera.from_config(SIM)
DOC = json.loads(ModelMetadata(architecture="cil", arch_config={}).to_json())


def test_a_camera_travels_through_the_json():
    meta = ModelMetadata.from_json(json.dumps(dict(DOC, camera=vars(CAM))))
    assert meta.camera == CAM and ModelMetadata.from_json(meta.to_json()) == meta
    assert camera_state(meta) == "trained for 320x240, hfov 100.0 deg, 0.30 m high, pitch -15.0 deg, rows 46..204"


@pytest.mark.parametrize("doc", [{k: v for k, v in DOC.items() if k != "camera"}, dict(DOC, camera=None)])
def test_an_export_without_a_camera_loads_as_unknown_camera(doc):
    meta = ModelMetadata.from_dict(doc)
    assert meta.camera is None and camera_state(meta).startswith("unknown camera: ")


@pytest.mark.parametrize("camera, message", [
    ("320x240", "camera is '320x240', expected an object with width, height"),
    ({k: v for k, v in vars(CAM).items() if k != "pitch_deg"}, "camera lacks pitch_deg"),
    (dict(vars(CAM), hfov_deg=190.0), "camera hfov_deg is 190.0, expected a number in [10, 179]"),
    (dict(vars(CAM), hfov_deg=float("nan")), "camera hfov_deg is nan"),
    (dict(vars(CAM), width=320.5), "camera width is 320.5, expected an integer in [16, 4096]"),
    (dict(vars(CAM), width=True), "camera width is True, expected an integer"),
    (dict(vars(CAM), mount_height_m="0.3"), "camera mount_height_m is '0.3', expected a number"),
    (dict(vars(CAM), crop_top=200, crop_bottom=40), "camera crop_top 200 + crop_bottom 40 leave no rows of 240"),
])
def test_a_camera_is_checked_as_strictly_as_the_rest(camera, message):
    with pytest.raises(UserError, match="m.onnx: metadata " + message.replace("[", r"\[").replace("]", r"\]")
                       .replace("(", r"\(").replace(")", r"\)").replace("+", r"\+")):
        ModelMetadata.from_dict(dict(DOC, camera=camera), "m.onnx")


def test_a_newer_exports_extra_camera_key_is_ignored():
    assert ModelMetadata.from_dict(dict(DOC, camera=dict(vars(CAM), roll_deg=0.0))).camera == CAM


def _recorded(tmp_path, name, camera):
    with RunWriter(tmp_path / name, camera=camera, vehicle="sim") as w:
        return w.path


def test_the_camera_of_recorded_runs(tmp_path):
    from inference.config import to_dict

    drive_record = to_dict(SIM)  # what drive --record writes (inference/cli.py)
    collect = {"width": 320, "height": 240, "hfov_deg": 100.0, "height_m": 0.3, "pitch_deg": -15.0, "forward_m": 0.4,
               "crop_top": 46, "crop_bottom": 36, "fps": 10.0, "source": "sitl"}  # sitl collect's spelling
    assert TrainedCamera.from_recorded(drive_record) == CAM == TrainedCamera.from_recorded(collect)
    a, b = _recorded(tmp_path, "a", drive_record), _recorded(tmp_path, "b", collect)
    assert trained_camera_of_runs([str(a), str(b)]) == CAM
    assert trained_camera_of_runs([str(a)], crop=(40, 30)) == TrainedCamera(320, 240, 100.0, 0.3, -15.0, 40, 30)
    # a rehearsal set's runs (200x88 crops, no mounting) and CARLA episodes have no camera: unknown
    rehearsal = _recorded(tmp_path, "reh", {"width": 200, "height": 88, "crop_top": 0, "crop_bottom": 0})
    assert trained_camera_of_runs([str(a), str(rehearsal)]) is None
    assert trained_camera_of_runs([str(a), str(tmp_path / "episode_000.h5")]) is None
    # two cameras: trained for neither
    high = TrainedCamera.from_config(load_vehicle_config("sim_highcam").camera)
    assert trained_camera([drive_record, dict(drive_record, hfov_deg=85.0)]) is None and high != CAM
