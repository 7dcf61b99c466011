"""``finetune import SRC --out RUN``: other people's driving data -> a recorded run (inference/recording.py).

  finetune import ~/mycar/data/tub_3 --out runs/run_010                  a Donkeycar tub (v2 or v1)
  finetune import ~/mycar/data --out runs/day_1                          a folder of tubs: one run per tub
  finetune import photos/ --out runs/run_011 [--csv photos/labels.csv]  images + frame,steer,throttle[,...]
  finetune import drive.mp4 --csv inputs.csv --out runs/run_012         video + t_s,steer,throttle[,...]
  finetune import drive.mp4 --log flight.tlog --vehicle maxx --video-start 1765000000.0 --out runs/run_013
  finetune import drive.mp4 --log 00000042.BIN --out runs/run_014       video + the autopilot's SD-card log

Then ``finetune label RUN --set LEFT 120:180 ...`` (or ``--propose ROUTE`` where the run has GPS) gives the
frames their commands: imported frames are unlabelled unless the source carries a ``command`` column.

Sources:

- Donkeycar tub v2: ``manifest.json`` (five JSON lines: inputs, types, metadata, manifest metadata, catalog
  metadata with ``paths``, ``current_index`` and ``deleted_indexes``), ``catalog_N.catalog`` (one JSON record
  per line: the image file name under the image input's key, ``user/angle`` and ``user/throttle`` in [-1, 1],
  ``user/mode``, ``_index``, ``_timestamp_ms``), ``catalog_N.catalog_manifest`` and ``images/``. Deleted
  indexes are left out. ``user/mode`` "user" rows are the human's driving (source human); "local_angle" and
  "local" rows were driven by Donkey's pilot (source policy, which finetune skips unless --include-policy).
  Donkey's angle is +1 = right like ours; a negative throttle (the ESC's brake/reverse) becomes brake.
  Speed is taken from ``car/speed`` or ``enc/speed`` (m/s) when the tub records one, else 0.
- Donkeycar tub v1 (the archived ``donkeycar.parts.datastore.Tub``, still in Donkeycar 5.3): ``meta.json``
  (``inputs``, ``types``, ``start``), one ``record_N.json`` per record (the same keys as v2, and
  ``milliseconds`` since the tub's start as its time) and the images beside them; ``exclude.json``'s indexes
  are left out. Records are read in index order.
- A folder of tubs (a car's ``data/`` with AUTO_CREATE_NEW_TUB: ``tub_N_YY-MM-DD`` each): one run per tub,
  ``--out/<tub name>``, written together (all or none).
- Image folder: a CSV with the columns ``frame,steer,throttle`` and optionally ``brake,speed,command,t_s``
  (checked; any other column is an error). ``frame`` is an image file name in the folder, or a number
  matching an image's numeric stem (``000123.jpg``). ``speed`` is m/s; ``command`` a name or 2..5.
- Video: a CSV with ``t_s`` (seconds from the first video frame, after ``--time-offset-s``) instead of
  ``frame``, or a flight log (``--log``, alias ``--tlog``; firmware_bridge.tlog_reader): a ``.tlog``
  (RC_CHANNELS / RC_CHANNELS_RAW, GLOBAL_POSITION_INT, GPS_RAW_INT, HEARTBEAT) or the autopilot's dataflash
  ``.BIN`` / text ``.log`` (RCIN, GPS, MODE; TimeUS on the log's GPS clock). The RC inputs on the vehicle
  config's steering and throttle channels are converted with its PWM calibration (firmware_bridge.pwm).
  Each frame gets the inputs linearly interpolated at its time stamp; frames further than ``--max-gap-s``
  from any input sample are dropped and counted. Positions count only with a 3D fix (GPS_RAW_INT fix_type
  or the dataflash GPS Status >= 3): a frame from before the fix, or next to a time without one, gets no
  position (empty lat/lon; ``finetune label --propose`` leaves it unlabelled), never the 0, 0 ArduPilot
  sends there. Frames while the autopilot drove (a mode other than MANUAL, ACRO, STEERING, SIMPLE: HOLD,
  AUTO, RTL, ...) are dropped and counted; frames with the vehicle config's autonomy switch high are the
  policy's (under RC override the autopilot logs the companion's commands as its RC inputs).

Bad rows end the import with one line naming the file and the row (``--on-bad skip`` skips them with a
warning each). A source's files must lie inside it: a tub's catalog, record or image name that is absolute,
climbs out with ``..`` or is a symlink resolving outside the tub (likewise an image folder's symlinks) is a
bad row (a catalog: an error), never read. Images are size-checked from their headers before they are
decoded (``inference.imagefile``). The run is written into a hidden folder next to ``--out``
(``inference.recording.partial_run_path``) and renamed into place only when complete, so neither an error
nor a kill leaves a run that ``find_runs`` would read; the next import to the same ``--out`` removes what a
killed one left. ``--out`` must be new or empty.
"""
import argparse
import bisect
import csv
import glob
import json
import logging
import math
import os
import re
import shutil
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Sequence, Tuple

import cv2
import numpy as np

from inference.errors import UserError
from inference.imagefile import ImageRefused, decode_image, read_image_bytes, size_problem
from inference.recording import LabelRow, RunWriter, partial_run_path, partial_run_pid
from inference.types import CommandCode

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".m4v", ".h264", ".webm")
CSV_REQUIRED = {"folder": ("frame", "steer", "throttle"), "video": ("t_s", "steer", "throttle")}
CSV_OPTIONAL = ("brake", "speed", "command", "t_s", "frame")
# Donkeycar writes inputs in these keys (donkeycar templates: user/angle, user/throttle, user/mode).
TUB_ANGLE, TUB_THROTTLE, TUB_MODE = "user/angle", "user/throttle", "user/mode"
TUB_SPEED_KEYS = ("car/speed", "enc/speed")
TUB_MODE_SOURCE = {"user": "human", "local_angle": "policy", "local": "policy", "pilot": "policy"}
# A video frame further than this from every input sample gets no label (a 10 Hz RC stream: 0.1 s apart).
DEFAULT_MAX_GAP_S = 0.25
# ArduPilot Rover modes in which the radio's sticks drive (rover/mode.h: MANUAL 0, ACRO 1, STEERING 3,
# SIMPLE 7). In the others (HOLD, AUTO, RTL, GUIDED, INITIALISING, ...) the autopilot drives and the sticks
# say nothing about what the frame needed: such frames are dropped.
STICK_MODES = frozenset((0, 1, 3, 7))
# Times above this (2001-09-09) are Unix times; a dataflash log without GPS time counts from boot.
UNIX_TIME_MIN_S = 1e9


