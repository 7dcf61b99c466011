"""The systemd unit and the udev rules: structure and the values the deployment relies on."""
import configparser
import re
from pathlib import Path

JETSON = Path(__file__).resolve().parents[2] / "deploy" / "jetson"

# udev rule syntax: KEY[{attr}] OP "value", comma-separated (udev(7)).
_TOKEN = re.compile(r'\s*([A-Z_]+(?:\{[^}]+\})?)\s*(==|!=|\+=|-=|:=|=)\s*"([^"]*)"\s*(?:,|$)')
_MATCH_KEYS = {"SUBSYSTEM", "SUBSYSTEMS", "KERNEL", "KERNELS", "ACTION", "ATTR", "ATTRS", "ENV", "DRIVERS"}
_ASSIGN_KEYS = {"SYMLINK", "GROUP", "MODE", "OWNER", "TAG", "ENV", "RUN"}


def unit():
    cp = configparser.ConfigParser(interpolation=None, strict=True)
    cp.optionxform = str  # systemd keys are case-sensitive
    cp.read_string((JETSON / "branchpilot.service").read_text())
    return cp


def test_service_runs_drive_with_the_vehicle_config_and_model():
    svc = unit()["Service"]
    exec_start = svc["ExecStart"]
    assert exec_start.startswith("/opt/branchpilot/venv/bin/drive ")
    assert "--vehicle ${BRANCHPILOT_VEHICLE}" in exec_start and "--model ${BRANCHPILOT_MODEL}" in exec_start
    assert svc["EnvironmentFile"] == "/etc/branchpilot/branchpilot.env"
    assert set(svc["SupplementaryGroups"].split()) == {"dialout", "video"}


def test_service_restarts_with_backoff_and_logs_to_the_journal():
    u = unit()
    svc = u["Service"]
    assert svc["Restart"] == "on-failure"
    assert float(svc["RestartSec"]) >= 1
    assert int(u["Unit"]["StartLimitBurst"]) >= 1 and int(u["Unit"]["StartLimitIntervalSec"]) > 0
    assert svc["StandardOutput"] == "journal" and svc["StandardError"] == "journal"
    assert u["Install"]["WantedBy"] == "multi-user.target"


def test_service_stops_cleanly():
    svc = unit()["Service"]
    # drive handles SIGTERM (release channels, exit); only the main process gets it, and it has a
    # few seconds before SIGKILL.
    assert svc["KillSignal"] == "SIGTERM" and svc["KillMode"] == "mixed"
    assert 1 <= float(svc["TimeoutStopSec"]) <= 10


def test_service_grants_the_vehicle_configs_realtime_priority():
    from inference.config import load_vehicle_config

    # The unprivileged service user may use SCHED_FIFO up to LimitRTPRIO; maxx.toml asks for no more.
    want = load_vehicle_config("maxx").loop.realtime_priority
    assert want > 0 and int(unit()["Service"]["LimitRTPRIO"]) >= want


def rules():
    out = []
    for n, line in enumerate((JETSON / "99-branchpilot.rules").read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        pos, tokens = 0, []
        while pos < len(line):
            m = _TOKEN.match(line, pos)
            assert m, f"line {n}: bad udev syntax at {line[pos:]!r}"
            tokens.append(m.groups())
            pos = m.end()
        out.append(tokens)
    return out


def test_udev_rules_parse_and_use_known_keys():
    rs = rules()
    assert rs
    for tokens in rs:
        for key, op, _ in tokens:
            base = key.split("{")[0]
            if op in ("==", "!="):
                assert base in _MATCH_KEYS, key
            else:
                assert base in _ASSIGN_KEYS, key


def _rules_with(symlink):
    return [dict(((k, op), v) for k, op, v in t) for t in rules() if ("SYMLINK", "+=", symlink) in t]


def test_pixhawk_rule_covers_the_usb_vendor_ids():
    pix = _rules_with("pixhawk")
    assert {r[("ATTRS{idVendor}", "==")] for r in pix} == {"1209", "2dae", "26ac"}
    for r in pix:
        assert r[("SUBSYSTEM", "==")] == "tty" and r[("GROUP", "=")] == "dialout"


def test_camera_rule():
    (cam,) = _rules_with("truckcam")
    assert cam[("SUBSYSTEM", "==")] == "video4linux" and cam[("ATTR{index}", "==")] == "0"
    assert cam[("GROUP", "=")] == "video"
