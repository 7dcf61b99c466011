"""Preflight (`drive --check`): is this truck, this model and this Pixhawk fit to drive?

Runs once before driving, not in the loop. Each check is a small function whose hardware and
clocks are injected, so every FAIL is reproducible in a test; ``run_preflight`` wires the real
camera, policy and MAVLink link to them, prints a PASS/WARN/FAIL table and returns non-zero when
anything FAILed. WARN is printed but does not fail (a working but worse setup, e.g. CPU inference
where TensorRT was asked for). Checks, in order:

  camera      opens, delivers frames of the configured size at (nearly) the configured rate
  model       loads with valid metadata, on which execution provider
  model/config the camera crop leaves a sensible model input (rows, aspect), speed range
  camera contract  the truck's camera (vehicle config) against the one the model was trained for (its
              metadata): where the road lands in the model input (deploy/camera_contract.py); WARN for an
              unknown camera (an older export)
  inference   p95 latency on the chosen provider fits the loop budget
  heartbeat   an ArduPilot ground vehicle answers
  param NAME  the autopilot parameters the bridge relies on read back as required
              (deploy/ardupilot/rover-companion.parm sets them)
  mode switch a switch position selects a mode the companion may drive in, and one selects HOLD
  actuation echo       the autopilot's parameters pass a test pattern of steering and throttle values to the
              servo outputs as the companion sends them (firmware_bridge/echo.py): names RCn_DZ, an
              undeclared SERVOn_REVERSED, MOT_THR_MIN/MAX, MOT_SLEWRATE, the calibration
  gps         3D fix
  rc switch   the RC autonomy switch channel is present and OFF
  actuation echo live  disarmed in MANUAL, the steering is moved to +0.3, -0.3 and back (throttle held at
              trim) and SERVO_OUTPUT_RAW must show what the parameters predict (another sender, a servo on
              another output); SKIP where the autopilot holds its outputs (armed, HOLD)
  disk        free space for recording
"""
import logging
import math
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Callable, List, Optional, Protocol, Tuple

import numpy as np

from firmware_bridge.echo import ECHO_TOLERANCE
from firmware_bridge.errors import UserError
from firmware_bridge.param_rules import (  # noqa: F401 - part of this module's API (the table's rows)
    FAIL,
    MAX_OVERRIDE_TIME_S,
    MODE_SWITCH_POSITIONS,
    PASS,
    PWM_TOLERANCE_US,
    RC_OPTIONS_IGNORE_OVERRIDES,
    ROVER_HOLD,
    SERVO_FUNCTION_STEERING,
    SERVO_FUNCTION_THROTTLE,
    SKIP,
    WARN,
    CheckResult,
    ParamRule,
    check_actuation_echo,
    check_mode_switch,
    check_params,
    check_switch_calibration,
    is_telem2_uart,
    param_rules,
    serial_baud_param,
)
from firmware_bridge.parm import companion_parm_path, load_parm  # noqa: F401 - part of this module's API
from firmware_bridge.types import Telemetry
from inference.config import VehicleConfig

log = logging.getLogger(__name__)

Clock = Callable[[], int]


class PreflightLink(Protocol):
    """What the checks ask of the autopilot link (``firmware_bridge.link.VehicleLink``; tests pass fakes)."""

    def connect(self, timeout_s: Optional[float] = None) -> None:
        """The handshake (heartbeat, target, streams); UserError naming what is wrong."""
        ...

    def start(self) -> None:
        """The receive thread, so telemetry keeps arriving while the checks wait."""
        ...

    def telemetry(self) -> Telemetry:
        """The newest telemetry snapshot."""
        ...

    def read_param(self, name: str, timeout_s: float = 2.0) -> Optional[float]:
        """The autopilot's value of ``name``, None when it did not answer within ``timeout_s``."""
        ...

    def send_echo_test(self, steer: float) -> bool:
        """One steering override for the live echo check (throttle at trim); False if not sent."""
        ...

    def release(self) -> None:
        """Hand the channels back to the radio."""
        ...

    def close(self) -> None:
        ...


