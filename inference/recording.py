"""The recorded-run format: what ``drive --record`` and ``sitl collect`` write and ``finetune`` reads.

A run is a plain folder a person can read and hand-label::

    RUN/meta.json            {"schema_version": 1, "camera": {...}, "vehicle": "...", "created": "...", ...}
    RUN/labels.csv           one row per frame, columns LABEL_COLUMNS, header first
    RUN/frames/000000.jpg    the frame each row's ``frame`` index names

Crash safety: each frame's JPEG is written under a temporary name and renamed into place *before*
its row is appended, and the row is flushed at once, so a killed process loses at most the frame
it was writing and a row never names a missing image. An existing non-empty folder is never
overwritten: the writer starts ``ROOT/run_NNN`` (the next free number) inside it instead.

A run that is written elsewhere and renamed into place when complete (``finetune import``) is written into
``partial_run_path(out, pid)``, a hidden sibling; ``find_runs`` never returns such a folder (one left by a
killed import is named in a warning), and the next import to the same ``out`` removes it.
"""
import csv
import dataclasses
import io
import json
import logging
import math
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Iterable, List, Optional, Union

import cv2
import numpy as np

from firmware_bridge.errors import UserError
from inference.imagefile import ImageRefused, ImageTooLarge, read_image

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
LABEL_COLUMNS = ("frame", "t_s", "steer", "throttle", "brake", "speed_mps", "command", "lat_deg", "lon_deg",
                 "course_deg", "source", "intervention", "perturbed")
SOURCES = ("human", "policy", "expert")
FRAME_NAME = "%06d.jpg"
# 90 keeps 200x88 crops of a 640x480 frame visually lossless at ~25 kB/frame; 30 Hz is ~0.75 MB/s on the SD card.
DEFAULT_JPEG_QUALITY = 90
_RUN_DIR = re.compile(r"^run_(\d{3,})$")
# ``.OUT.importing-PID``: a run being written by process PID, renamed to OUT when complete.
_PARTIAL_DIR = re.compile(r"^\.(.+)\.importing-(\d+)$")

NAN = float("nan")


@dataclass(frozen=True)
class LabelRow:
    """One row of ``labels.csv``; field order is the column order."""

    frame: int = -1  # index of frames/NNNNNN.jpg; -1 = let RunWriter assign the next one
    t_s: float = 0.0  # seconds since run start
    steer: float = 0.0  # [-1, 1], +1 = full right
    throttle: float = 0.0  # [0, 1] gas
    brake: float = 0.0  # [0, 1]
    speed_mps: float = 0.0
    command: Optional[int] = None  # CARLA code 2..5; None = unlabelled (empty cell)
    lat_deg: float = NAN
    lon_deg: float = NAN
    course_deg: float = NAN  # course over ground, 0 = north, clockwise
    source: str = "human"  # human | policy | expert
    intervention: bool = False  # the human took over during autonomy
    perturbed: bool = False  # noise-injected steering; steer is the expert's correction

    def to_csv(self) -> List[str]:
        def num(v: float, fmt: str) -> str:
            return "" if v is None or not math.isfinite(v) else fmt % v

        return [str(int(self.frame)), f"{self.t_s:.6f}", f"{self.steer:.5f}", f"{self.throttle:.5f}",
                f"{self.brake:.5f}", f"{self.speed_mps:.4f}",
                "" if self.command is None else str(int(self.command)),
                num(self.lat_deg, "%.8f"), num(self.lon_deg, "%.8f"), num(self.course_deg, "%.2f"),
                self.source, "1" if self.intervention else "0", "1" if self.perturbed else "0"]

    @classmethod
    def from_csv(cls, rec: Dict[str, str], where: str) -> "LabelRow":
        def num(key: str, default: float = NAN) -> float:
            text = (rec.get(key) or "").strip()
            return float(text) if text else default

        def flag(key: str) -> bool:
            return (rec.get(key) or "0").strip() in ("1", "true", "True")

        try:
            command_text = (rec.get("command") or "").strip()
            return cls(frame=int(rec["frame"]), t_s=num("t_s", 0.0), steer=num("steer", 0.0),
                       throttle=num("throttle", 0.0), brake=num("brake", 0.0), speed_mps=num("speed_mps", 0.0),
                       command=int(command_text) if command_text else None,
                       lat_deg=num("lat_deg"), lon_deg=num("lon_deg"), course_deg=num("course_deg"),
                       source=(rec.get("source") or "human").strip(),
                       intervention=flag("intervention"), perturbed=flag("perturbed"))
        except (KeyError, ValueError, TypeError) as exc:
            raise UserError(f"{where}: bad label row {rec!r} ({exc}): fix or delete the row") from None


