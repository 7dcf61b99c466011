"""Preflight checks against injected fakes: every check's PASS and each of its FAILs.

The fakes run on a simulated clock (``sleep`` advances it), so no test waits in real time.
"""
import dataclasses
import io
from collections import namedtuple

import numpy as np
import pytest

from deploy import preflight as pf
from firmware_bridge.errors import UserError
from firmware_bridge.types import Telemetry
from inference.config import load_vehicle_config
from inference.metadata import ModelMetadata
from inference.types import Frame

# ArduPilot Rover defaults for what rover-companion.parm leaves alone (RCn_* come from the radio
# calibration; these are ArduPilot's defaults, which the shipped vehicle configs use).
ARDUPILOT_DEFAULTS = {"RC_OPTIONS": 32.0, "RC1_MIN": 1100.0, "RC1_TRIM": 1500.0, "RC1_MAX": 1900.0,
                      "RC3_MIN": 1100.0, "RC3_TRIM": 1500.0, "RC3_MAX": 1900.0, "RC7_MIN": 1100.0, "RC7_MAX": 1900.0,
                      "SERVO1_MIN": 1100.0, "SERVO1_TRIM": 1500.0, "SERVO1_MAX": 1900.0, "SERVO3_MIN": 1100.0,
                      "SERVO3_TRIM": 1500.0, "SERVO3_MAX": 1900.0, "MOT_THR_MIN": 0.0}

FAST = pf.PreflightSettings(camera_first_frame_s=1.0, camera_sample_s=1.0, telemetry_wait_s=2.0,
                            inference_runs=20, param_timeout_s=0.1)


class FakeClock:
    def __init__(self):
        self.now_ns = 1_000_000_000

    def __call__(self):
        return self.now_ns

    def sleep(self, s):
        self.now_ns += max(1, int(s * 1e9))


class FakeCamera:
    """Delivers a new frame every 1/fps of the fake clock; ``first_after_s`` delays the first."""

    def __init__(self, clock, fps=30.0, shape=(480, 640), first_after_s=0.0, stall_after=None):
        self.clock, self.fps, self.shape = clock, fps, shape
        self.first_after_s, self.stall_after = first_after_s, stall_after
        self.started = self.closed = False
        self.t0 = None

    def start(self):
        self.started = True
        self.t0 = self.clock()

    def latest(self):
        if self.fps <= 0:
            return None
        elapsed = (self.clock() - self.t0) / 1e9 - self.first_after_s
        if elapsed < 0:
            return None
        n = int(elapsed * self.fps)
        if self.stall_after is not None:
            n = min(n, self.stall_after)
        img = np.full(self.shape + (3,), 100, np.uint8)
        return Frame(image=img, t_mono_ns=self.t0 + int((self.first_after_s + n / self.fps) * 1e9), frame_id=n)

    def close(self):
        self.closed = True


class FakePolicy:
    def __init__(self, clock, latency_s=0.005, provider="CPUExecutionProvider", meta=None):
        self.clock, self.latency_s, self.provider = clock, latency_s, provider
        self.meta = meta or ModelMetadata(architecture="cil", arch_config={})
        self.inputs = []

    def warmup(self):
        pass

    def predict(self, image, speed_mps, command):
        self.inputs.append(image.shape)
        self.clock.sleep(self.latency_s)


def good_telemetry(**kw):
    base = dict(t_mono_ns=1, link_alive=True, heartbeat_t_ns=1, autopilot="ArduPilot", vehicle_type="GROUND_ROVER",
                system_id=1, fix_type=3, satellites=11, gps_t_ns=1, lat_deg=52.0, lon_deg=4.0, position_t_ns=1,
                rc_channels_pwm=(1500, 1500, 1100, 1500, 1500, 1500, 1100, 1100), rc_t_ns=1)
    base.update(kw)
    return Telemetry(**base)


class FakeLink:
    """A deploy.preflight.PreflightLink: answers ``params`` (None for any other name), reports ``telemetry``."""

    def __init__(self, params, telemetry=None, connect_error=None):
        self.params = dict(params)
        self._t = telemetry or good_telemetry()
        self.connect_error = connect_error
        self.reads = []
        self.echo_tests = []
        self.closed = self.started = self.released = False

    def connect(self, timeout_s=None):
        if self.connect_error:
            raise UserError(self.connect_error)

    def start(self):
        self.started = True

    def telemetry(self):
        return self._t

    def read_param(self, name, timeout_s=2.0):
        self.reads.append(name)
        return self.params.get(name)

    def send_echo_test(self, steer):
        self.echo_tests.append(steer)
        return True

    def release(self):
        self.released = True

    def close(self):
        self.closed = True


