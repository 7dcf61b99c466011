"""Training data: recorded-run folders and CARLA CoRL2017 HDF5 files -> one in-memory ``FrameSet``.

Every frame goes through ``inference.preprocess.preprocess`` (the truck's crop, INTER_AREA resize, channel
order and scaling) and is stored back as uint8 HxWx3 in the model's channel order: 700 frames are 37 MB
instead of 150 MB of float32, and ``to_model_input`` re-applies the metadata's scaling on the fly (the
round trip is exact because ``preprocess`` resizes in uint8; a check at load proves it on the first frame).

Bad data is reported with its file and row and either skipped (``on_bad="skip"``) or fatal
(``on_bad="fatal"``). Rows that are valid but not for training (unlabelled, reversing CARLA frames, rows
the policy drove) are skipped and counted, never reported as errors.
"""
import csv
import hashlib
import io
import logging
import math
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Iterable, Iterator, List, Optional, Sequence, Tuple

import numpy as np

from inference.errors import UserError
from inference.imagefile import ImageRefused, ImageTooLarge, decode_image, read_image_bytes
from inference.metadata import ModelMetadata
from inference.preprocess import preprocess
from inference.recording import LabelRow, RunReader, find_runs
from inference.types import CommandCode

log = logging.getLogger(__name__)

ISSUE_KINDS = ("missing_image", "corrupt_image", "bad_row", "unknown_command", "bad_file")
SKIP_KINDS = ("unlabelled", "reverse_speed", "policy_rows", "max_frames", "not_selected")
VALID_CODES = frozenset(int(c) for c in CommandCode)

# CARLA CoRL2017 imitation-learning dataset (carla-simulator/imitation-learning README), 0-based columns of
# ``targets``: steer 0, gas 1, brake 2, position x 8 / y 9 (m), speed 10 (km/h), game time 20 (ms),
# high-level command 24, noise (perturbation active) 25.
CARLA_STEER, CARLA_GAS, CARLA_BRAKE = 0, 1, 2
CARLA_POS_X, CARLA_POS_Y, CARLA_SPEED_KMH, CARLA_GAME_TIME_MS = 8, 9, 10, 20
CARLA_COMMAND, CARLA_NOISE = 24, 25
CARLA_IMAGE_KEYS = ("rgb", "images_center")
# Thesis 6.6.1: "frames with speeds less than -1 were filtered out" (reversing); (-1, 0) is kept as noise.
CARLA_MIN_SPEED_KMH = -1.0
# Consecutive files continue one episode unless the game clock runs backwards or the car jumps: at CARLA's
# 10 Hz recording, 20 m between two frames is 720 km/h, i.e. a new episode.
CARLA_EPISODE_JUMP_M = 20.0
KMH_TO_MPS = 1.0 / 3.6
H5_SUFFIXES = (".h5", ".hdf5")
STREAM_MODES = ("auto", "preload", "stream")
# Which frames --max-frames keeps: "order" the first N in reading order; "command" an equal share of each
# command (all the frames of a rarer one), evenly spaced within it (pick_by_command).
MAX_FRAMES_BY = ("order", "command")
MAX_EXAMPLES = 20  # bad-data lines kept for the report; the log has all of them


@dataclass(frozen=True)
class DataIssue:
    kind: str  # one of ISSUE_KINDS
    path: str
    row: int  # labels.csv line number (header = 1) or HDF5 frame index; 0 = the whole file
    detail: str

    def __str__(self) -> str:
        return "%s:%d: %s (%s)" % (self.path, self.row, self.kind.replace("_", " "), self.detail)


@dataclass(frozen=True)
class DataSummary:
    frames: int
    groups: int
    per_command: Dict[str, int]
    perturbed: int
    issues: Dict[str, int]
    skipped: Dict[str, int]
    sources: Tuple[str, ...]
    examples: Tuple[str, ...] = ()  # the first bad-data reports, "file:row: kind (detail)"

    def lines(self) -> List[str]:
        out = ["%d frames from %d runs/episodes (%s)" % (self.frames, self.groups, ", ".join(self.sources))]
        out.append("per command: " + ", ".join("%s %d" % kv for kv in self.per_command.items()))
        out.append("perturbed rows: %d" % self.perturbed)
        out.append("bad data: " + (", ".join("%s %d" % kv for kv in self.issues.items() if kv[1]) or "none"))
        out.append("skipped: " + (", ".join("%s %d" % kv for kv in self.skipped.items() if kv[1]) or "none"))
        return out


