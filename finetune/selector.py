"""``finetune select RUNS... --frames 700 --out sel.json``: which recorded frames to label.

  finetune select runs/ --frames 700 --out sel.json
  finetune select runs/ dagger/ --frames 700 --out sel.json     a recording and an on-policy round together
  finetune label sel.json --web 8090                              then label only those frames
  finetune --data sel.json --init model.onnx --out ft/            and train on them

A user records far more than they can label. Two things make a labelling budget go far (docs/finetuning.md
has the measurements behind each number):

* **No near-duplicates.** At 10-30 fps neighbouring frames show nearly the same thing (the source thesis:
  "10 fps produces many duplicated frames which must be taken care of"). Once a frame is picked, the frames
  of the same run within ``--min-gap-s`` seconds or ``--min-gap-m`` metres of travel (from the recorded
  speed: a truck standing at a junction makes hundreds of identical frames) are passed over, and so is any
  frame of any run whose 9x8 grey thumbnail of what the model sees (the camera crop) differs from the
  picked one's by less than ``--max-image-diff`` grey levels on average.
* **Spread.** Frames are picked one at a time; each pick takes, among the frames not yet passed over, those
  of the least-picked takeover class (frames where someone took over from the model, and the seconds before:
  at most half of the selection when there are that many), of them those of the least-picked command
  (FOLLOW, LEFT, RIGHT, STRAIGHT, or not yet labelled), then turn (steer: sharp left, left, straight, right,
  sharp right), speed (stopped, then the slowest, middle and fastest third of the moving frames), condition
  (the run's town and weather, else the run itself) and place (a 10 m cell of the GPS track, else 10 m of the
  run's travel), and of those the first by a hash of the seed, run and frame. Each level is balanced as far
  as the frames allow: a rare command gives all its distinct frames and the others share the rest.

Candidates are the frames a fine-tune could train on once labelled: valid rows with an image, not rows the
model drove without a takeover (their labels are the model's own output; ``--include-policy`` keeps them).
Already labelled frames are candidates too. The selection (finetune/selection.py) lists frames by run and
frame number; the labels stay in the runs.
"""
import argparse
import hashlib
import logging
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np

from finetune.data import labelable_rows, model_drove_run
from finetune.options import TAKEOVER_WINDOW_S
from finetune.sampling import takeover_lead_in
from finetune.selection import check_out, write_selection
from inference.errors import UserError
from inference.imagefile import ImageRefused, read_image
from inference.recording import RunReader, find_runs
from inference.types import CommandCode

log = logging.getLogger(__name__)

DEFAULT_FRAMES = 700  # the mission's labelling budget (the source thesis fine-tuned on 700 real frames)
# 0.3 s: at 10 fps no two neighbouring frames, at 20-30 fps at most 3-4 a second. Measured on sitl collect
# runs at 10 fps (docs/finetuning.md, experiments/select_duplicates.py): the median thumbnail difference of
# frames 0.1 s apart is 3.1 grey levels, 0.3 s apart 7.0, 1 s apart 9.7; of frames of other places 24.9.
MIN_GAP_S = 0.3
MIN_GAP_M = 0.3  # the same stretch of road: standing or crawling, time alone does not separate frames
# 4 grey levels (of 255, mean over the 9x8 thumbnail): above the 3.1 of frames 0.1 s apart, below the 7.3 that
# 95% of frame pairs of other places exceed; frames of the same place in another run and the same weather
# (median 5.7) are mostly kept.
MAX_IMAGE_DIFF = 4.0
THUMB_W, THUMB_H = 9, 8
PLACE_CELL_M = 10.0  # about one junction
# steer bins: sharp left | left | straight | right | sharp right (the simulator's lane keeping: |steer| median
# 0.015; a junction turn 0.3-0.6)
TURN_EDGES = (-0.25, -0.05, 0.05, 0.25)
TURN_NAMES = ("sharp_left", "left", "straight", "right", "sharp_right")
STOPPED_MPS = 0.2
COMMAND_NAMES = {0: "unlabelled", **{int(c): c.name for c in CommandCode}}
FACTORS = ("takeover", "command", "turn", "speed", "condition", "place")  # the order picks are balanced in