def shipped_params():
    return {**ARDUPILOT_DEFAULTS, **pf.load_parm(pf.companion_parm_path())}


@pytest.fixture
def maxx():
    return load_vehicle_config("maxx")


@pytest.fixture
def clock():
    return FakeClock()


# --------------------------------------------------------------------------- the parameter file

def test_parm_file_parses_and_sets_what_the_bridge_requires(maxx):
    params = pf.load_parm(pf.companion_parm_path())
    assert params["SERIAL2_PROTOCOL"] == 2 and params["SERIAL2_BAUD"] == 921
    assert params["SYSID_MYGCS"] == maxx.link.source_system == 255
    assert 0 < params["RC_OVERRIDE_TIME"] <= 0.5
    assert params["FS_GCS_ENABLE"] == 1 and params["FS_ACTION"] == 2
    assert params["MODE_CH"] == maxx.channels.mode_channel
    assert params[f"RC{maxx.channels.autonomy_switch_channel}_OPTION"] == 0
    assert params["SERVO1_FUNCTION"] == 26 and params["SERVO3_FUNCTION"] == 70
    assert params["CRUISE_SPEED"] <= maxx.limits.speed_limit_mps
    assert params["MOT_THR_MAX"] >= maxx.limits.throttle_cap * 100
    # MODE1 (low switch position) is MANUAL, the only mode the companion drives in.
    assert params["MODE1"] == 0 and maxx.link.allowed_modes == ("MANUAL",)


@pytest.mark.parametrize("vehicle", ["maxx", "sim"])
def test_parm_file_satisfies_every_rule_for_shipped_vehicles(vehicle):
    rows = pf.check_params(shipped_params().get, pf.param_rules(load_vehicle_config(vehicle)))
    assert rows and all(r.status == pf.PASS for r in rows), [r for r in rows if r.status != pf.PASS]


def test_serial_rules_only_for_the_telem2_uart(maxx):
    names = {r.name for r in pf.param_rules(maxx)}
    assert {"SERIAL2_PROTOCOL", "SERIAL2_BAUD"} <= names
    sim = load_vehicle_config("sim")
    assert "SERIAL2_PROTOCOL" not in {r.name for r in pf.param_rules(sim)}
    assert pf.serial_baud_param(921600) == 921 and pf.serial_baud_param(57600) == 57


def test_load_parm_formats_and_errors(tmp_path):
    p = tmp_path / "x.parm"
    p.write_text("# c\nA,1\nB 2.5  # trailing\n\nC\t-1\n")
    assert pf.load_parm(p) == {"A": 1.0, "B": 2.5, "C": -1.0}
    p.write_text("A,1,2\n")
    with pytest.raises(UserError, match="x.parm:1: expected NAME,VALUE"):
        pf.load_parm(p)
    p.write_text("A,fast\n")
    with pytest.raises(UserError, match="not a number"):
        pf.load_parm(p)


@pytest.mark.parametrize("name,value,needle", [
    ("SYSID_MYGCS", 254, "want = 255"),
    ("RC_OVERRIDE_TIME", 3.0, "in (0, 1.0]"),
    ("RC_OVERRIDE_TIME", -1, "in (0, 1.0]"),
    ("RC_OVERRIDE_TIME", 0, "in (0, 1.0]"),
    ("RC_OPTIONS", 2 | 32, "ignore overrides"),
    ("FS_GCS_ENABLE", 0, ">= 1"),
    ("FS_ACTION", 0, "!= 0"),
    ("FS_THR_ENABLE", 0, ">= 1"),
    ("MODE_CH", 5, "= 8"),
    ("RC7_OPTION", 153, "= 0"),
    ("RCMAP_ROLL", 2, "= 1"),
    ("RCMAP_THROTTLE", 2, "= 3"),
    ("SERVO1_FUNCTION", 0, "= 26"),
    ("SERVO3_FUNCTION", 26, "= 70"),
    ("RC1_MIN", 1000, "= 1100 +-10"),
    ("RC3_MAX", 2000, "= 1900 +-10"),
    ("SERIAL2_PROTOCOL", 1, "= 2"),
    ("SERIAL2_BAUD", 57, "= 921"),
])
def test_each_required_param_fails_when_wrong(maxx, name, value, needle):
    params = shipped_params()
    params[name] = value
    rows = {r.name: r for r in pf.check_params(params.get, pf.param_rules(maxx))}
    row = rows["param " + name]
    assert row.status == pf.FAIL and needle in row.detail
    assert sum(r.failed for r in rows.values()) == 1