@dataclass(frozen=True, eq=False)
class FrameSet:
    """Preloaded frames and labels, in recording order within each group (run or episode)."""

    images: np.ndarray = field(repr=False)  # (N, H, W, 3) uint8, model channel order
    controls: np.ndarray = field(repr=False)  # (N, 3) float32 steer [-1,1], gas [0,1], brake [0,1]
    speed_mps: np.ndarray = field(repr=False)  # (N,) float32
    command: np.ndarray = field(repr=False)  # (N,) int64 CARLA codes 2..5
    perturbed: np.ndarray = field(repr=False)  # (N,) bool
    group: np.ndarray = field(repr=False)  # (N,) int32 index into ``groups``
    groups: Tuple[str, ...]  # run folder or "file.h5..file.h5" episode names
    group_hashes: Tuple[str, ...]  # per group: sha256 over its image bytes and label values, in order
    summary: DataSummary
    # (N,) float64 seconds on each group's own clock (recorded runs: labels.csv t_s; CARLA: game time), NaN
    # where unknown: sequence models take their history at the spacing in seconds from these.
    t_s: Optional[np.ndarray] = field(default=None, repr=False)
    # (N,) bool: a human (or the simulator's expert) took over from the model in this frame (labels.csv
    # ``intervention``); None = no frame is one.
    intervention: Optional[np.ndarray] = field(default=None, repr=False)
    # (N,) bool: the model was driving when this frame was taken, so its measured speed is the model's own
    # (``policy_drove``); None = no frame is one.
    policy_drove: Optional[np.ndarray] = field(default=None, repr=False)

    def times(self) -> np.ndarray:
        return self.t_s if self.t_s is not None else np.full(len(self), np.nan)

    def interventions(self) -> np.ndarray:
        return self.intervention if self.intervention is not None else np.zeros(len(self), bool)

    def policy_driven(self) -> np.ndarray:
        return self.policy_drove if self.policy_drove is not None else np.zeros(len(self), bool)

    def frame_interval_s(self) -> float:
        """The longest median frame interval of any group (s): the spacing every group's history can be
        taken at (a 10 fps and a 20 fps run together give 0.1 s). NaN where no group has two timed frames."""
        t, g = self.times(), self.group
        out = float("nan")
        for k in np.unique(g):
            d = np.diff(t[g == k])
            d = d[np.isfinite(d) & (d > 0)]
            if d.size:
                m = float(np.median(d))
                out = m if not out >= m else out
        return out

    @property
    def data_hash(self) -> str:
        return combine_hashes(self.group_hashes)

    def __len__(self) -> int:
        return int(self.images.shape[0])

    def subset(self, index: np.ndarray) -> "FrameSet":
        index = np.asarray(index, np.int64)
        used = np.unique(self.group[index])
        remap = np.full(len(self.groups), -1, np.int32)
        remap[used] = np.arange(len(used), dtype=np.int32)
        groups = tuple(self.groups[g] for g in used)
        hashes = tuple(self.group_hashes[g] for g in used)
        images = self.images.subset(index) if hasattr(self.images, "subset") else self.images[index]
        return FrameSet(images, self.controls[index], self.speed_mps[index], self.command[index],
                        self.perturbed[index], remap[self.group[index]], groups, hashes,
                        summarize(self.command[index], self.perturbed[index], groups, self.summary.issues,
                                  self.summary.skipped, self.summary.sources, self.summary.examples),
                        self.times()[index], _flags(self.intervention, index), _flags(self.policy_drove, index))


def _flags(values: Optional[np.ndarray], index: np.ndarray) -> Optional[np.ndarray]:
    return None if values is None else values[index]


def combine_hashes(group_hashes: Iterable[str]) -> str:
    """One hash for a set of groups, independent of their order, of where the data lives and of sharding."""
    return hashlib.sha256("\n".join(sorted(group_hashes)).encode()).hexdigest()


def summarize(command: np.ndarray, perturbed: np.ndarray, groups: Sequence[str], issues: Dict[str, int],
              skipped: Dict[str, int], sources: Sequence[str], examples: Sequence[str] = ()) -> DataSummary:
    counts = Counter(int(c) for c in command)
    return DataSummary(frames=int(len(command)), groups=len(groups),
                       per_command={c.name: counts.get(int(c), 0) for c in CommandCode},
                       perturbed=int(np.count_nonzero(perturbed)), issues=dict(issues), skipped=dict(skipped),
                       sources=tuple(sources), examples=tuple(examples))


