"""Rehearsal: frames of the original training data mixed into every fine-tuning batch, so the model does not
forget what the new frames do not show (the README's 700-frame experiment: 7 intersections of new data
overwrote the turn branches).

  finetune --init model.onnx --data new/ --out ft/                       the set beside the model, if any
  finetune --init model.onnx --data new/ --rehearse OLD --out ft/        OLD = a rehearsal set, or the runs /
                                                                         CARLA files the model was trained on
  finetune --init model.onnx --data new/ --rehearse bundled ...          the bundled model's set
  finetune --init model.onnx --data new/ --rehearse none ...             plain fine-tuning
  finetune rehearsal-set --model M.onnx --data OLD... --out M/rehearsal  make a compact set (shipped beside M)

Where the set comes from (``--rehearse``, default ``auto``): ``auto`` uses ``<model stem>/rehearsal/``
beside the ``--init`` file when it exists (``models/zoo/cil_sim.onnx`` -> ``models/zoo/cil_sim/rehearsal/``)
and rehearses nothing otherwise; ``bundled`` is the set shipped with ``models/zoo/cil_sim.onnx`` (for a copy
of that model somewhere else); a path is a rehearsal set or original data. Original data is reduced the way
the packer reduces it: whole runs split into train / held-out (``--val-fraction``, ``--seed``), then a
command-balanced sample of each.

A rehearsal set is a folder with ``rehearsal.json`` (what it was made from and for) and ``train/`` and
``val/`` of recorded runs (one per source episode) whose frames are already cropped and resized to the
network input (200x88 JPEG, ``crop_top = crop_bottom = 0``), so ``finetune`` reads it like any recorded run.
``val/`` holds episodes the model never trained on: the report's "original data" columns.

Mixing: each batch is ``round(ratio * batch)`` rehearsal frames and the rest new frames; an epoch is one
pass over the new data (so it has ``1 / (1 - ratio)`` times the steps). The rehearsal share of every batch
is balanced by command: the commands take turns, each drawn from its own shuffled pool. The epoch that is
kept is the one with the lowest mean of the new and the original validation loss.
"""
import argparse
import csv
import json
import logging
import re
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from finetune.data import FrameSet, GroupRef, load_groups, scan_groups, split_refs, summarize
from inference.errors import UserError
from inference.metadata import ModelMetadata
from inference.types import CommandCode

log = logging.getLogger(__name__)

MANIFEST = "rehearsal.json"
MODES = ("auto", "bundled", "none")
DEFAULT_RATIO = 0.5  # half of every batch: the thesis-scale new set (700 frames) is then seen as often as before
# Frames kept when OLD is original data (not a rehearsal set): a few thousand, as the shipped set.
DEFAULT_TRAIN_FRAMES = 4000
DEFAULT_VAL_FRAMES = 1200
# A branch is flagged as worse when its validation loss rose by more than this share (seed noise of the
# 700-frame experiment's per-command losses is a few percent).
WORSE_FRACTION = 0.05
COMMAND_ORDER = tuple(int(c) for c in CommandCode)


@dataclass(frozen=True)
class Rehearsal:
    train: FrameSet
    val: Optional[FrameSet]  # held-out original data; None when the source has none
    source: str  # what was loaded, for the report
    manifest: Dict[str, Any]  # rehearsal.json (or what was derived from raw data)


def bundled_dir() -> Path:
    import models

    return Path(models.__file__).resolve().parent / "zoo" / "cil_sim" / "rehearsal"


def beside(model: str) -> Path:
    """``dir/name.onnx`` -> ``dir/name/rehearsal`` (where the zoo keeps a model's files)."""
    p = Path(model).expanduser()
    return p.parent / p.stem / "rehearsal"


def is_set(path: Path) -> bool:
    return (path / MANIFEST).is_file()


def resolve(spec: str, init: str) -> Optional[Path]:
    """The folder to rehearse from, or None. ``spec``: auto | bundled | none | a path."""
    spec = (spec or "auto").strip()
    if spec == "none":
        return None
    if spec == "auto":
        if not init:
            return None
        here = beside(init)
        return here if is_set(here) else None
    if spec == "bundled":
        p = bundled_dir()
        if not is_set(p):
            raise UserError("--rehearse bundled: %s has no %s (an install without the model's files): give "
                            "--rehearse OLD_DATA or --rehearse none" % (p, MANIFEST))
        return p
    p = Path(spec).expanduser()
    if not p.exists():
        raise UserError("--rehearse %s: no such folder: give a rehearsal set, the original training data, "
                        "bundled, auto or none" % p)
    return p


