"""Make the flight logs in this folder with the real ArduPilot Rover firmware (SITL, ``--model rover``) and
MAVProxy, as a user's day on the field makes them: the dataflash ``.BIN`` the firmware writes to its SD card
(SITL: ``logs/`` in its working folder) and the ``.tlog`` MAVProxy records on the ground station's link.

    .venv/bin/python tests/data/ardurover/make_logs.py [--out tests/data/ardurover]

The flight: boot with the simulated GPS switched off (SIM_GPS1_ENABLE 0), so both logs start with the
autopilot streaming positions before any fix; after PRE_FIX_S the GPS is switched on; once it has a 3D fix
the rover is armed and driven in MANUAL from the radio (steering swept, throttle forward), switched to HOLD
by the mode switch (channel 8) for HOLD_S, driven again, then driven for OVERRIDE_S by a companion's
RC_CHANNELS_OVERRIDE with the autonomy switch (channel 7) high, and disarmed. LOG_DISARMED 1 logs from boot;
LOG_BITMASK (GPS, RC in, arming; MODE is always logged) and INS_LOG_BAT_MASK 0 (no IMU batch samples) keep
the .BIN small. The script prints the times (Unix seconds) at which it did each step; the tests read every
time they need from the logs themselves.
"""
import argparse
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[2]
sys.path.insert(0, str(ROOT / "tests" / "conformance"))

from real_firmware import Companion, Firmware, find_ardurover  # noqa: E402

PRE_FIX_S = 8.0
DRIVE_S = 12.0
HOLD_S = 3.0
OVERRIDE_S = 4.0
# Rover LOG_BITMASK bits (ArduPilot Rover/defines.h): GPS (1<<2), RC (1<<14), ARM_DISARM (1<<15).
LOG_BITMASK = (1 << 2) | (1 << 14) | (1 << 15)
MANUAL_PWM, HOLD_PWM = 1100, 1500  # channel 8 in rover-companion.parm: MODE1 = MANUAL, MODE4 = HOLD


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(HERE), help="where the .tlog and .BIN go (default: this folder)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    binary = find_ardurover()
    if binary is None:
        print("no ardurover: see ../shared/ardupilot/README.md", file=sys.stderr)
        return 2
    extra = out / "_make_logs.parm"
    extra.write_text("SIM_GPS1_ENABLE 0\nLOG_DISARMED 1\nLOG_BACKEND_TYPE 1\nLOG_BITMASK %d\nINS_LOG_BAT_MASK 0\n"
                     % LOG_BITMASK)
    events = {}
    mavproxy = None
    fw = None
    try:
        fw = Firmware(binary, extra_defaults=[extra])  # its ground station (sysid 254) on SERIAL0
        tlog = out / "ardurover_prefix.tlog"
        state = fw.dir / "mavproxy"
        state.mkdir()
        # MAVProxy on SERIAL1, a telemetry radio's port; it asks for its own streams (4 Hz, its default).
        mavproxy = subprocess.Popen(
            [str(ROOT / ".venv" / "bin" / "mavproxy.py"), "--master", "tcp:127.0.0.1:%d" % (fw.serial0 + 2),
             "--logfile", str(tlog), "--state-basedir", str(state), "--non-interactive", "--default-modules", ""],
            cwd=str(state), stdin=subprocess.DEVNULL, stdout=open(state / "out.txt", "wb"), stderr=subprocess.STDOUT)
        time.sleep(3.0)
        events["boot_unix_s"] = time.time()
        time.sleep(PRE_FIX_S)
        events["gps_on_unix_s"] = time.time()
        if fw.set_param("SIM_GPS1_ENABLE", 1) != 1:
            raise RuntimeError("SIM_GPS1_ENABLE did not take")
        if not fw.wait_gps(90.0):
            raise RuntimeError("no 3D fix within 90 s")
        events["fix_unix_s"] = time.time()
        fw.set_rc(8, MANUAL_PWM)
        if not fw.arm(True):
            raise RuntimeError("did not arm")
        events["armed_unix_s"] = time.time()
        _drive(fw, DRIVE_S)
        fw.set_rc(3, 1500)
        fw.set_rc(8, HOLD_PWM)
        events["hold_unix_s"] = time.time()
        _drive(fw, HOLD_S)
        fw.set_rc(8, MANUAL_PWM)
        events["manual_again_unix_s"] = time.time()
        _drive(fw, DRIVE_S / 2)
        comp = Companion("tcp:127.0.0.1:%d" % fw.serial2, fw.gcs.target_system)  # sysid 255, as drive
        fw.set_rc(7, 1900)
        comp.override = (1300, 0, 1600, 0, 0, 0, 0, 0)  # 0: that channel is not overridden
        events["override_unix_s"] = time.time()
        time.sleep(OVERRIDE_S)
        comp.override = None
        fw.set_rc(7, 1100)
        fw.set_rc(3, 1500)
        events["override_end_unix_s"] = time.time()
        time.sleep(1.0)
        comp.close()
        fw.arm(False)
        events["disarmed_unix_s"] = time.time()
        time.sleep(2.0)
    finally:
        if mavproxy is not None:
            mavproxy.send_signal(signal.SIGINT)
            try:
                mavproxy.wait(10.0)
            except subprocess.TimeoutExpired:
                mavproxy.kill()
                mavproxy.wait(5.0)
        if fw is not None:
            fw.close()
        extra.unlink()
    logs = sorted((fw.dir / "logs").glob("*.BIN"))
    if not logs:
        raise RuntimeError("the firmware wrote no .BIN in %s" % (fw.dir / "logs"))
    shutil.copyfile(str(logs[-1]), str(out / "ardurover_prefix.BIN"))
    raw = out / "ardurover_prefix.tlog.raw"  # MAVProxy's copy of the master link's bytes: not needed
    if raw.exists():
        raw.unlink()
    print(json.dumps(events, indent=1))
    for p in (out / "ardurover_prefix.tlog", out / "ardurover_prefix.BIN"):
        print("%s: %d bytes" % (p, p.stat().st_size))
    shutil.rmtree(str(fw.dir), ignore_errors=True)
    return 0


def _drive(fw: Firmware, seconds: float) -> None:
    """Steering swept at 0.4 Hz over +-300 us, throttle 1650 us; the helper's radio sends at 50 Hz."""
    t0 = time.monotonic()
    fw.set_rc(3, 1650)
    while time.monotonic() - t0 < seconds:
        t = time.monotonic() - t0
        fw.set_rc(1, int(1500 + 300 * math.sin(2 * math.pi * 0.4 * t)))
        fw.recv("HEARTBEAT", 0.05)  # keeps the link's input drained
    fw.set_rc(1, 1500)


if __name__ == "__main__":
    os.environ.setdefault("MAVLINK20", "1")
    raise SystemExit(main())