class _Collector:
    """Accumulates frames, labels, issues and the data hash while sources are read."""

    def __init__(self, meta: ModelMetadata, on_bad: str, max_frames: Optional[int], max_memory_mb: float):
        if on_bad not in ("skip", "fatal"):
            raise UserError("on_bad %r: use skip or fatal" % on_bad)
        self.meta = meta
        self.on_bad = on_bad
        self.max_frames = max_frames
        self.max_bytes = int(max_memory_mb * 1e6)
        self.frame_bytes = 3 * int(meta.input_height) * int(meta.input_width)
        gain = np.array([float(meta.value_scale) / float(s) for s in meta.std], np.float32)
        offset = np.array([float(m) / float(s) for m, s in zip(meta.mean, meta.std)], np.float32)
        self.gain, self.offset = gain.reshape(3, 1, 1), offset.reshape(3, 1, 1)
        self.images: List[np.ndarray] = []
        # steer, gas, brake, speed, command, perturbed, group, t_s, intervention, policy_drove
        self.labels: List[Tuple[float, float, float, float, int, bool, int, float, bool, bool]] = []
        self.groups: List[str] = []
        self.issues: List[DataIssue] = []
        self.skipped: Counter = Counter()
        self.hashes: List = []  # per group
        self.checked_roundtrip = False
        # {run folder: labels.csv line numbers} when only some rows may be read (pick_by_command), else None
        self.keep: Optional[Dict[str, frozenset]] = None

    lazy = False  # a _StreamCollector records where each frame is instead of decoding it

    @property
    def full(self) -> bool:
        return self.max_frames is not None and len(self.labels) >= self.max_frames

    def issue(self, kind: str, path, row: int, detail: str) -> None:
        item = DataIssue(kind, str(path), int(row), detail)
        if self.on_bad == "fatal":
            raise UserError("%s: fix or drop it, or pass --on-bad skip" % item)
        log.warning("skipped %s", item)
        self.issues.append(item)

    def new_group(self, name: str) -> int:
        self.groups.append(name)
        self.hashes.append(hashlib.sha256())
        return len(self.groups) - 1

    def add(self, image_bgr: np.ndarray, crop_top: int, crop_bottom: int, raw: bytes,
            steer: float, gas: float, brake: float, speed_mps: float, command: int, perturbed: bool,
            group: int, t_s: float = float("nan"), flags: Tuple[bool, bool] = (False, False)) -> None:
        if (len(self.images) + 1) * self.frame_bytes > self.max_bytes:
            raise UserError("the data needs more than --max-memory-mb %.0f MB of preloaded frames: raise it, "
                            "pass --loader stream (frames read from disk) or --max-frames" % (self.max_bytes / 1e6))
        chw = preprocess(image_bgr, self.meta, crop_top, crop_bottom)  # float32 (3, H, W)
        u8 = np.clip(np.rint((chw + self.offset) / self.gain), 0, 255).astype(np.uint8)
        if not self.checked_roundtrip:
            back = u8.astype(np.float32) * self.gain - self.offset
            err = float(np.max(np.abs(back - chw)))
            if err > 1e-4 * max(1.0, float(np.max(np.abs(self.gain))) * 255.0):
                raise RuntimeError("preprocess output is not uint8-representable (max error %g): the uint8 "
                                   "frame store would change what the model sees" % err)
            self.checked_roundtrip = True
        self.images.append(np.ascontiguousarray(u8.transpose(1, 2, 0)))  # (H, W, 3)
        self.hashes[group].update(raw)
        self._label(steer, gas, brake, speed_mps, command, perturbed, group, t_s, flags)

    def _label(self, steer: float, gas: float, brake: float, speed_mps: float, command: int, perturbed: bool,
               group: int, t_s: float, flags: Tuple[bool, bool]) -> None:
        """flags: (intervention, policy_drove). They enter the group's hash only where set, so data without
        takeovers keeps the hash it had before they were read."""
        self.labels.append((steer, gas, brake, speed_mps, int(command), bool(perturbed), group, float(t_s),
                            bool(flags[0]), bool(flags[1])))
        self.hashes[group].update(np.array([steer, gas, brake, speed_mps, command, perturbed], np.float64).tobytes())
        if flags[0] or flags[1]:
            self.hashes[group].update(np.array(flags, np.uint8).tobytes())

    def count(self) -> int:
        return len(self.labels)

    def finish(self, sources: Sequence[str], allow_empty: bool = False) -> FrameSet:
        if not self.count() and not allow_empty:
            raise UserError("no usable frames in %s (%s): label the runs (finetune label) or check the paths"
                            % (", ".join(sources), "; ".join(self._counts_text()) or "no rows"))
        lab = self.labels
        controls = np.array([r[0:3] for r in lab], np.float32).reshape(-1, 3)
        speed = np.array([r[3] for r in lab], np.float32)
        command = np.array([r[4] for r in lab], np.int64)
        perturbed = np.array([r[5] for r in lab], bool)
        group = np.array([r[6] for r in lab], np.int32)
        t_s = np.array([r[7] for r in lab], np.float64)
        intervention = np.array([r[8] for r in lab], bool)
        policy_drove = np.array([r[9] for r in lab], bool)
        # Groups that contributed no frame (all rows skipped) are dropped.
        used = np.unique(group)
        remap = np.full(len(self.groups), -1, np.int32)
        remap[used] = np.arange(len(used), dtype=np.int32)
        groups = tuple(self.groups[g] for g in used)
        issues = {k: 0 for k in ISSUE_KINDS}
        issues.update(Counter(i.kind for i in self.issues))
        skipped = {k: int(self.skipped.get(k, 0)) for k in SKIP_KINDS}
        summary = summarize(command, perturbed, groups, issues, skipped, sources,
                            tuple(str(i) for i in self.issues[:MAX_EXAMPLES]))
        hashes = tuple(self.hashes[g].hexdigest() for g in used)
        return FrameSet(self.image_store(), controls, speed, command, perturbed, remap[group], groups, hashes,
                        summary, t_s, intervention if intervention.any() else None,
                        policy_drove if policy_drove.any() else None)

    def image_store(self):
        h, w = int(self.meta.input_height), int(self.meta.input_width)
        return np.stack(self.images) if self.images else np.zeros((0, h, w, 3), np.uint8)

    def _counts_text(self) -> List[str]:
        c = Counter(i.kind for i in self.issues)
        c.update(self.skipped)
        return ["%s %d" % kv for kv in sorted(c.items())]


