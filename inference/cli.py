"""The ``drive`` CLI: run the policy on the truck (or the simulator) in a camera loop.

  drive --model model.onnx --mavlink udp:127.0.0.1:14550 --camera 0 --route autopilot
  drive --model model.onnx --camera clip.mp4 --command FOLLOW --dry-run      # no MAVLink: print controls
  drive --mavlink /dev/ttyTHS2:921600 --camera 0 --record runs/             # record the human, no model
  drive --check --model model.onnx                                          # preflight PASS/FAIL table
  drive --sim            # the bundled model drives the simulated truck through the simulated town

SIGINT/SIGTERM: release the channels, close the files, exit 0. Any internal error: neutral and
release first, then the error, then a non-zero exit (systemd restarts the service).
"""
import argparse
import dataclasses
import json
import logging
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, Dict, List, Optional

from inference.cliutil import add_config_args, run_cli, setup_logging
from inference.config import VehicleConfig, load_vehicle_config, to_dict
from inference.errors import UserError

if TYPE_CHECKING:
    from firmware_bridge.link import VehicleLink
    from inference.camera import CameraSource
    from inference.drive import DriveLoop, RunSummary
    from inference.interfaces import CommandSource, ControlLink, DrivePolicy, MissionSource
    from inference.recording import RunWriter
    from inference.web import LiveView

log = logging.getLogger("drive")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="drive", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", help="exported ONNX policy (with branchpilot metadata)")
    p.add_argument("--mavlink", help="MAVLink connection (overrides link.connection), e.g. /dev/ttyTHS2:921600, udp:127.0.0.1:14550")
    p.add_argument("--camera", help="camera URI (overrides camera.source): 0, /dev/video0, file.mp4, DIR, gst:..., http://...")
    p.add_argument("--camera-fps", type=float, help="pace a video file or image folder at this rate")
    p.add_argument("--route", help="autopilot (the mission on the Pixhawk) or a route file (.waypoints, .plan, .geojson, .csv)")
    p.add_argument("--command", help="fixed high-level command instead of a route (FOLLOW, LEFT, RIGHT, STRAIGHT)")
    p.add_argument("--record", metavar="DIR", help="record frames + labels for fine-tuning into DIR (and what a "
                   "replay needs: replay.jsonl, replay_frames/)")
    p.add_argument("--shadow", action="store_true",
                   help="the policy runs on the live camera and route while the human drives by radio; nothing is "
                        "sent; the agreement report goes to the --record run's shadow/ folder")
    p.add_argument("--replay", metavar="RUN", help="re-run a recorded run (drive --record) through the same loop with no "
                   "link: the same model must reproduce its controls; --model M shows where M differs on it")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--tlog", metavar="FILE", help="write the MAVLink stream to a .tlog")
    p.add_argument("--dry-run", action="store_true", help="no MAVLink: print the controls it would send")
    p.add_argument("--check", action="store_true", help="preflight: PASS/FAIL table, non-zero exit on any FAIL")
    p.add_argument("--sim", action="store_true", help="drive the bundled model in the simulator (starts sitl)")
    p.add_argument("--town", help="with --sim: town name")
    p.add_argument("--weather", help="with --sim: weather name")
    p.add_argument("--out", help="report folder (with --sim)")
    p.add_argument("--web", metavar="[HOST:]PORT",
                   help="serve the read-only live view (camera, command, controls, branches, map, timing) on "
                        "localhost:PORT or HOST:PORT (0 = a free port); off by default, on with --sim "
                        "(--web off to disable)")
    p.add_argument("--ardupilot", nargs="?", const="", metavar="BIN",
                   help="with --sim: the real ArduPilot Rover SITL firmware as the autopilot "
                        "(default $ARDUROVER, then ../shared/ardupilot/ardurover)")
    p.add_argument("--run-log", metavar="FILE", help="JSONL log of every step (overrides loop.run_log)")
    add_config_args(p, default_vehicle=None)
    return p


def config_from_args(args: argparse.Namespace) -> VehicleConfig:
    cfg = load_vehicle_config(args.vehicle or ("sim" if args.sim else "maxx"), args.overrides)
    cam = cfg.camera
    if args.camera is not None:
        cam = dataclasses.replace(cam, source=args.camera)
    if args.camera_fps is not None:
        if not 1.0 <= args.camera_fps <= 240.0:
            raise UserError(f"--camera-fps {args.camera_fps:g}: expected 1..240 frames per second")
        cam = dataclasses.replace(cam, fps=float(args.camera_fps))
    link = cfg.link
    if args.mavlink is not None:
        link = dataclasses.replace(link, connection=args.mavlink)
    if args.tlog is not None:
        link = dataclasses.replace(link, tlog=args.tlog)
    loop = cfg.loop
    if args.run_log is not None:
        loop = dataclasses.replace(loop, run_log=args.run_log)
    if args.duration is not None and not args.duration > 0:
        raise UserError(f"--duration {args.duration:g}: expected a positive number of seconds")
    return dataclasses.replace(cfg, camera=cam, link=link, loop=loop)