@dataclass
class Sample:
    """One frame's inputs before it is written; ``image`` is read lazily by the source."""

    where: str  # "file:row" for error lines
    t_s: float
    steer: float
    throttle: float  # [-1, 1] in; split into throttle / brake on write
    brake: float = 0.0
    speed_mps: float = 0.0
    command: Optional[int] = None
    source: str = "human"
    lat_deg: float = math.nan
    lon_deg: float = math.nan
    course_deg: float = math.nan


class BadRow(Exception):
    def __init__(self, where: str, detail: str):
        super().__init__("%s: %s" % (where, detail))
        self.where, self.detail = where, detail


class _Rows:
    """Bad rows: fatal at once (a UserError naming file and row) or, with --on-bad skip, warned and counted."""

    def __init__(self, on_bad: str):
        self.on_bad = on_bad
        self.skipped = 0

    def bad(self, where: str, detail: str) -> None:
        if self.on_bad == "fatal":
            raise UserError("%s: %s: fix or delete the row, or pass --on-bad skip" % (where, detail))
        log.warning("skipped %s: %s", where, detail)
        self.skipped += 1


def _short(value) -> str:
    """repr of a value read from a file, cut to fit an error line."""
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _number(text, name: str, where: str, lo: float = -math.inf, hi: float = math.inf) -> float:
    try:
        if isinstance(text, bool):
            raise TypeError
        v = float(text)
    except (TypeError, ValueError, OverflowError):  # OverflowError: a JSON integer beyond a float's range
        raise BadRow(where, "%s %s is not a number" % (name, _short(text))) from None
    if not math.isfinite(v):
        raise BadRow(where, "%s is %r" % (name, text))
    if not lo <= v <= hi:
        raise BadRow(where, "%s %g outside [%g, %g]" % (name, v, lo, hi))
    return v


def _command(text, where: str) -> Optional[int]:
    t = ("" if text is None else str(text)).strip()
    if not t:
        return None
    try:
        return int(CommandCode.parse(t))
    except UserError:
        raise BadRow(where, "command %r: use FOLLOW, LEFT, RIGHT, STRAIGHT or 2..5 (or leave it empty)" % t) from None


def _split_throttle(throttle: float, brake: float) -> Tuple[float, float]:
    """Signed throttle [-1, 1] (negative = the ESC's brake) and an explicit brake -> (throttle, brake) [0, 1]."""
    if throttle < 0.0:
        return 0.0, min(1.0, max(brake, -throttle))
    return min(1.0, throttle), min(1.0, max(0.0, brake))


# -- Donkeycar tub v2 ------------------------------------------------------------------------------------

def _inside(root_real: str, base: Path, name) -> Tuple[Optional[Path], str]:
    """(``base / name`` with every symlink resolved, "") when ``name`` is a relative file name whose real path
    lies inside the folder whose real path is ``root_real``; else (None, why, for an error line)."""
    if not isinstance(name, str) or not name:
        return None, "is not a file name"
    if any(ord(c) < 32 for c in name):
        return None, "contains a control character (NUL, newline, ...)"
    if os.path.isabs(name):
        return None, "is an absolute path"
    try:
        real = os.path.realpath(str(base / name))
    except (ValueError, OSError):  # a name the file system cannot encode (lone surrogates), a symlink loop
        return None, "is not a valid file name"
    if real != root_real and not real.startswith(root_real.rstrip(os.sep) + os.sep):
        return None, "resolves to %s, outside %s" % (real, root_real)
    return Path(real), ""


def _index_value(value) -> Optional[int]:
    """A record index read from JSON: an integer (3 or 3.0), else None."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int):
        return value
    if isinstance(value, float) and value.is_integer():
        return int(value)
    return None


def _json_lines(path: Path) -> List[Tuple[int, str]]:
    """(line number, text) of the non-empty lines; a last line without its newline (killed writer) is left out."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise UserError("%s: cannot read it (%s)" % (path, exc.strerror or exc)) from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise UserError("%s:%d: not UTF-8 text: restore the file" % (path, data[:exc.start].count(b"\n") + 1)) from None
    lines = text.split("\n")
    if lines and lines[-1].strip():
        log.warning("%s: last line is incomplete (the writer was stopped): left out", path)
    return [(n, ln) for n, ln in enumerate(lines[:-1], start=1) if ln.strip()]