class _StreamCollector(_Collector):
    """Labels in memory, frames left on disk: records (file, row) per frame for ``stream.LazyImages``.

    The group hash covers the labels and, per frame, a stamp (a run's JPEG size; a CARLA file's image
    shape and row) instead of the image bytes, which are not read before training: the hash of a streamed
    set differs from the preloaded one's and says so in the summary's sources ("streamed")."""

    lazy = True

    def __init__(self, meta: ModelMetadata, on_bad: str, max_frames: Optional[int], max_memory_mb: float):
        super().__init__(meta, on_bad, max_frames, max_memory_mb)
        self.files: Dict[Tuple[str, str], int] = {}
        self.file_info: List[Tuple[str, int, str, Tuple[int, int]]] = []
        self.refs: List[Tuple[int, int]] = []

    def add_ref(self, kind, file, key, crop, row, stamp, steer, gas, brake, speed_mps, command, perturbed,
                group, t_s: float = float("nan"), flags: Tuple[bool, bool] = (False, False)) -> None:
        f = self.files.get((file, key))
        if f is None:
            f = self.files[(file, key)] = len(self.file_info)
            self.file_info.append((file, int(kind), key, (int(crop[0]), int(crop[1]))))
        self.refs.append((f, int(row)))
        self.hashes[group].update(stamp)
        self._label(steer, gas, brake, speed_mps, command, perturbed, group, t_s, flags)

    def image_store(self):
        from finetune.stream import LazyImages

        ref = np.array(self.refs, np.int64).reshape(-1, 2)
        return LazyImages(self.meta, [i[0] for i in self.file_info], [i[1] for i in self.file_info],
                          [i[2] for i in self.file_info], [i[3] for i in self.file_info], ref[:, 0], ref[:, 1])


# -- recorded runs -------------------------------------------------------------------------------------------

def _row_problem(row: LabelRow) -> Optional[Tuple[str, str]]:
    """(kind, detail) when a parsed row cannot be trained on, else None. Unlabelled rows are not problems."""
    values = {"steer": row.steer, "throttle": row.throttle, "brake": row.brake, "speed_mps": row.speed_mps}
    for name, v in values.items():
        if not math.isfinite(v):
            return "bad_row", "%s is %r" % (name, v)
    if not -1.0 <= row.steer <= 1.0:
        return "bad_row", "steer %g outside [-1, 1]" % row.steer
    for name in ("throttle", "brake"):
        if not 0.0 <= values[name] <= 1.0:
            return "bad_row", "%s %g outside [0, 1]" % (name, values[name])
    if row.command is not None and int(row.command) not in VALID_CODES:
        return "unknown_command", "command %r, expected 2..5 (FOLLOW, LEFT, RIGHT, STRAIGHT)" % row.command
    return None


def _read_rows(reader: RunReader, col: "_Collector") -> List[Tuple[int, object]]:
    """(line number, LabelRow or the reason it does not parse) per data line of labels.csv."""
    path = reader.path / "labels.csv"
    text = path.read_text(encoding="utf-8", errors="replace")
    lines = text.splitlines()
    if not lines:
        return []
    if not text.endswith("\n") and len(lines) > 1:
        log.warning("%s: last row is incomplete (the recorder was killed): dropped", path)
        lines = lines[:-1]
    header = next(csv.reader([lines[0]]))
    if "frame" not in header:
        col.issue("bad_file", path, 1, "header lacks the frame column")
        return []
    out: List[Tuple[int, object]] = []
    for n, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        rec = next(csv.DictReader(io.StringIO(lines[0] + "\n" + line + "\n")))
        try:
            out.append((n, LabelRow.from_csv(rec, str(path))))
        except UserError as exc:
            inner = re.search(r"\(([^()]*)\): fix", str(exc))  # LabelRow.from_csv's cause, without the row dict
            out.append((n, inner.group(1) if inner else str(exc)))
    return out


