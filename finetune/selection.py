"""The selection file ``finetune select`` writes: which frames of which recorded runs to label and train on.

  finetune select runs/ --frames 700 --out sel.json     choose (finetune/selector.py)
  finetune label sel.json --web 8090                     label only those frames, in one page
  finetune label sel.json --set LEFT 120:180             the CLI; frame numbers are the selection's 0..N-1
  finetune --data sel.json --init model.onnx --out ft/   train on only those frames

A selection is one JSON document (format ``branchpilot-selection``, version 1)::

    {"format": "branchpilot-selection", "version": 1, "created": "...", "command_line": [...],
     "frames_requested": 700, "settings": {...}, "summary": {...},
     "runs": [{"run": "runs/run_003", "frames": [12, 40, ...]}, ...]}

``run`` is the run folder relative to the selection file's folder (absolute when it lies on another
drive), ``frames`` the ``frame`` numbers of its labels.csv rows. The labels themselves stay in each run's
labels.csv: labelling through a selection writes the command cells of those rows (through
``finetune.label.LabelFile``: only the command cell changes, each file is replaced atomically), so the runs
remain the one record of what was labelled. In the labelling tools the selection's frames are numbered
0..N-1 in the file's order (runs in order, frames ascending within each).
"""
import json
import math
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

from finetune import label
from inference.errors import UserError
from inference.types import CommandCode

FORMAT = "branchpilot-selection"
VERSION = 1
# A selection lists a few thousand frames; a file far beyond that is not one (and is not read into memory).
MAX_BYTES = 16 << 20
MAX_FRAMES = 1_000_000
CODES = tuple(int(c) for c in CommandCode)


@dataclass(frozen=True)
class Selection:
    path: Path
    runs: Tuple[Tuple[Path, Tuple[int, ...]], ...]  # (run folder, its selected frame numbers ascending)
    doc: Dict[str, Any]

    @property
    def frames(self) -> int:
        return sum(len(f) for _, f in self.runs)


def _bad(path: Path, what: str) -> UserError:
    return UserError("%s: %s: make it again with finetune select" % (path, what))


def read_selection(path: Path) -> Selection:
    """The selection in ``path``; a one-line UserError naming what is wrong with it."""
    path = Path(path).expanduser()
    try:
        size = path.stat().st_size
        if size > MAX_BYTES:
            raise _bad(path, "%d bytes is no selection (they are far below %d)" % (size, MAX_BYTES))
        doc = json.loads(path.read_bytes().decode("utf-8"))
    except OSError as exc:
        raise UserError("%s: cannot read it (%s)" % (path, exc.strerror or exc)) from None
    except (UnicodeDecodeError, ValueError, RecursionError):
        raise _bad(path, "not a JSON selection file") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise UserError("%s: not a selection file (no \"format\": \"%s\"): give the file finetune select wrote, "
                        "or a run folder" % (path, FORMAT))
    version = doc.get("version")
    if not isinstance(version, int) or isinstance(version, bool) or version > VERSION:
        raise UserError("%s: selection version %r is newer than this finetune reads (%d): update branchpilot"
                        % (path, version, VERSION))
    items = doc.get("runs")
    if not isinstance(items, list) or not items:
        raise _bad(path, "\"runs\" is not a non-empty list")
    runs, seen, total = [], set(), 0
    for k, item in enumerate(items):
        run, frames = _run_entry(path, k, item)
        if run in seen:
            raise _bad(path, "runs[%d]: %s is listed twice" % (k, run))
        seen.add(run)
        total += len(frames)
        if total > MAX_FRAMES:
            raise _bad(path, "more than %d frames" % MAX_FRAMES)
        runs.append((run, frames))
    return Selection(path, tuple(runs), doc)


def _run_entry(path: Path, k: int, item: Any) -> Tuple[Path, Tuple[int, ...]]:
    if not isinstance(item, dict) or not isinstance(item.get("run"), str) or not item["run"]:
        raise _bad(path, "runs[%d] is not {\"run\": FOLDER, \"frames\": [...]}" % k)
    frames = item.get("frames")
    if not isinstance(frames, list) or not frames:
        raise _bad(path, "runs[%d].frames is not a non-empty list of frame numbers" % k)
    for f in frames:
        if not isinstance(f, int) or isinstance(f, bool) or not 0 <= f < 10 ** 9:
            raise _bad(path, "runs[%d].frames holds %s, not a frame number" % (k, json.dumps(f)[:20]))
    if len(set(frames)) != len(frames):
        raise _bad(path, "runs[%d].frames lists a frame twice" % k)
    run = Path(item["run"]).expanduser()
    return (run if run.is_absolute() else path.parent / run), tuple(sorted(frames))


def check_out(out: Path) -> Path:
    """--out for a new selection: a .json file that does not exist yet."""
    out = Path(out).expanduser()
    if out.suffix.lower() != ".json":
        raise UserError("--out %s: a selection is a .json file: give e.g. %s.json" % (out, out.with_suffix("")))
    if out.exists():
        raise UserError("--out %s exists: give a new file (selections are never overwritten)" % out)
    return out


