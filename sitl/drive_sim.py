"""``drive --sim``: the bundled model drives the simulated truck through the simulated town.

What a user would do by hand, in one command: start ``sitl`` as a separate process on loopback (MAVLink
over UDP, the camera as an MJPEG stream), upload the town's route to the simulated autopilot as a ground
station would, switch to MANUAL, arm, turn the radio's autonomy switch on, and run the normal drive loop
with ``--route autopilot`` until the goal. ``drive`` talks to the simulator exactly as to the truck: this
module orchestrates processes and writes the report; the simulator runs as its own process (no other
module of ``sitl`` is imported here). It lives in ``sitl/`` because it knows the simulator's CLI and the
bundled model's place (models/zoo); ``drive --sim`` imports it only when --sim is given.

Report folder: ``trajectory.png`` (the drive over the town map, coloured by the active command, with the
route), ``latency.png`` (capture -> MAVLink-sent histogram), ``summary.json``, ``drive.jsonl`` (every step),
``sitl.log``. Exit 0 only when the goal was reached.
"""
import dataclasses
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from firmware_bridge.errors import UserError
from inference.config import VehicleConfig, to_dict
from inference.types import CommandCode

log = logging.getLogger(__name__)

BUNDLED_MODEL = Path(__file__).resolve().parent.parent / "models" / "zoo" / "cil_sim.onnx"
SITL_READY_TIMEOUT_S = 60.0
# BGR colours per command for the trajectory picture.
COMMAND_COLOURS = {CommandCode.FOLLOW: (235, 235, 235), CommandCode.LEFT: (255, 140, 0),
                   CommandCode.RIGHT: (40, 40, 230), CommandCode.STRAIGHT: (40, 200, 40)}


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def new_report_dir(out: Optional[str], town: str, weather: str) -> Path:
    """A fresh folder: ``out`` if new or empty, else ``out_2``, ``out_3`` ... (never overwrite)."""
    base = Path(out) if out else Path("runs") / "sim" / ("%s_%s_%s" % (town, weather, time.strftime("%Y%m%d-%H%M%S")))
    path, n = base, 1
    while path.exists() and any(path.iterdir()):
        n += 1
        path = base.with_name("%s_%d" % (base.name, n))
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError("%s: cannot create the report folder (%s): pass --out DIR" % (path, exc.strerror)) from None
    return path


def _sitl(*args: str) -> List[str]:
    return [sys.executable, "-m", "sitl"] + list(args)


def _run_sitl_tool(args: List[str], what: str) -> None:
    r = subprocess.run(_sitl(*args), capture_output=True, text=True, timeout=120)
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or ["exit %d" % r.returncode])[-1]
        raise UserError("sitl %s failed: %s" % (what, last))