def _load_run(ref: "GroupRef", col: _Collector, crop: Optional[Tuple[int, int]], include_policy: bool) -> None:
    path = Path(ref.files[0])
    try:
        reader = RunReader(path)
    except UserError as exc:  # meta.json unreadable or from a newer schema
        col.issue("bad_file", path / "meta.json", 0, str(exc).split(": ", 1)[-1])
        return
    camera = reader.meta.get("camera") or {}
    crop_top, crop_bottom = crop if crop is not None else (int(camera.get("crop_top", 0) or 0),
                                                           int(camera.get("crop_bottom", 0) or 0))
    model_drove = model_drove_run(reader.meta)
    group = col.new_group(str(path))
    csv_path = reader.path / "labels.csv"
    for line, row in _read_rows(reader, col):
        row = _trainable_row(ref, col, csv_path, line, row, include_policy)
        if row is None:
            continue
        # (intervention, policy_drove): the model drove the rows it labelled (source policy) and, in a run a
        # model drove (sitl collect --policy), every row where nobody took over.
        flags = (row.intervention, not row.intervention and (row.source == "policy" or model_drove))
        frame_path = reader.frame_path(row.frame)
        if col.lazy:
            try:
                size = frame_path.stat().st_size
            except OSError:
                size = 0
            if size == 0:
                col.issue("missing_image", csv_path, line, "%s not found or empty" % frame_path)
                continue
            col.add_ref(0, str(reader.path), "", (crop_top, crop_bottom), row.frame, np.int64(size).tobytes(),
                        row.steer, row.throttle, row.brake, row.speed_mps, int(row.command), row.perturbed, group,
                        t_s=float(row.t_s), flags=flags)
            continue
        image, raw = _run_image(col, csv_path, line, frame_path)
        if image is not None:
            col.add(image, crop_top, crop_bottom, raw, row.steer, row.throttle, row.brake, row.speed_mps,
                    int(row.command), row.perturbed, group, t_s=float(row.t_s), flags=flags)


def model_drove_run(meta: Dict) -> bool:
    """True for a run a model drove with the simulator's expert labelling it (``sitl collect --policy``
    writes meta.json ``driver.policy``): there the rows nobody took over show the model's own driving."""
    driver = meta.get("driver")
    return isinstance(driver, dict) and bool(driver.get("policy"))


def _trainable_row(ref: "GroupRef", col: _Collector, csv_path: Path, line: int, row,
                   include_policy: bool) -> Optional[LabelRow]:
    """The row when it is to be trained on; else None, counted as skipped or reported as bad data."""
    if ref.frames is not None and not isinstance(row, str) and row.frame not in ref.frames:
        col.skipped["not_selected"] += 1  # a selection (finetune select) reads only its frames
        return None
    if col.full or (col.keep is not None and line not in col.keep.get(str(Path(ref.files[0])), ())):
        col.skipped["max_frames"] += 1
        return None
    if isinstance(row, str):
        col.issue("bad_row", csv_path, line, row)
        return None
    problem = _row_problem(row)
    if problem:
        col.issue(problem[0], csv_path, line, problem[1])
        return None
    if row.command is None:
        col.skipped["unlabelled"] += 1
        return None
    # A row the policy drove without a human taking over labels the policy's own output: training on it
    # teaches the model nothing and reinforces its mistakes.
    if row.source == "policy" and not row.intervention and not include_policy:
        col.skipped["policy_rows"] += 1
        return None
    return row


def _run_image(col: _Collector, csv_path: Path, line: int, frame_path: Path):
    """(BGR image, its file's bytes), or (None, None) after reporting why the frame cannot be used."""
    try:
        raw = read_image_bytes(frame_path)
    except ImageTooLarge as exc:
        col.issue("corrupt_image", csv_path, line, str(exc))
        return None, None
    except ImageRefused as exc:
        col.issue("missing_image", csv_path, line, "%s not found or unreadable (%s)" % (frame_path, exc.detail))
        return None, None
    try:
        image = decode_image(raw, str(frame_path))  # the header's size is checked before decoding
    except ImageRefused as exc:
        col.issue("corrupt_image", csv_path, line, str(exc))
        return None, None
    if image.ndim != 3 or image.shape[2] != 3:
        col.issue("corrupt_image", csv_path, line, "%s does not decode as a colour image" % frame_path)
        return None, None
    return image, raw


# -- CARLA CoRL2017 HDF5 -------------------------------------------------------------------------------------

def _carla_files(path: Path) -> List[Path]:
    if path.is_file():
        return [path]
    return sorted(p for p in path.rglob("*") if p.suffix.lower() in H5_SUFFIXES and p.is_file())


def h5_problem(path: Path, exc: OSError) -> str:
    """What is wrong with an HDF5 file h5py cannot open, in words (truncated copy, not HDF5 at all, ...)."""
    text = str(exc)
    m = re.search(r"truncated file: eof = (\d+).*stored_eof = (\d+)", text)
    if m:
        return "truncated HDF5 file (%s of %s bytes on disk): copy it again" % (m.group(1), m.group(2))
    if "file signature not found" in text:
        return "not an HDF5 file (no HDF5 signature): give CARLA CoRL2017 .h5 files"
    return "not a readable HDF5 file: %s" % text


def _read_h5(path: Path, col: Optional["_Collector"], images: bool):
    """(rgb, targets) of one file (the image dataset's name instead of rgb when ``images`` is False), or None
    after reporting it as a bad file."""
    import h5py

    try:
        with h5py.File(str(path), "r") as f:
            key = next((k for k in CARLA_IMAGE_KEYS if k in f), None)
            if key is None or "targets" not in f:
                if col:
                    col.issue("bad_file", path, 0, "needs datasets 'rgb' and 'targets', has %s" % sorted(f.keys()))
                return None
            targets = np.asarray(f["targets"][()], np.float64)
            rgb = f[key][()] if images else key  # without images: the image dataset's name
            n_rgb, rgb_shape, rgb_dtype = f[key].shape[0], f[key].shape, f[key].dtype
    except OSError as exc:
        if col:
            col.issue("bad_file", path, 0, h5_problem(path, exc))
        return None
    if len(rgb_shape) != 4 or rgb_shape[3] != 3 or rgb_dtype != np.uint8 or targets.ndim != 2 or \
            targets.shape[1] <= CARLA_NOISE or targets.shape[0] != n_rgb:
        if col:
            col.issue("bad_file", path, 0, "rgb %s %s / targets %s: expected Nx88x200x3 uint8 and Nx28"
                      % (rgb_shape, rgb_dtype, targets.shape))
        return None
    return rgb, targets