@dataclass
class Candidates:
    """One entry per frame that could be picked (arrays of equal length)."""

    runs: List[Path]
    run: np.ndarray  # (N,) index into runs
    frame: np.ndarray  # (N,) labels.csv frame number
    t_s: np.ndarray  # (N,) seconds on the run's clock
    travel_m: np.ndarray  # (N,) metres travelled since the run's start (from speed_mps)
    thumb: np.ndarray  # (N, THUMB_H * THUMB_W) uint8 grey thumbnail of the cropped frame
    codes: Dict[str, np.ndarray]  # factor -> (N,) int code
    names: Dict[str, List[str]]  # factor -> name of each code
    timed: np.ndarray  # (len(runs),) bool: the run's frames have times (else the time gap is not used)
    moving: np.ndarray  # (len(runs),) bool: the run records speed (else the travel gap is not used)
    unusable: int = 0  # frames whose image is missing or does not decode


def thumbnail(path: Path, crop: Tuple[int, int]) -> Optional[np.ndarray]:
    """(THUMB_H * THUMB_W,) uint8: the frame's grey 9x8 thumbnail of its camera crop (what the model sees),
    or None when the image does not read."""
    try:
        grey = read_image(path, cv2.IMREAD_GRAYSCALE)
    except ImageRefused:
        return None
    top, bottom = crop
    if top + bottom < grey.shape[0]:
        grey = grey[top:grey.shape[0] - bottom]
    return cv2.resize(grey, (THUMB_W, THUMB_H), interpolation=cv2.INTER_AREA).reshape(-1)


def _condition(meta: Dict[str, Any], run: Path) -> str:
    parts = [str(meta[k]) for k in ("town", "weather", "conditions") if isinstance(meta.get(k), str) and meta[k]]
    return "/".join(parts) if parts else "run:" + run.name


def _run_rows(run: Path, include_policy: bool) -> Tuple[Optional[RunReader], list]:
    """The run's reader and its candidate rows; (None, []) for a run that cannot be read."""
    try:
        reader = RunReader(run)
    except UserError as exc:
        log.warning("skipped %s", exc)
        return None, []
    return reader, labelable_rows(reader, include_policy)


def scan(paths: Sequence[str], include_policy: bool = False, window_s: float = TAKEOVER_WINDOW_S) -> Candidates:
    """Every candidate frame of the recorded runs under ``paths``, with its features (images are read as
    grey thumbnails only)."""
    runs = find_runs([Path(p).expanduser() for p in paths])
    cols: Dict[str, list] = {k: [] for k in ("run", "frame", "t", "travel", "thumb", "steer", "speed", "cmd",
                                             "take", "cond", "lat", "lon")}
    timed, moving, unusable, kept_runs = [], [], 0, []
    for run in runs:
        reader, rows = _run_rows(run, include_policy)
        if reader is None or not rows:
            continue
        camera = reader.meta.get("camera") or {}
        crop = (int(camera.get("crop_top", 0) or 0), int(camera.get("crop_bottom", 0) or 0))
        t = np.array([r.t_s for r in rows], np.float64)
        speed = np.array([r.speed_mps for r in rows], np.float64)
        dt = np.clip(np.diff(t, prepend=t[0]), 0.0, 1.0)  # a gap over 1 s (a pause in recording) adds no travel
        travel = np.cumsum(speed * dt)
        iv = np.array([r.intervention for r in rows], bool)
        model_drove = model_drove_run(reader.meta)
        driven = np.array([not r.intervention and (r.source == "policy" or model_drove) for r in rows], bool)
        take = iv | takeover_lead_in(t, iv, np.zeros(len(rows), np.int64), window_s, driven)
        k = len(kept_runs)
        got_any = False
        for i, row in enumerate(rows):
            th = thumbnail(reader.frame_path(row.frame), crop)
            if th is None:
                unusable += 1
                continue
            got_any = True
            for key, v in (("run", k), ("frame", row.frame), ("t", t[i]), ("travel", travel[i]), ("thumb", th),
                           ("steer", row.steer), ("speed", row.speed_mps), ("cmd", row.command or 0),
                           ("take", bool(take[i])), ("cond", _condition(reader.meta, run)),
                           ("lat", row.lat_deg), ("lon", row.lon_deg)):
                cols[key].append(v)
        if got_any:
            kept_runs.append(run)
            timed.append(bool(np.ptp(t) > 0))
            moving.append(bool(np.any(speed > 0)))
    if not cols["run"]:
        raise UserError("no frame to select in %s (%d runs; %d frames without a readable image): give recorded "
                        "runs with frames" % (", ".join(map(str, paths)), len(runs), unusable))
    return _candidates(kept_runs, cols, np.array(timed), np.array(moving), unusable)


