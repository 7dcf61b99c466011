"""sitl.ardupilot without the firmware: the JSON physics codec, frames, servo mapping, instance ports, errors."""
import json
import math
import socket
import struct

import pytest

from firmware_bridge.errors import UserError
from sitl import ardupilot as ap
from sitl.params import default_parm_file
from sitl.vehicle import VehicleState
from sitl.world import load_town


def test_servo_packet_round_trip_and_junk():
    fr = ap.ServoFrame(frame_rate=200, frame_count=7, pwm=tuple(range(1000, 1016)))
    raw = ap.encode_servos(fr)
    assert len(raw) == 40 and struct.unpack_from("<H", raw)[0] == 18458  # <HHI16H, magic first
    assert ap.decode_servos(raw) == fr
    assert ap.decode_servos(raw[:-2]) is None  # wrong size
    assert ap.decode_servos(struct.pack("<HHI16H", 29569, 200, 7, *range(16))) is None  # 32-channel magic
    assert ap.decode_servos(b"\n{}\n") is None


def test_state_json_is_compact_between_newlines_with_the_mandatory_fields():
    raw = ap.encode_state(12.5, (0, 0, 0.1), (0.2, 0, -9.80665), (1, 2, 0), (0.5, 0, 0), (0, 0, 1.0))
    assert raw.startswith(b"\n") and raw.endswith(b"\n") and b" " not in raw  # with spaces it is ignored
    d = json.loads(raw.decode())
    assert d["timestamp"] == 12.5 and d["imu"]["gyro"] == [0, 0, 0.1] and d["imu"]["accel_body"][2] == -9.80665
    assert d["position"] == [1, 2, 0] and d["velocity"] == [0.5, 0, 0] and d["attitude"] == [0, 0, 1.0]
    assert ap.decode_state(raw) == d


@pytest.fixture(scope="module")
def town():
    return load_town("town1")


def _frame(town, **kw):
    off = ap.GeoOffset(town.frame, town.home_lat_deg, town.home_lon_deg)
    return ap.decode_state(ap.vehicle_state_frame(VehicleState(**kw), off, 3.0))


def test_enu_truck_becomes_ned_body_frd(town):
    # Driving north (ENU yaw 90 deg) at 2 m/s: NED velocity north, heading 0, gravity on body z.
    d = _frame(town, yaw_rad=math.pi / 2, speed_mps=2.0)
    assert d["velocity"] == pytest.approx([2.0, 0.0, 0.0], abs=1e-6)
    assert d["attitude"] == pytest.approx([0.0, 0.0, 0.0], abs=1e-6)
    assert d["imu"]["accel_body"] == pytest.approx([0.0, 0.0, -9.80665])
    # Driving east (ENU yaw 0) and turning left (ENU yaw rate +): heading 90 deg, NED yaw rate negative,
    # centripetal acceleration to the left (body -y), longitudinal acceleration on body x.
    d = _frame(town, yaw_rad=0.0, speed_mps=2.0, yaw_rate_rad_s=0.5, accel_mps2=1.0)
    assert d["velocity"] == pytest.approx([0.0, 2.0, 0.0], abs=1e-6)
    assert d["attitude"][2] == pytest.approx(math.pi / 2)
    assert d["imu"]["gyro"] == pytest.approx([0.0, 0.0, -0.5])
    assert d["imu"]["accel_body"] == pytest.approx([1.0, -1.0, -9.80665])
    # Driving south-west (ENU yaw -135 deg): compass 225 deg, sent as yaw in (-pi, pi].
    d = _frame(town, yaw_rad=math.radians(-135.0))
    assert d["attitude"][2] == pytest.approx(math.radians(225.0 - 360.0))
    # Driving north-west (ENU yaw 135 deg): compass 315 deg = -45 deg.
    assert _frame(town, yaw_rad=math.radians(135.0))["attitude"][2] == pytest.approx(math.radians(-45.0))


def test_positions_land_on_our_latitude_longitude_through_ardupilots_offset(town):
    home_lat, home_lon = town.frame.to_geodetic(20.0, -10.0)[:2]
    off = ap.GeoOffset(town.frame, home_lat, home_lon)
    assert off.ned(20.0, -10.0) == pytest.approx((0.0, 0.0), abs=1e-6)
    for x, y in ((150.0, 80.0), (-300.0, 240.0)):
        n, e = off.ned(x, y)
        # ArduPilot's Location::offset (spherical earth, longitude scaled at the mid latitude):
        lat = home_lat + n / ap.LATLON_TO_M
        lon = home_lon + e / (ap.LATLON_TO_M * math.cos(math.radians(0.5 * (home_lat + lat))))
        want = town.frame.to_geodetic(x, y)[:2]
        assert (lat, lon) == pytest.approx(want, abs=1e-9)  # ~0.1 mm
        assert math.hypot(n, e) == pytest.approx(math.hypot(x - 20.0, y + 10.0), rel=5e-3)


def test_servo_map_from_our_parm_file():
    params = ap.merged_params([default_parm_file()])
    m = ap.ServoMap.from_params(params)
    assert (m.steer.channel, m.throttle.channel) == (1, 3)  # SERVO1_FUNCTION 26, SERVO3_FUNCTION 70
    pwm = [0] * 16
    pwm[0], pwm[2] = m.steer.pwm_max, m.throttle.pwm_min
    assert m.actuators(pwm) == (1.0, -1.0)  # high steering PWM = right, low throttle = brake
    pwm[0], pwm[2] = m.steer.pwm_trim, 0  # an output that is off is neutral
    assert m.actuators(pwm) == (0.0, 0.0)
    swapped = dict(params, SERVO1_FUNCTION=70, SERVO3_FUNCTION=26, SERVO1_REVERSED=1, SERVO3_MIN=1000,
                   SERVO3_MAX=2000)
    m2 = ap.ServoMap.from_params(swapped)
    assert (m2.steer.channel, m2.throttle.channel) == (3, 1)
    pwm = [0] * 16
    pwm[2], pwm[0] = 2000, 1100
    assert m2.actuators(pwm) == (1.0, pytest.approx(1.0))  # SERVO1 reversed: its low PWM is forward


def test_instance_ports_and_probe_skip_a_taken_instance():
    p = ap.instance_ports(3)
    assert p == {"serial0": 5790, "serial1": 5792, "serial2": 5793, "rc": 5531, "physics": 9032}
    n = ap.find_free_instance(first=20)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", ap.instance_ports(n)["physics"]))  # held by "another run"
        assert not ap.instance_free(n)
        assert ap.find_free_instance(first=n) > n


def test_binary_lookup_errors(tmp_path, monkeypatch):
    with pytest.raises(UserError, match="no executable ardurover"):
        ap.find_binary(str(tmp_path / "nope"))
    monkeypatch.setenv("ARDUROVER", str(tmp_path / "missing"))
    with pytest.raises(UserError, match="ARDUROVER|ardurover"):
        ap.find_binary()


def test_cli_refuses_a_missing_firmware_in_one_line(tmp_path, capsys):
    from sitl.cli import main

    assert main(["run", "--ardupilot", str(tmp_path / "ardurover"), "--link", "udpout:127.0.0.1:9",
                 "--camera-port", "0", "--duration", "1"]) == 2
    err = capsys.readouterr().err
    assert "ardurover" in err and err.count("\n") == 1