def _episode_name(chain: Sequence[str]) -> str:
    return chain[0] if len(chain) == 1 else "%s..%s" % (chain[0], chain[-1])


class _ScanIssues:
    """Files found unusable while scanning: fatal at once, or a warning each and skipped."""

    def __init__(self, on_bad: str):
        self.on_bad = on_bad
        self.items: List[DataIssue] = []

    def issue(self, kind: str, path, row: int, detail: str) -> None:
        item = DataIssue(kind, str(path), int(row), detail)
        if self.on_bad == "fatal":
            raise UserError("%s: fix or drop it, or pass --on-bad skip" % item)
        log.warning("skipped %s", item)
        self.items.append(item)


def _scan_carla(files: Sequence[Path], source: str, issues: _ScanIssues) -> List["GroupRef"]:
    """Episodes of consecutive files: a new one where the game clock runs backwards or the car jumps.
    Reads only ``targets``; a file that cannot be read (truncated, not HDF5, wrong datasets) is reported
    through ``issues`` and ends the episode before it."""
    out: List[GroupRef] = []
    chain: List[str] = []
    rows = 0
    last = None
    for path in files:
        got = _read_h5(path, issues, images=False)
        if got is None:
            if chain:
                out.append(GroupRef("carla", _episode_name(chain), tuple(chain), rows, source))
            chain, rows, last = [], 0, None
            continue
        targets = got[1]
        t0, xy0 = targets[0, CARLA_GAME_TIME_MS], targets[0, [CARLA_POS_X, CARLA_POS_Y]]
        if chain and (last is None or t0 < last[0] or float(np.hypot(*(xy0 - last[1]))) > CARLA_EPISODE_JUMP_M):
            out.append(GroupRef("carla", _episode_name(chain), tuple(chain), rows, source))
            chain, rows = [], 0
        chain.append(str(path))
        rows += int(targets.shape[0])
        last = (targets[-1, CARLA_GAME_TIME_MS], targets[-1, [CARLA_POS_X, CARLA_POS_Y]])
    if chain:
        out.append(GroupRef("carla", _episode_name(chain), tuple(chain), rows, source))
    return out


def _load_carla(ref: "GroupRef", col: _Collector) -> None:
    group = col.new_group(ref.name)
    for name in ref.files:
        path = Path(name)
        if col.full:
            col.skipped["max_frames"] += _count_h5_rows(path)
            continue
        got = _read_h5(path, col, images=not col.lazy)
        if got is None:
            continue
        rgb, targets = got
        n_rows = targets.shape[0]
        for i in range(n_rows):
            if col.full:
                col.skipped["max_frames"] += n_rows - i
                break
            t = targets[i]
            if not np.all(np.isfinite(t[[CARLA_STEER, CARLA_GAS, CARLA_BRAKE, CARLA_SPEED_KMH, CARLA_COMMAND]])):
                col.issue("bad_row", path, i, "non-finite steer/gas/brake/speed/command")
                continue
            code = int(round(t[CARLA_COMMAND]))
            if code not in VALID_CODES or abs(t[CARLA_COMMAND] - code) > 1e-6:
                col.issue("unknown_command", path, i, "command %r, expected 2..5" % t[CARLA_COMMAND])
                continue
            if t[CARLA_SPEED_KMH] < CARLA_MIN_SPEED_KMH:
                col.skipped["reverse_speed"] += 1
                continue
            steer = float(np.clip(t[CARLA_STEER], -1.0, 1.0))
            gas, brake = float(np.clip(t[CARLA_GAS], 0.0, 1.0)), float(np.clip(t[CARLA_BRAKE], 0.0, 1.0))
            if col.lazy:
                col.add_ref(1, str(path), rgb, (0, 0), i, np.array([n_rows, i], np.int64).tobytes(), steer, gas,
                            brake, float(t[CARLA_SPEED_KMH]) * KMH_TO_MPS, code, bool(t[CARLA_NOISE] > 0.5), group,
                            t_s=float(t[CARLA_GAME_TIME_MS]) / 1000.0)
                continue
            image = np.ascontiguousarray(rgb[i, :, :, ::-1])  # the file is RGB; preprocess takes camera BGR
            col.add(image, 0, 0, rgb[i].tobytes(), steer, gas, brake, float(t[CARLA_SPEED_KMH]) * KMH_TO_MPS,
                    code, bool(t[CARLA_NOISE] > 0.5), group, t_s=float(t[CARLA_GAME_TIME_MS]) / 1000.0)