def _candidates(runs: List[Path], cols: Dict[str, list], timed: np.ndarray, moving: np.ndarray,
                unusable: int) -> Candidates:
    run = np.array(cols["run"], np.int64)
    travel = np.array(cols["travel"], np.float64)
    speed = np.array(cols["speed"], np.float64)
    codes: Dict[str, np.ndarray] = {}
    names: Dict[str, List[str]] = {}
    codes["takeover"], names["takeover"] = np.array(cols["take"], np.int64), ["ordinary", "takeover"]
    cmd = np.array(cols["cmd"], np.int64)
    cmd_values = sorted(COMMAND_NAMES)
    codes["command"] = np.searchsorted(cmd_values, cmd)
    names["command"] = [COMMAND_NAMES[c] for c in cmd_values]
    codes["turn"], names["turn"] = np.searchsorted(TURN_EDGES, np.array(cols["steer"], np.float64)), list(TURN_NAMES)
    codes["speed"], names["speed"] = _speed_bins(speed)
    codes["condition"], names["condition"] = _index(cols["cond"])
    codes["place"], names["place"] = _index(_places(cols, run, travel))
    return Candidates(runs, run, np.array(cols["frame"], np.int64), np.array(cols["t"], np.float64), travel,
                      np.stack(cols["thumb"]), codes, names, timed, moving, unusable)


def _index(values: Sequence[str]) -> Tuple[np.ndarray, List[str]]:
    uniq = sorted(set(values))
    pos = {v: i for i, v in enumerate(uniq)}
    return np.array([pos[v] for v in values], np.int64), uniq


def _speed_bins(speed: np.ndarray) -> Tuple[np.ndarray, List[str]]:
    """stopped, then terciles of the moving frames' speeds (their edges in the names)."""
    moving = speed[speed >= STOPPED_MPS]
    edges = np.quantile(moving, [1 / 3, 2 / 3]) if moving.size else np.array([np.inf, np.inf])
    code = np.where(speed < STOPPED_MPS, 0, 1 + np.searchsorted(edges, speed, side="right"))
    return code.astype(np.int64), ["stopped", "slow (< %.2f m/s)" % edges[0],
                                   "middle (%.2f-%.2f m/s)" % (edges[0], edges[1]), "fast (> %.2f m/s)" % edges[1]]