def _tub_manifest(tub: Path, tub_real: str) -> Dict:
    path = tub / "manifest.json"
    real, why = _inside(tub_real, tub, "manifest.json")
    if real is None:
        raise UserError("%s %s: a tub's files must lie inside it; copy the real tub" % (path, why))
    lines = [ln for _, ln in _json_lines(real)]
    if len(lines) < 5:
        raise UserError("%s: %d lines, a tub v2 manifest has 5 (inputs, types, metadata, manifest metadata, "
                        "catalogs): is this a Donkeycar tub?" % (path, len(lines)))
    parsed = []
    for n, text in enumerate(lines[:5], start=1):
        try:
            parsed.append(json.loads(text))
        except (ValueError, RecursionError) as exc:  # RecursionError: nesting too deep to parse
            raise UserError("%s:%d: not valid JSON (%s): restore the manifest" % (
                path, n, "nested too deep to parse" if isinstance(exc, RecursionError) else exc)) from None
    inputs, types, catalogs = parsed[0], parsed[1], parsed[4]
    if not (isinstance(inputs, list) and isinstance(types, list) and len(inputs) == len(types)):
        raise UserError("%s:1-2: inputs and types must be JSON lists of the same length" % path)
    if not isinstance(catalogs, dict) or not isinstance(catalogs.get("paths"), list):
        raise UserError("%s:5: catalog metadata lacks 'paths': is this a Donkeycar tub v2?" % path)
    bad_input = next((k for k in inputs if not isinstance(k, str)), None)
    if bad_input is not None:
        raise UserError("%s:1: input %s is not a name (a string): restore the manifest" % (path, _short(bad_input)))
    deleted = _deleted_indexes(path, catalogs.get("deleted_indexes"))
    catalog_files = _catalog_files(path, tub, tub_real, catalogs["paths"])
    image_keys = [k for k, t in zip(inputs, types) if t == "image_array"]
    for key in (TUB_ANGLE, TUB_THROTTLE):
        if key not in inputs:
            raise UserError("%s:1: the tub does not record %s (inputs: %s)" % (path, key, ", ".join(map(str, inputs))))
    if not image_keys:
        raise UserError("%s:2: the tub records no image_array input: nothing to import" % path)
    return {"image_key": image_keys[0], "paths": catalog_files, "deleted": deleted, "inputs": inputs,
            "metadata": parsed[2] if isinstance(parsed[2], dict) else {}}


def _deleted_indexes(path: Path, deleted_raw) -> set:
    """The manifest's deleted_indexes (absent = none) as a set of record indexes; UserError for anything else."""
    deleted_list = [] if deleted_raw is None else deleted_raw
    if not isinstance(deleted_list, list):
        raise UserError("%s:5: deleted_indexes %s is not a list of record indexes: restore the manifest"
                        % (path, _short(deleted_raw)))
    deleted = set()
    for value in deleted_list:
        index = _index_value(value)
        if index is None:
            raise UserError("%s:5: deleted_indexes holds %s, not a record index (an integer): restore the manifest"
                            % (path, _short(value)))
        deleted.add(index)
    return deleted


def _catalog_files(path: Path, tub: Path, tub_real: str, names) -> List[Tuple[str, Path]]:
    """(name, real path) of each catalog the manifest lists; every one must lie inside the tub."""
    catalog_files = []
    for name in names:
        real, why = _inside(tub_real, tub, name)
        if real is None:
            raise UserError("%s:5: catalog path %s %s: a tub lists only its own catalog files; restore the "
                            "manifest" % (path, _short(name), why))
        catalog_files.append((name, real))
    return catalog_files


def _tub_sample(rec: Dict, where: str, ts_ms: float, t0_ms: float, image_key: str, speed_key: Optional[str],
                tub_real: str, image_dir: Path) -> Tuple[Sample, Path]:
    """One tub record (v1 or v2: the same keys) -> (sample, real path of its image); BadRow when bad."""
    throttle, brake = _split_throttle(_number(rec.get(TUB_THROTTLE), TUB_THROTTLE, where, -1, 1), 0.0)
    mode = rec.get(TUB_MODE, "user")
    if not isinstance(mode, str) or mode not in TUB_MODE_SOURCE:
        raise BadRow(where, "%s %s is not one of %s" % (TUB_MODE, _short(mode), ", ".join(TUB_MODE_SOURCE)))
    image = rec.get(image_key)
    if not isinstance(image, str) or not image:
        raise BadRow(where, "no image file under %s" % image_key)
    image_path, why = _inside(tub_real, image_dir, image)
    if image_path is None:
        raise BadRow(where, "image %s %s: a tub's images must lie inside it" % (_short(image), why))
    speed = _number(rec[speed_key], speed_key, where, 0, 100) if speed_key and speed_key in rec else 0.0
    s = Sample(where, (ts_ms - t0_ms) / 1000.0, _number(rec.get(TUB_ANGLE), TUB_ANGLE, where, -1, 1),
               throttle, brake, speed, None, TUB_MODE_SOURCE[mode])
    return s, image_path


def _speed_key(tub: Path, inputs: Sequence) -> Optional[str]:
    key = next((k for k in TUB_SPEED_KEYS if k in inputs), None)
    if key is None:
        log.warning("%s records no speed (%s): speed_mps is 0 in the run", tub, " or ".join(TUB_SPEED_KEYS))
    return key


def tub_samples(tub: Path, rows: _Rows) -> Iterator[Tuple[Sample, Path]]:
    """(sample, real path of its image) per record; nothing outside the tub is read or yielded."""
    tub_real = os.path.realpath(str(tub))
    man = _tub_manifest(tub, tub_real)
    speed_key = _speed_key(tub, man["inputs"])
    t0 = None
    deleted = 0
    for name, real in man["paths"]:
        cat = tub / name
        if not real.is_file():
            raise UserError("%s: listed in %s but missing: copy the whole tub" % (cat, tub / "manifest.json"))
        if not (tub / (Path(name).stem + ".catalog_manifest")).is_file():
            log.warning("%s: its .catalog_manifest is missing (Donkeycar needs it; this reader does not)", cat)
        for n, text in _json_lines(real):
            where = "%s:%d" % (cat, n)
            try:
                rec = json.loads(text)
                if not isinstance(rec, dict):
                    raise BadRow(where, "not a JSON object")
            except (ValueError, RecursionError) as exc:  # RecursionError: nesting too deep to parse
                rows.bad(where, "not valid JSON (%s)" % (
                    "nested too deep to parse" if isinstance(exc, RecursionError) else exc))
                continue
            except BadRow as exc:
                rows.bad(exc.where, exc.detail)
                continue
            try:
                if "_index" in rec:
                    index = _index_value(rec["_index"])
                    if index is None:
                        raise BadRow(where, "_index %s is not a record index (an integer)" % _short(rec["_index"]))
                    if index in man["deleted"]:
                        deleted += 1
                        continue
                # Milliseconds since 1970; the bound keeps the differences below finite (1e16 ms: year 318857).
                ts = _number(rec.get("_timestamp_ms"), "_timestamp_ms", where, 0, 1e16)
                t0 = ts if t0 is None else t0
                s, image_path = _tub_sample(rec, where, ts, t0, man["image_key"], speed_key, tub_real,
                                            tub / "images")
            except BadRow as exc:
                rows.bad(exc.where, exc.detail)
                continue
            yield s, image_path
    if deleted:
        log.info("%s: %d deleted records left out", tub, deleted)