@pytest.mark.parametrize("name,value", [("MOT_THR_MAX", 30), ("CRUISE_SPEED", 5.0)])
def test_soft_params_warn(maxx, name, value):
    params = shipped_params()
    params[name] = value
    rows = {r.name: r for r in pf.check_params(params.get, pf.param_rules(maxx))}
    assert rows["param " + name].status == pf.WARN
    assert not any(r.failed for r in rows.values())


def test_sysid_read_under_its_4_7_name(maxx):
    params = shipped_params()
    params["MAV_GCS_SYSID"] = params.pop("SYSID_MYGCS")
    rows = {r.name: r for r in pf.check_params(params.get, pf.param_rules(maxx))}
    assert rows["param SYSID_MYGCS"].status == pf.PASS and "MAV_GCS_SYSID" in rows["param SYSID_MYGCS"].detail


def test_missing_params_fail_and_stop_after_misses(maxx):
    calls = []

    def read(name):
        calls.append(name)
        return None

    rules = pf.param_rules(maxx)
    rows = pf.check_params(read, rules, max_misses=3)
    assert len(rows) == len(rules) and all(r.failed for r in rows)
    assert "no answer" in rows[0].detail and "unanswered" in rows[-1].detail
    # SYSID_MYGCS is tried under both names, every other rule once, and reading stops after 3 misses.
    assert len(calls) <= 4


# --------------------------------------------------------------------------- camera

def test_camera_pass(maxx, clock):
    cam = FakeCamera(clock)
    row, sample = pf.check_camera(lambda uri, c: cam, maxx, clock=clock, sleep=clock.sleep, settings=FAST)
    assert row.status == pf.PASS and "640x480" in row.detail and "30.0 Hz" in row.detail
    assert sample.shape == (480, 640, 3) and cam.closed


@pytest.mark.parametrize("cam_kw,needle", [
    (dict(fps=0), "no frame"),
    (dict(first_after_s=5.0), "no frame"),
    (dict(shape=(240, 320)), "frames are 320x240, config says 640x480"),
    (dict(fps=20.0), "too slow"),
    (dict(stall_after=1), "camera stalls"),
])
def test_camera_fails(maxx, clock, cam_kw, needle):
    cam = FakeCamera(clock, **cam_kw)
    row, _ = pf.check_camera(lambda uri, c: cam, maxx, clock=clock, sleep=clock.sleep, settings=FAST)
    assert row.status == pf.FAIL and needle in row.detail, row
    assert cam.closed


def test_camera_open_error(maxx, clock):
    def boom(uri, c):
        raise UserError("camera 0: cannot open: plug it in")

    row, sample = pf.check_camera(boom, maxx, clock=clock, sleep=clock.sleep, settings=FAST)
    assert row.status == pf.FAIL and "plug it in" in row.detail and sample is None


# --------------------------------------------------------------------------- model and inference

def test_model_pass_and_provider_warning(maxx, clock):
    row, pol = pf.check_model(lambda p, c: FakePolicy(clock, provider="TensorrtExecutionProvider"), "m.onnx", maxx)
    assert row.status == pf.PASS and "TensorrtExecutionProvider" in row.detail
    row, pol = pf.check_model(lambda p, c: FakePolicy(clock), "m.onnx", maxx)
    assert row.status == pf.WARN and "--ort-wheel" in row.detail


def test_model_load_error(maxx):
    def boom(p, c):
        raise UserError("m.onnx: metadata lacks architecture: re-export the model with export-onnx")

    row, pol = pf.check_model(boom, "m.onnx", maxx)
    assert row.status == pf.FAIL and "re-export" in row.detail and pol is None


