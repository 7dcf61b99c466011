"""Make the Donkeycar tubs in this folder with Donkeycar's own classes (Donkeycar 5.3.0 from PyPI, in a
throwaway venv; never a project dependency):

    python3 -m venv /tmp/dkvenv && /tmp/dkvenv/bin/pip install --no-deps donkeycar==5.3.0 \
        && /tmp/dkvenv/bin/pip install "numpy<2" pillow pyfiglet prettytable
    /tmp/dkvenv/bin/python tests/data/donkeycar/make_tubs.py [--out tests/data/donkeycar]

- ``tub_v1/``: the archived ``donkeycar.parts.datastore.Tub`` (meta.json, record_N.json, N_cam-image_array_.jpg
  in the tub's root), records 1-12 at 20 Hz, record 5 excluded (``exclude_index`` + ``write_exclude``, what
  the v1 tub tools did to drop a record; exclude.json), records 11-12 driven by the pilot (``user/mode``
  "local"), record 7 braking (throttle -0.3).
- ``data/``: a car's data folder with ``AUTO_CREATE_NEW_TUB``: ``TubHandler(data).create_tub_path()`` names
  each session's tub (tub_N_YY-MM-DD); two v2 tubs (``donkeycar.parts.tub_v2.Tub``, 8 records each, one
  deleted with ``delete_records``) and one v1 tub (``TubHandler.new_tub_writer``), as a car upgraded from
  Donkeycar 3 to 5 has them.

The camera images are 160x120 (Donkeycar's default IMAGE_W/IMAGE_H), drawn here: a road whose centre line
moves with the steering, so that a reader that mixes records up is caught.
"""
import argparse
import math
import shutil
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
W, H = 160, 120
RATE_HZ = 20.0
INPUTS = ["cam/image_array", "user/angle", "user/throttle", "user/mode"]
TYPES = ["image_array", "float", "float", "str"]


def frame(angle: float, k: int) -> np.ndarray:
    """(H, W, 3) RGB: grey road, sky, a white centre line shifted by ``angle``, a frame counter as noise."""
    img = np.zeros((H, W, 3), np.uint8)
    img[: H // 3] = (120, 160, 220)
    img[H // 3:] = (90, 90, 90)
    for y in range(H // 3, H):
        x = int(W / 2 + angle * (y - H / 3) * 0.9)
        img[y, max(0, x - 2):min(W, x + 2)] = (255, 255, 255)
    rng = np.random.default_rng(k)
    img[H // 3:] = np.clip(img[H // 3:].astype(int) + rng.integers(-6, 7, img[H // 3:].shape), 0, 255)
    return img


def angle_at(k: int) -> float:
    return round(0.8 * math.sin(k / 3.0), 4)


def make_v1(path: Path, n: int, excluded=(), pilot=()) -> None:
    from donkeycar.parts.datastore import TubWriter

    tub = TubWriter(path=str(path), inputs=INPUTS, types=TYPES)
    for k in range(n):
        mode = "local" if k in pilot else "user"
        tub.run(frame(angle_at(k), k), angle_at(k), 0.35 if k != 6 else -0.3, mode)
        time.sleep(1.0 / RATE_HZ)
    for index in excluded:
        tub.exclude_index(index)
    tub.write_exclude()


def make_v2(path: Path, n: int, deleted=()) -> None:
    from donkeycar.parts.tub_v2 import Tub

    tub = Tub(str(path), inputs=INPUTS, types=TYPES, metadata=[])
    for k in range(n):
        tub.write_record({"cam/image_array": frame(angle_at(k), 100 + k), "user/angle": angle_at(k),
                          "user/throttle": 0.3, "user/mode": "user"})
        time.sleep(1.0 / RATE_HZ)
    if deleted:
        tub.delete_records(list(deleted))
    tub.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(HERE))
    out = Path(ap.parse_args().out)
    from donkeycar.parts.datastore import TubHandler

    v1 = out / "tub_v1"
    data = out / "data"
    for p in (v1, data):
        if p.exists():
            shutil.rmtree(str(p))
    make_v1(v1, 12, excluded=[5], pilot=[10, 11])  # put_record numbers records from 1: k = 10 is record 11
    data.mkdir(parents=True)
    handler = TubHandler(path=str(data))
    make_v2(Path(handler.create_tub_path()), 8, deleted=[3])
    make_v2(Path(handler.create_tub_path()), 8)
    tw = handler.new_tub_writer(inputs=INPUTS, types=TYPES)
    for k in range(6):
        tw.run(frame(angle_at(k), 200 + k), angle_at(k), 0.25, "user")
        time.sleep(1.0 / RATE_HZ)
    for p in sorted(out.rglob("*")):
        if p.is_dir():
            print(p.relative_to(out), len(list(p.iterdir())), "entries")
    return 0


if __name__ == "__main__":
    sys.exit(main())