# -- Donkeycar tub v1 (the archived donkeycar.parts.datastore.Tub, still shipped in Donkeycar 5.3) --------

V1_RECORD = re.compile(r"record_(\d{1,12})\.json\Z")
V1_JSON_MAX_BYTES = 1 << 20  # a v1 record or meta.json is a few hundred bytes of JSON


def is_tub_v1(folder: Path) -> bool:
    """meta.json beside record_N.json files (a recorded run has meta.json too, but labels.csv instead)."""
    try:
        return (folder / "meta.json").is_file() and any(V1_RECORD.match(p.name) for p in folder.iterdir())
    except OSError:
        return False


def _v1_json(tub_real: str, tub: Path, name: str, what: str):
    """A v1 tub's JSON file, parsed; BadRow naming it when it is outside the tub, too big or not JSON."""
    where = str(tub / name)
    real, why = _inside(tub_real, tub, name)
    if real is None:
        raise BadRow(where, "%s %s: a tub's files must lie inside it" % (what, why))
    try:
        size = real.stat().st_size
        if size > V1_JSON_MAX_BYTES:
            raise BadRow(where, "%s is %d bytes, a tub's JSON files are far below %d" % (what, size, V1_JSON_MAX_BYTES))
        text = real.read_bytes().decode("utf-8")
        return json.loads(text)
    except OSError as exc:
        raise BadRow(where, "cannot read it (%s)" % (exc.strerror or exc)) from None
    except UnicodeDecodeError:
        raise BadRow(where, "not UTF-8 text") from None
    except (ValueError, RecursionError) as exc:
        raise BadRow(where, "not valid JSON (%s)" % (
            "nested too deep to parse" if isinstance(exc, RecursionError) else exc)) from None


def _tub_v1_meta(tub: Path, tub_real: str) -> Dict:
    try:
        meta = _v1_json(tub_real, tub, "meta.json", "meta.json")
    except BadRow as exc:
        raise UserError("%s: %s: restore the tub's meta.json" % (exc.where, exc.detail)) from None
    path = tub / "meta.json"
    inputs, types = (meta.get("inputs"), meta.get("types")) if isinstance(meta, dict) else (None, None)
    if not (isinstance(inputs, list) and isinstance(types, list) and len(inputs) == len(types)):
        raise UserError("%s: 'inputs' and 'types' must be JSON lists of the same length: is this a Donkeycar "
                        "tub?" % path)
    bad = next((k for k in inputs + types if not isinstance(k, str)), None)
    if bad is not None:
        raise UserError("%s: input or type %s is not a name (a string): restore meta.json" % (path, _short(bad)))
    for key in (TUB_ANGLE, TUB_THROTTLE):
        if key not in inputs:
            raise UserError("%s: the tub does not record %s (inputs: %s)" % (path, key, ", ".join(inputs)))
    image_keys = [k for k, t in zip(inputs, types) if t == "image_array"]
    if not image_keys:
        raise UserError("%s: the tub records no image_array input: nothing to import" % path)
    excluded = set()
    if (tub / "exclude.json").exists():
        try:
            values = _v1_json(tub_real, tub, "exclude.json", "exclude.json")
        except BadRow as exc:
            raise UserError("%s: %s: restore it or delete it (it lists the records to leave out)"
                            % (exc.where, exc.detail)) from None
        indexes = [_index_value(v) for v in values] if isinstance(values, list) else [None]
        if None in indexes:
            raise UserError("%s: not a JSON list of record indexes (integers): restore it or delete it"
                            % (tub / "exclude.json"))
        excluded = set(indexes)
    return {"inputs": inputs, "image_key": image_keys[0], "excluded": excluded}


def tub_v1_samples(tub: Path, rows: _Rows) -> Iterator[Tuple[Sample, Path]]:
    """(sample, real path of its image) per record_N.json in index order, exclude.json's indexes left out;
    ``milliseconds`` (since the tub's start) is the time. Nothing outside the tub is read or yielded."""
    tub_real = os.path.realpath(str(tub))
    man = _tub_v1_meta(tub, tub_real)
    speed_key = _speed_key(tub, man["inputs"])
    records = sorted((int(m.group(1)), p.name) for p in tub.iterdir() for m in [V1_RECORD.match(p.name)] if m)
    t0 = None
    excluded = 0
    for index, name in records:
        where = str(tub / name)
        if index in man["excluded"]:
            excluded += 1
            continue
        try:
            rec = _v1_json(tub_real, tub, name, "the record")
            if not isinstance(rec, dict):
                raise BadRow(where, "not a JSON object")
            ts = _number(rec.get("milliseconds"), "milliseconds", where, 0, 1e16)
            t0 = ts if t0 is None else t0
            s, image_path = _tub_sample(rec, where, ts, t0, man["image_key"], speed_key, tub_real, tub)
        except BadRow as exc:
            rows.bad(exc.where, exc.detail)
            continue
        yield s, image_path
    if excluded:
        log.info("%s: %d records listed in exclude.json left out", tub, excluded)


def tub_kind(folder: Path) -> Optional[str]:
    """"donkeycar_tub_v2", "donkeycar_tub_v1" or None."""
    if (folder / "manifest.json").is_file():
        return "donkeycar_tub_v2"
    if is_tub_v1(folder):
        return "donkeycar_tub_v1"
    return None