def test_model_config(maxx):
    meta = ModelMetadata(architecture="cil", arch_config={})
    assert pf.check_model_config(meta, maxx).status == pf.PASS
    no_rows = dataclasses.replace(maxx, camera=dataclasses.replace(maxx.camera, crop_top=300, crop_bottom=200))
    row = pf.check_model_config(meta, no_rows)
    assert row.status == pf.FAIL and "leave no rows" in row.detail
    squashed = dataclasses.replace(maxx, camera=dataclasses.replace(maxx.camera, crop_top=0, crop_bottom=0))
    assert "aspect" in pf.check_model_config(meta, squashed).detail
    fast = dataclasses.replace(maxx, limits=dataclasses.replace(maxx.limits, speed_limit_mps=20.0))
    row = pf.check_model_config(meta, fast)
    assert row.status == pf.WARN and "speed range" in row.detail


def test_inference_budget(maxx, clock):
    x = np.zeros((3, 88, 200), np.float32)
    ok = pf.check_inference(FakePolicy(clock, latency_s=0.005), x, maxx, clock=clock, settings=FAST)
    assert ok.status == pf.PASS and "p95 5.0 ms" in ok.detail and "budget 16.7 ms" in ok.detail
    slow = pf.check_inference(FakePolicy(clock, latency_s=0.030), x, maxx, clock=clock, settings=FAST)
    assert slow.status == pf.FAIL and "p95 30.0 ms" in slow.detail


def test_model_input_follows_metadata(maxx):
    seq = ModelMetadata(architecture="supercam_lstm", arch_config={}, layout="NTCHW", sequence_length=4)
    assert pf._model_input(seq, maxx, None).shape == (4, 3, 88, 200)
    single = ModelMetadata(architecture="cil", arch_config={})
    assert pf._model_input(single, maxx, np.zeros((480, 640, 3), np.uint8)).shape == (3, 88, 200)


# --------------------------------------------------------------------------- autopilot telemetry

def test_heartbeat(maxx):
    assert pf.check_heartbeat(FakeLink({}), maxx).status == pf.PASS
    row = pf.check_heartbeat(FakeLink({}, connect_error="no heartbeat on /dev/ttyTHS2 in 10 s: check TELEM2"), maxx)
    assert row.status == pf.FAIL and "TELEM2" in row.detail
    plane = FakeLink({}, telemetry=good_telemetry(vehicle_type="FIXED_WING"))
    assert pf.check_heartbeat(plane, maxx).status == pf.FAIL
    px4 = FakeLink({}, telemetry=good_telemetry(autopilot="PX4"))
    assert pf.check_heartbeat(px4, maxx).status == pf.WARN


def test_gps():
    assert pf.check_gps(good_telemetry(), 1.0).status == pf.PASS
    two_d = pf.check_gps(good_telemetry(fix_type=2), 10.0)
    assert two_d.status == pf.FAIL and "2D fix only" in two_d.detail
    no_position = pf.check_gps(good_telemetry(lat_deg=float("nan"), lon_deg=float("nan")), 10.0)
    assert no_position.status == pf.FAIL and "no position" in no_position.detail
    never = pf.check_gps(Telemetry(), 10.0)
    assert never.status == pf.FAIL and "no GPS_RAW_INT" in never.detail


def test_rc_switch(maxx):
    assert pf.check_rc_switch(good_telemetry(), maxx).status == pf.PASS
    on = good_telemetry(rc_channels_pwm=(1500,) * 6 + (1900, 1100))
    row = pf.check_rc_switch(on, maxx)
    assert row.status == pf.FAIL and "is ON (1900 us" in row.detail
    short = pf.check_rc_switch(good_telemetry(rc_channels_pwm=(1500,) * 4), maxx)
    assert short.status == pf.FAIL and "channel 7 absent" in short.detail
    unset = pf.check_rc_switch(good_telemetry(rc_channels_pwm=(1500,) * 6 + (65535, 1100)), maxx)
    assert unset.status == pf.FAIL
    assert pf.check_rc_switch(Telemetry(), maxx).status == pf.FAIL


def test_wait_telemetry_times_out_on_the_fake_clock(clock):
    link = FakeLink({}, telemetry=good_telemetry(fix_type=0))
    t = pf.wait_telemetry(link, lambda t: t.has_fix, clock=clock, sleep=clock.sleep, timeout_s=3.0)
    assert t.fix_type == 0 and clock.now_ns >= 1_000_000_000 + 3_000_000_000


# --------------------------------------------------------------------------- disk

Usage = namedtuple("Usage", "total used free")


