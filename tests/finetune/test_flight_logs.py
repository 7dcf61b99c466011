"""``finetune import VIDEO --log LOG`` on the logs the real firmware wrote (tests/data/ardurover/: ArduRover 4.7
SITL booted with its GPS off; a MAVProxy .tlog and the firmware's .BIN of one flight): frames from before the
3D fix get no position (never 0, 0, never interpolated towards it), frames while the autopilot drove (HOLD)
are dropped, frames under a companion's RC override are the policy's, and ``finetune label --propose``
labels the rest without an "off route" thousands of km long. The reference facts come from pymavlink
directly, not from the code under test."""
import logging
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from pymavlink import DFReader, mavutil

from finetune.cli import main as cli_main
from inference.recording import RunReader

DATA = Path(__file__).resolve().parents[1] / "data" / "ardurover"
TLOG, BIN = DATA / "ardurover_prefix.tlog", DATA / "ardurover_prefix.BIN"
HOME = (-35.363261, 149.165230)
FPS = 5.0
HOLD = 4


def _metres(lat, lon, ref=HOME):
    dn = (lat - ref[0]) * 111_320.0
    de = (lon - ref[1]) * 111_320.0 * math.cos(math.radians(ref[0]))
    return math.hypot(dn, de)


def _video(path: Path, seconds: float) -> Path:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (64, 48))
    assert w.isOpened()
    rng = np.random.default_rng(0)
    for _ in range(int(seconds * FPS)):
        w.write((rng.random((48, 64, 3)) * 255).astype(np.uint8))
    w.release()
    return path


def _tlog_facts():
    """(first RC time, first 3D fix time, [(t, mode)] of the autopilot's heartbeats, RC samples)."""
    conn = mavutil.mavlink_connection(str(TLOG))
    fix_t, modes, rc = None, [], []
    while True:
        m = conn.recv_match(type=["GPS_RAW_INT", "HEARTBEAT", "RC_CHANNELS"], blocking=False)
        if m is None:
            break
        if m.get_type() == "GPS_RAW_INT" and m.fix_type >= 3 and fix_t is None:
            fix_t = m._timestamp
        elif m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and m.autopilot != 8:
            modes.append((m._timestamp, m.custom_mode))
        elif m.get_type() == "RC_CHANNELS":
            rc.append((m._timestamp, m.chan1_raw, m.chan3_raw, m.chan7_raw))
    return rc[0][0], fix_t, modes, rc


def _bin_facts():
    r = DFReader.DFReader_binary(str(BIN))
    fix_t, modes, rc = None, [], []
    while True:
        m = r.recv_match(type=["GPS", "MODE", "RCIN"])
        if m is None:
            break
        if m.get_type() == "GPS" and m.Status >= 3 and fix_t is None:
            fix_t = m._timestamp
        elif m.get_type() == "MODE":
            modes.append((m._timestamp, m.ModeNum))
        elif m.get_type() == "RCIN":
            rc.append((m._timestamp, m.C1, m.C3, m.C7))
    return rc[0][0], fix_t, modes, rc


def _intervals(modes, mode):
    """[start, end) times during which ``mode`` was in force (from mode samples in time order)."""
    out = []
    for (t, m), nxt in zip(modes, modes[1:] + [(math.inf, None)]):
        if m == mode and (not out or out[-1][1] != t):
            out.append((t, nxt[0]))
    merged = []
    for a, b in out:
        if merged and merged[-1][1] >= a:
            merged[-1] = (merged[-1][0], max(b, merged[-1][1]))
        else:
            merged.append((a, b))
    return merged