def _count_h5_rows(path: Path) -> int:
    import h5py

    try:
        with h5py.File(str(path), "r") as f:
            return int(f["targets"].shape[0])
    except (OSError, KeyError):
        return 0


# -- entry point ---------------------------------------------------------------------------------------------

def _is_carla(path: Path) -> bool:
    if path.is_file():
        return path.suffix.lower() in H5_SUFFIXES
    return path.is_dir() and not any(path.rglob("labels.csv")) and any(_carla_files(path))


@dataclass(frozen=True)
class GroupRef:
    """One run or CARLA episode found on disk, before its frames are read."""

    kind: str  # "run" or "carla"
    name: str
    files: Tuple[str, ...]  # the run folder, or the episode's .h5 files in order
    rows: int  # rows on file: an upper bound of the frames it yields (for splitting and sharding)
    source: str  # the --data item it was found under
    frames: Optional[frozenset] = None  # a selection's frame numbers (finetune select); None = every row


def _count_run_rows(run: Path) -> int:
    try:
        with open(run / "labels.csv", "rb") as f:
            return max(0, sum(1 for line in f if line.strip()) - 1)
    except OSError:
        return 0


def scan_groups(paths: Iterable, on_bad: str = "skip") -> List[GroupRef]:
    """Every run / CARLA episode under ``paths``, in order, without decoding a frame.

    An unreadable CARLA file (truncated, not HDF5, without ``rgb``/``targets``) is a one-line error with
    ``on_bad="fatal"``, else a warning naming it and what is wrong, and it is left out; when nothing usable
    is left, the error names the files and why, rather than counting runs later."""
    out: List[GroupRef] = []
    issues = _ScanIssues(on_bad)
    for item in paths:
        p = Path(item).expanduser()
        if not p.exists():
            raise UserError("%s: no such file or folder: give recorded runs or CARLA .h5 files" % p)
        if is_selection_file(p):
            out.extend(_scan_selection(p))
        elif _is_carla(p):
            out.extend(_scan_carla(_carla_files(p), str(p), issues))
        else:
            out.extend(GroupRef("run", str(r), (str(r),), _count_run_rows(r), str(p)) for r in find_runs([p]))
    if not out and issues.items:
        first = issues.items[0]
        more = " (and %d more unusable files)" % (len(issues.items) - 1) if len(issues.items) > 1 else ""
        raise UserError("%s: %s%s" % (first.path, first.detail, more))
    return out


def is_selection_file(path: Path) -> bool:
    """A ``finetune select`` output: a .json file (a run is a folder, CARLA data .h5)."""
    return path.is_file() and path.suffix.lower() == ".json"


def _scan_selection(path: Path) -> List[GroupRef]:
    from finetune.selection import read_selection

    sel = read_selection(path)
    return [GroupRef("run", str(run), (str(run),), len(frames), str(path), frozenset(frames))
            for run, frames in sel.runs]


class _NoIssues:
    """Stands in for a collector while rows are only counted: the real read reports bad data."""

    def issue(self, kind: str, path, row: int, detail: str) -> None:
        pass


