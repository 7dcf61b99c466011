"""``finetune label RUN_DIR``: set the high-level command of recorded frames, in the run's labels.csv.

  finetune label RUN --list-unlabelled
  finetune label RUN --set LEFT 120:180 --set FOLLOW 181:400      frame ranges are inclusive
  finetune label RUN --propose route.waypoints [--overwrite]       from the run's GPS and the route
  finetune label RUN --sheets [DIR]                                a contact sheet PNG per command range

Frame numbers are the ``frame`` column (the NNNNNN of frames/NNNNNN.jpg). ``--propose`` replays the run's
GPS rows through the same ``inference.route`` follower the truck uses, so a label says what the truck
would have been told there; rows without a fix get no proposal, and labelled rows are kept unless
``--overwrite``. Only the ``command`` cell of changed rows is rewritten; every other byte of labels.csv
stays as recorded (line endings included: the recorder's csv writer ends rows with CRLF), and the file is
replaced atomically (write a temporary file, then rename).
"""
import argparse
import csv
import io
import logging
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np

from inference.errors import UserError
from inference.recording import RunReader
from inference.types import CommandCode

log = logging.getLogger(__name__)

UNLABELLED = "UNLABELLED"
# Contact sheet layout: thumbnails at the model's 200x88 aspect, 6 per row, at most 24 per range (evenly
# spaced through it) so a sheet of a long range stays one readable screen.
THUMB_W, THUMB_H, SHEET_COLS, SHEET_MAX = 200, 110, 6, 24
COMMAND_COLOURS = {"FOLLOW": (80, 200, 80), "LEFT": (220, 120, 40), "RIGHT": (40, 120, 230),
                   "STRAIGHT": (200, 80, 200), UNLABELLED: (128, 128, 128)}  # BGR


# What ends a line of labels.csv: what the csv module takes for one (not str.splitlines's \v, \f, \x1c..,
# \u2028, which may sit inside a cell).
_EOL = re.compile(r"\r\n|\n|\r")


@dataclass
class _Line:
    raw: str  # the line as recorded, without the newline
    cells: Optional[List[str]]  # parsed cells when the row is well formed
    frame: Optional[int]
    eol: str = "\n"  # the line's own ending, written back as it was


def split_lines(text: str) -> List[Tuple[str, str]]:
    """``text`` as (line, its ending) pairs; the last line's ending is "" when the text does not end one."""
    out: List[Tuple[str, str]] = []
    pos = 0
    for m in _EOL.finditer(text):
        out.append((text[pos:m.start()], m.group()))
        pos = m.end()
    if pos < len(text):
        out.append((text[pos:], ""))
    return out