# -- balanced sampling of original data -----------------------------------------------------------------------

def _ref_commands(ref: GroupRef) -> List[Tuple[int, str]]:
    """(command code, labels.csv line) of each labelled row of one run, or (code, "") per frame of a CARLA
    episode: labels only, no image decoded. Unlabelled and unparsable rows are left out."""
    out: List[Tuple[int, str]] = []
    if ref.kind == "carla":
        import h5py

        from finetune.data import CARLA_COMMAND

        for name in ref.files:
            try:
                with h5py.File(name, "r") as f:
                    out.extend((int(round(c)), "") for c in np.asarray(f["targets"][:, CARLA_COMMAND]))
            except (OSError, KeyError):
                continue
        return out
    try:
        with open(Path(ref.files[0]) / "labels.csv", newline="", encoding="utf-8", errors="replace") as f:
            text = f.read()
    except OSError:
        return out
    lines = text.splitlines()
    if not lines:
        return out
    header = next(csv.reader([lines[0]]))
    if "command" not in header:
        return out
    col = header.index("command")
    body = lines[1:] if text.endswith("\n") else lines[1:-1]  # a row cut short by a crash is left out
    for line in body:
        cells = next(csv.reader([line]), [])
        try:
            out.append((int(float(cells[col])), line))
        except (IndexError, ValueError):
            continue
    return out


def quotas(counts: Dict[int, int], total: int) -> Dict[int, int]:
    """Frames to keep per command: ``total`` shared equally, a command with fewer frames keeps them all and
    its unused share goes to the others (water filling)."""
    left = {c: int(n) for c, n in counts.items() if n > 0}
    out = {c: 0 for c in counts}
    budget = int(total)
    while left and budget > 0:
        share = budget // len(left)
        if share == 0:
            break
        small = {c: n for c, n in left.items() if n <= share}
        if not small:
            for c in left:
                out[c] += share
            budget -= share * len(left)
            break
        for c, n in small.items():
            out[c] += n
            budget -= n
            del left[c]
    return out


def sample_balanced(refs: Sequence[GroupRef], meta: ModelMetadata, frames: int, seed: int,
                    on_bad: str = "skip", max_memory_mb: float = 4000.0) -> FrameSet:
    """About ``frames`` frames of ``refs``, balanced by command (``quotas``). Rows are chosen from the labels
    before any image is decoded (a recorded run is read through a view that lists only the chosen rows), so
    the cost and the memory are those of the sample. For sequence models each kept frame brings its T-1
    predecessors."""
    import tempfile

    counts: Counter = Counter()
    per_ref = []
    for ref in refs:
        cmds = _ref_commands(ref)
        per_ref.append(cmds)
        counts.update(c for c, _ in cmds)
    want = quotas({c: counts.get(c, 0) for c in COMMAND_ORDER}, frames)
    prob = {c: (want[c] / counts[c] if counts.get(c) else 0.0) for c in COMMAND_ORDER}
    rng = np.random.default_rng(seed)
    T = int(meta.sequence_length)
    common = dict(on_bad=on_bad, max_memory_mb=max_memory_mb, allow_empty=True)
    parts: List[FrameSet] = []
    with tempfile.TemporaryDirectory(prefix="rehearse_") as tmp:
        for k, (ref, cmds) in enumerate(zip(refs, per_ref)):
            keep = rng.random(len(cmds)) < np.array([prob.get(c, 0.0) for c, _ in cmds])
            if T > 1:
                for lag in range(1, T):
                    keep[:-lag] |= keep[lag:]
            if ref.kind == "carla":  # whole files are read anyway; the sample is taken after decoding
                fs = load_groups([ref], meta, **common)
                p = np.array([prob.get(int(c), 0.0) for c in fs.command])
                sel = np.flatnonzero(rng.random(len(fs)) < p)
                if len(sel):
                    parts.append(fs.subset(sel))
                continue
            lines = [line for (_, line), kept in zip(cmds, keep) if kept]
            if not lines:
                continue
            view = _run_view(Path(ref.files[0]), lines, Path(tmp) / ("%05d" % k))
            fs = load_groups([GroupRef("run", str(view), (str(view),), len(lines), ref.source)], meta, **common)
            if len(fs):
                parts.append(replace_groups(fs, (ref.name,)))
    if not parts:
        raise UserError("no usable frames to rehearse in %s: check the path"
                        % ", ".join(dict.fromkeys(r.source for r in refs)))
    return concat(parts)


