"""firmware_bridge.tlog_reader on the logs the real firmware wrote (tests/data/ardurover/: ArduRover 4.7 SITL
booted with its GPS off, a MAVProxy .tlog and the firmware's own dataflash .BIN of the same flight): positions
count only with a 3D fix, modes and RC inputs come back in order, a file that is no log is one line. The
reference facts are read here with pymavlink directly, not through the reader under test."""
import math
from pathlib import Path

import pytest
from pymavlink import DFReader, mavutil

from firmware_bridge.errors import UserError
from firmware_bridge.tlog_reader import read_flight_log

DATA = Path(__file__).resolve().parents[1] / "data" / "ardurover"
TLOG, BIN = DATA / "ardurover_prefix.tlog", DATA / "ardurover_prefix.BIN"
HOME = (-35.363261, 149.165230)  # make_logs.py's --home (ArduPilot's CMAC test site)
MANUAL, HOLD, INITIALISING = 0, 4, 16


def _metres(lat, lon):
    dn = (lat - HOME[0]) * 111_320.0
    de = (lon - HOME[1]) * 111_320.0 * math.cos(math.radians(HOME[0]))
    return math.hypot(dn, de)


def _tlog_first_fix_s() -> float:
    conn = mavutil.mavlink_connection(str(TLOG))
    while True:
        m = conn.recv_match(type="GPS_RAW_INT", blocking=False)
        assert m is not None, "the tlog has no 3D fix"
        if m.fix_type >= 3:
            return m._timestamp


def _bin_gps():
    r = DFReader.DFReader_binary(str(BIN))
    out = []
    while True:
        m = r.recv_match(type="GPS")
        if m is None:
            return out
        out.append((m._timestamp, m.Status, m.Lat, m.Lng))


def test_tlog_positions_before_the_3d_fix_are_nan_never_0_0():
    log = read_flight_log(TLOG)
    fix_t = _tlog_first_fix_s()
    assert log.kind == "tlog" and log.fix_reported and log.unix_time
    before = [p for p in log.positions if p.t_unix_s < fix_t]
    assert len(before) >= 30  # ~10 s of GLOBAL_POSITION_INT at 4 Hz, sent at lat/lon 0, 0
    assert all(math.isnan(p.lat_deg) and math.isnan(p.speed_mps) for p in before)
    fixed = [p for p in log.positions if math.isfinite(p.lat_deg)]
    assert len(fixed) == log.fixed_positions >= 100
    assert max(_metres(p.lat_deg, p.lon_deg) for p in fixed) < 200.0  # all at the test site, none at 0, 0
    assert [m.mode for m in log.modes] == [INITIALISING, HOLD, MANUAL, HOLD, MANUAL]
    assert len(log.rc) >= 150 and all(len(r.pwm) >= 8 for r in log.rc)
    # The companion's RC_CHANNELS_OVERRIDE shows in RC_CHANNELS, with the autonomy switch high.
    assert any(r.pwm[0] == 1300 and r.pwm[2] == 1600 and r.pwm[6] == 1900 for r in log.rc)


def test_dataflash_bin_gps_status_rcin_and_mode():
    log = read_flight_log(BIN)
    gps = _bin_gps()
    fix_t = min(t for t, status, _, _ in gps if status >= 3)
    assert log.kind == "dataflash" and log.unix_time
    assert len(log.positions) == len(gps)
    for p, (t, status, lat, lon) in zip(log.positions, gps):
        assert p.t_unix_s == pytest.approx(t)
        if status < 3:
            assert math.isnan(p.lat_deg)
        else:
            assert p.lat_deg == pytest.approx(lat) and p.lon_deg == pytest.approx(lon)
    # Status 1 (no fix) came with a position 40 km away (-35.0, 147.6): never a position here.
    assert any(status == 1 and abs(lon - 147.62) < 0.01 for _, status, _, lon in gps)
    assert all(p.t_unix_s >= fix_t for p in log.positions if math.isfinite(p.lat_deg))
    assert [m.mode for m in log.modes] == [HOLD, MANUAL, HOLD, MANUAL]
    span = log.rc[-1].t_unix_s - log.rc[0].t_unix_s
    assert len(log.rc) / span == pytest.approx(10.0, rel=0.05)  # RCIN at 10 Hz
    assert any(r.pwm[0] == 1300 and r.pwm[2] == 1600 and r.pwm[6] == 1900 for r in log.rc)


def test_the_tlog_and_the_bin_of_one_flight_share_a_clock():
    """The .BIN's times are TimeUS on its GPS clock; the tlog's the ground station's wall clock."""
    tlog, df = read_flight_log(TLOG), read_flight_log(BIN)
    hold_t = [m.t_unix_s for m in tlog.modes if m.mode == HOLD][-1]
    hold_d = [m.t_unix_s for m in df.modes if m.mode == HOLD][-1]
    assert abs(hold_t - hold_d) < 2.0  # the tlog sees the change at the next 1 Hz HEARTBEAT


def test_a_file_that_is_no_flight_log_is_one_line(tmp_path):
    junk = tmp_path / "notes.bin"
    junk.write_bytes(b"hello, this is not a log\n" * 40)
    with pytest.raises(UserError, match="no MAVLink messages in it"):
        read_flight_log(junk)
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    with pytest.raises(UserError, match="is empty"):
        read_flight_log(empty)
    cut = tmp_path / "cut.BIN"
    cut.write_bytes(BIN.read_bytes()[:5000])  # the first FMT messages only
    with pytest.raises(UserError, match="without RCIN, GPS or MODE"):
        read_flight_log(cut)
    with pytest.raises(UserError, match="no such log"):
        read_flight_log(tmp_path / "missing.tlog")


def test_modes_are_read_from_an_ardupilot_rover_only(tmp_path):
    """custom_mode numbers are ArduPilot Rover's: a PX4 vehicle's (MANUAL = 1 << 16), a ground station's or
    an ArduCopter's heartbeat says nothing about them."""
    import struct

    from firmware_bridge.mavlink_helpers import new_codec

    class Sink:
        buf = b""

        def write(self, b):
            self.buf += b

    frames = b""
    m = mavutil.mavlink
    for k, (sysid, comp, mav_type, autopilot, mode) in enumerate([
            (1, 1, m.MAV_TYPE_GROUND_ROVER, m.MAV_AUTOPILOT_PX4, 1 << 16),
            (255, 190, m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0),
            (2, 1, m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_ARDUPILOTMEGA, 5),
            (3, 1, m.MAV_TYPE_GROUND_ROVER, m.MAV_AUTOPILOT_ARDUPILOTMEGA, HOLD)]):
        sink = Sink()
        new_codec(sink, sysid, comp).heartbeat_send(mav_type, autopilot, 0, mode, 0)
        frames += struct.pack(">Q", int((1765000000.0 + k) * 1e6)) + sink.buf
    path = tmp_path / "mixed.tlog"
    path.write_bytes(frames)
    log = read_flight_log(path)
    assert [(s.mode, s.t_unix_s) for s in log.modes] == [(HOLD, pytest.approx(1765000003.0))]