def write_selection(out: Path, runs: Sequence[Tuple[Path, Sequence[int]]], extra: Dict[str, Any]) -> Path:
    """Write a selection to ``out`` (a new .json file: never overwritten), atomically: a temporary file in the
    same folder, then a rename."""
    out = check_out(out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError("--out %s: cannot create its folder (%s)" % (out, exc.strerror or exc)) from None
    base = out.parent.resolve()
    doc = {"format": FORMAT, "version": VERSION}
    doc.update(extra)
    doc["runs"] = [{"run": _relative(Path(run), base), "frames": sorted(int(f) for f in frames)}
                   for run, frames in runs if len(frames)]
    tmp = out.with_name("." + out.name + ".tmp")
    try:
        tmp.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
        os.replace(str(tmp), str(out))
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise UserError("--out %s: cannot write it (%s): give a writable folder" % (out, exc.strerror or exc)) from None
    return out


def _relative(run: Path, base: Path) -> str:
    try:
        return os.path.relpath(str(run.resolve()), str(base))
    except ValueError:  # another drive (Windows): no relative path
        return str(run.resolve())


# -- labelling through a selection -------------------------------------------------------------------------------

@dataclass
class _Item:
    frame: int  # the selection's number, 0..N-1
    file: label.LabelFile
    line: Any  # the LabelFile's line of this frame
    run_frame: int


class _Frames:
    """What finetune.label.write_sheets asks of a reader: each frame's image path, a folder name."""

    def __init__(self, path: Path, items: List[_Item]) -> None:
        self.path = path.with_suffix("")  # sel.json -> sel/: its contact sheets go to sel/contact_sheets
        self._items = items

    def frame_path(self, frame: int) -> Path:
        item = self._items[frame]
        return item.file.reader.frame_path(item.run_frame)


def _open_items(sel: Selection) -> List[_Item]:
    items: List[_Item] = []
    for run, frames in sel.runs:
        lf = label.LabelFile(run)
        lines = {ln.frame: ln for ln in lf.rows()}
        missing = [f for f in frames if f not in lines]
        if missing:
            raise UserError("%s: run %s has no frame %d any more (its labels.csv changed since the selection was "
                            "made): make the selection again with finetune select" % (sel.path, run, missing[0]))
        items += [_Item(len(items) + k, lf, lines[f], f) for k, f in enumerate(frames)]
    return items


class SelectionLabels:
    """A selection's frames as ``finetune label`` edits a run's (``LabelFile``'s interface: rows, command_of,
    set_command, changed, save, frame_range, reader, path); each run's labels.csv is written on save."""

    def __init__(self, path: Path) -> None:
        self.selection = read_selection(path)
        self.path = self.selection.path
        self.items = _open_items(self.selection)
        self.reader = _Frames(self.path, self.items)
        self.changed = 0

    def rows(self) -> List[_Item]:
        return list(self.items)

    def command_of(self, item: _Item) -> Optional[int]:
        return item.file.command_of(item.line)

    def set_command(self, item: _Item, code: Optional[int]) -> bool:
        done = item.file.set_command(item.line, code)
        self.changed += int(done)
        return done

    def frame_range(self) -> Tuple[int, int]:
        return 0, len(self.items) - 1

    def files(self) -> List[label.LabelFile]:
        return list({id(i.file): i.file for i in self.items}.values())

    def save(self) -> None:
        """Each changed run's labels.csv, atomically (one file at a time: a failure names the file; the runs
        saved before it keep their new labels)."""
        for lf in self.files():
            if lf.changed:
                lf.save()

    def saved_to(self) -> str:
        n = sum(1 for lf in self.files() if lf.changed)
        return "%d labels.csv of %s" % (n, self.path)

    def propose_from(self, route: str, vehicle: Optional[str], overwrite: bool) -> Dict[str, int]:
        """--propose ROUTE: each run's GPS replayed whole through the route (as for a run), then written on the
        selected rows only."""
        counts = {"proposed": 0, "kept": 0, "no_fix": 0}
        proposed = _proposals(self.selection, route, vehicle)
        for item in self.items:
            code = proposed[(item.file.reader.path, item.run_frame)]
            if code is None:
                counts["no_fix"] += 1
            elif self.command_of(item) is not None and not overwrite:
                counts["kept"] += 1
            else:
                self.set_command(item, code)
                counts["proposed"] += 1
        return counts


def _proposals(sel: Selection, route: str, vehicle: Optional[str]) -> Dict[Tuple[Path, int], Optional[int]]:
    """(run path as LabelFile reads it, frame) -> the command --propose gives there, or None (no fix): each
    run's rows cleared in a scratch copy, proposed with overwrite, read back (nothing is written)."""
    out: Dict[Tuple[Path, int], Optional[int]] = {}
    for run, _ in sel.runs:
        scratch = label.LabelFile(run)
        rows = scratch.rows()
        if _has_fix(scratch):  # a run without GPS gets no proposals (label.propose refuses it); the others do
            for ln in rows:
                scratch.set_command(ln, None)
            label.propose(scratch, route, vehicle, overwrite=True)
        out.update(((scratch.reader.path, ln.frame), scratch.command_of(ln)) for ln in rows)
    return out


def _has_fix(lf: label.LabelFile) -> bool:
    if "lat_deg" not in lf.header or "lon_deg" not in lf.header:
        return False
    i, j = lf.header.index("lat_deg"), lf.header.index("lon_deg")
    return any(_num(ln.cells[i]) is not None and _num(ln.cells[j]) is not None for ln in lf.rows())


def open_labels(path: Path):
    """A run's LabelFile, or a selection file's SelectionLabels: what ``finetune label PATH`` edits."""
    path = Path(path)
    if path.is_file():
        return SelectionLabels(path)
    return label.LabelFile(path)


# -- the labelling page on a selection --------------------------------------------------------------------------

def _num(v: Optional[str]) -> Optional[float]:
    try:
        f = float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


class SelectionSession:
    """``finetune label SEL --web``: the labelling page over a selection's frames (what the page's handler
    asks of a LabelSession: doc, frames, frame_jpeg, save). The page numbers them 0..N-1 and shows each one's
    run and frame."""

    def __init__(self, path: Path, propose_route: Optional[str] = None, vehicle: Optional[str] = None) -> None:
        labels = SelectionLabels(path)
        self.run = labels.path
        self.selection = labels.selection
        self.items = labels.items
        self.frames = [i.frame for i in self.items]
        self.reader = labels.reader
        self.saves = 0
        self._lock = threading.Lock()
        proposed = None
        if propose_route:
            got = _proposals(self.selection, propose_route, vehicle)
            proposed = [got[(i.file.reader.path, i.run_frame)] for i in self.items]
        self.doc = self._document(labels, proposed, propose_route)

    def _document(self, labels: SelectionLabels, proposed: Optional[List[Optional[int]]],
                  route: Optional[str]) -> Dict[str, Any]:
        from inference.geodesy import LocalFrame

        recs = [dict(zip(i.file.header, i.line.cells)) for i in self.items]
        fixes = [(_num(r.get("lat_deg")), _num(r.get("lon_deg"))) for r in recs]
        origin = next(((a, b) for a, b in fixes if a is not None and b is not None), None)
        track: List[Optional[List[float]]] = [None] * len(recs)
        route_en: List[List[float]] = []
        if origin is not None:
            local = LocalFrame(origin[0], origin[1])
            track = [[round(v, 2) for v in local.to_enu(a, b)] if a is not None and b is not None else None
                     for a, b in fixes]
            if route:
                from inference.routefile import read_route

                route_en = [[round(v, 2) for v in local.to_enu(w.lat_deg, w.lon_deg)]
                            for w in read_route(route).waypoints]
        return {
            "run": "%s: %d frames of %d runs" % (self.run.name, len(self.items), len(self.selection.runs)),
            "path": str(self.run), "frames": self.frames,
            "where": ["%s/frames/%06d.jpg" % (i.file.reader.path.name, i.run_frame) for i in self.items],
            "commands": [labels.command_of(i) for i in self.items], "proposed": proposed,
            "propose_route": route or "", "t_s": [_num(r.get("t_s")) for r in recs],
            "steer": [_num(r.get("steer")) for r in recs], "speed_mps": [_num(r.get("speed_mps")) for r in recs],
            "source": [r.get("source", "") for r in recs], "track": track, "route": route_en,
            "codes": {c.name: int(c) for c in CommandCode},
        }

    def frame_jpeg(self, frame: int) -> Optional[bytes]:
        if not 0 <= frame < len(self.items):
            return None
        p = self.reader.frame_path(frame)
        return p.read_bytes() if p.is_file() else None

    def save(self, commands: Dict[int, Optional[int]]) -> Dict[str, Any]:
        """Write these selection frame -> command (None = unlabelled) into the runs' labels.csv files, each
        read fresh (whatever else changed in them since is kept) and replaced atomically."""
        for frame, code in commands.items():
            if code is not None and not (isinstance(code, int) and not isinstance(code, bool) and code in CODES):
                raise UserError("frame %s: command %r is not one of %s" % (frame, code, CODES))
        with self._lock:
            fresh = SelectionLabels(self.selection.path)
            changed = sum(fresh.set_command(fresh.items[f], code) for f, code in commands.items()
                          if 0 <= f < len(fresh.items))
            if changed:
                fresh.save()
            self.saves += 1
            unl = sum(1 for i in fresh.items if fresh.command_of(i) is None)
            return {"changed": changed, "path": str(self.run), "unlabelled": unl, "frames": len(fresh.items)}



def open_session(path: Path, propose_route: Optional[str] = None, vehicle: Optional[str] = None):
    """The labelling page's session for a selection file, or None for a run (finetune.labelweb's own)."""
    path = Path(path)
    return SelectionSession(path, propose_route, vehicle) if path.is_file() else None