@dataclass(frozen=True)
class PreflightSettings:
    """How long and how hard each check looks. Defaults are for the truck; tests shorten them."""

    # A UVC camera takes 1-2 s from open to its first frame; 5 s is "it is not coming".
    camera_first_frame_s: float = 5.0
    # 2 s = 60 frames at 30 Hz: the measured rate is then good to about +-2 %.
    camera_sample_s: float = 2.0
    # The loop runs at the camera rate: below 90 % the camera is mis-set (exposure, USB bandwidth).
    camera_rate_tolerance: float = 0.9
    # How often the camera/telemetry waits poll; 5 ms is well below a 33 ms frame period.
    poll_s: float = 0.005
    # Inference may use half the loop period; the rest is capture, preprocess, MAVLink and jitter
    # headroom (ARCHITECTURE.md "Timing budget": everything but inference is kept near zero).
    inference_budget_fraction: float = 0.5
    inference_runs: int = 50  # p95 of 50 runs: the 3rd-slowest, stable enough to decide on
    inference_max_s: float = 10.0  # stop timing early on a hopeless provider
    # GPS_RAW_INT and RC_CHANNELS arrive at the bridge's telemetry rate (10 Hz); a cold GPS takes
    # minutes, but a preflight is run once the fix LED is on, so 10 s is "there is no fix".
    telemetry_wait_s: float = 10.0
    param_timeout_s: float = 2.0
    # After this many unanswered parameter reads in a row, the rest are not tried (each costs a timeout).
    param_max_misses: int = 3
    # One 4S pack drives the Maxx for roughly 20-30 min; record a whole pack.
    record_minutes: float = 30.0
    # JPEG quality of the recorder's frames (cv2.imwrite default) for the per-frame size estimate.
    record_jpeg_quality: int = 95
    # The live actuation echo: steering values held in turn (small: a visible wheel movement, within any
    # servo's travel; 0 last, so the wheels end straight), each for echo_hold_s, judged on the outputs reported
    # after echo_settle_s (the override is applied within one 20 Hz SERVO_OUTPUT_RAW sample, <= 60 ms measured
    # on ArduRover 4.7 SITL; the link asks for the stream at 10 Hz, so 0.3 s leaves 3 samples).
    echo_steer_values: Tuple[float, ...] = (0.3, -0.3, 0.0)
    echo_hold_s: float = 0.6
    echo_settle_s: float = 0.3
    # Overrides during the test go out at 20 Hz, the drive loop's rate (RC_OVERRIDE_TIME 0.5 s must never expire).
    echo_send_period_s: float = 0.05


# --------------------------------------------------------------------------- camera

def check_camera(open_camera: Callable[..., Any], cfg: VehicleConfig, *, clock: Clock = time.monotonic_ns,
                 sleep: Callable[[float], None] = time.sleep,
                 settings: PreflightSettings = PreflightSettings()) -> Tuple[CheckResult, Optional[np.ndarray]]:
    """Open the camera, collect frames for ``camera_sample_s``; returns the result and one sample image.

    ``open_camera(uri, camera_cfg)`` returns an object with ``start()``, ``latest()`` and ``close()``
    (inference.camera.CameraSource)."""
    cam_cfg = cfg.camera
    name = "camera"
    try:
        cam = open_camera(cam_cfg.source, cam_cfg)
    except UserError as exc:
        return CheckResult(name, FAIL, str(exc)), None
    try:
        cam.start()
        first = _wait(lambda: cam.latest(), clock, sleep, settings.camera_first_frame_s, settings.poll_s)
        if first is None:
            return CheckResult(name, FAIL, f"no frame from {cam_cfg.source} within "
                               f"{settings.camera_first_frame_s:.1f} s: check the cable and camera.source"), None
        stamps = [first.t_mono_ns]
        last_id = first.frame_id
        shapes = {tuple(first.image.shape[:2])}
        deadline = clock() + int(settings.camera_sample_s * 1e9)
        while clock() < deadline:
            f = cam.latest()
            if f is not None and f.frame_id != last_id:
                last_id = f.frame_id
                stamps.append(f.t_mono_ns)
                shapes.add(tuple(f.image.shape[:2]))
            sleep(settings.poll_s)
        sample = first.image
    finally:
        cam.close()
    want = (cam_cfg.height, cam_cfg.width)
    bad = sorted(s for s in shapes if s != want)
    if bad:
        h, w = bad[0]
        return CheckResult(name, FAIL, f"frames are {w}x{h}, config says {cam_cfg.width}x{cam_cfg.height}: "
                           "set camera.width/height to what the camera delivers"), sample
    if len(stamps) < 3 or stamps[-1] <= stamps[0]:
        return CheckResult(name, FAIL, f"only {len(stamps)} frame(s) in {settings.camera_sample_s:.1f} s, "
                           f"want {cam_cfg.fps:.0f} Hz: camera stalls"), sample
    rate_hz = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1e9)
    detail = (f"{cam_cfg.width}x{cam_cfg.height} at {rate_hz:.1f} Hz (config {cam_cfg.fps:.1f} Hz) "
              f"from {cam_cfg.source}")
    if rate_hz < settings.camera_rate_tolerance * cam_cfg.fps:
        return CheckResult(name, FAIL, detail + ": too slow, lower camera.fps or fix exposure/USB"), sample
    return CheckResult(name, PASS, detail), sample