class SitlProcess:
    """The simulator as a child process; ``READY`` on its stdout means MAVLink and camera are up."""

    def __init__(self, args: List[str], log_path: Path) -> None:
        self._log = open(log_path, "w", encoding="utf-8")
        self.proc = subprocess.Popen(_sitl(*args), stdout=subprocess.PIPE, stderr=self._log, text=True,
                                     start_new_session=True)
        self._ready = threading.Event()
        self._reader = threading.Thread(target=self._read, name="sitl-stdout", daemon=True)
        self._reader.start()
        self.log_path = log_path

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            if line.strip() == "READY":
                self._ready.set()
            self._log.write(line)
            self._log.flush()

    def wait_ready(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._ready.wait(0.1):
                return
            if self.proc.poll() is not None:
                break
        tail = ""
        try:
            tail = (self.log_path.read_text().strip().splitlines() or [""])[-1]
        except OSError:
            pass
        self.stop()
        raise UserError("the simulator did not come up within %.0f s (%s): see %s"
                        % (timeout_s, tail or "no output", self.log_path))

    def stop(self) -> None:
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
                self.proc.wait(timeout=10)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                try:
                    os.killpg(self.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                self.proc.wait(timeout=5)
        self._reader.join(timeout=2)
        self._log.close()


# --------------------------------------------------------------------------- report drawing

def _read_steps(path: Path) -> List[Dict[str, Any]]:
    rows = []
    if path.exists():
        with open(path, encoding="utf-8") as f:
            for line in f:
                try:
                    rows.append(json.loads(line))
                except ValueError:
                    continue  # a torn last line from a killed run
    return rows


def draw_trajectory(map_dir: Path, steps: List[Dict[str, Any]], route_latlon: List[Tuple[float, float]],
                    out_png: Path) -> None:
    import cv2

    from inference.geodesy import LocalFrame

    img = cv2.imread(str(map_dir / "map.png"))
    geo = json.loads((map_dir / "map.json").read_text())
    frame = LocalFrame(geo["home_lat_deg"], geo["home_lon_deg"])
    m_per_px = geo["m_per_px"]
    top_north = geo["origin_north_m"] + geo["height_px"] * m_per_px

    def px(lat: float, lon: float) -> Tuple[int, int]:
        e, n = frame.to_enu(lat, lon)
        return int(round((e - geo["origin_east_m"]) / m_per_px)), int(round((top_north - n) / m_per_px))

    pts = [px(lat, lon) for lat, lon in route_latlon]
    for a, b in zip(pts, pts[1:]):
        cv2.line(img, a, b, (0, 215, 255), 6, cv2.LINE_AA)
    prev = None
    for s in steps:
        if s.get("lat_deg") is None or s.get("lon_deg") is None:
            continue
        p = px(s["lat_deg"], s["lon_deg"])
        code = s.get("command")
        colour = COMMAND_COLOURS.get(CommandCode(code), (255, 255, 255)) if code in (2, 3, 4, 5) else (128, 128, 128)
        if prev is not None:
            cv2.line(img, prev, p, colour, 4, cv2.LINE_AA)
        prev = p
    if pts:
        cv2.circle(img, pts[0], 12, (0, 200, 0), -1)
        cv2.circle(img, pts[-1], 12, (0, 0, 220), -1)
    y = 30
    for code, colour in COMMAND_COLOURS.items():
        cv2.rectangle(img, (20, y - 16), (44, y + 4), colour, -1)
        cv2.putText(img, code.name, (52, y), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (20, 20, 20), 2, cv2.LINE_AA)
        y += 30
    cv2.putText(img, "route", (52, y), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (20, 20, 20), 2, cv2.LINE_AA)
    cv2.rectangle(img, (20, y - 10), (44, y - 4), (0, 215, 255), -1)
    cv2.imwrite(str(out_png), img)


def draw_histogram(values_ms: List[float], out_png: Path, title: str) -> None:
    import cv2

    w, h, pad = 640, 360, 50
    img = np.full((h, w, 3), 255, np.uint8)
    if values_ms:
        v = np.asarray(values_ms, float)
        hi = max(float(np.percentile(v, 99.5)) * 1.1, 1e-3)
        counts, edges = np.histogram(np.clip(v, 0, hi), bins=40, range=(0, hi))
        bw = (w - 2 * pad) / len(counts)
        top = max(int(counts.max()), 1)
        for i, c in enumerate(counts):
            x0 = int(pad + i * bw)
            y0 = int(h - pad - (h - 2 * pad) * c / top)
            cv2.rectangle(img, (x0, y0), (int(x0 + bw) - 1, h - pad), (200, 120, 40), -1)
        for q, colour in ((50, (0, 150, 0)), (99, (0, 0, 220))):
            x = int(pad + (w - 2 * pad) * np.percentile(v, q) / hi)
            cv2.line(img, (x, pad), (x, h - pad), colour, 2)
            cv2.putText(img, "p%d %.1f ms" % (q, np.percentile(v, q)), (x + 4, pad + 14 * (q // 50)),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)
        for frac in (0.0, 0.5, 1.0):
            x = int(pad + (w - 2 * pad) * frac)
            cv2.putText(img, "%.0f" % (hi * frac), (x - 10, h - pad + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                        (0, 0, 0), 1, cv2.LINE_AA)
    cv2.line(img, (pad, h - pad), (w - pad, h - pad), (0, 0, 0), 1)
    cv2.putText(img, title, (pad, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "ms", (w - pad + 6, h - pad + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.imwrite(str(out_png), img)


def _pct(values: List[float], q: float) -> Optional[float]:
    return round(float(np.percentile(values, q)), 3) if values else None


def write_report(out: Path, steps: List[Dict[str, Any]], route_latlon: List[Tuple[float, float]],
                 summary: Dict[str, Any]) -> Dict[str, Any]:
    latency = [s["ms"]["latency"] for s in steps if s.get("ms", {}).get("latency") is not None]
    inference_ms = [s["ms"]["inference"] for s in steps if s.get("ms", {}).get("inference") is not None]
    step_ms = [s["ms"]["step"] for s in steps if s.get("ms", {}).get("step") is not None]
    engaged = sum(1 for s in steps if s.get("sent", {}).get("engaged"))
    per_command: Dict[str, int] = {}
    for s in steps:
        if s.get("command") in (2, 3, 4, 5) and s.get("sent", {}).get("engaged"):
            name = CommandCode(s["command"]).name
            per_command[name] = per_command.get(name, 0) + 1
    dist = 0.0
    pts = [(s["lat_deg"], s["lon_deg"]) for s in steps if s.get("lat_deg") is not None]
    if len(pts) > 1:
        from inference.geodesy import distance_m

        dist = sum(distance_m(a[0], a[1], b[0], b[1]) for a, b in zip(pts, pts[1:]))
    summary = dict(summary)
    summary.update({
        "steps": len(steps), "engaged_steps": engaged, "steps_per_command": per_command,
        "distance_driven_m": round(dist, 1),
        "latency_ms": {"p50": _pct(latency, 50), "p99": _pct(latency, 99), "n": len(latency)},
        "inference_ms": {"p50": _pct(inference_ms, 50), "p99": _pct(inference_ms, 99)},
        "step_ms": {"p50": _pct(step_ms, 50), "p99": _pct(step_ms, 99)},
    })
    try:
        draw_trajectory(out, steps, route_latlon, out / "trajectory.png")
    except Exception as exc:  # noqa: BLE001 - a missing map must not hide the drive's result
        log.warning("trajectory picture not drawn: %s", exc)
    draw_histogram(latency, out / "latency.png", "capture -> MAVLink sent latency (%d frames)" % len(latency))
    (out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    try:
        from inference.report import write_drive_report

        write_drive_report(out, steps, route_latlon, summary)
    except Exception as exc:  # noqa: BLE001 - the page is a view of the files above, never the result
        log.warning("report page not written: %s", exc)
    return summary


def pace_against_expert(expert_json: Path, summary: Dict[str, Any]) -> Dict[str, Any]:
    """``expert_time_s`` (the expert's time on the same route, from ``sitl route --expert-json``) and
    ``pace`` = expert time / the drive's time, when both reached the goal; {} without the file."""
    try:
        ref = json.loads(expert_json.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    out: Dict[str, Any] = {"expert_time_s": ref.get("time_s"), "expert_mean_speed_mps": ref.get("mean_speed_mps")}
    dur = summary.get("duration_s")
    if ref.get("outcome") == "success" and summary.get("goal_reached") and dur:
        out["pace"] = round(float(ref["time_s"]) / float(dur), 3)
    return out


# --------------------------------------------------------------------------- the run

def main(args: Any, cfg: VehicleConfig) -> int:
    from firmware_bridge.link import VehicleLink
    from firmware_bridge.mission_file import read_qgc_wpl
    from inference.camera import open_camera
    from inference.drive import DriveLoop, capture_preprocessor
    from inference.policy import Policy
    from inference.route import load_route_source

    town = args.town or "town1"
    weather = args.weather or "clear_noon"
    route_name = args.route or "default"
    duration_s = float(args.duration or 240.0)
    model = Path(args.model) if args.model else BUNDLED_MODEL
    if not model.is_file():
        raise UserError("%s: no such model: pass --model M.onnx, or train the bundled one (see models/zoo/README.md)"
                        % model)
    policy = Policy(str(model), cfg.policy)
    policy.warmup()  # a broken model fails here, before the simulator starts

    out = new_report_dir(args.out, town, weather)
    wp = out / "route.waypoints"
    _run_sitl_tool(["route", "--town", town, "--route", route_name, "--out", str(wp), "--expert-json",
                    str(out / "expert.json"), "--vehicle", args.vehicle or "sim"], "route")
    _run_sitl_tool(["map", "--town", town, "--out", str(out)], "map")
    mav_port, cam_port = _free_port(socket.SOCK_DGRAM), _free_port(socket.SOCK_STREAM)
    switch = "%d=%d" % (cfg.channels.autonomy_switch_channel, 1900)
    # --ardupilot [BIN]: sitl runs the real firmware as the autopilot (it finds BIN, or says why not).
    firmware = getattr(args, "ardupilot", None)
    firmware_args = [] if firmware is None else (["--ardupilot", firmware] if firmware else ["--ardupilot"])
    sitl = SitlProcess(["run", "--town", town, "--weather", weather, "--route", route_name,
                        "--link", "udpout:127.0.0.1:%d" % mav_port, "--camera-port", str(cam_port),
                        "--rc", switch, "--duration", str(duration_s + 120), "--vehicle", args.vehicle or "sim"]
                       + firmware_args + sum((["--set", o] for o in args.overrides), []), out / "sitl.log")
    cfg = dataclasses.replace(
        cfg, link=dataclasses.replace(cfg.link, connection="udp:127.0.0.1:%d" % mav_port),
        camera=dataclasses.replace(cfg.camera, source="http://127.0.0.1:%d/stream.mjpg" % cam_port),
        loop=dataclasses.replace(cfg.loop, run_log=str(out / "drive.jsonl")))
    link = camera = loop = view = recorder = None
    summary_in: Dict[str, Any] = {"town": town, "weather": weather, "route": route_name, "model": str(model),
                                  "goal_reached": False}
    t_start = time.monotonic()
    try:
        sitl.wait_ready(SITL_READY_TIMEOUT_S)
        print("drive --sim: simulator up; watch the camera at http://127.0.0.1:%d/" % cam_port, file=sys.stderr)
        link = VehicleLink(cfg.link, cfg.channels)
        link.connect(cfg.link.connect_timeout_s)
        link.start()
        items = read_qgc_wpl(str(wp))
        link.upload_mission(items)
        print("drive --sim: uploaded %d mission items to the simulated autopilot" % len(items), file=sys.stderr)
        mode = cfg.link.allowed_modes[0] if cfg.link.allowed_modes else "MANUAL"
        link.set_mode(mode)
        start = next((it for it in items if it.is_navigation), None)
        if start is not None:  # like a driver: wait for the GPS position before arming and driving
            _wait_position(link, start.lat_deg, start.lon_deg, timeout_s=150.0 if firmware is not None else 90.0,
                           need_ekf=firmware is not None)
        _arm_when_ready(link, timeout_s=90.0 if firmware is not None else 30.0)
        route = load_route_source("autopilot", link, cfg.route)
        camera = open_camera(cfg.camera.source, cfg.camera, prepare=capture_preprocessor(policy, cfg))
        camera.start()
        from inference.web import start_live_view

        view = start_live_view(getattr(args, "web", None) or "127.0.0.1:0", cfg, route, map_dir=out)
        observers: List[Any] = []
        if args.record:
            # --record DIR: the frames, the labels (the policy's, as it drives) and what a replay needs
            # (drive --replay DIR/run_NNN reproduces this run's controls and reasons).
            from inference.recording import RunWriter
            from inference.replay import ReplayLog

            recorder = RunWriter(args.record, camera=to_dict(cfg.camera), vehicle=cfg.name,
                                 extra_meta={"model": str(model.resolve()), "route": "autopilot", "sim": True})
            observers.append(ReplayLog(recorder.path, cfg, model=str(model.resolve()), route="autopilot"))
            print("drive --sim: recording to %s" % recorder.path, file=sys.stderr)
        loop = DriveLoop(camera, policy, route, link, config=cfg, recorder=recorder,
                         status=lambda line: print("drive: " + line, file=sys.stderr, flush=True),
                         observers=observers + ([view] if view is not None else []))
        summary = loop.run(duration_s=duration_s)
        summary_in.update({"reason": summary.reason, "overruns": summary.overruns,
                           "duration_s": round(summary.duration_s, 2),
                           "loop_rate_hz": round(summary.steps / summary.duration_s, 2) if summary.duration_s else None,
                           "goal_reached": summary.reason == "goal reached"})
    finally:
        if view is not None:
            view.close()
        if loop is not None:
            loop.finish()
        elif recorder is not None:
            recorder.close()
        if link is not None:
            try:
                link.arm(False)
            except UserError as exc:
                log.warning("disarm at the end failed: %s", exc)
            link.close()
        if camera is not None:
            camera.close()
        sitl.stop()
    summary_in["wall_s"] = round(time.monotonic() - t_start, 1)
    summary_in.update(pace_against_expert(out / "expert.json", summary_in))
    route_latlon = [(it.lat_deg, it.lon_deg) for it in read_qgc_wpl(str(wp)) if it.is_navigation]
    report = write_report(out, _read_steps(out / "drive.jsonl"), route_latlon, summary_in)
    print(json.dumps({k: report[k] for k in ("goal_reached", "reason", "distance_driven_m", "duration_s",
                                             "expert_time_s", "pace", "latency_ms") if k in report}, sort_keys=True))
    print("drive --sim: report in %s (index.html, trajectory.png, latency.png, summary.json)" % out, file=sys.stderr)
    return 0 if report.get("goal_reached") else 1


# EKF_STATUS_REPORT.flags: ESTIMATOR_POS_HORIZ_ABS, ESTIMATOR_CONST_POS_MODE.
_EKF_POS_HORIZ_ABS, _EKF_CONST_POS_MODE = 16, 128


def _wait_position(link: Any, lat_deg: float, lon_deg: float, timeout_s: float, within_m: float = 2.0,
                   need_ekf: bool = False) -> None:
    """Wait until the autopilot's position is within ``within_m`` of the truck's start and, with ``need_ekf``
    (the real firmware), its EKF fuses the GPS: ArduPilot's EKF3 does ~40 s after boot, and until then
    reports the GPS's own 5 Hz position and speed (DCM fallback), 0.3 s behind the truck."""
    from inference.geodesy import distance_m

    deadline = time.monotonic() + timeout_s
    while True:
        tel = link.telemetry()
        d = (distance_m(tel.lat_deg, tel.lon_deg, lat_deg, lon_deg)
             if tel.position_t_ns and tel.fix_type >= 3 and tel.lat_deg == tel.lat_deg else None)
        ekf = link.latest("EKF_STATUS_REPORT")
        flags = int(ekf[0].flags) if ekf else 0
        ekf_ok = not need_ekf or (bool(flags & _EKF_POS_HORIZ_ABS) and not flags & _EKF_CONST_POS_MODE)
        if d is not None and d <= within_m and ekf_ok:
            return
        if time.monotonic() >= deadline:
            raise UserError("the autopilot's position is %s from the route's start%s after %.0f s: check its GPS "
                            "and EKF (sitl.log)" % ("%.1f m" % d if d is not None else "unknown",
                                                    "" if ekf_ok else " and its EKF does not use the GPS", timeout_s))
        time.sleep(0.5)


def _arm_when_ready(link: Any, timeout_s: float) -> None:
    """The simulated autopilot refuses to arm until its GPS has a fix, as the real one does."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            link.arm(True)
            return
        except UserError:
            if time.monotonic() >= deadline:
                raise
            time.sleep(1.0)
