"""The actuation echo against the real ArduPilot Rover firmware (ardurover --model rover, ArduPilot's rover test
defaults, then deploy/ardupilot/rover-companion.parm, then the sim vehicle's radio calibration):

* `drive --check` (the command, as a separate process) passes with the shipped parm file, and fails naming
  RC1_DZ when it is 30 and SERVO1_REVERSED when it is 1, in the parameter-predicted row and in the live row
  (disarmed in MANUAL the firmware passes the steering through to SERVO1);
* `drive`'s loop (DriveLoop over the real VehicleLink, armed in MANUAL with the autonomy switch on) keeps
  driving while the outputs follow, and releases for the rest of the run once SERVO1_REVERSED=1 makes them
  disagree.

One firmware instance for the module (parameters are set and restored through the ground station on SERIAL0;
ArduPilot applies them at once). Skips with one line where the firmware is not on this machine.
"""
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from real_firmware import Firmware, find_ardurover, skip_reason

pytestmark = pytest.mark.e2e  # starts the firmware and drive --check as processes
BIN = find_ardurover()
ROOT = Path(__file__).resolve().parents[2]
MODEL = ROOT / "tests" / "data" / "tiny_cil.onnx"
mavutil = pytest.importorskip("pymavlink.mavutil")
M = mavutil.mavlink


@pytest.fixture(scope="module")
def fw(tmp_path_factory):
    if BIN is None:
        pytest.skip(skip_reason())
    from inference.config import load_vehicle_config

    ch = load_vehicle_config("sim").channels
    cal = tmp_path_factory.mktemp("parm") / "radio-calibration.parm"
    # The radio calibration of the truck (section 4 of docs/hardware.md) = the sim vehicle config's; ArduPilot's
    # SITL defaults calibrate 1000..2000 instead.
    cal.write_text("".join("RC%d_MIN,%d\nRC%d_TRIM,%d\nRC%d_MAX,%d\n" % (c.channel, c.pwm_min, c.channel, c.pwm_trim,
                                                                       c.channel, c.pwm_max)
                           for c in (ch.steering, ch.throttle)))
    endpoint = Firmware(BIN, extra_defaults=[cal])
    try:
        assert endpoint.wait_gps(90.0), "ardurover: no GPS fix"
        yield endpoint
    finally:
        endpoint.close()


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    import cv2

    folder = tmp_path_factory.mktemp("frames")
    rng = np.random.default_rng(0)
    for i in range(80):  # 4 s at the sim camera's 20 Hz
        cv2.imwrite(str(folder / ("%06d.jpg" % i)), rng.integers(0, 255, (240, 320, 3), dtype=np.uint8))
    return folder


def drive_check(fw, frames):
    """``drive --check`` against the firmware's SERIAL2 (the companion's TELEM2): (exit code, row -> (status,
    detail), the whole output)."""
    proc = subprocess.run(
        [sys.executable, "-m", "branchpilot.drive", "--check", "--vehicle", "sim", "--model", str(MODEL),
         "--record", str(frames), "--set", "link.connection=" + fw.link_url, "--set", "camera.source=%s" % frames,
         # 5 Hz: the inference row's budget on a CPU shared with the firmware (test_preflight.py times it exactly)
         "--set", "loop.rate_hz=5"],
        cwd=str(ROOT), env=dict(os.environ, PYTHONUNBUFFERED="1"), capture_output=True, text=True, timeout=240)
    rows = {}
    for line in proc.stdout.splitlines()[1:-1]:
        name, rest = line[:22].strip(), line[22:].split(None, 1)
        rows[name] = (rest[0], rest[1] if len(rest) > 1 else "")
    return proc.returncode, rows, proc.stdout + proc.stderr


def with_param(fw, name, value):
    class Set:
        def __enter__(self):
            self.old = fw.param(name)
            assert fw.set_param(name, value) == pytest.approx(value)

        def __exit__(self, *exc):
            fw.set_param(name, self.old)
    return Set()


def test_drive_check_passes_with_the_shipped_parm_file(fw, frames):
    rc, rows, out = drive_check(fw, frames)
    assert rc == 0, out
    assert rows["actuation echo"][0] == "PASS", out
    assert rows["actuation echo live"][0] == "PASS", out
    # The SITL's servo calibration is ArduPilot's 1000..2000: +0.3 of the companion's 1100..1900 is 1620 us in,
    # 0.3 of the servo's 500 us half range out.
    assert "SERVO1 +0.3 -> 1650 us, -0.3 -> 1350 us, +0.0 -> 1500 us: as sent" in rows["actuation echo live"][1], out