def _wait(get: Callable[[], Any], clock: Clock, sleep: Callable[[float], None], timeout_s: float,
          poll_s: float) -> Any:
    deadline = clock() + int(timeout_s * 1e9)
    while True:
        value = get()
        if value is not None or clock() >= deadline:
            return value
        sleep(poll_s)


# --------------------------------------------------------------------------- model

def check_model(load_policy: Callable[..., Any], model_path: str, cfg: VehicleConfig, *,
                clock: Clock = time.monotonic_ns) -> Tuple[CheckResult, Any]:
    """Load and warm up the model, as ``drive`` does before anything moves; PASS names architecture,
    provider and the time both took (with TensorRT the first start builds the engine there, later ones
    read it from policy.trt_cache_dir), WARN when not on the first asked provider. A model the policy
    refuses at warm-up (NaN/inf outputs) FAILs here."""
    t0 = clock()
    try:
        policy = load_policy(model_path, cfg.policy)
        policy.warmup()
    except UserError as exc:
        return CheckResult("model", FAIL, str(exc)), None
    load_s = (clock() - t0) / 1e9
    meta = policy.meta
    detail = (f"{meta.architecture} {meta.precision}, {Path(str(model_path)).name}, on {policy.provider}, "
              f"loaded and warmed up in {load_s:.1f} s")
    wanted = cfg.policy.providers[0] if cfg.policy.providers else ""
    if wanted and policy.provider != wanted:
        hint = (": install the JetPack onnxruntime-gpu wheel (deploy/jetson/install.sh --ort-wheel)"
                if wanted in ("TensorrtExecutionProvider", "CUDAExecutionProvider") else "")
        return CheckResult("model", WARN, detail + f" (asked for {wanted}{hint})"), policy
    return CheckResult("model", PASS, detail), policy


# A cropped camera frame whose aspect ratio is this far from the model input's is stretched so much
# that lane geometry differs from training (CARLA 800x600 cropped to 200x88 is ~10 % off).
ASPECT_TOLERANCE = 0.25


def check_model_config(meta: Any, cfg: VehicleConfig) -> CheckResult:
    """The vehicle's crop and limits against what the model expects."""
    cam = cfg.camera
    rows = cam.height - cam.crop_top - cam.crop_bottom
    if rows <= 0:
        return CheckResult("model/config", FAIL, f"camera.crop_top {cam.crop_top} + crop_bottom {cam.crop_bottom} "
                           f"leave no rows of {cam.height}: reduce the crop")
    notes = []
    status = PASS
    if rows < meta.input_height or cam.width < meta.input_width:
        status = WARN
        notes.append(f"cropped {cam.width}x{rows} is smaller than the model input "
                     f"{meta.input_width}x{meta.input_height} (upsampled)")
    aspect_cam = cam.width / float(rows)
    aspect_model = meta.input_width / float(meta.input_height)
    if abs(aspect_cam / aspect_model - 1.0) > ASPECT_TOLERANCE:
        status = WARN
        notes.append(f"cropped aspect {aspect_cam:.2f} vs model {aspect_model:.2f}: "
                     "adjust camera.crop_top/crop_bottom")
    if cfg.limits.speed_limit_mps > meta.speed_norm_mps:
        status = WARN
        notes.append(f"limits.speed_limit_mps {cfg.limits.speed_limit_mps:.1f} above the model's speed range "
                     f"{meta.speed_norm_mps:.1f} m/s")
    base = (f"input {meta.layout} {meta.input_width}x{meta.input_height} from {cam.width}x{cam.height} "
            f"rows {cam.crop_top}..{cam.height - cam.crop_bottom}")
    return CheckResult("model/config", status, "; ".join([base] + notes))


