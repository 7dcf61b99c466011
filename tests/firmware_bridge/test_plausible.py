"""Issue 17 item 7 (bridge parts): implausible GPS fixes and speeds are dropped at the boundary, and an
unsigned companion facing a signing autopilot is told about signing, not SYSID_MYGCS."""
import hashlib
import math

import pytest
from fb_peer import Rig

from firmware_bridge.errors import UserError
from firmware_bridge.plausible import MAX_GROUND_SPEED_MPS, position_ok, speed_ok


@pytest.mark.parametrize("lat, lon, ok", [(90.0, 180.0, True), (-90.0, -180.0, True), (90.0001, 0.0, False),
                                          (0.0, 180.0001, False), (214.7, 8.0, False), (math.nan, 8.0, False),
                                          (47.0, math.inf, False), (0.0, 0.0, True)])
def test_position_ok_boundaries(lat, lon, ok):
    assert position_ok(lat, lon) is ok


@pytest.mark.parametrize("v, ok", [(0.0, True), (MAX_GROUND_SPEED_MPS, True), (MAX_GROUND_SPEED_MPS + 0.01, False),
                                   (463.0, False), (-0.1, False), (math.nan, False)])
def test_speed_ok_boundaries(v, ok):
    assert speed_ok(v) is ok


def test_fix_at_lat_214_is_not_accepted(rig):
    good = rig.link.telemetry()
    assert good.has_fix and abs(good.lat_deg + 35.363261) < 1e-6
    rig.ap.pos["lat"] = rig.ap.gps["lat"] = 2147000000  # 214.7 deg
    rig.pump(0.5)
    t = rig.link.telemetry()
    assert abs(t.lat_deg + 35.363261) < 1e-6  # the last plausible position, ageing
    assert (t.t_mono_ns - t.position_t_ns) / 1e9 >= 0.45
    assert (t.t_mono_ns - t.gps_t_ns) / 1e9 >= 0.45
    assert rig.link.stats().implausible_values > 0


def test_463_mps_is_not_accepted(rig):
    rig.ap.pos["vx"] = rig.ap.pos["vy"] = 32767  # cm/s, int16: 463 m/s over ground
    rig.ap.gps["vel"] = 46300
    rig.pump(0.6)
    t = rig.link.telemetry()
    assert t.ground_speed_mps < 2.0
    assert (t.t_mono_ns - t.velocity_t_ns) / 1e9 >= 0.5  # stale: the drive loop's fast path goes neutral
    rig.ap.pos["vx"], rig.ap.pos["vy"] = 100, 150
    rig.ap.gps["vel"] = 100
    rig.pump(0.2)
    t = rig.link.telemetry()
    assert t.ground_speed_mps == pytest.approx(math.hypot(1.0, 1.5)) and t.t_mono_ns - t.velocity_t_ns < 2e8


def test_signed_autopilot_unsigned_companion_blames_signing():
    r = Rig(peer_kw=dict(key=hashlib.sha256(b"branchpilot test").digest()))
    with pytest.raises(UserError) as exc:
        r.link.connect(timeout_s=3.0)
    msg = str(exc.value)
    assert "signs its MAVLink" in msg and "link.signing_key_file" in msg
    assert "did not answer a read of SYSID_MYGCS" not in msg