def _route_source(args: argparse.Namespace, cfg: VehicleConfig, link: Optional["MissionSource"],
                  policy: Optional["DrivePolicy"]) -> Optional["CommandSource"]:
    if args.route and args.command:
        raise UserError("give --route or --command, not both")
    if args.command:
        from inference.drive import FixedCommand

        return FixedCommand(args.command)
    spec = args.route or (cfg.route.source if policy is not None else "")
    if spec:
        from inference.route import load_route_source

        if not args.route:
            log.info("route from the vehicle config (route.source): %s", spec)
        if spec.strip().lower() == "autopilot" and args.dry_run:
            raise UserError("route.source = autopilot needs the vehicle link, not --dry-run: give --route FILE "
                            "or --command FOLLOW")
        return load_route_source(spec, link, cfg.route)  # link: None with --dry-run
    if policy is not None:
        raise UserError("the policy needs a high-level command: give --route autopilot|FILE or --command FOLLOW "
                        "(or set route.source in the vehicle config)")
    return None  # record-only: no command labels unless a route is given


def replay(args: argparse.Namespace) -> int:
    """``drive --replay RUN [--model M] [--out DIR]``: 0 when the run's own model reproduces it exactly, or when
    another model was compared; 1 when the run's own model does not reproduce it."""
    from inference.replay import read_run, replay_run

    run = read_run(args.replay)
    other = bool(args.model) and not _same_file(args.model, run.model)
    report = replay_run(args.replay, args.model or None)
    print(report.text(), flush=True)
    if args.out:
        out = Path(args.out).expanduser()
        out.mkdir(parents=True, exist_ok=True)
        (out / "replay.json").write_text(json.dumps(report.to_json(), indent=1) + "\n", encoding="utf-8")
    if report.exact or other:
        return 0
    print("drive: replay with the run's own model differs from the recording on %d of %d steps (another machine's "
          "execution provider or library versions?)" % (report.steps - report.identical, report.steps),
          file=sys.stderr)
    return 1


def _same_file(a: str, b: str) -> bool:
    import hashlib

    try:
        digest = [hashlib.sha256(Path(p).expanduser().read_bytes()).hexdigest() for p in (a, b)]
    except OSError:
        return False
    return digest[0] == digest[1]


def drive(args: argparse.Namespace, cfg: VehicleConfig) -> int:
    """The drive on the truck (or against any autopilot link): model, camera, route, link, loop."""
    from inference.realtime import enter_realtime

    if args.replay:
        return replay(args)
    if not args.model and not args.record:
        raise UserError("nothing to do: give --model M.onnx to drive, --record DIR to record, or both")
    if args.shadow and not (args.model and args.record):
        raise UserError("drive --shadow needs --model M.onnx (what shadows) and --record DIR (where the report, "
                        "the frames and the human's labels go)")

    # Before the model session, the camera and the link start their threads: they inherit it.
    sched = enter_realtime(cfg.loop.realtime_priority)
    try:
        return _drive_loop(args, cfg, sched)
    finally:
        sched.restore()


@dataclasses.dataclass
class _Opened:
    """What a drive opened, closed by ``close`` whatever happened (the loop, once made, closes its observers
    and the recording)."""

    camera: "CameraSource"
    vehicle: Optional["VehicleLink"]  # None with --dry-run
    observers: List[Any] = dataclasses.field(default_factory=list)
    recorder: Optional["RunWriter"] = None
    loop: Optional["DriveLoop"] = None
    view: Optional["LiveView"] = None
    old_handlers: Dict[int, Any] = dataclasses.field(default_factory=dict)

    def stop_on_signals(self) -> None:
        """SIGINT/SIGTERM end the loop after its step (the channels are released by ``close``)."""
        loop = self.loop
        assert loop is not None

        def on_signal(signum: int, _frame: Any) -> None:
            loop.stop(f"signal {signal.Signals(signum).name}")

        for sig in (signal.SIGINT, signal.SIGTERM):
            self.old_handlers[sig] = signal.signal(sig, on_signal)

    def close(self, disarm: bool) -> None:
        for sig, h in self.old_handlers.items():
            signal.signal(sig, h)
        if self.view is not None:
            self.view.close()
        if self.loop is not None:
            self.loop.finish()
        else:
            for obs in self.observers:
                obs.close()
            if self.recorder is not None:
                self.recorder.close()
        self.camera.close()
        if self.vehicle is not None:
            if disarm:
                try:
                    self.vehicle.arm(False)
                except UserError as exc:
                    log.warning("disarm on exit failed: %s", exc)
            self.vehicle.close()