def check_camera_contract(meta: Any, cfg: VehicleConfig) -> CheckResult:
    """The vehicle's camera against the camera in the model's metadata (deploy/camera_contract.py judges by
    how far the road moves in the model input); WARN when the model does not say (an export before the
    camera contract)."""
    from deploy.camera_contract import judge
    from inference.metadata import camera_state

    name = "camera contract"
    if meta.camera is None:
        return CheckResult(name, WARN, camera_state(meta))
    status, detail = judge(meta.camera, cfg.camera, meta.input_width, meta.input_height)
    return CheckResult(name, status, detail)


def _model_input(meta: Any, cfg: VehicleConfig, sample: Optional[np.ndarray]) -> np.ndarray:
    from inference.preprocess import preprocess

    image = sample if sample is not None else np.full((cfg.camera.height, cfg.camera.width, 3), 128, np.uint8)
    x = preprocess(image, meta, cfg.camera.crop_top, cfg.camera.crop_bottom)
    if meta.layout == "NTCHW":
        x = np.repeat(x[None], meta.sequence_length, axis=0)
    return x


def check_inference(policy: Any, model_input: np.ndarray, cfg: VehicleConfig, *, clock: Clock = time.monotonic_ns,
                    settings: PreflightSettings = PreflightSettings()) -> CheckResult:
    """Time ``policy.predict`` on ``model_input`` (a warmed-up policy); FAIL when p95 exceeds the loop budget."""
    from inference.types import CommandCode

    period_s = 1.0 / cfg.loop_rate_hz
    budget_s = settings.inference_budget_fraction * period_s
    times = []
    start = clock()
    for _ in range(settings.inference_runs):
        t0 = clock()
        policy.predict(model_input, 0.0, CommandCode.FOLLOW)
        times.append((clock() - t0) / 1e9)
        if (clock() - start) / 1e9 > settings.inference_max_s:
            break
    p50, p95 = np.percentile(times, [50, 95])
    detail = (f"p50 {p50 * 1e3:.1f} ms, p95 {p95 * 1e3:.1f} ms over {len(times)} runs on {policy.provider}; "
              f"budget {budget_s * 1e3:.1f} ms ({settings.inference_budget_fraction * 100:.0f} % of "
              f"{cfg.loop_rate_hz:.1f} Hz)")
    if p95 > budget_s:
        return CheckResult("inference", FAIL, detail + ": use TensorRT/fp16 or lower camera.fps/loop.rate_hz")
    return CheckResult("inference", PASS, detail)


# --------------------------------------------------------------------------- autopilot

def check_heartbeat(link: PreflightLink, cfg: VehicleConfig) -> CheckResult:
    """``link.connect()`` (the bridge's handshake) and what it identified."""
    try:
        link.connect(timeout_s=cfg.link.connect_timeout_s)
    except UserError as exc:
        return CheckResult("heartbeat", FAIL, str(exc))
    t = link.telemetry()
    detail = f"{t.autopilot or '?'} {t.vehicle_type or '?'}, system {t.system_id} on {cfg.link.connection}"
    if "ROVER" not in t.vehicle_type.upper() and "GROUND" not in t.vehicle_type.upper():
        return CheckResult("heartbeat", FAIL, detail + ": not a ground vehicle: flash ArduPilot Rover")
    if "ARDUPILOT" not in t.autopilot.upper():
        return CheckResult("heartbeat", WARN, detail + ": parameters are checked by ArduPilot names")
    return CheckResult("heartbeat", PASS, detail)


