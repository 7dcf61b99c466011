"""ArduPilot parameter files as Mission Planner and QGroundControl save them (``.parm``).

One parser for the whole project: the preflight checks the truck's Pixhawk against the companion file,
and the simulated autopilot loads the same file, so the tests run with what the truck gets.
Format: ``NAME,VALUE`` or ``NAME VALUE`` per line (tabs allowed), ``#`` starts a comment.
"""
import math
from pathlib import Path
from typing import Dict, List, Tuple, Union

from firmware_bridge.errors import UserError

PARAM_ID_LEN = 16  # MAVLink param_id is char[16]


def parse_parm(text: str, where: str = "<parm>") -> List[Tuple[int, str, float]]:
    """(line number, NAME, value) for each assignment; UserError naming the line on a malformed one."""
    out = []
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.replace(",", " ").replace("\t", " ").split()
        if len(parts) != 2:
            raise UserError("%s:%d: expected NAME,VALUE, got %r: fix the line" % (where, lineno, raw.strip()))
        name, value_text = parts
        try:
            value = float(value_text)
        except ValueError:
            raise UserError("%s:%d: %s: value %r is not a number: fix the line"
                            % (where, lineno, name, value_text)) from None
        if not math.isfinite(value) or len(name) > PARAM_ID_LEN:
            raise UserError("%s:%d: %s=%r is not a valid parameter: fix the line" % (where, lineno, name, value_text))
        out.append((lineno, name.upper(), value))
    return out


def read_parm_text(path: Union[str, Path]) -> str:
    """The text of a .parm file; UserError naming the file (and the line of a byte that is not UTF-8)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise UserError("%s: cannot read parameter file (%s): give a .parm path" % (p, exc.strerror or exc)) from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise UserError("%s:%d: not a text parameter file (byte 0x%02x is not UTF-8): save it as plain text "
                        "(ASCII/UTF-8) from the ground station" % (p, line, data[exc.start])) from None


def load_parm(path: Union[str, Path]) -> Dict[str, float]:
    """NAME -> value of a .parm file (the last assignment wins, as when the GCS loads it)."""
    return {name: value for _, name, value in parse_parm(read_parm_text(path), str(path))}


def companion_parm_path() -> Path:
    """deploy/ardupilot/rover-companion.parm beside the packages (source tree or installed)."""
    return Path(__file__).resolve().parent.parent / "deploy" / "ardupilot" / "rover-companion.parm"