def test_drive_check_fails_naming_rc1_dz(fw, frames):
    with with_param(fw, "RC1_DZ", 30):
        rc, rows, out = drive_check(fw, frames)
    assert rc == 1, out
    status, detail = rows["actuation echo"]
    assert status == "FAIL" and "steering +0.10 arrives at SERVO1 as +0.03: RC1_DZ=30 (+0.30 as +0.24" in detail, out
    assert "set RC1_DZ=0" in detail
    status, detail = rows["actuation echo live"]
    assert status == "FAIL" and "steering +0.30 arrives at SERVO1 as +0.24" in detail, out
    assert sorted(n for n, (s, _) in rows.items() if s == "FAIL") == ["actuation echo", "actuation echo live"], out


def test_drive_check_fails_naming_servo1_reversed(fw, frames):
    with with_param(fw, "SERVO1_REVERSED", 1):
        rc, rows, out = drive_check(fw, frames)
    assert rc == 1, out
    status, detail = rows["actuation echo"]
    assert status == "FAIL" and "steering +1.00 arrives at SERVO1 as -1.00: SERVO1_REVERSED=1" in detail, out
    assert "set SERVO1_REVERSED=0" in detail
    assert "channels.steering.output_reversed = true" in detail  # the fix for a servo mounted mirrored
    assert rows["actuation echo live"][0] == "FAIL" and "+0.3 -> 1350 us" in rows["actuation echo live"][1], out
    assert rows["param SERVO1_REVERSED"][0] == "WARN", out


# --------------------------------------------------------------------------- drive

class Policy:
    """Steers 0.3 right and asks for no gas (the truck stays put; the steering output is what is judged)."""

    def __init__(self):
        from inference.metadata import ModelMetadata

        self.meta = ModelMetadata(architecture="cil", arch_config={}, input_height=88, input_width=200)

    def predict(self, image, speed_mps, command):
        from inference.types import Prediction

        return Prediction(steer=0.3, gas=0.0, brake=0.0, speed_pred_mps=0.0, branch=0, t_mono_ns=time.monotonic_ns())


def drive_for(fw, seconds):
    """The drive loop over the real VehicleLink to SERIAL2 for ``seconds`` of real time at 20 Hz, armed in
    MANUAL with the autonomy switch on; every StepResult."""
    sys.path.insert(0, str(ROOT / "tests" / "inference"))
    from fakes import FakeCamera

    from firmware_bridge.link import VehicleLink
    from inference.config import load_vehicle_config
    from inference.drive import DriveLoop, FixedCommand

    cfg = load_vehicle_config("sim", ["link.connection=" + fw.link_url, "loop.rate_hz=20",
                                      "postprocess.anti_stall=false"])
    link = VehicleLink(cfg.link, cfg.channels)
    results = []
    try:
        link.connect(20.0)
        link.start()
        fw.set_rc(8, 1100)
        assert fw.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0) == M.MAV_RESULT_ACCEPTED
        assert fw.arm(True)
        fw.set_rc(7, 1900)  # the autonomy switch on
        loop = DriveLoop(FakeCamera(time.monotonic_ns, lambda i: 0.5, shape=(240, 320, 3)), Policy(),
                         FixedCommand("FOLLOW"), link, config=cfg, status=lambda line: None)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            t0 = time.monotonic()
            results.append(loop.step())
            time.sleep(max(0.0, 0.05 - (time.monotonic() - t0)))
        loop.finish()
    finally:
        fw.set_rc(7, 1100)
        link.close()
        fw.arm(False)
    return results


def test_drive_keeps_driving_while_the_outputs_follow_and_releases_on_a_sustained_mismatch(fw):
    from firmware_bridge.safety import NeutralReason

    results = drive_for(fw, 4.0)
    engaged = [r for r in results if r.sent.engaged]
    assert len(engaged) > 40, [r.reason for r in results][:20]  # 2 s and more of the 4 s engaged
    assert not any(r.cause is NeutralReason.ACTUATION_ECHO for r in results), [r.reason for r in results]

    with with_param(fw, "SERVO1_REVERSED", 1):
        results = drive_for(fw, 5.0)
    first_engaged = next(i for i, r in enumerate(results) if r.sent.engaged)
    held = [i for i, r in enumerate(results) if r.cause is NeutralReason.ACTUATION_ECHO]
    assert held, [r.reason for r in results]
    # engaged, then released within a second and a half (0.3 s of latency window, 0.5 s sustained, the stream)
    assert (held[0] - first_engaged) * 0.05 <= 1.5, (first_engaged, held[0])
    assert not any(r.sent.engaged for r in results[held[0]:])
    reason = results[held[0]].reason
    assert reason.startswith("actuation echo: steering output -0.30 (SERVO1) for +0.30 sent"), reason
    assert "reversed" in reason and "SERVO1_REVERSED" in reason