def wait_telemetry(link: PreflightLink, ready: Callable[[Telemetry], bool], *, clock: Clock = time.monotonic_ns,
                   sleep: Callable[[float], None] = time.sleep, timeout_s: float = 10.0,
                   poll_s: float = 0.05) -> Telemetry:
    """Newest telemetry once ``ready(telemetry)`` or the timeout passed (whatever arrived by then)."""
    deadline = clock() + int(timeout_s * 1e9)
    while True:
        t = link.telemetry()
        if ready(t) or clock() >= deadline:
            return t
        sleep(poll_s)


def check_gps(t: Any, waited_s: float) -> CheckResult:
    if t.has_fix:
        return CheckResult("gps", PASS, f"3D fix (type {t.fix_type}), {t.satellites} satellites, "
                           f"{t.lat_deg:.6f} {t.lon_deg:.6f}")
    if t.gps_t_ns <= 0:
        return CheckResult("gps", FAIL, f"no GPS_RAW_INT from the autopilot in {waited_s:.0f} s: "
                           "check the GPS cable/GPS_TYPE")
    if t.fix_type >= 3:
        return CheckResult("gps", FAIL, f"3D fix ({t.satellites} satellites) but no position (GLOBAL_POSITION_INT) "
                           f"after {waited_s:.0f} s: wait for the autopilot's EKF to initialise")
    what = "2D fix only" if t.fix_type == 2 else f"no fix (type {t.fix_type})"
    return CheckResult("gps", FAIL, f"{what}, {t.satellites} satellites after {waited_s:.0f} s: "
                       "wait for a 3D fix with open sky")


def check_rc_switch(t: Any, cfg: VehicleConfig) -> CheckResult:
    ch = cfg.channels.autonomy_switch_channel
    thr = cfg.channels.autonomy_switch_threshold_pwm
    if t.rc_t_ns <= 0:
        return CheckResult("rc switch", FAIL, "no RC_CHANNELS from the autopilot: is the receiver connected?")
    pwm = t.rc_pwm(ch)
    if pwm is None:
        return CheckResult("rc switch", FAIL, f"RC channel {ch} absent ({len(t.rc_channels_pwm)} channels): bind "
                           f"the receiver and assign the autonomy switch to channel {ch}")
    if pwm >= thr:
        return CheckResult("rc switch", FAIL, f"autonomy switch on channel {ch} is ON ({pwm} us >= {thr}): "
                           "switch it off before starting")
    return CheckResult("rc switch", PASS, f"channel {ch} present and off ({pwm} us < {thr})")


# --------------------------------------------------------------------------- the actuation echo, live

