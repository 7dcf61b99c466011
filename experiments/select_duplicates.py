"""How alike recorded frames are, by the measure ``finetune select`` skips near-duplicates with: the mean
absolute difference of 9x8 grey thumbnails of the camera crop (finetune/selector.py). Prints a markdown
table for docs/finetuning.md: frames of one run at growing time lags, frames of the same place in another
run and the same weather (GPS within 0.5 m, course within 5 degrees), and random frames of other places;
beside it the bits of a 64-bit difference hash (8 rows of 9 grey cells, left < right) that differ, the
perceptual hash it was compared with.

  sitl collect --vehicle deploy/vehicles/sim_highcam.toml --town town1 --weathers clear_noon,wet_noon \\
      --episodes 12 --fps 10 --seed 31 --out rec
  python -m experiments.select_duplicates rec
"""
import argparse
import math
from pathlib import Path
from typing import List

import numpy as np

from finetune.selector import thumbnail
from inference.recording import RunReader, find_runs

LAGS_S = (0.1, 0.3, 0.5, 1.0, 3.0)


def main(argv: List[str] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+")
    p.add_argument("--pairs", type=int, default=4000, help="random pairs drawn; default %(default)s")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    runs = []
    for run in find_runs(args.runs):
        r = RunReader(run)
        cam = r.meta.get("camera") or {}
        crop = (int(cam.get("crop_top", 0) or 0), int(cam.get("crop_bottom", 0) or 0))
        rows = r.rows
        th = np.stack([thumbnail(r.frame_path(x.frame), crop) for x in rows]).astype(np.int16)  # (N, 72)
        runs.append((run, rows, th, float(cam.get("fps") or 10.0), r.meta.get("weather")))
    def mad(a, b):  # the thumbnail difference, and the 64-bit dHash distance of the same pair
        ga, gb = a.reshape(8, 9), b.reshape(8, 9)
        return float(np.abs(a - b).mean()), int(np.count_nonzero((ga[:, 1:] > ga[:, :-1]) != (gb[:, 1:] > gb[:, :-1])))

    lines = ["| frames compared | pairs | thumbnail difference: median | 5th percentile | 95th percentile | "
             "dHash bits: median | 5th percentile |", "|---|---|---|---|---|---|---|"]

    def row(name, pairs):
        ds, hs = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])
        lines.append("| %s | %d | %.1f | %.1f | %.1f | %d | %d |" % (
            name, len(ds), np.median(ds), np.percentile(ds, 5), np.percentile(ds, 95), np.median(hs),
            np.percentile(hs, 5)))

    for lag_s in LAGS_S:
        ds = []
        for _, _rows, th, fps, _ in runs:
            lag = max(1, int(round(lag_s * fps)))
            ds += [mad(th[i], th[i + lag]) for i in range(0, len(th) - lag, 3)]
        row("same run, %.1f s apart" % lag_s, ds)
    rng = np.random.default_rng(args.seed)
    flat = [(k, i) for k, (_, _, th, _, _) in enumerate(runs) for i in range(len(th))]
    fixes = np.array([[runs[k][1][i].lat_deg, runs[k][1][i].lon_deg, runs[k][1][i].course_deg] for k, i in flat])
    lat0 = np.nanmean(fixes[:, 0])
    east = fixes[:, 1] * math.radians(1.0) * 6371000.0 * math.cos(math.radians(lat0))
    north = fixes[:, 0] * math.radians(1.0) * 6371000.0
    same_place, other = [], []
    for _ in range(args.pairs):
        a, b = rng.choice(len(flat), 2, replace=False)
        (ka, ia), (kb, ib) = flat[a], flat[b]
        if ka != kb or abs(ia - ib) > 100:
            other.append(mad(runs[ka][2][ia], runs[kb][2][ib]))
    for a in rng.choice(len(flat), min(args.pairs // 10, len(flat)), replace=False):
        ka, ia = flat[a]
        d = np.hypot(east - east[a], north - north[a])
        dc = np.abs((fixes[:, 2] - fixes[a, 2] + 180.0) % 360.0 - 180.0)
        hit = [j for j in np.flatnonzero((d < 0.5) & (dc < 5.0)) if flat[j][0] != ka and
               runs[flat[j][0]][4] == runs[ka][4]]
        if hit:
            kb, ib = flat[hit[0]]
            same_place.append(mad(runs[ka][2][ia], runs[kb][2][ib]))
    if same_place:
        row("same place and weather, another run", same_place)
    row("other places (another run, or > 100 frames apart)", other)
    print("%d runs, %d frames: %s" % (len(runs), len(flat), ", ".join(sorted({str(Path(a)) for a in args.runs}))))
    print()
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