def _next_free_run(root: Path) -> Path:
    used = [int(m.group(1)) for m in (_RUN_DIR.match(p.name) for p in root.iterdir()) if m]
    return root / f"run_{max(used) + 1 if used else 0:03d}"


class RunWriter:
    """Append frames and label rows to a new run folder; never overwrites anything."""

    def __init__(self, root: Union[str, Path], camera: Dict[str, Any], vehicle: str,
                 extra_meta: Optional[Dict[str, Any]] = None, *, jpeg_quality: int = DEFAULT_JPEG_QUALITY,
                 fsync: bool = False) -> None:
        root = Path(root).expanduser()
        if root.exists() and not root.is_dir():
            raise UserError(f"{root}: exists and is not a folder: give --record a folder")
        self.path = self._claim(root)
        self._frames = self.path / "frames"
        self._frames.mkdir()
        self._quality = int(jpeg_quality)
        self._fsync = fsync  # power-loss safety (SD card) costs a few ms per frame; SIGKILL needs only flush
        self._next = 0
        self.count = 0
        self._meta: Dict[str, Any] = {"schema_version": SCHEMA_VERSION, "camera": dict(camera),
                                      "vehicle": str(vehicle),
                                      "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        self._meta.update(extra_meta or {})
        self._write_meta()
        self._csv_file = open(self.path / "labels.csv", "w", newline="", encoding="utf-8")
        self._csv = csv.writer(self._csv_file)
        self._csv.writerow(LABEL_COLUMNS)
        self._csv_file.flush()
        log.info("recording to %s", self.path)

    @staticmethod
    def _claim(root: Path) -> Path:
        if not root.exists() or (root.is_dir() and not any(root.iterdir())):
            root.mkdir(parents=True, exist_ok=True)
            return root
        for _ in range(100):  # another writer may claim the same number between listing and mkdir
            candidate = _next_free_run(root)
            try:
                candidate.mkdir()
                return candidate
            except FileExistsError:
                continue
        raise UserError(f"{root}: could not claim a new run_NNN folder: clean up the folder")

    def _write_meta(self) -> None:
        tmp = self.path / "meta.json.tmp"
        tmp.write_text(json.dumps(self._meta, indent=2, sort_keys=True, default=str) + "\n", encoding="utf-8")
        os.replace(str(tmp), str(self.path / "meta.json"))

    def write(self, image_bgr: np.ndarray, row: LabelRow) -> LabelRow:
        """Store one frame and its row (frame index assigned when ``row.frame`` is -1); returns the row written."""
        row = self._checked_row(row, "write")
        ok, buf = cv2.imencode(".jpg", image_bgr, [cv2.IMWRITE_JPEG_QUALITY, self._quality])
        if not ok:
            raise ValueError(f"could not JPEG-encode an image of shape {image_bgr.shape!r}")
        return self._store(buf.tobytes(), row)

    def write_jpeg(self, jpeg: bytes, row: LabelRow) -> LabelRow:
        """Like ``write`` for a frame that already is a JPEG (an import): its bytes are kept as they are,
        without a second lossy encode. The caller checks that they decode."""
        row = self._checked_row(row, "write_jpeg")
        return self._store(bytes(jpeg), row)

    def _checked_row(self, row: LabelRow, what: str) -> LabelRow:
        """The row with its frame index assigned (-1 = next free); refuses a used index or an unknown source."""
        if self._csv_file.closed:
            raise RuntimeError("RunWriter.%s after close" % what)
        if row.frame == -1:
            row = dataclasses.replace(row, frame=self._next)
        elif row.frame < self._next:
            raise ValueError(f"frame index {row.frame} already used (next free is {self._next})")
        if row.source not in SOURCES:
            raise ValueError(f"source {row.source!r} is not one of {SOURCES}")
        return row

    def _store(self, jpeg: bytes, row: LabelRow) -> LabelRow:
        final = self._frames / (FRAME_NAME % row.frame)
        tmp = final.with_suffix(".jpg.tmp")
        with open(tmp, "wb") as f:
            f.write(jpeg)
            if self._fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(str(tmp), str(final))
        self._csv.writerow(row.to_csv())
        self._csv_file.flush()
        if self._fsync:
            os.fsync(self._csv_file.fileno())
        self._next = row.frame + 1
        self.count += 1
        return row

    def close(self) -> None:
        if self._csv_file.closed:
            return
        self._csv_file.close()
        self._meta["frames"] = self.count
        self._write_meta()
        log.info("recorded %d frames to %s", self.count, self.path)

    def __enter__(self) -> "RunWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def is_run(path: Path) -> bool:
    return (path / "labels.csv").is_file() and (path / "meta.json").is_file()


def partial_run_path(out: Path, pid: int) -> Path:
    """Where process ``pid`` writes the run that becomes ``out`` once it is complete."""
    return out.parent / (".%s.importing-%d" % (out.name, pid))


def partial_run_pid(path: Path) -> Optional[int]:
    """The writer's pid when ``path`` is a partial run's folder (``partial_run_path``), else None."""
    m = _PARTIAL_DIR.match(path.name)
    return int(m.group(2)) if m else None


def partial_run_final(path: Path) -> Optional[Path]:
    """The run a partial run's folder becomes once complete (``partial_run_path``'s ``out``), else None."""
    m = _PARTIAL_DIR.match(path.name)
    return path.parent / m.group(1) if m else None


class RunReader:
    """Read one recorded run. A last row cut short by a crash is dropped with a warning."""

    def __init__(self, path: Union[str, Path]) -> None:
        self.path = Path(path).expanduser()
        if not is_run(self.path):
            raise UserError(f"{self.path}: not a recorded run (needs labels.csv and meta.json): give a run folder")
        try:
            self.meta: Dict[str, Any] = json.loads((self.path / "meta.json").read_text(encoding="utf-8"))
        except ValueError as exc:
            raise UserError(f"{self.path}: meta.json is not valid JSON ({exc}): fix the file") from None
        version = self.meta.get("schema_version")
        if not isinstance(version, int) or version > SCHEMA_VERSION:
            raise UserError(f"{self.path}: meta.json schema_version {version!r} is not one this code reads "
                            f"(<= {SCHEMA_VERSION}): update branchpilot")
        self._rows: Optional[List[LabelRow]] = None

    @property
    def rows(self) -> List[LabelRow]:
        if self._rows is None:
            self._rows = self._read_rows()
        return self._rows

    def _read_rows(self) -> List[LabelRow]:
        where = str(self.path / "labels.csv")
        text = (self.path / "labels.csv").read_text(encoding="utf-8")
        complete = text.endswith("\n")
        lines = text.splitlines()
        if not lines:
            return []
        header = next(csv.reader([lines[0]]))
        missing = [c for c in ("frame",) if c not in header]
        if missing:
            raise UserError("{}: header lacks {}: expected columns {}".format(where, missing, ",".join(LABEL_COLUMNS)))
        body = lines[1:]
        if body and not complete:
            log.warning("%s: last row is incomplete (the recorder was killed): dropped", where)
            body = body[:-1]
        out = []
        for rec in csv.DictReader(io.StringIO("\n".join([lines[0]] + body) + "\n")):
            if not any((v or "").strip() for v in rec.values()):
                continue
            out.append(LabelRow.from_csv(rec, where))
        return out

    def frame_path(self, frame: int) -> Path:
        return self.path / "frames" / (FRAME_NAME % int(frame))

    def image(self, frame: int) -> np.ndarray:
        """The frame, BGR; a UserError naming the file when it is missing, unreadable or too large to decode."""
        p = self.frame_path(frame)
        try:
            return read_image(p)
        except ImageTooLarge:
            raise
        except ImageRefused as exc:
            raise UserError(f"{p}: missing or unreadable frame ({exc.detail}): re-record or drop its row from "
                            "labels.csv") from None

    def __len__(self) -> int:
        return len(self.rows)


def find_runs(paths: Iterable[Union[str, Path]]) -> List[Path]:
    """Run folders among ``paths``: each path is a run, or a folder searched (recursively) for runs."""
    found: List[Path] = []
    for item in paths:
        p = Path(item).expanduser()
        if not p.exists():
            raise UserError(f"{p}: no such folder: give a recorded run or a folder of runs")
        if partial_run_pid(p) is not None:
            raise UserError(f"{p}: the partial run of a `finetune import` that has not finished (running or "
                            "killed): give the run it becomes; if no import is running, delete it and import again")
        if is_run(p):
            found.append(p)
            continue
        inner = []
        for q in sorted(q.parent for q in p.rglob("labels.csv") if is_run(q.parent)):
            rel = q.relative_to(p)
            # the run itself, or a folder of runs it lies in (a folder of tubs imported at once)
            part = next((p / a for a in [rel] + list(rel.parents)[:-1] if partial_run_pid(p / a) is not None), None)
            if part is not None:
                log.warning("%s: skipped, the partial run of a `finetune import` that has not finished (pid %d, "
                            "running or killed): if none is running, delete it or import to %s again", q,
                            partial_run_pid(part), partial_run_final(part))
                continue
            inner.append(q)
        if not inner:
            raise UserError(f"{p}: contains no recorded runs (folders with labels.csv and meta.json)")
        found.extend(inner)
    seen = set()
    unique = []
    for p in found:
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(p)
    return unique