def check_echo_live(link: PreflightLink, cfg: VehicleConfig, read_param: Callable[[str], Optional[float]], *,
                    clock: Clock = time.monotonic_ns, sleep: Callable[[float], None] = time.sleep,
                    settings: PreflightSettings = PreflightSettings()) -> CheckResult:
    """Move the steering through ``settings.echo_steer_values`` while the autopilot is disarmed in an allowed
    mode (ArduRover passes the steering through disarmed in MANUAL and holds the throttle at trim:
    docs/ardupilot.md) and compare SERVO_OUTPUT_RAW with what the parameters predict and with what was sent.
    The channels are released afterwards whatever happens."""
    from firmware_bridge.echo import STEERING, echo_value, expected_output_pwm, read_chain

    name = "actuation echo live"
    sc = cfg.channels.steering
    t = link.telemetry()
    if t.armed:
        return CheckResult(name, SKIP, "armed: the check moves nothing on an armed truck; run drive --check disarmed")
    allowed = tuple(m.upper() for m in cfg.link.allowed_modes)
    if t.mode.upper() not in allowed:
        return CheckResult(name, SKIP, f"mode {t.mode or 'unknown'}: outside {'/'.join(allowed)} a disarmed Rover "
                           "holds its outputs; with the mode switch at MANUAL (disarmed) the check moves the "
                           "steering +-0.3 to see them")
    chain, missing = read_chain(read_param, STEERING, sc.channel)
    if chain is None:
        return CheckResult(name, SKIP, f"no answer for {', '.join(missing)} (the actuation echo row says so)")
    if _wait(lambda: link.telemetry().servo_t_ns or None, clock, sleep, 1.0, settings.poll_s) is None:
        return CheckResult(name, WARN, "no SERVO_OUTPUT_RAW from the autopilot within 1 s: drive cannot judge "
                           "the actuation echo (the link asks for it with SET_MESSAGE_INTERVAL; check SRn_RC_CHAN)")
    observed = {}  # value -> median output PWM on the steering channel
    try:
        for v in settings.echo_steer_values:
            start = clock()
            settled = start + int(settings.echo_settle_s * 1e9)
            samples, last = [], 0
            while clock() - start < settings.echo_hold_s * 1e9:
                if not link.send_echo_test(v):
                    return CheckResult(name, SKIP, "the autopilot armed or the link went quiet during the test: "
                                       "run drive --check again disarmed")
                tel = link.telemetry()
                if tel.servo_t_ns != last and tel.servo_t_ns >= settled and len(tel.servo_outputs_pwm) >= sc.channel:
                    last = tel.servo_t_ns
                    samples.append(tel.servo_outputs_pwm[sc.channel - 1])
                sleep(settings.echo_send_period_s)
            if not samples:
                return CheckResult(name, WARN, f"no SERVO_OUTPUT_RAW during the {settings.echo_hold_s:.1f} s at "
                                   f"{v:+.2f}: drive cannot judge the actuation echo")
            observed[v] = sorted(samples)[len(samples) // 2]
    finally:
        link.release()
    out = f"SERVO{sc.channel}"
    shown = out + " " + ", ".join(f"{v:+.1f} -> {pwm} us" for v, pwm in observed.items())
    if all(abs(pwm - chain.servo_trim) <= 2 for pwm in observed.values()) and any(observed):
        return CheckResult(name, SKIP, f"{out} stayed at trim ({shown}) while disarmed: this autopilot holds the "
                           "steering when disarmed; drive's echo monitor judges it once engaged")
    # One echo unit at this output: the tolerance in microseconds on the narrower side of trim.
    tol_us = ECHO_TOLERANCE * min(chain.servo_max - chain.servo_trim, chain.servo_trim - chain.servo_min)
    for v, pwm in observed.items():
        want = expected_output_pwm(v, sc, chain)
        if want is None or abs(pwm - want) > tol_us:
            return CheckResult(name, FAIL, f"{out} shows {pwm} us for {v:+.2f} commanded where the parameters "
                               f"predict {want} us ({shown}): another sender overrides RC{sc.channel} (a ground "
                               "station or a second companion with the GCS system id), or the steering servo is not "
                               f"on output {sc.channel}")
    for v, pwm in observed.items():
        got = echo_value(pwm, chain.servo_min, chain.servo_trim, chain.servo_max, sc.output_reversed)
        if abs(got - v) > ECHO_TOLERANCE:
            return CheckResult(name, FAIL, f"steering {v:+.2f} arrives at {out} as {got:+.2f} ({shown}), as the "
                               "parameters predict: see the actuation echo row for the parameter")
    return CheckResult(name, PASS, f"{shown}: as sent (disarmed, throttle held at trim)")


# --------------------------------------------------------------------------- disk

def estimate_frame_bytes(cfg: VehicleConfig, sample: Optional[np.ndarray], quality: int = 95) -> int:
    """Bytes of one recorded JPEG: the sample frame encoded as the recorder does, else 1/10 of raw
    (typical JPEG compression of camera images)."""
    if sample is not None:
        import cv2

        ok, buf = cv2.imencode(".jpg", sample, [int(cv2.IMWRITE_JPEG_QUALITY), int(quality)])
        if ok:
            return int(buf.size)
    return cfg.camera.width * cfg.camera.height * 3 // 10


def check_disk(path: Path, frame_bytes: int, cfg: VehicleConfig, *, minutes: float = 30.0,
               disk_usage: Callable[[str], Any] = shutil.disk_usage) -> CheckResult:
    target = Path(path).expanduser()
    probe = target
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    free = disk_usage(str(probe)).free
    need = int(frame_bytes * cfg.camera.fps * minutes * 60)
    detail = (f"{free / 1e9:.1f} GB free at {probe}, {minutes:.0f} min of recording at {cfg.camera.fps:.0f} Hz "
              f"needs {need / 1e9:.1f} GB ({frame_bytes / 1e3:.0f} kB/frame)")
    if free < need:
        return CheckResult("disk", FAIL, detail + ": free space or record elsewhere")
    return CheckResult("disk", PASS, detail)


def check_realtime(cfg: VehicleConfig, enter: Optional[Callable[[int], Any]] = None) -> CheckResult:
    """Would ``drive`` get its SCHED_FIFO priority (``loop.realtime_priority``)? Tried and undone at once."""
    prio = cfg.loop.realtime_priority
    if prio <= 0:
        return CheckResult("realtime", SKIP, "loop.realtime_priority = 0: normal scheduling")
    if enter is None:
        from inference.realtime import enter_realtime

        enter = enter_realtime
    sched = enter(prio)
    try:
        if sched.active:
            return CheckResult("realtime", PASS, f"SCHED_FIFO {prio} permitted for the drive loop")
        # The truck drives without it, with more timing jitter: a warning, not a failure.
        return CheckResult("realtime", WARN, sched.refused)
    finally:
        sched.restore()


# --------------------------------------------------------------------------- the table

# Width of the CHECK column: the longest row name the shipped configs produce ("param RC_OVERRIDE_TIME").
NAME_WIDTH = 22


def format_row(name: str, status: str, detail: str) -> str:
    return f"{name:<{NAME_WIDTH}}  {status:<6} {detail}"


def format_summary(results: List[CheckResult]) -> str:
    counts = {s: sum(1 for r in results if r.status == s) for s in (PASS, WARN, FAIL, SKIP)}
    verdict = "NOT READY" if counts[FAIL] else "READY"
    return (f"{verdict}: {len(results)} checks, {counts[PASS]} PASS, {counts[WARN]} WARN, "
            f"{counts[FAIL]} FAIL, {counts[SKIP]} SKIP")


def format_table(results: List[CheckResult]) -> str:
    lines = [format_row("CHECK", "RESULT", "DETAIL")]
    lines += [format_row(r.name, r.status, r.detail) for r in results]
    lines.append(format_summary(results))
    return "\n".join(lines)


def _guard(name: str, fn: Callable[[], Any], default: Any = None) -> Tuple[Optional[CheckResult], Any]:
    """Run one check; anything unexpected becomes that check's FAIL row rather than a traceback."""
    try:
        return None, fn()
    except UserError as exc:
        return CheckResult(name, FAIL, str(exc)), default
    except Exception as exc:  # a preflight reports every check, whatever one of them hits
        log.debug("preflight check %s raised", name, exc_info=True)
        return CheckResult(name, FAIL, f"internal error {type(exc).__name__}: {exc}"), default


def _default_open_camera(uri: str, cam_cfg: Any) -> Any:
    from inference.camera import open_camera

    return open_camera(uri, cam_cfg)


def _default_load_policy(path: str, policy_cfg: Any) -> Any:
    from inference.policy import Policy

    return Policy(path, policy_cfg)


def _default_link(cfg: VehicleConfig) -> PreflightLink:
    from firmware_bridge.link import VehicleLink

    return VehicleLink(cfg.link, cfg.channels)


def run_preflight(cfg: VehicleConfig, model_path: Optional[str], out: Optional[IO[str]] = None, *,
                  record_dir: Optional[str] = None,
                  open_camera: Callable[..., Any] = _default_open_camera,
                  load_policy: Callable[..., Any] = _default_load_policy,
                  make_link: Callable[[VehicleConfig], PreflightLink] = _default_link,
                  clock: Clock = time.monotonic_ns, sleep: Callable[[float], None] = time.sleep,
                  disk_usage: Callable[[str], Any] = shutil.disk_usage,
                  settings: PreflightSettings = PreflightSettings(),
                  enter_realtime: Optional[Callable[[int], Any]] = None) -> int:
    """Run every check, printing the table to ``out`` (default sys.stdout) row by row as each check
    finishes (a first TensorRT start can take a while); 0 when nothing FAILed, 1 otherwise."""
    out = sys.stdout if out is None else out
    results = []  # type: List[CheckResult]
    out.write(format_row("CHECK", "RESULT", "DETAIL") + "\n")
    out.flush()

    def add(rows: Any) -> None:
        for r in rows if isinstance(rows, list) else [rows]:
            results.append(r)
            out.write(format_row(r.name, r.status, r.detail) + "\n")
            out.flush()

    # camera
    err, got = _guard("camera", lambda: check_camera(open_camera, cfg, clock=clock, sleep=sleep, settings=settings),
                      (None, None))
    add(err or got[0])
    sample = got[1]

    # model
    if not model_path:
        add(CheckResult("model", FAIL, "no model given: pass --model MODEL.onnx"))
    else:
        err, got = _guard("model", lambda: check_model(load_policy, model_path, cfg, clock=clock), (None, None))
        add(err or got[0])
        policy = got[1]
        if policy is not None:
            err, row = _guard("model/config", lambda: check_model_config(policy.meta, cfg))
            add(err or row)
            err, row = _guard("camera contract", lambda: check_camera_contract(policy.meta, cfg))
            add(err or row)
            err, row = _guard("inference", lambda: check_inference(
                policy, _model_input(policy.meta, cfg, sample), cfg, clock=clock, settings=settings))
            add(err or row)
        else:
            add(CheckResult("inference", SKIP, "model did not load"))

    # autopilot
    link = None
    err, link = _guard("heartbeat", lambda: make_link(cfg))
    if err is not None:
        add(err)
    else:
        try:
            err, row = _guard("heartbeat", lambda: check_heartbeat(link, cfg))
            row = err or row
            add(row)
            if row.failed:
                add(CheckResult("params/gps/rc", SKIP, "no autopilot"))
            else:
                _autopilot_checks(link, cfg, add, clock, sleep, settings)
        finally:
            _guard("link close", link.close)

    # disk
    where = Path(record_dir) if record_dir else Path.cwd()
    err, row = _guard("disk", lambda: check_disk(where, estimate_frame_bytes(cfg, sample, settings.record_jpeg_quality),
                                                 cfg, minutes=settings.record_minutes, disk_usage=disk_usage))
    add(err or row)

    err, row = _guard("realtime", lambda: check_realtime(cfg, enter_realtime))
    add(err or row)

    out.write(format_summary(results) + "\n")
    out.flush()
    return 1 if any(r.failed for r in results) else 0


def _autopilot_checks(link: PreflightLink, cfg: VehicleConfig, add: Callable[[Any], None], clock: Clock,
                      sleep: Callable[[float], None], settings: PreflightSettings) -> None:
    link.start()

    def read_param(name: str) -> Optional[float]:
        value = link.read_param(name, timeout_s=settings.param_timeout_s)
        return None if value is None or not math.isfinite(value) else float(value)

    err, rows = _guard("params", lambda: check_params(read_param, param_rules(cfg),
                                                      max_misses=settings.param_max_misses))
    add(err or rows)
    params_answered = not (err or any("unanswered" in r.detail for r in rows))
    if params_answered:
        err, row = _guard("mode switch", lambda: check_mode_switch(read_param, cfg))
        add(err or row)
        err, row = _guard("switch threshold", lambda: check_switch_calibration(read_param, cfg))
        add(err or row)
        # The longest a throttle step may take at the output: the loop's stale-frame limit.
        max_lag_s = cfg.limits.stale_frame_periods / cfg.loop_rate_hz
        err, row = _guard("actuation echo", lambda: check_actuation_echo(read_param, cfg, max_lag_s))
        add(err or row)
    t0 = clock()
    err, t = _guard("gps", lambda: wait_telemetry(link, lambda t: t.has_fix and t.rc_t_ns > 0, clock=clock,
                                                  sleep=sleep, timeout_s=settings.telemetry_wait_s))
    if err is not None:
        add([err, CheckResult("rc switch", SKIP, "no telemetry")])
        return
    waited_s = (clock() - t0) / 1e9
    add(check_gps(t, waited_s))
    add(check_rc_switch(t, cfg))
    if params_answered:
        err, row = _guard("actuation echo live", lambda: check_echo_live(link, cfg, read_param, clock=clock,
                                                                         sleep=sleep, settings=settings))
        add(err or row)