def test_disk(maxx, tmp_path):
    frame = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    nbytes = pf.estimate_frame_bytes(maxx, frame)
    assert 10_000 < nbytes < 640 * 480 * 3
    need = nbytes * 30 * 30 * 60
    ok = pf.check_disk(tmp_path / "runs" / "new", nbytes, maxx, disk_usage=lambda p: Usage(0, 0, need + 1))
    assert ok.status == pf.PASS and str(tmp_path) in ok.detail
    full = pf.check_disk(tmp_path, nbytes, maxx, disk_usage=lambda p: Usage(0, 0, need - 1))
    assert full.status == pf.FAIL
    assert pf.estimate_frame_bytes(maxx, None) == 640 * 480 * 3 // 10


# --------------------------------------------------------------------------- the whole run

def _run(cfg, clock, camera=None, policy=None, link=None, model="m.onnx", free=10**12):
    out = io.StringIO()
    rc = pf.run_preflight(
        cfg, model, out, record_dir="/tmp",
        open_camera=lambda uri, c: camera or FakeCamera(clock),
        load_policy=lambda p, c: policy or FakePolicy(clock, provider="TensorrtExecutionProvider"),
        make_link=lambda c: link or FakeLink(shipped_params()),
        clock=clock, sleep=clock.sleep, disk_usage=lambda p: Usage(0, 0, free), settings=FAST)
    return rc, out.getvalue()


def test_run_preflight_all_pass(maxx, clock):
    link = FakeLink(shipped_params())
    rc, text = _run(maxx, clock, link=link)
    assert rc == 0, text
    assert text.splitlines()[0].split() == ["CHECK", "RESULT", "DETAIL"]
    assert "READY:" in text and " 0 FAIL" in text
    for name in ("camera", "model", "model/config", "inference", "heartbeat", "param SYSID_MYGCS", "mode switch",
                 "gps", "rc switch", "disk"):
        assert any(line.startswith(name + " ") and " PASS " in line for line in text.splitlines()), name
    assert link.started and link.closed


@pytest.mark.parametrize("case", ["camera", "model", "heartbeat", "param", "gps", "rc", "disk", "params_unanswered",
                                  "no_model", "link_import"])
def test_run_preflight_any_fail_is_nonzero(maxx, clock, case):
    kw = {}
    if case == "camera":
        kw["camera"] = FakeCamera(clock, shape=(240, 320))
    elif case == "model":
        kw["policy"] = FakePolicy(clock, latency_s=0.5, provider="TensorrtExecutionProvider")
    elif case == "heartbeat":
        kw["link"] = FakeLink({}, connect_error="no heartbeat")
    elif case == "param":
        kw["link"] = FakeLink({**shipped_params(), "RC_OVERRIDE_TIME": -1})
    elif case == "gps":
        kw["link"] = FakeLink(shipped_params(), telemetry=good_telemetry(fix_type=1))
    elif case == "rc":
        kw["link"] = FakeLink(shipped_params(), telemetry=good_telemetry(rc_channels_pwm=(1900,) * 8))
    elif case == "disk":
        kw["free"] = 1000
    elif case == "params_unanswered":  # an autopilot that answers no PARAM_REQUEST_READ
        kw["link"] = FakeLink({})
    elif case == "no_model":
        kw["model"] = None
    rc, text = (_run_link_import_error(maxx, clock) if case == "link_import" else _run(maxx, clock, **kw))
    assert rc == 1, text
    assert "NOT READY" in text and any(" FAIL " in line for line in text.splitlines()[1:-1])
    if case == "params_unanswered":
        failed = [line.split()[0:2] for line in text.splitlines()[1:-1] if " FAIL " in line]
        assert failed and all(row[0] == "param" for row in failed), text
        assert "reads in a row went unanswered" in text and "mode switch" not in text


def _run_link_import_error(cfg, clock):
    def make_link(c):
        raise ImportError("No module named 'firmware_bridge.link'")

    out = io.StringIO()
    rc = pf.run_preflight(cfg, "m.onnx", out, open_camera=lambda uri, c: FakeCamera(clock),
                          load_policy=lambda p, c: FakePolicy(clock, provider="TensorrtExecutionProvider"),
                          make_link=make_link, clock=clock, sleep=clock.sleep,
                          disk_usage=lambda p: Usage(0, 0, 10**12), settings=FAST)
    return rc, out.getvalue()


def test_run_preflight_reports_every_check_when_one_crashes(maxx, clock):
    class Broken(FakePolicy):
        def predict(self, *a):
            raise RuntimeError("CUDA failure 700")

    rc, text = _run(maxx, clock, policy=Broken(clock, provider="TensorrtExecutionProvider"))
    assert rc == 1
    assert "internal error RuntimeError: CUDA failure 700" in text
    assert "gps " in text and "disk " in text  # the later checks still ran