def pick_by_command(refs: Sequence[GroupRef], n: int, include_policy: bool = False) -> Dict[str, frozenset]:
    """The labels.csv lines (per run folder) of at most ``n`` trainable rows, commands balanced.

    Each command gets an equal share of ``n``; a command with fewer rows gives all of them and its unused
    share goes to the others (water filling). Within a command the kept rows are evenly spaced over its
    rows in reading order, so every run and every part of each turn is represented. Deterministic: the
    same runs and ``n`` give the same rows. Rows that would not be trained on (bad, unlabelled, policy
    rows) are not counted; a frame whose image turns out missing at load makes the result one frame short.
    """
    if any(r.kind != "run" for r in refs):
        raise UserError("--max-frames-by command reads recorded runs only, not CARLA files: use --max-frames-by "
                        "order for them")
    rows: Dict[int, List[Tuple[str, int]]] = {int(c): [] for c in CommandCode}
    for ref in refs:
        for line, row in trainable_rows(ref, include_policy):
            rows[int(row.command)].append((str(Path(ref.files[0])), line))
    quota = {c: 0 for c in rows}
    left, open_ = int(n), [c for c in rows if rows[c]]
    while left > 0 and open_:
        share = max(1, left // len(open_))
        for c in list(open_):
            take = min(share, len(rows[c]) - quota[c], left)
            quota[c] += take
            left -= take
            if quota[c] >= len(rows[c]):
                open_.remove(c)
            if left <= 0:
                break
    keep: Dict[str, set] = {}
    for c, have in rows.items():
        q = quota[c]
        for i in range(q):
            run, line = have[(2 * i + 1) * len(have) // (2 * q)]
            keep.setdefault(run, set()).add(line)
    return {run: frozenset(lines) for run, lines in keep.items()}


def trainable_rows(ref: GroupRef, include_policy: bool = False) -> Iterator[Tuple[int, LabelRow]]:
    """(labels.csv line, row) of each row of a recorded run that would be trained on (valid, labelled, not a
    policy row, in the selection), from labels.csv alone: a frame whose image turns out missing at load is
    counted here. Nothing is reported: the real read reports bad data."""
    try:
        reader = RunReader(Path(ref.files[0]))
    except UserError:
        return
    for line, row in _read_rows(reader, _NoIssues()):
        if isinstance(row, str) or _row_problem(row) or row.command is None:
            continue
        if ref.frames is not None and row.frame not in ref.frames:
            continue
        if row.source == "policy" and not row.intervention and not include_policy:
            continue
        yield line, row


def labelable_rows(reader: RunReader, include_policy: bool = False) -> List[LabelRow]:
    """The rows of a run that could be trained on once labelled (``finetune select``'s candidates): valid,
    labelled or not, not rows the policy drove without a takeover (their labels are its own output)."""
    out = []
    for _, row in _read_rows(reader, _NoIssues()):
        if isinstance(row, str) or _row_problem(row):
            continue
        if row.source == "policy" and not row.intervention and not include_policy:
            continue
        out.append(row)
    return out


def command_counts(ref: GroupRef, include_policy: bool = False) -> Optional[Dict[int, int]]:
    """{command code: trainable rows} of a recorded run (from labels.csv); None for a CARLA episode."""
    if ref.kind != "run":
        return None
    counts = Counter(int(row.command) for _, row in trainable_rows(ref, include_policy))
    return {int(c): counts.get(int(c), 0) for c in CommandCode}


def split_refs(refs: Sequence[GroupRef], val_fraction: float, seed: int,
               include_policy: bool = False) -> Tuple[List[GroupRef], List[GroupRef]]:
    """(training, held-out) whole runs/episodes: finetune's own split (``sampling.split_units``, keyed on the
    run names, every command kept on the training side), which the rehearsal-set packer repeats so that its
    held-out runs are the ones the model never trained on."""
    from finetune.sampling import split_units

    held = set(split_units([r.rows for r in refs], val_fraction, seed, [r.name for r in refs],
                           [command_counts(r, include_policy) for r in refs]))
    return [r for i, r in enumerate(refs) if i not in held], [r for i, r in enumerate(refs) if i in held]


def load_groups(refs: Sequence[GroupRef], meta: ModelMetadata, *, on_bad: str = "skip",
                crop: Optional[Tuple[int, int]] = None, include_policy: bool = False,
                max_frames: Optional[int] = None, max_memory_mb: float = 4000.0,
                allow_empty: bool = False, stream: str = "preload", max_frames_by: str = "order") -> FrameSet:
    """Decode and preprocess the frames of ``refs`` (in order) into one FrameSet.

    ``crop`` (top, bottom) overrides each run's ``meta.json`` camera crop; CARLA frames are never cropped.
    ``allow_empty``: an empty result is a FrameSet of 0 frames instead of an error (a rank's empty shard).
    ``stream``: "preload" decodes every frame now (within ``max_memory_mb``); "stream" keeps only the labels
    and reads frames on demand (``finetune.stream``); "auto" preloads when the frames fit ``max_memory_mb``.
    ``max_frames_by``: which ``max_frames`` frames are kept, the first ones ("order") or a command-balanced
    pick over all of them ("command", ``pick_by_command``).
    """
    if stream not in STREAM_MODES:
        raise UserError("--loader %r: use one of %s" % (stream, ", ".join(STREAM_MODES)))
    if max_frames_by not in MAX_FRAMES_BY:
        raise UserError("--max-frames-by %r: use one of %s" % (max_frames_by, ", ".join(MAX_FRAMES_BY)))
    if stream == "auto":
        from finetune.stream import estimate_preload_mb

        need = estimate_preload_mb(refs, meta)
        if max_frames is not None:
            need = min(need, max_frames * 3 * int(meta.input_height) * int(meta.input_width) / 1e6)
        stream = "stream" if need > max_memory_mb else "preload"
        if stream == "stream":
            log.info("data: up to %.0f MB of preprocessed frames, over --max-memory-mb %.0f: streaming them from "
                     "disk", need, max_memory_mb)
    col = (_StreamCollector if stream == "stream" else _Collector)(meta, on_bad, max_frames, max_memory_mb)
    if max_frames is not None and max_frames_by == "command":
        col.keep = pick_by_command(refs, max_frames, include_policy)
    for ref in refs:
        if ref.kind == "carla":
            _load_carla(ref, col)
        else:
            _load_run(ref, col, crop, include_policy)
    sources = list(dict.fromkeys(r.source for r in refs))
    if col.lazy:
        sources = [s + " (streamed)" for s in sources]
    frames = col.finish(sources, allow_empty=allow_empty)
    for line in frames.summary.lines():
        log.info("data: %s", line)
    return frames


def load_frames(paths: Iterable, meta: ModelMetadata, **kw) -> FrameSet:
    """Read every run folder / CARLA file under ``paths`` (in the given order) into one FrameSet."""
    paths = list(paths)
    refs = scan_groups(paths)
    if not refs:
        raise UserError("no runs or CARLA files in %s: check the paths" % ", ".join(str(p) for p in paths))
    return load_groups(refs, meta, **kw)