class LabelFile:
    """labels.csv as lines: edit the command cell of well-formed rows, keep everything else verbatim."""

    def __init__(self, run: Path):
        self.reader = RunReader(run)  # checks it is a run (labels.csv + meta.json)
        self.path = self.reader.path / "labels.csv"
        text = read_labels_text(self.path)
        lines = split_lines(text)
        if not lines:
            raise UserError("%s is empty: record the run again" % self.path)
        # A last line without its newline is a row the recorder was writing when it was killed: it is
        # kept out of labelling and out of the rewritten file (a rewrite would otherwise end it with a
        # newline and turn the fragment into a row that every reader then trusts).
        self.cut_row: Optional[str] = None
        if not lines[-1][1] and len(lines) > 1:
            self.cut_row = lines.pop()[0]
            log.warning("%s: last row is incomplete (the recorder was killed): %r is left out", self.path,
                        self.cut_row)
        self.header_raw, self.header_eol = lines[0]
        self.eol = self.header_eol or "\n"  # for a line that had none (a header-only file)
        self.header = next(csv.reader([self.header_raw]))
        for col in ("frame", "command"):
            if col not in self.header:
                raise UserError("%s: header lacks the %s column: is this a recorded run?" % (self.path, col))
        self.i_frame, self.i_cmd = self.header.index("frame"), self.header.index("command")
        self.lines: List[_Line] = []
        for raw, eol in lines[1:]:
            cells = next(csv.reader([raw]), None) if raw.strip() else None
            frame = None
            if cells is not None and len(cells) == len(self.header):
                try:
                    frame = int(cells[self.i_frame])
                except ValueError:
                    frame = None
            self.lines.append(_Line(raw, cells if frame is not None else None, frame, eol or self.eol))
        self.changed = 0

    def rows(self) -> List[_Line]:
        return [ln for ln in self.lines if ln.frame is not None]

    def command_of(self, ln: _Line) -> Optional[int]:
        text = ln.cells[self.i_cmd].strip()
        try:
            return int(text) if text else None
        except ValueError:
            return None

    def set_command(self, ln: _Line, code: Optional[int]) -> bool:
        new = "" if code is None else str(int(code))
        if ln.cells[self.i_cmd] == new:
            return False
        ln.cells[self.i_cmd] = new
        buf = io.StringIO()
        csv.writer(buf, lineterminator="").writerow(ln.cells)
        ln.raw = buf.getvalue()
        self.changed += 1
        return True

    def frame_range(self) -> Tuple[int, int]:
        frames = [ln.frame for ln in self.rows()]
        if not frames:
            raise UserError("%s has no rows: nothing to label" % self.path)
        return min(frames), max(frames)

    def saved_to(self) -> str:
        return str(self.path)

    def propose_from(self, route: str, vehicle: Optional[str], overwrite: bool) -> Dict[str, int]:
        return propose(self, route, vehicle, overwrite)

    def save(self) -> None:
        """Replace labels.csv atomically: a temporary file in the same folder, fsynced, then renamed over it.
        Any failure leaves the old file as it was and no temporary behind. A cut last row is not written."""
        body = "".join([self.header_raw, self.header_eol or self.eol] + [ln.raw + ln.eol for ln in self.lines])
        tmp = self.path.with_name("labels.csv.tmp")
        try:
            with open(tmp, "w", encoding="utf-8", newline="") as f:
                f.write(body)
                f.flush()
                os.fsync(f.fileno())
            os.replace(str(tmp), str(self.path))
        except OSError as exc:
            try:
                tmp.unlink()
            except OSError:
                pass
            raise UserError("%s: could not rewrite it (%s): free space or fix permissions; the file is unchanged"
                            % (self.path, exc.strerror or exc)) from None
        if self.cut_row is not None:
            log.warning("%s: the incomplete last row was dropped from the file", self.path)
            self.cut_row = None


