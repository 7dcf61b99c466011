"""Tiny synthetic recorded runs, Donkeycar tubs and CARLA files for the finetune tests (and tests/faults)."""
import json
from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np

from inference.recording import LabelRow, RunWriter

CAMERA = {"width": 160, "height": 120, "crop_top": 20, "crop_bottom": 10}


def synth_image(steer: float, rng: np.random.Generator, h: int = 120, w: int = 160) -> np.ndarray:
    """A BGR frame whose bright 'lane' column position encodes the steering label (learnable)."""
    img = (rng.random((h, w, 3)) * 40).astype(np.uint8)
    x = int((steer + 1.0) / 2.0 * (w - 20))
    img[:, x:x + 20, :] = 220
    return img


def write_run(root: Path, commands: Sequence[Optional[int]], seed: int = 0, perturbed_every: int = 0,
              lat_lon=None) -> Path:
    rng = np.random.default_rng(seed)
    with RunWriter(root, CAMERA, "test") as w:
        for i, cmd in enumerate(commands):
            steer = float(np.clip({3: -0.6, 4: 0.6}.get(cmd, 0.0) + rng.normal(0, 0.05), -1, 1))
            lat, lon = lat_lon(i) if lat_lon else (float("nan"), float("nan"))
            w.write(synth_image(steer, rng), LabelRow(t_s=i * 0.05, steer=steer, throttle=0.4, brake=0.0,
                                                      speed_mps=1.0 + 0.01 * i, command=cmd, source="expert",
                                                      lat_deg=lat, lon_deg=lon,
                                                      perturbed=bool(perturbed_every and i % perturbed_every == 0)))
        return w.path


def write_carla(path: Path, n: int = 200, seed: int = 0, t0_ms: float = 0.0, x0: float = 0.0,
                speeds_kmh=None, commands=None) -> Path:
    import h5py

    rng = np.random.default_rng(seed)
    rgb = (rng.random((n, 88, 200, 3)) * 255).astype(np.uint8)
    targets = np.zeros((n, 28), np.float32)
    targets[:, 0] = rng.uniform(-0.5, 0.5, n)
    targets[:, 1] = 0.5
    targets[:, 10] = 18.0 if speeds_kmh is None else speeds_kmh  # km/h
    targets[:, 8] = x0 + np.arange(n) * 0.5
    targets[:, 20] = t0_ms + np.arange(n) * 100.0
    targets[:, 24] = 2.0 if commands is None else commands
    with h5py.File(str(path), "w") as f:
        f.create_dataset("rgb", data=rgb)
        f.create_dataset("targets", data=targets)
    return path


def write_tub_v2(tub: Path, records, max_len: int = 10, deleted=(), rng=None, h: int = 120, w: int = 160) -> Path:
    """A tub as Donkeycar's TubWriter leaves it (datastore_v2 layout): manifest.json of five JSON lines,
    catalog_N.catalog of JSON lines with sorted keys (max_len records each), catalog_N.catalog_manifest with
    the line lengths, images/<index>_cam_image_array_.jpg. ``records``: (angle, throttle, mode) per record."""
    rng = rng or np.random.default_rng(0)
    (tub / "images").mkdir(parents=True)
    inputs = ["cam/image_array", "user/angle", "user/throttle", "user/mode"]
    types = ["image_array", "float", "float", "str"]
    paths, lines = [], {}
    for i, (angle, throttle, mode) in enumerate(records):
        name = "%d_cam_image_array_.jpg" % i
        cv2.imwrite(str(tub / "images" / name), synth_image(angle, rng, h, w))
        rec = {"cam/image_array": name, "user/angle": angle, "user/throttle": throttle, "user/mode": mode,
               "_timestamp_ms": 1700000000000 + 50 * i, "_index": i, "_session_id": "25-01-01_0"}
        cat = "catalog_%d.catalog" % (i // max_len)
        if cat not in lines:
            paths.append(cat)
            lines[cat] = []
        lines[cat].append(json.dumps(rec, allow_nan=False, sort_keys=True) + "\n")
    for k, cat in enumerate(paths):
        (tub / cat).write_text("".join(lines[cat]))
        man = {"created_at": 1700000000.0, "line_lengths": [len(x) for x in lines[cat]],
               "path": "catalog_%d.catalog_manifest" % k, "start_index": k * max_len}
        (tub / ("catalog_%d.catalog_manifest" % k)).write_text(json.dumps(man, allow_nan=False, sort_keys=True) + "\n")
    catalogs = {"paths": paths, "current_index": len(records), "max_len": max_len, "deleted_indexes": list(deleted)}
    (tub / "manifest.json").write_text("\n".join([json.dumps(inputs), json.dumps(types), json.dumps({}),
                                                  json.dumps({"created_at": 1700000000.0}),
                                                  json.dumps(catalogs)]) + "\n")
    return tub