def _run_view(run: Path, lines: Sequence[str], view: Path) -> Path:
    """A recorded run listing only ``lines`` of ``run``'s labels.csv; frames and meta.json are links."""
    view.mkdir(parents=True)
    (view / "meta.json").symlink_to((run / "meta.json").resolve())
    (view / "frames").symlink_to((run / "frames").resolve())
    with open(run / "labels.csv", encoding="utf-8", errors="replace") as f:
        header = f.readline()
    (view / "labels.csv").write_text(header + "".join(line + "\n" for line in lines), encoding="utf-8")
    return view


def replace_groups(fs: FrameSet, groups: Tuple[str, ...]) -> FrameSet:
    from dataclasses import replace

    return replace(fs, groups=groups)


def concat(parts: Sequence[FrameSet]) -> FrameSet:
    """FrameSets one after the other (groups kept apart)."""
    parts = [p for p in parts if len(p)] or list(parts[:1])
    offsets = np.cumsum([0] + [len(p.groups) for p in parts[:-1]])
    groups = tuple(g for p in parts for g in p.groups)
    hashes = tuple(h for p in parts for h in p.group_hashes)
    command = np.concatenate([p.command for p in parts])
    perturbed = np.concatenate([p.perturbed for p in parts])
    issues: Counter = Counter()
    skipped: Counter = Counter()
    for p in parts:
        issues.update(p.summary.issues)
        skipped.update(p.summary.skipped)
    sources = tuple(dict.fromkeys(s for p in parts for s in p.summary.sources))
    examples = tuple(e for p in parts for e in p.summary.examples)[:20]
    return FrameSet(np.concatenate([p.images for p in parts]), np.concatenate([p.controls for p in parts]),
                    np.concatenate([p.speed_mps for p in parts]), command, perturbed,
                    np.concatenate([p.group + o for p, o in zip(parts, offsets)]).astype(np.int32), groups, hashes,
                    summarize(command, perturbed, groups, dict(issues), dict(skipped), sources, examples),
                    np.concatenate([p.times() for p in parts]),
                    _flags([p.intervention for p in parts], [p.interventions() for p in parts]),
                    _flags([p.policy_drove for p in parts], [p.policy_driven() for p in parts]))


def _flags(given: Sequence[Optional[np.ndarray]], full: Sequence[np.ndarray]) -> Optional[np.ndarray]:
    """The parts' per-frame flags one after the other; None when no part has any."""
    return None if all(g is None for g in given) else np.concatenate(full)


def split_raw(path: Path, val_fraction: float, seed: int) -> Tuple[List[GroupRef], List[GroupRef]]:
    """Whole runs / episodes of original data -> (train, held out), the split ``finetune`` itself makes."""
    refs = scan_groups([path])
    if not refs:
        raise UserError("--rehearse %s: no runs or CARLA files there: give a rehearsal set or the original "
                        "training data" % path)
    if len(refs) < 2:
        return refs, []
    return split_refs(refs, val_fraction, seed)


# -- loading for training ------------------------------------------------------------------------------------

def load(path: Path, meta: ModelMetadata, seed: int = 0, val_fraction: float = 0.2, on_bad: str = "skip",
         max_memory_mb: float = 4000.0, train_frames: int = DEFAULT_TRAIN_FRAMES,
         val_frames: int = DEFAULT_VAL_FRAMES) -> Rehearsal:
    """A rehearsal set as it is, or original data reduced to a balanced sample with a held-out part."""
    common = dict(on_bad=on_bad, max_memory_mb=max_memory_mb)
    if is_set(path):
        try:
            manifest = json.loads((path / MANIFEST).read_text(encoding="utf-8"))
        except ValueError as exc:
            raise UserError("%s: not valid JSON (%s): remake the set with finetune rehearsal-set"
                            % (path / MANIFEST, exc)) from None
        size = manifest.get("input_size") or [None, None]
        if list(size) != [int(meta.input_height), int(meta.input_width)]:
            raise UserError("--rehearse %s: its frames are %sx%s (HxW), the model takes %dx%d: make a set for this "
                            "model with finetune rehearsal-set" % (path, size[0], size[1], meta.input_height,
                                                                   meta.input_width))
        train = load_groups(scan_groups([path / "train"]), meta, **common)
        val_dir = path / "val"
        val = load_groups(scan_groups([val_dir]), meta, **common) if val_dir.is_dir() else None
        return Rehearsal(train, val, "rehearsal set %s" % path, manifest)
    train_refs, val_refs = split_raw(path, val_fraction, seed)
    train = sample_balanced(train_refs, meta, train_frames, seed, **common)
    val = sample_balanced(val_refs, meta, val_frames, seed + 1, **common) if val_refs else None
    manifest = {"source": [str(path)], "vehicle": majority_vehicle(train_refs)}
    return Rehearsal(train, val, "sample of %s (%d frames; %d held-out runs)" % (path, len(train), len(val_refs)),
                     manifest)