def _natural(name: str) -> List:
    """tub_2 before tub_10."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def tubs_in(folder: Path) -> List[Path]:
    """The tubs directly inside ``folder`` (a car's data/ folder with AUTO_CREATE_NEW_TUB), in name order."""
    try:
        subs = [p for p in folder.iterdir() if p.is_dir() and not p.name.startswith(".")]
    except OSError as exc:
        raise UserError("%s: cannot list it (%s)" % (folder, exc.strerror or exc)) from None
    return sorted((p for p in subs if tub_kind(p)), key=lambda p: _natural(p.name))


def tub_items(tub: Path, rows: _Rows) -> Iterator[Tuple[Sample, Path]]:
    return tub_samples(tub, rows) if tub_kind(tub) == "donkeycar_tub_v2" else tub_v1_samples(tub, rows)


# -- CSV (image folder, video) ---------------------------------------------------------------------------

def _read_csv(path: Path, kind: str) -> Tuple[List[str], List[Tuple[int, Dict[str, str]]]]:
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except OSError as exc:
        raise UserError("%s: cannot read it (%s)" % (path, exc.strerror or exc)) from None
    except UnicodeDecodeError:
        raise UserError("%s is not a text CSV file: give the labels as UTF-8 CSV" % path) from None
    lines = text.splitlines()
    if not lines:
        raise UserError("%s is empty: it needs a header %s" % (path, ",".join(CSV_REQUIRED[kind])))
    if not text.endswith("\n") and len(lines) > 1:
        log.warning("%s: last row is incomplete: left out", path)
        lines = lines[:-1]
    header = [h.strip() for h in next(csv.reader([lines[0]]))]
    allowed = list(CSV_REQUIRED[kind]) + [c for c in CSV_OPTIONAL if c not in CSV_REQUIRED[kind]]
    if kind == "video":
        allowed.remove("frame")
    for col in header:
        if col not in allowed:
            raise UserError("%s:1: unknown column %r: the columns are %s (optional: %s)" % (
                path, col, ",".join(CSV_REQUIRED[kind]), ",".join(c for c in allowed if c not in CSV_REQUIRED[kind])))
    dup = sorted({c for c in header if header.count(c) > 1})
    if dup:
        raise UserError("%s:1: column %s appears twice" % (path, dup[0]))
    missing = [c for c in CSV_REQUIRED[kind] if c not in header]
    if missing:
        raise UserError("%s:1: header lacks %s: the columns are %s[,%s]" % (
            path, ",".join(missing), ",".join(CSV_REQUIRED[kind]),
            ",".join(c for c in allowed if c not in CSV_REQUIRED[kind])))
    out = []
    for n, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        cells = next(csv.reader([line]))
        if len(cells) != len(header):
            out.append((n, {"__bad__": "%d cells, the header has %d" % (len(cells), len(header))}))
            continue
        out.append((n, dict(zip(header, (c.strip() for c in cells)))))
    return header, out


def _csv_sample(path: Path, n: int, rec: Dict[str, str], t_default: float) -> Sample:
    where = "%s:%d" % (path, n)
    if "__bad__" in rec:
        raise BadRow(where, rec["__bad__"])
    throttle = _number(rec["throttle"], "throttle", where, 0, 1)
    brake = _number(rec["brake"], "brake", where, 0, 1) if rec.get("brake", "") != "" else 0.0
    t_s = _number(rec["t_s"], "t_s", where) if rec.get("t_s", "") != "" else t_default
    return Sample(where, t_s, _number(rec["steer"], "steer", where, -1, 1), throttle, brake,
                  _number(rec["speed"], "speed", where, 0, 100) if rec.get("speed", "") != "" else 0.0,
                  _command(rec.get("command"), where))


def _find_csv(folder: Path, given: Optional[str]) -> Path:
    if given:
        p = Path(given).expanduser()
        if not p.is_file():
            raise UserError("--csv %s: no such file" % p)
        return p
    found = sorted(folder.glob("*.csv"))
    if len(found) != 1:
        raise UserError("%s: %s: name the labels with --csv FILE" % (
            folder, "no .csv file" if not found else "%d .csv files (%s)" % (len(found), ", ".join(p.name for p in found))))
    return found[0]


def folder_samples(folder: Path, csv_path: Path, rows: _Rows, fps: float) -> Iterator[Tuple[Sample, Path]]:
    _, records = _read_csv(csv_path, "folder")
    folder_real = os.path.realpath(str(folder))
    images = {p.name: p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES}
    by_number: Dict[int, Path] = {}
    for p in images.values():
        try:
            by_number.setdefault(int(p.stem), p)
        except ValueError:
            pass
    for k, (n, rec) in enumerate(records):
        try:
            s = _csv_sample(csv_path, n, rec, k / fps)
            name = rec["frame"]
            image = images.get(name) or images.get(Path(name).name)
            if image is None and name.isdigit():
                image = by_number.get(int(name))
            if image is None:
                raise BadRow(s.where, "frame %r: no such image in %s" % (name, folder))
            real, why = _inside(folder_real, folder, image.name)
            if real is None:
                raise BadRow(s.where, "image %s %s: the images must lie inside the folder" % (image.name, why))
        except BadRow as exc:
            rows.bad(exc.where, exc.detail)
            continue
        yield s, real


# -- video -----------------------------------------------------------------------------------------------

class _Track:
    """Time-stamped input samples (sorted) -> values interpolated at a time, None beyond ``max_gap_s``."""

    def __init__(self, samples: Sequence[Sample], max_gap_s: float):
        self.s = list(samples)
        self.t = [x.t_s for x in self.s]
        self.max_gap_s = max_gap_s

    def at(self, t: float) -> Optional[Sample]:
        if not self.s:
            return None
        j = bisect.bisect_left(self.t, t)
        before = self.s[j - 1] if j > 0 else None
        after = self.s[j] if j < len(self.s) else None
        gap = self.max_gap_s + 1e-9  # sample times are decimal text: 2.2 - 2.0 is 0.2000000000000002
        if after is not None and after.t_s == t:
            return replace(after)  # a copy: the caller fills in its frame's fields
        if before is None or after is None:
            near = before or after
            return replace(near) if abs(near.t_s - t) <= gap else None
        if min(t - before.t_s, after.t_s - t) > gap:
            return None
        w = (t - before.t_s) / (after.t_s - before.t_s)

        def lerp(a: float, b: float) -> float:
            return a + w * (b - a)

        return Sample("%s..%s" % (before.where, after.where), t, lerp(before.steer, after.steer),
                      lerp(before.throttle, after.throttle), lerp(before.brake, after.brake),
                      lerp(before.speed_mps, after.speed_mps), before.command, before.source,
                      lerp(before.lat_deg, after.lat_deg), lerp(before.lon_deg, after.lon_deg),
                      before.course_deg)  # a course is not interpolated across 0/360


def _csv_track(csv_path: Path, rows: _Rows) -> List[Sample]:
    _, records = _read_csv(csv_path, "video")
    out: List[Sample] = []
    for n, rec in records:
        try:
            s = _csv_sample(csv_path, n, rec, math.nan)
            if out and s.t_s <= out[-1].t_s:
                raise BadRow(s.where, "t_s %g does not increase (previous row %g)" % (s.t_s, out[-1].t_s))
        except BadRow as exc:
            rows.bad(exc.where, exc.detail)
            continue
        out.append(s)
    if not out:
        raise UserError("%s: no usable rows" % csv_path)
    return out


def _log_tracks(path: Path, vehicle: Optional[str], video_start: Optional[float]):
    """(input samples, position samples, mode samples) of a .tlog or dataflash log on the video's clock
    (0 = first frame). Position samples without a 3D fix are kept with NaN positions (tlog_reader)."""
    from firmware_bridge.pwm import pwm_to_value
    from firmware_bridge.tlog_reader import plausible, read_flight_log
    from inference.config import load_vehicle_config

    ch = load_vehicle_config(vehicle, []).channels
    flight = read_flight_log(path)
    rc = flight.rc
    si, ti = ch.steering.channel - 1, ch.throttle.channel - 1
    usable = [r for r in rc if len(r.pwm) > max(si, ti) and plausible(r.pwm[si]) and plausible(r.pwm[ti])]
    what = "RC_CHANNELS / RC_CHANNELS_RAW" if flight.kind == "tlog" else "RCIN"
    if not usable:
        raise UserError("%s: no %s with plausible pulses on channels %d (steering) and %d (throttle): check "
                        "--vehicle's [channels] and that the log records the RC inputs (%s)"
                        % (path, what, ch.steering.channel, ch.throttle.channel,
                           "the ground station's RC_CHAN stream" if flight.kind == "tlog" else "LOG_BITMASK: RC"))
    if len(usable) < len(rc):
        log.warning("%s: %d RC samples with a pulse outside %s-%s us on the steering/throttle channel left out",
                    path, len(rc) - len(usable), 800, 2200)
    if video_start is None:
        video_start = usable[0].t_unix_s
        log.warning("%s: no --video-start: assuming the video starts at the first RC sample (%.3f)", path, video_start)
    elif not flight.unix_time and video_start > UNIX_TIME_MIN_S:
        raise UserError("%s: the log has no GPS time (no fix with a time in it), so its times are seconds since "
                        "boot: give --video-start in seconds since boot (the first RC sample is at %.3f), or leave "
                        "it out" % (path, usable[0].t_unix_s))
    switch, on_pwm = ch.autonomy_switch_channel - 1, ch.autonomy_switch_threshold_pwm
    samples = []
    for k, r in enumerate(usable):
        throttle, brake = _split_throttle(pwm_to_value(r.pwm[ti], ch.throttle), 0.0)
        # Under RC override the autopilot reports the companion's commands as its RC inputs (measured on
        # ArduRover 4.7: RC_CHANNELS and RCIN carry the override), so the switch tells who drove.
        source = "policy" if 0 <= switch < len(r.pwm) and plausible(r.pwm[switch]) and r.pwm[switch] >= on_pwm \
            else "human"
        samples.append(Sample("%s:RC#%d" % (path, k), r.t_unix_s - video_start,
                              pwm_to_value(r.pwm[si], ch.steering), throttle, brake, source=source))
    if not flight.fix_reported and flight.positions:
        log.warning("%s: no GPS_RAW_INT in the tlog: its %d positions are left out (without the fix type a "
                    "position from before the GPS fix cannot be told from a real one); record the autopilot's "
                    "EXT_STAT stream too", path, len(flight.positions))
    elif flight.positions and not flight.fixed_positions:
        log.warning("%s: no position with a 3D GPS fix in the log: the run gets no GPS", path)
    fixes = [Sample("%s:GPS#%d" % (path, k), p.t_unix_s - video_start, 0.0, 0.0, 0.0, p.speed_mps,
                    lat_deg=p.lat_deg, lon_deg=p.lon_deg, course_deg=p.course_deg)
             for k, p in enumerate(flight.positions)]
    modes = [(m.t_unix_s - video_start, m.mode) for m in flight.modes]
    return samples, fixes, modes, flight.kind


def _mode_at(modes: Sequence[Tuple[float, int]], times: List[float], t: float) -> Optional[int]:
    """The mode in force at ``t`` (the last change at or before it); None before the first."""
    j = bisect.bisect_right(times, t)
    return modes[j - 1][1] if j > 0 else None


def video_samples(video: Path, track: List[Sample], fixes: List[Sample], offset_s: float, max_gap_s: float,
                  stats: Dict[str, int], modes: Sequence[Tuple[float, int]] = ()) -> Iterator[Tuple[Sample, np.ndarray]]:
    """Frames with their inputs; ``fixes`` with NaN positions mark times without a GPS fix (never
    interpolated across); frames in a mode where the autopilot drove (``modes``: (t, mode), not STICK_MODES)
    are dropped and counted."""
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise UserError("%s: OpenCV cannot open this video: convert it to MP4 (H.264) or give a folder of images"
                        % video)
    problem = size_problem(int(cap.get(cv2.CAP_PROP_FRAME_WIDTH) or 0), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT) or 0))
    if problem:
        cap.release()
        raise UserError("%s: its frames are %s" % (video, problem))
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    inputs, gps = _Track(track, max_gap_s), _Track(fixes, max_gap_s * 4)
    mode_times = [m[0] for m in modes]
    k = 0
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            # Frame k is at k / fps (the container's constant rate); raw streams without one use the
            # decoder's position.
            t = k / fps if fps > 0 else float(cap.get(cv2.CAP_PROP_POS_MSEC) or 0.0) / 1000.0
            k += 1
            s = inputs.at(t + offset_s)
            if s is None:
                stats["no_inputs"] += 1
                continue
            mode = _mode_at(modes, mode_times, t + offset_s)
            if mode is not None and mode not in STICK_MODES:
                stats["autopilot_mode"] = stats.get("autopilot_mode", 0) + 1
                continue
            g = gps.at(t + offset_s)
            if g is not None and math.isfinite(g.lat_deg) and math.isfinite(g.lon_deg):
                s.lat_deg, s.lon_deg, s.course_deg = g.lat_deg, g.lon_deg, g.course_deg
                if s.speed_mps == 0.0 and math.isfinite(g.speed_mps):  # the RC inputs carry no speed; the fix does
                    s.speed_mps = g.speed_mps
            elif fixes:
                stats["no_fix"] = stats.get("no_fix", 0) + 1
            s.t_s = t
            s.where = "%s:frame %d (%s)" % (video, k - 1, s.where)
            yield s, frame
    finally:
        cap.release()
    if k == 0:
        raise UserError("%s: no frame decodes: the file is damaged or not a video" % video)