def test_model_reports_load_time_that_includes_an_engine_build(maxx, clock):
    def load(p, c):
        clock.sleep(42.0)  # what a first TensorRT engine build costs is whatever the clock says
        return FakePolicy(clock, provider="TensorrtExecutionProvider")

    row, _ = pf.check_model(load, "m.onnx", maxx, clock=clock)
    assert row.status == pf.PASS and "loaded and warmed up in 42.0 s" in row.detail


def test_rows_stream_as_checks_finish(maxx, clock):
    seen = []

    class Spy(io.StringIO):
        def write(self, text):
            seen.append(text)
            return super().write(text)

    def load(p, c):
        # When the model is loading, the header and the camera row are already out.
        assert seen[0].startswith("CHECK") and seen[1].startswith("camera ")
        return FakePolicy(clock, provider="TensorrtExecutionProvider")

    out = Spy()
    rc = pf.run_preflight(maxx, "m.onnx", out, open_camera=lambda uri, c: FakeCamera(clock), load_policy=load,
                          make_link=lambda c: FakeLink(shipped_params()), clock=clock, sleep=clock.sleep,
                          disk_usage=lambda p: Usage(0, 0, 10**12), settings=FAST)
    assert rc == 0
    lines = out.getvalue().splitlines()
    assert lines == pf.format_table([pf.CheckResult(*_split(line)) for line in lines[1:-1]]).splitlines()


def _split(line):
    name, rest = line[:pf.NAME_WIDTH].strip(), line[pf.NAME_WIDTH:].split(None, 1)
    return name, rest[0], rest[1] if len(rest) > 1 else ""


def test_mode_switch(maxx):
    params = shipped_params()
    row = pf.check_mode_switch(params.get, maxx)
    assert row.status == pf.PASS and "MANUAL, MANUAL, HOLD, HOLD, HOLD, HOLD" in row.detail
    no_manual = {**params, "MODE1": 4, "MODE2": 10}
    row = pf.check_mode_switch(no_manual.get, maxx)
    assert row.status == pf.FAIL and "can never drive" in row.detail
    no_hold = {**params, **{f"MODE{i}": 0 for i in range(1, 7)}}
    assert pf.check_mode_switch(no_hold.get, maxx).status == pf.WARN
    missing = dict(params)
    del missing["MODE3"]
    row = pf.check_mode_switch(missing.get, maxx)
    assert row.status == pf.FAIL and "MODE3" in row.detail


class _Sched:
    def __init__(self, active, refused=""):
        self.active, self.refused, self.restored = active, refused, False

    def restore(self):
        self.restored = True


def test_realtime_check_pass_warn_skip(maxx):
    got = []

    def permitted(prio):
        got.append(_Sched(True))
        return got[-1]

    row = pf.check_realtime(maxx, permitted)
    assert row.status == pf.PASS and "SCHED_FIFO 10" in row.detail and got[0].restored  # tried, then undone
    refused = _Sched(False, "realtime priority 10 not permitted (...): allow it with LimitRTPRIO=10 ...")
    row = pf.check_realtime(maxx, lambda prio: refused)
    assert row.status == pf.WARN and "LimitRTPRIO=10" in row.detail and refused.restored
    off = dataclasses.replace(maxx, loop=dataclasses.replace(maxx.loop, realtime_priority=0))
    assert pf.check_realtime(off, permitted).status == pf.SKIP


def test_run_preflight_has_a_realtime_row(maxx, clock):
    out = io.StringIO()
    rc = pf.run_preflight(
        maxx, "m.onnx", out, record_dir="/tmp", open_camera=lambda uri, c: FakeCamera(clock),
        load_policy=lambda p, c: FakePolicy(clock, provider="TensorrtExecutionProvider"),
        make_link=lambda c: FakeLink(shipped_params()), clock=clock, sleep=clock.sleep,
        disk_usage=lambda p: Usage(0, 0, 10**12), settings=FAST,
        enter_realtime=lambda prio: _Sched(False, "realtime priority 10 not permitted"))
    text = out.getvalue()
    assert rc == 0, text  # a WARN does not make the truck NOT READY
    assert any(line.startswith("realtime ") and " WARN " in line for line in text.splitlines())