def _drive_loop(args: argparse.Namespace, cfg: VehicleConfig, sched: Any) -> int:
    from inference.camera import open_camera
    from inference.drive import DriveLoop, DryRunLink, capture_preprocessor
    from inference.policy import Policy
    from inference.realtime import report as report_scheduling

    policy = None
    if args.model:
        policy = Policy(args.model, cfg.policy)
        policy.warmup()  # before anything moves: a broken model never reaches the loop
    camera = open_camera(cfg.camera.source, cfg.camera, prepare=capture_preprocessor(policy, cfg))
    vehicle = None
    if not args.dry_run:
        from firmware_bridge.link import VehicleLink

        vehicle = VehicleLink(cfg.link, cfg.channels, read_only=args.shadow)
    link: ControlLink = vehicle if vehicle is not None else DryRunLink(cfg, out=sys.stdout)
    opened = _Opened(camera, vehicle)
    try:
        if vehicle is not None:
            vehicle.connect(cfg.link.connect_timeout_s)
            vehicle.start()
        route = _route_source(args, cfg, vehicle, policy)
        camera.start()
        if args.record:
            cfg = _start_recording(args, cfg, opened)
        from inference.web import start_live_view

        opened.view = view = start_live_view(args.web, cfg, route)
        opened.loop = loop = DriveLoop(
            camera, policy, route, link, config=cfg, recorder=opened.recorder,
            status=lambda line: print("drive: " + line, file=sys.stderr, flush=True),
            observers=opened.observers + ([view] if view is not None else []), shadow=args.shadow)
        opened.stop_on_signals()
        report_scheduling(sched)  # now that everything opened: a failure above is its own one line
        try:
            summary = loop.run(duration_s=args.duration)
        except UserError:
            raise  # step() already sent neutral and released; a config/input fault is its one line (exit 2)
        except Exception:  # noqa: BLE001 - step() already sent neutral, released and logged it
            log.critical("drive loop failed (neutral sent, channels released); exiting non-zero")
            return 1
        print(json.dumps(_summary_report(summary, opened.recorder), sort_keys=True), flush=True)
        return 0
    finally:
        opened.close(cfg.loop.disarm_on_exit)


def _start_recording(args: argparse.Namespace, cfg: VehicleConfig, opened: _Opened) -> VehicleConfig:
    """``--record DIR``: the run writer, the replay log beside it (and the shadow report with --shadow); the
    config with the step log in the run when none is configured."""
    from inference.recording import RunWriter
    from inference.replay import ReplayLog

    extra = {"model": args.model or "", "route": args.route or args.command or ""}
    recorder = opened.recorder = RunWriter(args.record, camera=to_dict(cfg.camera), vehicle=cfg.name,
                                           extra_meta=extra)
    if not cfg.loop.run_log:
        # The step log (raw prediction, applied and sent controls) belongs with the frames it explains.
        step_log = str(recorder.path / "drive.jsonl")
        cfg = dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, run_log=step_log))
    model_path = str(Path(args.model).expanduser().resolve()) if args.model else ""
    opened.observers.append(ReplayLog(recorder.path, cfg, model=model_path, route=extra["route"]))
    if args.shadow:
        from inference.shadow import ShadowReport

        opened.observers.append(ShadowReport(recorder.path / "shadow", cfg, model=model_path))
    return cfg


def _summary_report(summary: "RunSummary", recorder: Optional["RunWriter"]) -> Dict[str, Any]:
    """The one JSON line ``drive`` prints at the end."""
    report: Dict[str, Any] = {
        "reason": summary.reason, "steps": summary.steps, "overruns": summary.overruns,
        "duration_s": round(summary.duration_s, 2), "camera": summary.camera,
        "ms": {k: {q: round(v, 3) for q, v in d.items() if q != "n"} for k, d in summary.timings_ms.items()
               if d["n"]}}
    if recorder is not None:
        report["recorded"] = str(recorder.path)
    return report


def run_on_vehicle(argv: Optional[List[str]] = None) -> int:
    """``drive`` without the simulator or the preflight (``python -m inference.cli``): what the truck runs.
    The ``drive`` command itself is ``branchpilot.drive`` (it adds ``--sim`` and ``--check``)."""
    def _main(argv: List[str]) -> int:
        args = build_parser().parse_args(argv)
        setup_logging(args.verbose)
        if args.sim or args.check:
            raise UserError("--sim and --check belong to the drive command (branchpilot.drive), not to "
                            "python -m inference.cli: run drive %s" % ("--sim" if args.sim else "--check"))
        return drive(args, config_from_args(args))

    return run_cli("drive", _main, argv)


if __name__ == "__main__":
    raise SystemExit(run_on_vehicle())
