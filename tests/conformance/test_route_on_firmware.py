"""Issue #16, "Done when" 2 and item 4, against the real firmware (ardurover --model rover):
a mission whose WP1 is 40 m north of home with a right turn there; `drive --model M --mavlink tcp:...` with
no --route (maxx.toml's route.source = autopilot) drives the first leg engaged and gives RIGHT before WP1.

The model is tests/data/probe_cil.onnx: steer = 2 * mean(frame) - 1 + 0.1 * (command - 2), gas 0.4; on the
mid-grey folder camera it drives straight on FOLLOW and steers right on RIGHT (the route, the engagement and
the command reaching the model are under test, not driving skill). The radio holds MANUAL (ch8 low) and
the autonomy switch on (ch7 high); a ground station on SERIAL0 uploads the mission and arms.
"""
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from real_firmware import HOME, Firmware, find_ardurover, skip_reason

cv2 = pytest.importorskip("cv2")
np = pytest.importorskip("numpy")
BIN = find_ardurover()
pytestmark = [pytest.mark.e2e, pytest.mark.skipif(BIN is None, reason=skip_reason())]
ROOT = Path(__file__).resolve().parents[2]
MODEL = ROOT / "tests" / "data" / "probe_cil.onnx"
FPS = 20.0
DURATION_S = 40.0


def _offset(lat, lon, north_m, east_m):
    dlat = math.degrees(north_m / 6378137.0)
    dlon = math.degrees(east_m / (6378137.0 * math.cos(math.radians(lat))))
    return lat + dlat, lon + dlon


def _frames(folder: Path, n: int) -> Path:
    folder.mkdir()
    img = np.full((480, 640, 3), 128, np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    for i in range(n):
        (folder / f"{i:05d}.jpg").write_bytes(buf.tobytes())
    return folder


def _enu(lat, lon):
    return (math.radians(lon - HOME[1]) * 6378137.0 * math.cos(math.radians(HOME[0])),
            math.radians(lat - HOME[0]) * 6378137.0)


def test_drive_without_route_drives_the_first_leg_and_says_right_before_wp1(tmp_path):
    from pymavlink import mavutil

    m = mavutil.mavlink
    lat0, lon0 = HOME[0], HOME[1]
    wp1 = _offset(lat0, lon0, 40.0, 0.0)
    wp2 = _offset(lat0, lon0, 40.0, 30.0)
    camera = _frames(tmp_path / "cam", int(FPS * (DURATION_S + 10)))
    # The truck's radio calibration (docs/hardware.md section 4) = maxx.toml's, which drive runs with here;
    # ArduPilot's SITL defaults calibrate 1000..2000 instead, which the actuation echo rightly refuses (+0.40
    # sent arrives as +0.32).
    from inference.config import load_vehicle_config

    ch = load_vehicle_config("maxx").channels
    cal = tmp_path / "radio-calibration.parm"
    cal.write_text("".join("RC%d_MIN,%d\nRC%d_TRIM,%d\nRC%d_MAX,%d\n" % (c.channel, c.pwm_min, c.channel, c.pwm_trim,
                                                                       c.channel, c.pwm_max)
                           for c in (ch.steering, ch.throttle)))
    with Firmware(BIN, extra_defaults=[cal]) as fw:
        assert fw.wait_gps(60.0), "no GPS fix from the firmware"
        assert fw.upload_mission([(m.MAV_CMD_NAV_WAYPOINT, lat0, lon0), (m.MAV_CMD_NAV_WAYPOINT, *wp1),
                                  (m.MAV_CMD_NAV_WAYPOINT, *wp2)]) == m.MAV_MISSION_ACCEPTED
        fw.radio.set(8, 1100)  # MODE1 = MANUAL
        fw.radio.set(7, 1900)  # autonomy switch on
        assert fw.command(m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0) == m.MAV_RESULT_ACCEPTED
        assert fw.arm(True), "the firmware did not arm"
        run_log = tmp_path / "drive.jsonl"
        cmd = [sys.executable, "-m", "branchpilot.drive", "--model", str(MODEL), "--mavlink", f"tcp:127.0.0.1:{fw.serial2}",
               "--camera", str(camera), "--camera-fps", str(FPS), "--duration", str(DURATION_S),
               "--run-log", str(run_log), "--set", "policy.providers=[\"CPUExecutionProvider\"]",
               "--set", "loop.realtime_priority=0"]
        proc = subprocess.run(cmd, cwd=str(ROOT), capture_output=True, text=True, timeout=DURATION_S + 60,
                              env={**__import__("os").environ, "PYTHONPATH": str(ROOT)})
        (tmp_path / "drive.err").write_text(proc.stderr)
        assert proc.returncode == 0, proc.stderr[-2000:]
    assert "cmd FOLLOW (turn in" in proc.stderr  # no --route given: the route came from the autopilot's mission
    rows = [json.loads(line) for line in run_log.read_text().splitlines()]
    engaged = [r for r in rows if r["sent"]["engaged"]]
    assert engaged, "never engaged: " + proc.stderr[-1500:]
    pos = [(_enu(r["lat_deg"], r["lon_deg"]), r) for r in engaged if r["lat_deg"] is not None]
    # the first leg, engaged: from near home to near WP1, and no route stop on it
    north = [p[0][1] for p in pos]
    assert min(north) < 5.0 and max(north) > 30.0, (min(north), max(north))
    first_leg = [r for (e, n), r in pos if n < 40.0 - 2.0]
    assert not any("route stop" in (r["reason"] or "") for r in first_leg)
    # RIGHT (4) before WP1, about turn_lead_m (8 m) before it
    right = [(e, n) for (e, n), r in pos if r["command"] == 4]
    assert right, "no RIGHT command while engaged"
    assert right[0][1] < 40.0 and right[0][1] == pytest.approx(32.0, abs=3.0)