# -- writing ---------------------------------------------------------------------------------------------

def _claim_out(out: Path) -> Path:
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UserError("--out %s exists and is not empty: give a new folder (runs are never overwritten)" % out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError("--out %s: cannot create its folder (%s)" % (out, exc.strerror or exc)) from None
    for old in sorted(out.parent.glob(".%s.importing-*" % glob.escape(out.name))):
        pid = partial_run_pid(old)
        if pid is None or old != partial_run_path(out, pid) or not old.is_dir():
            continue
        if pid != os.getpid() and _alive(pid):
            raise UserError("--out %s: another finetune import (pid %d) is writing it into %s: wait for it to "
                            "finish, or delete that folder if no import is running" % (out, pid, old))
        log.warning("removed %s, the partial run an interrupted import (pid %d) left", old, pid)
        shutil.rmtree(str(old))
    return partial_run_path(out, os.getpid())


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # PermissionError: it exists, another user's
        return True
    return True


def write_run(out: Path, items: Iterator[Tuple[Sample, object]], meta_extra: Dict, crop: Tuple[int, int],
              rows: _Rows) -> Dict[str, int]:
    """Write every (sample, image path or BGR array) to a new run at ``out``; atomic (hidden folder, rename)."""
    tmp = _claim_out(out)
    writer = None
    camera: Dict[str, int] = {}
    counts = {"frames": 0, "bad_rows": 0}
    try:
        for s, image in items:
            jpeg = None
            if isinstance(image, Path):
                try:
                    raw = read_image_bytes(image)
                    img = decode_image(raw, str(image))
                except ImageRefused as exc:  # missing, not a regular file, damaged, or a header claiming too much
                    rows.bad(s.where, "image %s" % exc)
                    continue
                if image.suffix.lower() in (".jpg", ".jpeg") and raw[:2] == b"\xff\xd8":
                    jpeg = raw  # kept byte for byte: no second lossy encode
            else:
                img = image
            if writer is None:
                h, w = img.shape[:2]
                if crop[0] + crop[1] >= h:
                    raise UserError("--crop-top %d + --crop-bottom %d leave nothing of the %d-row images"
                                    % (crop[0], crop[1], h))
                camera = {"width": int(w), "height": int(h), "crop_top": int(crop[0]), "crop_bottom": int(crop[1])}
                writer = RunWriter(tmp, camera, meta_extra.pop("vehicle", "imported"), meta_extra)
            elif img.shape[:2] != (camera["height"], camera["width"]):
                rows.bad(s.where, "image is %dx%d, the first was %dx%d" % (
                    img.shape[1], img.shape[0], camera["width"], camera["height"]))
                continue
            throttle, brake = _split_throttle(s.throttle, s.brake)
            row = LabelRow(t_s=s.t_s, steer=s.steer, throttle=throttle, brake=brake, speed_mps=s.speed_mps,
                           command=s.command, lat_deg=s.lat_deg, lon_deg=s.lon_deg, course_deg=s.course_deg,
                           source=s.source)
            if jpeg is not None:
                writer.write_jpeg(jpeg, row)
            else:
                writer.write(img, row)
            counts["frames"] += 1
        if writer is None:
            raise UserError("nothing to import: no row with a readable image (%d bad rows skipped)" % rows.skipped)
        writer.close()
        if out.exists():
            out.rmdir()  # new and empty (checked above)
        os.replace(str(tmp), str(out))
    except BaseException:
        if writer is not None:
            writer.close()
        shutil.rmtree(str(tmp), ignore_errors=True)
        raise
    counts["bad_rows"] = rows.skipped
    return counts


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="finetune import", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("src", help="a Donkeycar tub (v1 or v2) or a folder of tubs, a folder of images with a CSV, "
                               "or a video file")
    p.add_argument("--out", required=True, help="the new run folder (new or empty), e.g. runs/run_010; for a "
                                                "folder of tubs, the folder that gets one run per tub")
    p.add_argument("--csv", help="the labels CSV (image folder: default the folder's only .csv; video: t_s,...)")
    p.add_argument("--log", "--tlog", dest="log", metavar="LOG",
                   help="video: the flight log with the radio's inputs instead of --csv: a .tlog, or the "
                        "autopilot's dataflash .BIN / .log")
    p.add_argument("--vehicle", default="maxx", help="vehicle config whose [channels] PWM calibration converts "
                                                     "the log's RC inputs (default %(default)s)")
    p.add_argument("--video-start", type=float, help="video + log: Unix time (s) of the first video frame "
                                                     "(default: the first RC sample)")
    p.add_argument("--time-offset-s", type=float, default=0.0,
                   help="video: add this to each frame's time before looking up its inputs")
    p.add_argument("--max-gap-s", type=float, default=DEFAULT_MAX_GAP_S,
                   help="video: a frame further than this from any input sample is dropped (default %(default)s)")
    p.add_argument("--fps", type=float, default=20.0, help="image folder without t_s: frame rate for t_s")
    p.add_argument("--crop-top", type=int, default=0, help="camera rows above the road, written to meta.json")
    p.add_argument("--crop-bottom", type=int, default=0, help="camera rows of own bumper, written to meta.json")
    p.add_argument("--on-bad", default="fatal", choices=("fatal", "skip"), help="a bad row stops (default) or is skipped")
    p.add_argument("-v", "--verbose", action="count", default=1)
    return p


def import_tubs(tubs: Sequence[Path], out: Path, on_bad: str, crop: Tuple[int, int]) -> List[Tuple[Path, Dict]]:
    """Each tub -> the run ``out/<tub name>``; all or nothing: the runs are written inside a hidden folder
    next to ``out`` that is renamed into place when the last is complete."""
    tmp = _claim_out(out)
    done: List[Tuple[Path, Dict]] = []
    try:
        tmp.mkdir()
        for tub in tubs:
            kind = tub_kind(tub)
            rows = _Rows(on_bad)
            try:
                counts = write_run(tmp / tub.name, tub_items(tub, rows),
                                   {"imported_from": str(tub), "import_format": kind}, crop, rows)
            except UserError as exc:
                if str(tub) in str(exc):
                    raise
                raise UserError("%s: %s" % (tub, exc)) from None
            done.append((out / tub.name, counts))
        if out.exists():
            out.rmdir()  # new and empty (checked by _claim_out)
        os.replace(str(tmp), str(out))
    except BaseException:
        shutil.rmtree(str(tmp), ignore_errors=True)
        raise
    return done


def main(argv: List[str]) -> int:
    from inference.cliutil import setup_logging

    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    src, out = Path(args.src).expanduser(), Path(args.out).expanduser()
    if not src.exists():
        raise UserError("%s: no such file or folder: give a Donkeycar tub, an image folder or a video" % src)
    if args.crop_top < 0 or args.crop_bottom < 0:
        raise UserError("--crop-top / --crop-bottom must be >= 0")
    crop = (args.crop_top, args.crop_bottom)
    rows = _Rows(args.on_bad)
    meta: Dict = {"imported_from": str(src)}
    stats: Dict[str, int] = {"no_inputs": 0}
    kind = tub_kind(src) if src.is_dir() else None
    if kind:
        meta["import_format"] = kind
        items: Iterator = tub_items(src, rows)
    elif src.is_dir():
        has_images = any(p.suffix.lower() in IMAGE_SUFFIXES for p in src.iterdir())
        tubs = [] if (has_images or args.csv) else tubs_in(src)
        if tubs:
            done = import_tubs(tubs, out, args.on_bad, crop)
            print("imported %d tubs into %s, one run each (%s); label commands with: finetune label %s --set ..."
                  % (len(done), out, ", ".join("%s: %d frames, %d bad rows skipped" % (
                      run.name, c["frames"], c["bad_rows"]) for run, c in done), done[0][0]))
            return 0
        if not has_images and not args.csv and not any(src.glob("*.csv")):
            raise UserError("%s: not a Donkeycar tub (manifest.json, or meta.json with record_N.json), nor a folder "
                            "of tubs, nor images with a labels CSV: give one of those, or a video" % src)
        csv_path = _find_csv(src, args.csv)
        meta.update(import_format="image_folder_csv", labels_csv=str(csv_path))
        items = folder_samples(src, csv_path, rows, args.fps)
    elif src.suffix.lower() in VIDEO_SUFFIXES:
        if bool(args.csv) == bool(args.log):
            raise UserError("%s: a video needs exactly one of --csv FILE (t_s,steer,throttle,...) and --log FILE "
                            "(.tlog, .BIN or .log)" % src)
        modes: Sequence[Tuple[float, int]] = ()
        if args.csv:
            track, fixes = _csv_track(Path(args.csv).expanduser(), rows), []
            meta.update(import_format="video_csv", labels_csv=args.csv)
        else:
            track, fixes, modes, log_kind = _log_tracks(Path(args.log).expanduser(), args.vehicle, args.video_start)
            meta.update(import_format="video_" + log_kind, flight_log=args.log, vehicle=args.vehicle)
        items = video_samples(src, track, fixes, args.time_offset_s, args.max_gap_s, stats, modes)
    else:
        raise UserError("%s: not a Donkeycar tub (no manifest.json or meta.json), a folder or a video (%s)" % (
            src, " ".join(VIDEO_SUFFIXES)))
    counts = write_run(out, items, meta, crop, rows)
    extra = ""
    if stats["no_inputs"]:
        extra += ", %d video frames without inputs dropped" % stats["no_inputs"]
    if stats.get("autopilot_mode"):
        extra += ", %d frames in a mode where the autopilot drove (HOLD, AUTO, ...) dropped" % stats["autopilot_mode"]
    if stats.get("no_fix"):
        extra += ", %d frames without a GPS fix (no position)" % stats["no_fix"]
    print("imported %d frames into %s (%d bad rows skipped%s); label commands with: finetune label %s --set ..."
          % (counts["frames"], out, counts["bad_rows"], extra, out))
    return 0


__all__ = ("main", "tub_samples", "tub_v1_samples", "tubs_in", "import_tubs", "folder_samples", "video_samples",
           "write_run")