def read_labels_text(path: Path) -> str:
    """labels.csv as text, or a one-line UserError for a file that is not UTF-8 text or cannot be read."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise UserError("%s: cannot read it (%s): check the file and its permissions" % (path, exc.strerror or exc)) from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise UserError("%s is not a text CSV file (byte %d is not UTF-8): restore it from the recording or a "
                        "backup" % (path, exc.start)) from None


def parse_range(text: str, first: int, last: int) -> Tuple[int, int]:
    """'120:180' (inclusive), '120', '120:' (to the end), ':50' -> (lo, hi)."""
    t = text.strip()
    try:
        if ":" in t:
            a, b = t.split(":", 1)
            lo = int(a) if a.strip() else first
            hi = int(b) if b.strip() else last
        else:
            lo = hi = int(t)
    except ValueError:
        raise UserError("frame range %r: use START:END (inclusive), START:, :END or one frame" % text) from None
    if lo > hi:
        raise UserError("frame range %r is empty (start after end): use START:END with START <= END" % text)
    return lo, hi


def command_ranges(entries: Sequence[Tuple[int, Optional[int]]]) -> List[Tuple[int, int, str]]:
    """Contiguous (first frame, last frame, command name) runs over (frame, code) pairs in file order."""
    out: List[Tuple[int, int, str]] = []
    for frame, code in entries:
        name = UNLABELLED if code is None else CommandCode(code).name if code in set(CommandCode) else str(code)
        if out and out[-1][2] == name:
            out[-1] = (out[-1][0], frame, name)
        else:
            out.append((frame, frame, name))
    return out


def _num(rec: Dict[str, str], key: str, default: float = math.nan) -> float:
    try:
        return float(rec.get(key, "") or default)
    except ValueError:
        return default


def propose(lf: LabelFile, route_path: str, vehicle: Optional[str], overwrite: bool) -> Dict[str, int]:
    """Fill commands from the route where the run has GPS; returns counts per outcome."""
    from inference.config import RouteConfig, load_vehicle_config
    from inference.route import load_route_source, replay

    cfg = load_vehicle_config(vehicle, []).route if vehicle else RouteConfig()
    source = load_route_source(route_path, None, cfg)
    rows = lf.rows()
    samples = []
    for ln in rows:
        rec = dict(zip(lf.header, ln.cells))
        samples.append((_num(rec, "lat_deg"), _num(rec, "lon_deg"), _num(rec, "speed_mps", 0.0),
                        _num(rec, "course_deg"), _num(rec, "t_s", 0.0)))
    if not any(math.isfinite(s[0]) and math.isfinite(s[1]) for s in samples):
        raise UserError("%s has no GPS positions (lat_deg/lon_deg empty): label it with --set instead" % lf.path)
    counts = {"proposed": 0, "kept": 0, "no_fix": 0}
    for ln, sample, cmd in zip(rows, samples, replay(source, samples)):
        if not (math.isfinite(sample[0]) and math.isfinite(sample[1])) or not cmd.valid or cmd.stop:
            counts["no_fix"] += 1
            continue
        if lf.command_of(ln) is not None and not overwrite:
            counts["kept"] += 1
            continue
        lf.set_command(ln, int(cmd.code))
        counts["proposed"] += 1
    return counts


def _thumb(reader: RunReader, frame: int, name: str) -> np.ndarray:
    img = cv2.imread(str(reader.frame_path(frame)), cv2.IMREAD_COLOR)
    if img is None:
        tile = np.full((THUMB_H, THUMB_W, 3), 40, np.uint8)
        cv2.putText(tile, "missing", (60, 60), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 255), 1, cv2.LINE_AA)
    else:
        tile = cv2.resize(img, (THUMB_W, THUMB_H), interpolation=cv2.INTER_AREA)
    colour = COMMAND_COLOURS.get(name, (255, 255, 255))
    cv2.rectangle(tile, (0, 0), (THUMB_W - 1, 18), colour, -1)
    cv2.putText(tile, "%d %s" % (frame, name), (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return tile


def write_sheets(lf: LabelFile, out_dir: Path) -> List[Path]:
    """One PNG per contiguous command range: up to SHEET_MAX frames spread evenly, each captioned."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError("--sheets %s: cannot create the folder (%s): give a writable folder"
                        % (out_dir, exc.strerror or exc)) from None
    if not os.access(str(out_dir), os.W_OK):
        raise UserError("--sheets %s: the folder is not writable: give a writable folder" % out_dir)
    rows = lf.rows()
    entries = [(ln.frame, lf.command_of(ln)) for ln in rows]
    written = []
    for lo, hi, name in command_ranges(entries):
        frames = [f for f, _ in entries if lo <= f <= hi]
        pick = [frames[int(round(i))] for i in np.linspace(0, len(frames) - 1, min(SHEET_MAX, len(frames)))]
        tiles = [_thumb(lf.reader, f, name) for f in pick]
        n_rows = int(math.ceil(len(tiles) / SHEET_COLS))
        sheet = np.full((30 + n_rows * THUMB_H, SHEET_COLS * THUMB_W, 3), 255, np.uint8)
        cv2.putText(sheet, "%s  frames %d-%d (%d frames, %d shown)  %s" % (name, lo, hi, len(frames), len(tiles),
                                                                          lf.reader.path.name),
                    (6, 21), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
        for k, tile in enumerate(tiles):
            r, c = divmod(k, SHEET_COLS)
            sheet[30 + r * THUMB_H:30 + (r + 1) * THUMB_H, c * THUMB_W:(c + 1) * THUMB_W] = tile
        path = out_dir / ("range_%06d-%06d_%s.png" % (lo, hi, name))
        try:
            ok = cv2.imwrite(str(path), sheet)
        except cv2.error:
            ok = False
        if not ok:
            raise UserError("%s: could not write the contact sheet: check the folder is writable" % path)
        written.append(path)
    return written


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="finetune label", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", help="recorded run folder (frames/, labels.csv, meta.json), or a selection file of "
                               "finetune select (its frames only, numbered 0..N-1)")
    p.add_argument("--set", nargs=2, action="append", default=[], metavar=("COMMAND", "RANGE"),
                   help="set COMMAND (FOLLOW/LEFT/RIGHT/STRAIGHT or 2..5) on frames RANGE, e.g. LEFT 120:180")
    p.add_argument("--clear", action="append", default=[], metavar="RANGE", help="unlabel frames RANGE")
    p.add_argument("--propose", metavar="ROUTE", help="propose commands from this route file and the run's GPS")
    p.add_argument("--vehicle", help="vehicle config whose [route] settings --propose uses (default: built-in)")
    p.add_argument("--overwrite", action="store_true", help="--propose also replaces existing labels")
    p.add_argument("--list-unlabelled", action="store_true", help="print the unlabelled frame ranges")
    p.add_argument("--sheets", nargs="?", const="", default=None, metavar="DIR",
                   help="write a contact sheet PNG per command range (default DIR: RUN/contact_sheets)")
    p.add_argument("--dry-run", action="store_true", help="report what would change; write nothing")
    p.add_argument("-v", "--verbose", action="count", default=0)
    return p