def _places(cols: Dict[str, list], run: np.ndarray, travel: np.ndarray) -> List[str]:
    """A 10 m cell of the GPS track (east, north of the first fix), or 10 m of the run's travel without GPS."""
    lat, lon = np.array(cols["lat"], np.float64), np.array(cols["lon"], np.float64)
    fix = np.isfinite(lat) & np.isfinite(lon)
    out = ["run%d:%d" % (r, int(d // PLACE_CELL_M)) for r, d in zip(run, travel)]
    if fix.any():
        lat0, lon0 = lat[fix][0], lon[fix][0]
        east = (lon - lon0) * math.radians(1.0) * 6371000.0 * math.cos(math.radians(lat0))
        north = (lat - lat0) * math.radians(1.0) * 6371000.0
        for i in np.flatnonzero(fix):
            out[i] = "%d,%d" % (int(east[i] // PLACE_CELL_M), int(north[i] // PLACE_CELL_M))
    return out


@dataclass
class Picked:
    index: np.ndarray  # candidate positions, in the order picked
    near_time: int  # candidates passed over: within the time or travel gap of a pick in the same run
    near_image: int  # ... a thumbnail too like a pick's


def choose(c: Candidates, frames: int, seed: int = 0, min_gap_s: float = MIN_GAP_S, min_gap_m: float = MIN_GAP_M,
           max_image_diff: float = MAX_IMAGE_DIFF) -> Picked:
    """Pick up to ``frames`` candidates, spread over FACTORS, no two near-duplicates (module docstring)."""
    n = len(c.run)
    tiebreak = np.array([int.from_bytes(hashlib.sha256(("%d/%s/%d" % (seed, c.runs[r].name, f)).encode()).digest()[:8],
                                        "big") >> 1 for r, f in zip(c.run, c.frame)], np.int64)
    counts = {f: np.zeros(len(c.names[f]), np.int64) for f in FACTORS}
    eligible = np.ones(n, bool)
    thumbs = c.thumb.astype(np.int16)
    picked: List[int] = []
    near_time = near_image = 0
    while len(picked) < frames and eligible.any():
        j = _next(np.flatnonzero(eligible), c.codes, counts, tiebreak)
        picked.append(j)
        for f in FACTORS:
            counts[f][c.codes[f][j]] += 1
        eligible[j] = False
        same = eligible & (c.run == c.run[j])
        gap = np.zeros(n, bool)
        if c.timed[c.run[j]]:
            gap |= np.abs(c.t_s - c.t_s[j]) < min_gap_s
        if c.moving[c.run[j]]:
            gap |= np.abs(c.travel_m - c.travel_m[j]) < min_gap_m
        near = same & gap
        near_time += int(near.sum())
        eligible &= ~near
        idx = np.flatnonzero(eligible)
        alike = idx[np.abs(thumbs[idx] - thumbs[j]).mean(axis=1) < max_image_diff]
        near_image += len(alike)
        eligible[alike] = False
    return Picked(np.array(picked, np.int64), near_time, near_image)


def _next(idx: np.ndarray, codes: Dict[str, np.ndarray], counts: Dict[str, np.ndarray],
          tiebreak: np.ndarray) -> int:
    """The eligible candidate of the least-picked value of each factor in turn, then the first by hash."""
    for f in FACTORS:
        have = counts[f][codes[f][idx]]
        idx = idx[have == have.min()]
        if len(idx) == 1:
            return int(idx[0])
    return int(idx[np.argmin(tiebreak[idx])])


def summary(c: Candidates, p: Picked) -> Dict[str, Any]:
    out: Dict[str, Any] = {"candidates": int(len(c.run)), "selected": int(len(p.index)), "runs": len(c.runs),
                           "runs_selected": int(len(np.unique(c.run[p.index]))), "unreadable_images": c.unusable,
                           "near_duplicates_skipped": {"time_or_travel_gap": p.near_time, "image": p.near_image}}
    for f in FACTORS:
        got = np.bincount(c.codes[f][p.index], minlength=len(c.names[f]))
        have = np.bincount(c.codes[f], minlength=len(c.names[f]))
        if f == "place":
            out["places"] = {"selected": int(np.count_nonzero(got)), "recorded": int(np.count_nonzero(have))}
        else:
            out[f] = {name: {"selected": int(g), "recorded": int(h)} for name, g, h in zip(c.names[f], got, have)
                      if h}
    return out


def summary_lines(s: Dict[str, Any]) -> List[str]:
    lines = ["%d of %d candidate frames from %d of %d runs; near-duplicates passed over: %d by the time/travel gap, "
             "%d by the image" % (s["selected"], s["candidates"], s["runs_selected"], s["runs"],
                                  s["near_duplicates_skipped"]["time_or_travel_gap"],
                                  s["near_duplicates_skipped"]["image"])]
    for f in FACTORS[:-1]:
        lines.append("%s: %s" % (f, ", ".join("%s %d/%d" % (k, v["selected"], v["recorded"]) for k, v in s[f].items())))
    lines.append("places (%g m cells): %d of %d" % (PLACE_CELL_M, s["places"]["selected"], s["places"]["recorded"]))
    return lines


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="finetune select", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="recorded runs, or folders of runs")
    p.add_argument("--frames", type=int, default=DEFAULT_FRAMES, help="how many to select; default %(default)s")
    p.add_argument("--out", required=True, help="the selection file to write (.json, new)")
    p.add_argument("--min-gap-s", type=float, default=MIN_GAP_S,
                   help="no two frames of a run closer in time; default %(default)s")
    p.add_argument("--min-gap-m", type=float, default=MIN_GAP_M,
                   help="no two frames of a run closer in travel (from its speed); default %(default)s")
    p.add_argument("--max-image-diff", type=float, default=MAX_IMAGE_DIFF,
                   help="frames whose 9x8 grey thumbnails differ by less (mean grey levels) are duplicates; "
                        "default %(default)s")
    p.add_argument("--takeover-window", type=float, default=TAKEOVER_WINDOW_S, metavar="SECONDS",
                   help="frames this long before a takeover count as takeover frames; default %(default)s")
    p.add_argument("--include-policy", action="store_true",
                   help="also consider rows the model drove without a takeover (their labels are its own output)")
    p.add_argument("--seed", type=int, default=0, help="tie-break among equally good frames; default %(default)s")
    p.add_argument("-v", "--verbose", action="count", default=0)
    return p


def main(argv: List[str]) -> int:
    from inference.cliutil import setup_logging

    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    if args.frames < 1:
        raise UserError("--frames %d: give how many frames to select, e.g. 700" % args.frames)
    if min(args.min_gap_s, args.min_gap_m, args.max_image_diff, args.takeover_window) < 0:
        raise UserError("--min-gap-s, --min-gap-m, --max-image-diff and --takeover-window take values >= 0")
    check_out(Path(args.out))  # before the scan: a bad --out fails at once
    t0 = time.perf_counter()
    c = scan(args.runs, args.include_policy, args.takeover_window)
    p = choose(c, args.frames, args.seed, args.min_gap_s, args.min_gap_m, args.max_image_diff)
    s = summary(c, p)
    by_run: Dict[int, List[int]] = {}
    for i in p.index:
        by_run.setdefault(int(c.run[i]), []).append(int(c.frame[i]))
    settings = {"min_gap_s": args.min_gap_s, "min_gap_m": args.min_gap_m, "max_image_diff": args.max_image_diff,
                "thumbnail": [THUMB_W, THUMB_H], "takeover_window_s": args.takeover_window,
                "include_policy": args.include_policy, "seed": args.seed, "place_cell_m": PLACE_CELL_M,
                "turn_edges": list(TURN_EDGES), "factors": list(FACTORS)}
    out = write_selection(Path(args.out), [(c.runs[r], by_run[r]) for r in sorted(by_run)], {
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "command_line": ["finetune", "select"] + list(argv),
        "frames_requested": args.frames, "settings": settings, "summary": s})
    for line in summary_lines(s):
        print(line)
    short = " (only %d distinct frames)" % len(p.index) if len(p.index) < args.frames else ""
    print("wrote %s: %d frames%s in %.1f s; label them with: finetune label %s --web 8090"
          % (out, len(p.index), short, time.perf_counter() - t0, out), file=sys.stdout)
    return 0