def majority_vehicle(refs: Sequence[GroupRef]) -> str:
    """The vehicle config most runs were recorded with ('' when none says)."""
    names: Counter = Counter()
    for ref in refs:
        if ref.kind != "run":
            continue
        try:
            names[str(json.loads((Path(ref.files[0]) / "meta.json").read_text()).get("vehicle") or "")] += 1
        except (OSError, ValueError):
            continue
    names.pop("", None)
    return names.most_common(1)[0][0] if names else ""


# -- batches ---------------------------------------------------------------------------------------------------

def rehearsal_count(batch_size: int, ratio: float) -> int:
    """Rehearsal frames in a batch of ``batch_size``; at least one new frame always stays."""
    if not 0.0 <= ratio < 1.0:
        raise UserError("--rehearse-ratio %g: give a share of each batch in [0, 1)" % ratio)
    return min(batch_size - 1, int(round(ratio * batch_size)))


class Mixer:
    """Adds the rehearsal share to each batch of new-data positions.

    Rehearsal positions start at ``offset`` (the new frames come first in the combined FrameSet). The
    commands take turns; each command's pool is reshuffled when used up, so every rehearsal frame is seen
    before any is repeated."""

    def __init__(self, command: np.ndarray, offset: int, per_batch: int, rng: np.random.Generator):
        self.offset = int(offset)
        self.per_batch = int(per_batch)
        self.rng = rng
        self.pools = {c: np.flatnonzero(command == c) for c in COMMAND_ORDER}
        self.pools = {c: p for c, p in self.pools.items() if len(p)}
        self.queue: Dict[int, List[int]] = {c: [] for c in self.pools}
        self.turn = 0

    def _draw(self, code: int) -> int:
        q = self.queue[code]
        if not q:
            q.extend(self.rng.permutation(self.pools[code]).tolist())
        return q.pop()

    def take(self, n: int, code: Optional[int] = None) -> List[int]:
        """``n`` positions: of ``code`` when given and present, else the commands in turn."""
        codes = list(self.pools)
        out = []
        for _ in range(n):
            if code is not None and code in self.pools:
                c = code
            else:
                c = codes[self.turn % len(codes)]
                self.turn += 1
            out.append(self.offset + self._draw(c))
        return out

    def extend(self, batches: List[List[int]], command: Optional[np.ndarray] = None) -> List[List[int]]:
        """Each batch + ``per_batch`` rehearsal positions. With ``command`` (single-command batches) the
        rehearsal frames share the batch's command."""
        out = []
        for b in batches:
            code = int(command[b[0]]) if command is not None and len(b) else None
            out.append(list(b) + self.take(self.per_batch, code))
        return out


# -- report ----------------------------------------------------------------------------------------------------

def worse_branches(before: Dict[str, Any], after: Dict[str, Any], where: str,
                   fraction: float = WORSE_FRACTION) -> List[str]:
    """One line per command whose validation loss rose by more than ``fraction``."""
    out = []
    for c in CommandCode:
        b, a = before["per_command"][c.name], after["per_command"][c.name]
        if "loss" not in b or "loss" not in a:
            continue
        if a["loss"] > b["loss"] * (1.0 + fraction):
            out.append("%s branch got worse on %s: validation loss %.4f -> %.4f (%+.0f%%), steer MAE %.4f -> %.4f"
                       % (c.name, where, b["loss"], a["loss"], 100.0 * (a["loss"] / b["loss"] - 1.0),
                          b["steer_mae"], a["steer_mae"]))
    return out


# -- the rehearsal-set packer ------------------------------------------------------------------------------------

def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", Path(name).name if Path(name).name else name)[:80] or "run"