def main(argv: List[str], open_labels=None) -> int:
    """``open_labels(path)``: what to edit (default LabelFile; ``finetune label`` passes
    finetune.selection.open_labels, which also opens a selection's frames of several runs)."""
    from inference.cliutil import setup_logging

    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    lf = (open_labels or LabelFile)(Path(args.run))
    first, last = lf.frame_range()
    rows = lf.rows()
    for code_text, rng in args.set:
        code = CommandCode.parse(code_text)
        lo, hi = parse_range(rng, first, last)
        hit = [ln for ln in rows if lo <= ln.frame <= hi]
        if not hit:
            raise UserError("--set %s %s: no frames in %d..%d (the run has %d..%d)" % (code_text, rng, lo, hi, first, last))
        n = sum(lf.set_command(ln, int(code)) for ln in hit)
        print("%s: frames %d-%d -> %s (%d rows changed)" % (lf.path.parent.name, lo, hi, code.name, n))
    for rng in args.clear:
        lo, hi = parse_range(rng, first, last)
        n = sum(lf.set_command(ln, None) for ln in rows if lo <= ln.frame <= hi)
        print("%s: frames %d-%d unlabelled (%d rows changed)" % (lf.path.parent.name, lo, hi, n))
    if args.propose:
        counts = lf.propose_from(args.propose, args.vehicle, args.overwrite)
        print("proposed from %s: %d rows labelled, %d already labelled kept, %d without fix/route" % (
            args.propose, counts["proposed"], counts["kept"], counts["no_fix"]))
    if lf.changed and not args.dry_run:
        lf.save()
        print("wrote %s (%d rows changed)" % (lf.saved_to(), lf.changed))
    elif lf.changed:
        print("dry run: %d rows would change; nothing written" % lf.changed)
    entries = [(ln.frame, lf.command_of(ln)) for ln in rows]
    if args.list_unlabelled:
        unl = [(lo, hi) for lo, hi, name in command_ranges(entries) if name == UNLABELLED]
        n = sum(1 for _, c in entries if c is None)
        print("unlabelled: %d of %d frames%s" % (n, len(entries), (": " + ", ".join(
            "%d:%d" % r for r in unl)) if unl else ""))
    if args.sheets is not None:
        out = Path(args.sheets) if args.sheets else lf.reader.path / "contact_sheets"
        if args.dry_run:
            print("dry run: contact sheets not written")
        else:
            paths = write_sheets(lf, out)
            print("wrote %d contact sheets to %s" % (len(paths), out))
    if not (args.set or args.clear or args.propose or args.list_unlabelled or args.sheets is not None):
        for lo, hi, name in command_ranges(entries):
            print("%d:%d %s" % (lo, hi, name))
    return 0


__all__ = ("LabelFile", "parse_range", "command_ranges", "propose", "write_sheets", "main")
