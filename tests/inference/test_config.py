import dataclasses

import pytest

from firmware_bridge.errors import UserError
from inference.config import VehicleConfig, load_vehicle_config, to_toml, vehicles_dir


def test_shipped_configs_load_and_round_trip(tmp_path):
    shipped = sorted(vehicles_dir().glob("*.toml"))
    assert {p.stem for p in shipped} >= {"maxx", "sim"}
    for p in shipped:
        cfg = load_vehicle_config(str(p))
        out = tmp_path / p.name
        out.write_text(to_toml(cfg))
        assert load_vehicle_config(str(out)) == cfg


def test_shipped_names_resolve():
    assert load_vehicle_config("maxx").name == "maxx"
    sim = load_vehicle_config("sim")
    assert sim.link.connection.startswith("udp:")
    assert sim.channels.steering.channel == 1 and sim.channels.throttle.channel == 3


def test_defaults_are_safe():
    cfg = VehicleConfig()
    assert cfg.limits.reverse_allowed is False
    assert 0 < cfg.limits.throttle_cap <= 1
    assert cfg.loop_rate_hz == cfg.camera.fps
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.name = "x"


def test_overrides():
    cfg = load_vehicle_config("maxx", ["limits.speed_limit_mps=2", "camera.source=/dev/video1",
                                       "channels.steering.reversed=true", 'link.allowed_modes=["MANUAL","ACRO"]'])
    assert cfg.limits.speed_limit_mps == 2.0
    assert cfg.camera.source == "/dev/video1"
    assert cfg.channels.steering.reversed is True
    assert cfg.link.allowed_modes == ("MANUAL", "ACRO")


def _write(tmp_path, text):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return str(p)


@pytest.mark.parametrize("text,needle", [
    ("[limits]\nspeed_limt_mps = 2\n", "unknown key limits.speed_limt_mps"),
    ("[limits]\nspeed_limit_mps = \"fast\"\n", "limits.speed_limit_mps: expected a number"),
    ("[limits]\nthrottle_cap = 1.5\n", "limits.throttle_cap: expected a value <= 1.0"),
    ("[channels.steering]\nchannel = 0\n", "channels.steering.channel: expected a value >= 1"),
    ("[channels.steering]\nreversed = 1\n", "channels.steering.reversed: expected true or false"),
    ("[link]\ncontrol_message = \"pwm\"\n", "link.control_message: expected one of rc_override, manual_control"),
    ("[link]\nallowed_modes = \"MANUAL\"\n", "link.allowed_modes: expected a list of string"),
    ("limits = 3\n", "limits: expected a table"),
    ("[limits\n", "invalid TOML"),
    ("[camera]\nwidth = 3.5\n", "camera.width: expected an integer"),
])
def test_bad_config_one_line_naming_file_and_key(tmp_path, text, needle):
    path = _write(tmp_path, text)
    with pytest.raises(UserError) as exc:
        load_vehicle_config(path)
    msg = str(exc.value)
    assert needle in msg
    assert path in msg
    assert "\n" not in msg


def test_missing_file_names_shipped(tmp_path):
    with pytest.raises(UserError, match="no such vehicle config.*maxx"):
        load_vehicle_config(str(tmp_path / "nope.toml"))


def test_binary_file(tmp_path):
    p = tmp_path / "x.toml"
    p.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(UserError, match="x.toml"):
        load_vehicle_config(str(p))


@pytest.mark.parametrize("item,needle", [
    ("limits.speed_limit_mps", "expected section.key=value"),
    ("limits.nope=1", "unknown key limits.nope"),
    ("camera.fps=-3", "camera.fps: expected a value >= 1.0"),
])
def test_bad_overrides(item, needle):
    with pytest.raises(UserError, match=needle):
        load_vehicle_config("sim", [item])


@pytest.mark.parametrize("text,needle", [
    ("[channels.throttle]\npwm_min = 1900\npwm_max = 1100\n", "bad.toml: channels.throttle.pwm_min: pwm_min 1900 "
     "is not below pwm_max 1100"),
    ("[channels.steering]\npwm_trim = 2000\n", "bad.toml: channels.steering.pwm_trim: pwm_trim 2000 is outside"),
    ("[channels.steering]\nchannel = 3\n", "bad.toml: channels.throttle.channel: steering and throttle are both "
     "on channel 3"),
    ("[channels]\nautonomy_switch_channel = 3\n", "bad.toml: channels.autonomy_switch_channel: channel 3 is also "
     "the throttle channel"),
    ("[channels]\nmode_channel = 1\n", "bad.toml: channels.mode_channel: channel 1 is also the steering channel"),
])
def test_calibration_cross_checks_name_file_and_key(tmp_path, text, needle):
    with pytest.raises(UserError) as exc:
        load_vehicle_config(_write(tmp_path, text))
    assert needle in str(exc.value) and "\n" not in str(exc.value)


def test_calibration_cross_check_sees_set_overrides():
    with pytest.raises(UserError, match=r"maxx.toml with --set: channels.throttle.pwm_trim"):
        load_vehicle_config("maxx", ["channels.throttle.pwm_trim=1000"])