def write_set(out: Path, train: FrameSet, val: Optional[FrameSet], meta: ModelMetadata, manifest: Dict[str, Any],
              jpeg_quality: int = 90) -> Dict[str, Any]:
    """Write a rehearsal set: one recorded run per source group, frames at the network input size."""
    from inference.recording import LabelRow, RunWriter

    if out.exists() and any(out.iterdir()):
        raise UserError("--out %s exists and is not empty: give a new folder" % out)
    h, w = int(meta.input_height), int(meta.input_width)
    camera = {"width": w, "height": h, "crop_top": 0, "crop_bottom": 0, "source": "rehearsal"}
    rgb = meta.channel_order == "RGB"
    counts = {}
    for split, fs in (("train", train), ("val", val)):
        if fs is None or len(fs) == 0:
            continue
        used = set()
        for g, name in enumerate(fs.groups):
            idx = np.flatnonzero(fs.group == g)
            base = _safe(name)
            folder = base
            k = 1
            while folder in used:
                folder, k = "%s_%d" % (base, k), k + 1
            used.add(folder)
            with RunWriter(out / split / folder, camera, manifest.get("vehicle") or "unknown",
                           {"rehearsal_of": name}, jpeg_quality=jpeg_quality) as wr:
                for j, i in enumerate(idx):
                    img = fs.images[i][:, :, ::-1] if rgb else fs.images[i]  # stored as camera BGR
                    steer, gas, brake = (float(v) for v in fs.controls[i])
                    wr.write(np.ascontiguousarray(img), LabelRow(
                        t_s=0.1 * j, steer=steer, throttle=gas, brake=brake, speed_mps=float(fs.speed_mps[i]),
                        command=int(fs.command[i]), source="expert", perturbed=bool(fs.perturbed[i])))
        counts[split] = {"frames": len(fs), "runs": len(fs.groups), "per_command": fs.summary.per_command}
    doc = dict(manifest)
    doc.update({"schema_version": 1, "input_size": [h, w], "jpeg_quality": int(jpeg_quality), "splits": counts,
                "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    (out / MANIFEST).write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    return doc


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="finetune rehearsal-set", description=(
        "Make a compact rehearsal set of a model's training data: a command-balanced sample of the training "
        "runs and of held-out runs, cropped and resized to the network input, as recorded runs."))
    p.add_argument("--model", required=True, help="the model the data trained (its input size and crop)")
    p.add_argument("--data", nargs="+", required=True, help="the model's training data (runs / CARLA files)")
    p.add_argument("--out", required=True, help="new folder, e.g. models/zoo/cil_sim/rehearsal")
    p.add_argument("--frames", type=int, default=2400, help="training-run frames to keep; default %(default)s")
    p.add_argument("--val-frames", type=int, default=600, help="held-out frames to keep; default %(default)s")
    p.add_argument("--val-fraction", type=float, default=0.2,
                   help="share held out as whole runs: the split the model's own training made with the same "
                        "--data order, --val-fraction and --seed; default %(default)s")
    p.add_argument("--seed", type=int, default=1, help="split and sampling seed; default %(default)s")
    p.add_argument("--jpeg-quality", type=int, default=75,
                   help="75 (default): 2.9 kB a 200x88 sim frame, mean error 2/255 against the source; 90: 4.5 kB")
    p.add_argument("-v", "--verbose", action="count", default=1)
    return p


def main(argv: List[str]) -> int:
    from finetune.options import require_train_extra
    from inference.cliutil import setup_logging

    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    require_train_extra("finetune rehearsal-set")
    from models.onnx_load import load_from_onnx

    out = Path(args.out).expanduser()
    if out.exists() and any(out.iterdir()):
        raise UserError("--out %s exists and is not empty: give a new folder" % out)
    model = Path(args.model).expanduser()
    if not model.is_file() or model.suffix.lower() != ".onnx":
        raise UserError("--model %s: give the model's .onnx file" % model)
    _, meta = load_from_onnx(model)
    refs = scan_groups(args.data)
    if len(refs) < 2:
        raise UserError("--data: %d runs/episodes; a rehearsal set needs training and held-out runs" % len(refs))
    train_refs, val_refs = split_refs(refs, args.val_fraction, args.seed)
    train = sample_balanced(train_refs, meta, args.frames, args.seed)
    val = sample_balanced(val_refs, meta, args.val_frames, args.seed + 1)
    manifest = {"model": model.name, "source": list(args.data), "vehicle": majority_vehicle(train_refs),
                "split": {"val_fraction": args.val_fraction, "seed": args.seed,
                          "held_out": [r.name for r in val_refs]},
                "note": "command-balanced sample of the training runs (train/) and of runs held out of "
                        "training (val/); frames cropped and resized to the network input"}
    doc = write_set(out, train, val, meta, manifest, args.jpeg_quality)
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    print("wrote %s: %d training frames %s, %d held-out frames, %.1f MB"
          % (out, doc["splits"]["train"]["frames"], doc["splits"]["train"]["per_command"],
             doc["splits"].get("val", {}).get("frames", 0), size / 1e6))
    return 0