@pytest.mark.parametrize("log_path,facts", [(TLOG, _tlog_facts), (BIN, _bin_facts)], ids=["tlog", "bin"])
def test_import_from_a_real_flight_log(tmp_path, capsys, log_path, facts):
    t0, fix_t, modes, rc = facts()
    video = _video(tmp_path / "drive.mp4", rc[-1][0] - t0)
    out = tmp_path / "run"
    assert cli_main(["import", str(video), "--log", str(log_path), "--vehicle", "maxx", "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert "without a GPS fix (no position)" in said and "mode where the autopilot drove" in said
    rows = RunReader(out).rows
    assert len(rows) > 100
    t_abs = [t0 + r.t_s for r in rows]
    # Before the 3D fix: no position at all (the autopilot sent 0, 0 there).
    before = [r for r, t in zip(rows, t_abs) if t < fix_t]
    assert len(before) >= 30 and all(math.isnan(r.lat_deg) and math.isnan(r.course_deg) for r in before)
    fixed = [r for r in rows if math.isfinite(r.lat_deg)]
    assert len(fixed) > 0.6 * len(rows)
    assert max(_metres(r.lat_deg, r.lon_deg) for r in fixed) < 200.0  # none at 0,0, none half-way to it
    # HOLD (the mode switch): the autopilot drove; those frames are gone.
    holds = [iv for iv in _intervals(modes, HOLD) if iv[0] > fix_t]
    assert holds and not any(a <= t < b for t in t_abs for a, b in holds)
    # Under the companion's override (autonomy switch high) the RC inputs are the policy's commands.
    override = [t for t, _, _, c7 in rc if c7 >= 1700]
    policy = [r for r, t in zip(rows, t_abs) if override[0] + 0.3 < t < override[-1] - 0.3]
    assert policy and all(r.source == "policy" for r in policy)
    assert all(r.steer == pytest.approx(-0.5, abs=0.01) and r.throttle == pytest.approx(0.25, abs=0.01)
               for r in policy)  # 1300 / 1600 us on maxx's 1100-1500-1900 calibration
    assert sum(r.source == "human" for r in rows) > 0.7 * len(rows)
    meta = RunReader(out).meta
    assert meta["import_format"] == ("video_tlog" if log_path == TLOG else "video_dataflash")


def test_label_propose_on_a_run_with_a_prefix_period(tmp_path, capsys, caplog):
    t0, _, _, rc = _tlog_facts()
    video = _video(tmp_path / "drive.mp4", rc[-1][0] - t0)
    run = tmp_path / "run"
    assert cli_main(["import", str(video), "--log", str(TLOG), "--out", str(run)]) == 0
    rows = RunReader(run).rows
    fixed = [r for r in rows if math.isfinite(r.lat_deg)]
    # A route along the driven path: its first and last fix, and one beyond.
    a, b = fixed[0], fixed[-1]
    route = tmp_path / "route.csv"
    route.write_text("%.7f,%.7f\n%.7f,%.7f\n%.7f,%.7f\n" % (a.lat_deg, a.lon_deg, b.lat_deg, b.lon_deg,
                                                        2 * b.lat_deg - a.lat_deg, 2 * b.lon_deg - a.lon_deg))
    capsys.readouterr()
    with caplog.at_level(logging.WARNING):
        assert cli_main(["label", str(run), "--propose", str(route)]) == 0
    said = capsys.readouterr().out
    labelled = int(said.split(" rows labelled")[0].rsplit(" ", 1)[1])
    without = int(said.split(" without fix/route")[0].rsplit(" ", 1)[1])
    assert labelled > 0 and without >= len(rows) - len(fixed)
    far = [r.getMessage() for r in caplog.records if "off route" in r.getMessage()]
    assert not any(float(msg.split("off route: ")[1].split(" m")[0]) > 1000 for msg in far), far
    labels = RunReader(run).rows
    assert all(r.command is None for r in labels if math.isnan(r.lat_deg))


def _text_log(path: Path, keep) -> Path:
    """The firmware's .BIN as a text dataflash log (Mission Planner's "convert .bin to .log" layout: FMT
    lines, then one comma-separated line per message), messages of ``keep`` only."""
    r = DFReader.DFReader_binary(str(BIN))
    lines = []
    while True:
        m = r.recv_match(type=list(keep | {"FMT"}))
        if m is None:
            break
        kind = m.get_type()
        if kind not in keep | {"FMT"} or (kind == "FMT" and m.Name not in keep | {"FMT"}):
            continue
        values = [getattr(m, f) for f in m.get_fieldnames()]
        lines.append(", ".join([kind] + [("%.7f" % v if isinstance(v, float) else str(v)) for v in values]))
    path.write_text("\n".join(lines) + "\n")
    return path


def test_text_dataflash_log_imports_like_the_bin(tmp_path):
    """No Mission Planner on this machine: the text form is written here; what it carries is the firmware's."""
    text = _text_log(tmp_path / "00000001.log", {"GPS", "RCIN", "MODE"})
    t0, _, _, rc = _bin_facts()
    video = _video(tmp_path / "drive.mp4", rc[-1][0] - t0)
    runs = {}
    for name, log_path in (("bin", BIN), ("log", text)):
        assert cli_main(["import", str(video), "--log", str(log_path), "--out", str(tmp_path / name)]) == 0
        runs[name] = RunReader(tmp_path / name).rows
    assert len(runs["bin"]) == len(runs["log"]) > 100
    for x, y in zip(runs["bin"], runs["log"]):
        assert (x.t_s, x.source) == (y.t_s, y.source)
        assert x.steer == pytest.approx(y.steer, abs=1e-4)
        assert (math.isnan(x.lat_deg) and math.isnan(y.lat_deg)) or x.lat_deg == pytest.approx(y.lat_deg, abs=1e-6)


def test_a_log_of_another_kind_is_one_line(tmp_path, capsys):
    video = _video(tmp_path / "drive.mp4", 4.0)
    junk = tmp_path / "flight.BIN"
    junk.write_bytes(bytes(range(256)) * 8)
    assert cli_main(["import", str(video), "--log", str(junk), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert "flight.BIN" in err and "RC_CHANNELS" not in err
    assert not (tmp_path / "o").exists()


def test_a_log_without_gps_time_counts_from_boot(tmp_path, capsys):
    """RCIN and MODE without GPS: times are seconds since boot; a Unix --video-start is refused, none works."""
    text = _text_log(tmp_path / "nogps.log", {"RCIN", "MODE"})
    video = _video(tmp_path / "drive.mp4", 4.0)
    assert cli_main(["import", str(video), "--log", str(text), "--video-start", "1798200000",
                     "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "no GPS time" in err and "seconds since boot" in err and len(err.strip().splitlines()) == 1
    assert cli_main(["import", str(video), "--log", str(text), "--out", str(tmp_path / "o")]) == 0
    rows = RunReader(tmp_path / "o").rows
    assert len(rows) >= 3 * FPS and all(math.isnan(r.lat_deg) for r in rows)  # the first 0.3 s were HOLD
