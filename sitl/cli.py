"""``sitl``: the software-in-the-loop simulator (the Pixhawk and the world; ``drive`` is unchanged).

  sitl --town town1 --weather clear_noon --link udpout:127.0.0.1:14550 --link tcpin:127.0.0.1:5760 \\
       --camera-port 8554 [--route default] [--speed-factor 1] [--rc 7=1900] [--duration 60]
  sitl collect --town town1 --weathers train --episodes 20 --out data/sim
  sitl bench --model model.onnx --suite corl2017 --towns town1,town2 --weathers train --episodes-per-task 5 --out DIR
  sitl bench --model model.onnx --towns town1 --weathers all --episodes-per-task 25 --jobs 2 --batch 6 --out DIR
  sitl bench compare A/bench.json B/bench.json     paired test of two models on the same episodes
  sitl route --town town1 --route default --out route.waypoints
  sitl map --town town1 --out DIR
  sitl --ardupilot [BIN] ... / sitl bench --ardupilot [BIN] ...   the real ArduPilot firmware as the autopilot
      (BIN defaults to $ARDUROVER, then ../shared/ardupilot/ardurover; docs/ardupilot.md)

``sitl`` (= ``sitl run``) steps the simulated autopilot and truck at 50 Hz (ArduPilot Rover's loop rate;
the vehicle model sub-steps at 100 Hz) against the wall clock times ``--speed-factor``, serves MAVLink on
every ``--link`` and the rendered camera as MJPEG on ``--camera-port`` (0 = no camera), and prints
``READY`` on stdout once both are up, then the endpoints (``sitl: MAVLink ...``, ``sitl: camera URL``, ``sitl: viewer URL``). ``--route NAME`` places the truck at the start of a route: a
route of the town, ``START,GOAL`` place names, or ``default``.

Wherever a town is taken, ``gen:SEED`` is a town generated from the seed (``sitl/towngen.py``; seeds from
1000000 on are held out, docs/heldout.md).
"""
import argparse
import json
import logging
import math
import signal
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional

from inference.cliutil import add_config_args, run_cli, setup_logging
from inference.errors import UserError

log = logging.getLogger("sitl")

SUBCOMMANDS = ("run", "collect", "bench", "route", "map", "shadow")
# ArduPilot Rover's default main loop rate (SCHED_LOOP_RATE 50 Hz); VehicleParams sub-steps at 100 Hz.
LOOP_DT_S = 0.02
# A stalled wall clock (laptop suspend, debugger) must not turn into one huge physics step.
MAX_STEP_S = 0.1
STATUS_PERIOD_S = 5.0  # simulated seconds between status lines (-v)


def _add_run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--town", default="town1",
                   help="town name (town1, town2), gen:SEED (generated) or a town .json; default %(default)s")
    p.add_argument("--weather", default="clear_noon", help="weather name; default %(default)s")
    p.add_argument("--route", default="default",
                   help="where the truck starts: a route of the town, START,GOAL place names, or default")
    p.add_argument("--link", action="append", default=[], metavar="CONN",
                   help="MAVLink endpoint, pymavlink spelling (repeatable): udpout:127.0.0.1:14550, tcpin:0.0.0.0:5760")
    p.add_argument("--camera-port", type=int, default=8554, help="MJPEG camera stream port (0 = no camera)")
    p.add_argument("--camera-host", default="127.0.0.1", help="address the camera stream binds to")
    p.add_argument("--speed-factor", type=float, default=1.0, help="simulated seconds per wall second")
    p.add_argument("--rc", action="append", default=[], metavar="CH=PWM",
                   help="simulated transmitter channel, e.g. --rc 7=1900 (autonomy switch on); repeatable")
    p.add_argument("--duration", type=float, help="stop after this many simulated seconds")
    p.add_argument("--params", help="ArduPilot .parm file (default deploy/ardupilot/rover-companion.parm)")
    p.add_argument("--no-params", action="store_true", help="start from the built-in defaults, no .parm file")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE", help="set one parameter after the file")
    p.add_argument("--signing-key", help="MAVLink 2 signing key file (32 bytes or a passphrase): unsigned input is rejected")
    p.add_argument("--gcs-sysid", type=_gcs_sysid, metavar="N",
                   help="system id of the ground station the autopilot takes RC override from and watches for the GCS "
                        "failsafe (SYSID_MYGCS; MAV_GCS_SYSID on the firmware); default the .parm file's, 255 = drive "
                        "and MAVProxy; MAVSDK is 245 (docs/ground_stations.md)")
    p.add_argument("--gps-noise", type=float, help="GPS horizontal noise standard deviation in m (SIM_GPS_NOISE)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ready", action="store_true",
                   help="what a driver does before drive can drive: the route as the autopilot's mission (as a ground "
                        "station uploads it), the autonomy switch on, armed in MANUAL once the GPS has a fix")
    _add_ardupilot_arg(p)
    add_config_args(p, default_vehicle="sim")


def _gcs_sysid(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if not 1 <= n <= 255:
        raise argparse.ArgumentTypeError("%r: give a MAVLink system id 1..255 (MAVSDK's is 245)" % text)
    return n


def _add_ardupilot_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ardupilot", nargs="?", const="", metavar="BIN",
                   help="the real ArduPilot Rover firmware (SITL build) as the autopilot, our world as its JSON "
                        "physics (sitl/ardupilot.py); BIN defaults to $ARDUROVER, then ../shared/ardupilot/ardurover")


def resolve_ardupilot(value: Optional[str]) -> Optional[str]:
    """The firmware binary for ``--ardupilot [BIN]`` (None when not asked for); one-line error when absent."""
    if value is None:
        return None
    from sitl.ardupilot import find_binary

    found = find_binary(value or None)
    if found is None:
        raise UserError("--ardupilot: no ardurover found: give its path, set ARDUROVER=BIN, or put the SITL build "
                        "at ../shared/ardupilot/ardurover")
    return str(found)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sitl", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd")
    run = sub.add_parser("run", help="real-time simulator (the default)", description=__doc__,
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_run_args(run)

    col = sub.add_parser("collect", help="expert driving data in the recorded-run format")
    try:
        from sitl.collect import add_collect_args
    except ImportError:  # pragma: no cover - part 2 not installed
        add_collect_args = None
    if add_collect_args is not None:
        add_collect_args(col)
    col.add_argument("-v", "--verbose", action="count", default=0)

    b = sub.add_parser("bench", help="closed-loop CoRL 2017 benchmark of a model (lockstep, simulated clock)")
    b.add_argument("--model", required=True, help="exported ONNX policy")
    b.add_argument("--suite", default="corl2017",
                   help="corl2017 (straight, one_turn, navigation, navigation_dynamic), follow (navigation_follow: "
                        "behind a slower lead car), road_users (follow_car, stopped_car, person_crossing: one road "
                        "user on the route) or corl2017_road_users (corl2017's episodes, then road_users'); "
                        "default %(default)s")
    b.add_argument("--towns", default="town1", help="comma list of towns (names, gen:SEED, .json); default %(default)s")
    b.add_argument("--weathers", default="train", help="comma list, or train / test / all; default %(default)s")
    b.add_argument("--tasks", default="", help="comma list of the suite's tasks to run; default all")
    b.add_argument("--episodes-per-task", type=int, default=5)
    b.add_argument("--time-limit", type=float, help="seconds per episode (default: 2 x the expert's time on the episode + 10 s)")
    b.add_argument("--out", required=True, help="folder for bench.json and bench.md")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--jobs", type=int, default=1,
                   help="processes side by side, one core each (the report is the same for any N); default 1")
    b.add_argument("--batch", type=int, default=1,
                   help="episodes driven side by side in a process, their frames through the model in one run "
                        "(sitl/batch.py; same outcomes where the model's batch rows are exact); default 1")
    _add_ardupilot_arg(b)
    add_config_args(b, default_vehicle="sim")

    r = sub.add_parser("route", help="write a town route as a QGC WPL 110 mission")
    r.add_argument("--town", default="town1", help="town name, gen:SEED or a town .json")
    r.add_argument("--route", default="default")
    r.add_argument("--out", required=True, help=".waypoints file to write")
    r.add_argument("--expert-json", default="",
                   help="also drive the route with the expert (as sitl bench does, no camera) and write its time "
                        "to the goal here (drive --sim reports its pace against it)")
    r.add_argument("--vehicle", default="sim", help="vehicle config for --expert-json's limits; default %(default)s")
    r.add_argument("-v", "--verbose", action="count", default=0)

    sh = sub.add_parser("shadow", help="shadow mode in the simulator: the expert drives by radio, a model shadows; "
                                       "the report drive --shadow gives on the truck (sitl/shadow_sim.py)")
    sh.add_argument("--model", required=True, help="exported ONNX policy that shadows")
    sh.add_argument("--town", default="town1", help="town name, gen:SEED or a town .json")
    sh.add_argument("--weather", default="clear_noon")
    sh.add_argument("--task", default="navigation", help="CoRL 2017 task whose route the expert drives")
    sh.add_argument("--index", type=int, default=0, help="which of the task's start/goal pairs (0 = the first)")
    sh.add_argument("--out", required=True, help="folder for summary.json, report.html and the frames")
    add_config_args(sh, default_vehicle="sim")

    m = sub.add_parser("map", help="top-down town image + its georeference (map.png, map.json)")
    m.add_argument("--town", default="town1", help="town name, gen:SEED or a town .json")
    m.add_argument("--weather", default="clear_noon")
    m.add_argument("--out", required=True)
    m.add_argument("--max-px", type=int, default=1600, help="longest side of the image")
    m.add_argument("-v", "--verbose", action="count", default=0)
    return p


def resolve_route(town, name: str):
    """A planner route for ``--route``: a named route of the town, ``START,GOAL`` places, or ``default``
    (the town's own default when it has one, else the first CoRL navigation task of the town)."""
    named = getattr(town, "routes", None)
    if isinstance(named, dict) and name in named:
        spec = named[name]
        return town.route(*spec) if isinstance(spec, (list, tuple)) else spec
    if "," in name:
        a, b = [x.strip() for x in name.split(",", 1)]
        return town.route(a, b)
    if name == "default":
        from sitl.bench import make_tasks

        for task_name in ("navigation", "one_turn", "straight"):
            tasks = [t for t in make_tasks(town, "corl2017", 1, 0) if t.name == task_name]
            if tasks:
                return town.route(tasks[0].start, tasks[0].goal)
        raise UserError("%s: no default route could be planned: give --route START,GOAL" % town.name)
    raise UserError("--route %r: give START,GOAL place names of %s (e.g. %s) or default"
                    % (name, town.name, ",".join(sorted(town.places)[:2])))


def _apply_param_args(ap, items: List[str]) -> None:
    for item in items:
        name, _, value = item.partition("=")
        name = name.strip().upper()
        try:
            v = float(value)
        except ValueError:
            raise UserError("--param %r: expected NAME=NUMBER, e.g. --param RC_OVERRIDE_TIME=0.5" % item) from None
        if name not in ap.params or not math.isfinite(v):
            raise UserError("--param %r: unknown parameter or bad value: see sitl/params.py for the names" % item)
        ap.params.set(name, v)


def _start_camera(args, town, weather, cfg, vehicle, clock):
    """The MJPEG server with the renderer, or None with the reason logged."""
    if args.camera_port == 0:
        return None
    from sitl.render import CameraParams, Renderer

    try:
        from sitl import mjpeg
    except ImportError:
        raise UserError("the camera stream (sitl/mjpeg.py) is not available in this checkout: "
                        "run with --camera-port 0") from None
    renderer = Renderer(town, weather, CameraParams.from_config(cfg.camera))
    server = mjpeg.MjpegServer(args.camera_host, args.camera_port)  # serving from here on
    return renderer, server


_DRIVE_SIDE = {"udpout:": "udp:", "udpin:": "udpout:", "udp:": "udpout:", "tcpin:": "tcp:"}


def endpoint_lines(links, server) -> list:
    """What ``sitl`` serves, printed after READY: each MAVLink link (and the ``drive --mavlink`` that
    talks to it), the camera stream and its viewer page."""
    out = []
    for conn in links:
        peer = next((conn.replace(k, v, 1) for k, v in _DRIVE_SIDE.items() if conn.startswith(k)), None)
        out.append("sitl: MAVLink %s%s" % (conn, " (drive --mavlink %s)" % peer if peer else ""))
    if server is not None:
        base = "http://%s:%d" % (server.host, server.port)
        out.append("sitl: camera %s/stream.mjpg (drive --camera %s/stream.mjpg)" % (base, base))
        out.append("sitl: viewer %s/" % base)
    else:
        out.append("sitl: camera off (--camera-port 0)")
    return out


def drive_command_lines(links, server, vehicle: str, ready: bool, switch_channel: int) -> list:
    """The ``drive`` command that connects to this ``sitl``, ready to paste (the design card's command with the
    simulator's link and camera), and what still stands between it and driving when ``--ready`` was not given."""
    peer = None
    for conn in links:
        peer = next((conn.replace(k, v, 1) for k, v in _DRIVE_SIDE.items() if conn.startswith(k)), None)
        if peer:
            break
    if peer is None or server is None:
        return []
    cam = "http://%s:%d/stream.mjpg" % (server.host, server.port)
    out = ["sitl: drive with: drive --vehicle %s --model models/zoo/cil_sim.onnx --mavlink %s --camera %s "
           "--route autopilot" % (vehicle, peer, cam)]
    if not ready:
        out.append("sitl: before it drives: a mission on the autopilot (QGroundControl, or sitl --ready), armed, "
                   "MANUAL, and the autonomy switch on (--rc %d=1900); or start sitl with --ready" % switch_channel)
    return out


def _make_ready(ap, town, route, cfg) -> None:
    """--ready's first half: the route as the autopilot's mission (what an upload from a ground station leaves:
    item 0 home, then the waypoints and command marks) and the autonomy switch on. Arming waits for the GPS."""
    from firmware_bridge.types import MissionItem
    from inference.routefile import route_to_mission
    from sitl.world import to_inference_route

    home = MissionItem(seq=0, command=16, lat_deg=town.home_lat_deg, lon_deg=town.home_lon_deg, alt_m=0.0, frame=0)
    ap.missions[0] = [home] + route_to_mission(to_inference_route(route))
    ap.rc.set(cfg.channels.autonomy_switch_channel, max(1900, cfg.channels.autonomy_switch_threshold_pwm + 100))


def main_run_firmware(args: argparse.Namespace) -> int:
    """``sitl run --ardupilot``: the real firmware paced at ``--speed-factor`` (its own ``--speedup``), our
    truck, town and camera as its physics, the simulated radio on its RC input, and each ``--link`` bridged
    to one of its serial ports (the first to SERIAL2 = TELEM2, the companion's port; a second to SERIAL1)."""
    from firmware_bridge.transport import open_transport
    from inference.config import load_vehicle_config
    from sitl.ardupilot import BOOT_SETTLE_S, FirmwareAutopilot, SerialBridge
    from sitl.autopilot import parse_rc_assignments
    from sitl.params import default_parm_file
    from sitl.vehicle import BicycleModel
    from sitl.weather import get_weather
    from sitl.world import load_town

    binary = Path(resolve_ardupilot(args.ardupilot))
    if not args.link:
        raise UserError("no --link given: add e.g. --link udpout:127.0.0.1:14550 (bridged to the firmware's SERIAL2)")
    if len(args.link) > 2:
        raise UserError("--ardupilot: give at most two --link (bridged to SERIAL2 and SERIAL1); a ground station "
                        "can also connect to the firmware's SERIAL1 directly")
    if args.signing_key or args.gps_noise is not None:
        raise UserError("--signing-key and --gps-noise are settings of sitl's own autopilot: with --ardupilot set "
                        "the firmware's parameters instead (--param SIM_GPS1_NOISE=... and MAVLink signing setup)")
    if not (0.05 <= args.speed_factor <= 100.0):
        raise UserError("--speed-factor %g: give 0.05 .. 100" % args.speed_factor)
    if args.duration is not None and args.duration <= 0:
        raise UserError("--duration %g: give a positive number of seconds" % args.duration)
    rc = parse_rc_assignments(args.rc)
    extra: Dict[str, float] = {}
    for item in args.param:
        name, _, value = item.partition("=")
        try:
            extra[name.strip().upper()] = float(value)
        except ValueError:
            raise UserError("--param %r: expected NAME=NUMBER, e.g. --param RC_OVERRIDE_TIME=0.5" % item) from None
    if args.gcs_sysid is not None:  # both names: Rover 4.7 renamed SYSID_MYGCS, each version takes its own
        extra["SYSID_MYGCS"] = extra["MAV_GCS_SYSID"] = float(args.gcs_sysid)
    cfg = load_vehicle_config(args.vehicle, args.overrides)
    town = load_town(args.town)
    weather = get_weather(args.weather)
    route = resolve_route(town, args.route)
    parm = None if args.no_params else (args.params or (str(default_parm_file()) if default_parm_file() else None))

    vehicle = BicycleModel()
    x, y, yaw = route.pose_at(0.0)
    vehicle.reset(x, y, yaw)
    fw = FirmwareAutopilot(binary, vehicle, town, Path(parm) if parm else None, channels=cfg.channels,
                           speedup=args.speed_factor, extra_params=extra)
    fw.rc.set(cfg.channels.mode_channel, 1100)
    for ch, pwm in rc:
        fw.rc.set(ch, pwm)
    stopping: List[str] = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append("SIGTERM"))
    bridges: List[SerialBridge] = []
    camera = None
    try:
        fw.start()
        for conn, port, what in zip(args.link, (fw.ports["serial2"], fw.ports["serial1"]), ("SERIAL2", "SERIAL1")):
            bridges.append(SerialBridge(open_transport(conn), fw.open_serial(port), "%s <-> %s" % (conn, what)))
        camera = _start_camera(args, town, weather, cfg, vehicle, None)
        log.info("ArduPilot firmware %s as the autopilot (-I %d, %d Hz physics, speedup %g); town %s, weather %s, "
                 "route %s -> %s (%.0f m); links %s; camera %s", binary, fw.instance_used, fw.frame_rate,
                 args.speed_factor, town.name, weather.name, route.start.name, route.goal.name, route.length_m,
                 "; ".join(b.name for b in bridges),
                 "port %d" % args.camera_port if camera else "off")
        log.info("firmware endpoints: %s", ", ".join("%s %s" % kv for kv in fw.endpoints().items()))
        while fw.sim_s < BOOT_SETTLE_S and not stopping:  # it refuses missions right after its boot
            fw.advance(LOOP_DT_S)
            for b in bridges:
                b.pump()
        print("READY", flush=True)
        frame_period_s = 1.0 / cfg.camera.fps
        next_frame_sim = 0.0
        next_status = STATUS_PERIOD_S
        t0 = fw.sim_s
        while not stopping:
            fw.advance(LOOP_DT_S)  # the firmware sleeps to keep --speedup: this paces the loop
            for b in bridges:
                b.pump()
            sim = fw.sim_s - t0
            if camera is not None and sim >= next_frame_sim:
                next_frame_sim = max(next_frame_sim + frame_period_s, sim)
                renderer, server = camera
                st = vehicle.state
                server.publish(renderer.render(st.x_m, st.y_m, st.yaw_rad, st.t_s), time.time())
            if sim >= next_status:
                next_status += STATUS_PERIOD_S
                st = vehicle.state
                log.info("t=%.0f s x=%.1f y=%.1f m %.2f m/s servos steer %d throttle %d", sim, st.x_m, st.y_m,
                         st.speed_mps, fw.pwm[fw.servo_map.steer.channel - 1], fw.pwm[fw.servo_map.throttle.channel - 1])
            if args.duration is not None and sim >= args.duration:
                break
    finally:
        for b in bridges:
            b.close()
        if camera is not None:
            camera[1].close()
        fw.stop()
    log.info("stopped after %.1f s simulated: odometer %.1f m", fw.sim_s, vehicle.state.odometer_m)
    sys.stdout.flush()
    return 0


def main_run(args: argparse.Namespace) -> int:
    from firmware_bridge.transport import open_transport
    from inference.config import load_vehicle_config
    from sitl.autopilot import SimAutopilot, SimClock, load_signing_key, parse_rc_assignments
    from sitl.params import default_parm_file
    from sitl.vehicle import BicycleModel
    from sitl.weather import get_weather
    from sitl.world import load_town

    if getattr(args, "ardupilot", None) is not None:  # the real firmware as the autopilot
        return main_run_firmware(args)
    if not args.link:
        raise UserError("no --link given: add e.g. --link udpout:127.0.0.1:14550 (where drive listens)")
    if not (0.05 <= args.speed_factor <= 100.0):
        raise UserError("--speed-factor %g: give 0.05 .. 100" % args.speed_factor)
    if args.duration is not None and args.duration <= 0:
        raise UserError("--duration %g: give a positive number of seconds" % args.duration)
    rc = parse_rc_assignments(args.rc)
    cfg = load_vehicle_config(args.vehicle, args.overrides)
    town = load_town(args.town)
    weather = get_weather(args.weather)
    route = resolve_route(town, args.route)
    parm = None if args.no_params else (args.params or (str(default_parm_file()) if default_parm_file() else None))
    key = load_signing_key(args.signing_key) if args.signing_key else None

    clock = SimClock(time.monotonic_ns())
    vehicle = BicycleModel()
    x, y, yaw = route.pose_at(0.0)
    vehicle.reset(x, y, yaw)
    ap = SimAutopilot(vehicle, town.home_lat_deg, town.home_lon_deg, params_file=parm, clock=clock,
                      signing_key=key, seed=args.seed)
    _apply_param_args(ap, args.param)
    if args.gcs_sysid is not None:
        ap.params.set("SYSID_MYGCS", args.gcs_sysid)
    if args.gps_noise is not None:
        ap.params.set("SIM_GPS_NOISE", max(0.0, args.gps_noise))
    ap.rc.set(cfg.channels.mode_channel, 1100)
    for ch, pwm in rc:
        ap.rc.set(ch, pwm)
    transports = []
    for conn in args.link:
        t = open_transport(conn)
        transports.append(t)
        ap.add_link(t, conn)
    camera = _start_camera(args, town, weather, cfg, vehicle, clock)
    arm_pending = bool(args.ready)
    next_arm_sim = 0.0
    if args.ready:
        _make_ready(ap, town, route, cfg)
    log.info("town %s, weather %s, route %s -> %s (%.0f m), links %s, camera %s", town.name, weather.name,
             route.start.name, route.goal.name, route.length_m, ", ".join(args.link),
             "port %d" % args.camera_port if camera else "off")

    stopping = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append("SIGTERM"))
    frame_period_s = 1.0 / cfg.camera.fps
    next_frame_sim = 0.0
    sim_s = 0.0
    next_status_sim = STATUS_PERIOD_S
    ready = False
    wall_prev = time.monotonic()
    next_tick = wall_prev
    try:
        while not stopping:
            wall = time.monotonic()
            dt = min(MAX_STEP_S, (wall - wall_prev) * args.speed_factor) or LOOP_DT_S * 1e-3
            wall_prev = wall
            clock.advance(dt)
            ap.step(dt)
            sim_s += dt
            if camera is not None and sim_s >= next_frame_sim:
                next_frame_sim = max(next_frame_sim + frame_period_s, sim_s)
                renderer, server = camera
                st = vehicle.state
                img = renderer.render(st.x_m, st.y_m, st.yaw_rad, st.t_s)
                server.publish(img, time.time())
            if not ready:
                print("READY", flush=True)
                ready = True
                for line in endpoint_lines(args.link, camera[1] if camera is not None else None):
                    print(line, flush=True)
                for line in drive_command_lines(args.link, camera[1] if camera is not None else None,
                                                args.vehicle or "sim", args.ready, cfg.channels.autonomy_switch_channel):
                    print(line, flush=True)
            if arm_pending and sim_s >= next_arm_sim and ap.gps is not None and ap.gps.fix_type >= 3:
                next_arm_sim = sim_s + 1.0  # a refused arm (pre-arm checks) is tried again once a second
                ap.set_mode("MANUAL")
                ok, why = ap.arm(True)
                if ok:
                    arm_pending = False
                    print("sitl: ready: %d mission items, armed in MANUAL, autonomy switch on"
                          % ap.mission_protocol.total(), flush=True)
            if sim_s >= next_status_sim:
                next_status_sim += STATUS_PERIOD_S
                st = vehicle.state
                log.info("t=%.0f s %s %s x=%.1f y=%.1f m %.2f m/s overrides %s%s", sim_s,
                         "ARMED" if ap.armed else "disarmed", ap.mode, st.x_m, st.y_m, st.speed_mps,
                         sorted(ap.overrides) or "-", " FAILSAFE " + ap.failsafe if ap.failsafe else "")
            if args.duration is not None and sim_s >= args.duration:
                break
            next_tick += LOOP_DT_S / args.speed_factor
            delay = next_tick - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_tick = time.monotonic()  # running late: do not try to catch up with a burst
    finally:
        for t in transports:
            t.close()
        if camera is not None:
            camera[1].close()
    s = vehicle.state
    log.info("stopped after %.1f s simulated: odometer %.1f m, armed %s, mode %s", sim_s, s.odometer_m, ap.armed, ap.mode)
    return 0


def main_bench(args: argparse.Namespace) -> int:
    from sitl.bench import run_bench
    from sitl.weather import parse_weathers

    if args.episodes_per_task < 1:
        raise UserError("--episodes-per-task %d: give at least 1" % args.episodes_per_task)
    if args.verbose <= 0:  # every episode engages and releases: the bridge's warnings are noise here
        logging.getLogger("firmware_bridge.link").setLevel(logging.ERROR)
    towns = [t.strip() for t in args.towns.split(",") if t.strip()]
    weathers = [w.name for w in parse_weathers(args.weathers)]

    if not (1 <= args.jobs <= 64) or not (1 <= args.batch <= 64):
        raise UserError("--jobs %d --batch %d: give 1 .. 64 each (--jobs up to the free cores)" % (args.jobs, args.batch))
    status = StatusLine(sys.stderr)

    def progress(e) -> None:
        pace = "pace %.2f" % e.pace if e.pace is not None else "pace -"
        status.clear()
        print("%-10s %-6s %-18s %s -> %s: %-8s %.1f/%.1f m in %.1f s sim (%.1f s wall), %s (%.2f m/s, expert "
              "%s m/s in %s s)" % (
                  e.task, e.town, e.weather, e.start, e.goal, e.outcome, e.progress_m, e.route_length_m, e.sim_s,
                  e.wall_s, pace, e.mean_speed_mps, e.expert_mean_speed_mps, e.expert_time_s), flush=True)

    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    try:
        report = run_bench(args.model, suite=args.suite, towns=towns, weathers=weathers, tasks=tasks,
                           episodes_per_task=args.episodes_per_task, vehicle=args.vehicle, overrides=args.overrides,
                           time_limit_s=args.time_limit, seed=args.seed, progress=progress,
                           ardupilot=resolve_ardupilot(args.ardupilot), jobs=args.jobs, batch=args.batch,
                           status=lambda p: status.show(progress_text(p)))
    finally:
        status.clear()
    j, m = report.write(Path(args.out).expanduser())
    print(report.to_markdown())
    print("wrote %s and %s" % (j, m))
    return 0


def _duration(s: float) -> str:
    s = int(round(s))
    return "%dh%02dm" % (s // 3600, s % 3600 // 60) if s >= 3600 else "%dm%02ds" % (s // 60, s % 60)


def progress_text(p) -> str:
    """``sitl bench: 12/600 episodes (2%), 3m10s, ETA 2h01m``: the ETA from the route lengths left."""
    eta = "ETA %s" % _duration(p.eta_s) if p.eta_s is not None else "ETA -"
    return "sitl bench: %d/%d episodes (%.0f%%), %s, %s" % (p.done, p.total, 100.0 * p.done / max(1, p.total),
                                                         _duration(p.elapsed_s), eta)


class StatusLine:
    """A progress line on ``stream``: redrawn in place (carriage return) on a terminal, a plain line each time
    otherwise, so a log file holds whole lines and no control characters."""

    def __init__(self, stream) -> None:
        self.stream = stream
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self._shown = False

    def show(self, text: str) -> None:
        if self.tty:
            self.stream.write("\r\x1b[K" + text)
            self._shown = True
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def clear(self) -> None:
        if self.tty and self._shown:
            self.stream.write("\r\x1b[K")
            self.stream.flush()
            self._shown = False


def main_compare(argv: List[str]) -> int:
    """``sitl bench compare A.json B.json``: which differences between two models are real."""
    from sitl.stats import ALPHA, BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, compare, load_report

    p = argparse.ArgumentParser(prog="sitl bench compare",
                                description="Paired comparison of two sitl bench reports on the episodes both ran: "
                                            "exact McNemar test on success, paired bootstrap on pace.")
    p.add_argument("a", metavar="A.json", help="bench.json of model A (a folder holding one works too)")
    p.add_argument("b", metavar="B.json", help="bench.json of model B")
    p.add_argument("--resamples", type=int, default=BOOTSTRAP_RESAMPLES, help="bootstrap resamples; default %(default)s")
    p.add_argument("--seed", type=int, default=BOOTSTRAP_SEED, help="bootstrap seed; default %(default)s")
    p.add_argument("--out", help="also write the comparison here: FILE.json and FILE.md")
    p.add_argument("-v", "--verbose", action="count", default=0)
    args = p.parse_args(argv)
    if not (100 <= args.resamples <= 1_000_000):
        raise UserError("--resamples %d: give 100 .. 1000000" % args.resamples)

    def path(x: str) -> str:
        q = Path(x).expanduser()
        return str(q / "bench.json") if q.is_dir() else str(q)

    a, b = path(args.a), path(args.b)
    cmp = compare(load_report(a), load_report(b), a, b, args.resamples, args.seed)
    md = cmp.to_markdown()
    print(md)
    real = [(r.scope, r.success_verdict, r.p_success_adj) for r in cmp.rows if r.success_verdict != "no real difference"]
    real += [(r.scope + " (pace)", r.pace_verdict, r.p_pace_adj) for r in cmp.rows
             if r.pace_verdict not in ("no real difference", "-")]
    if real:
        print("real differences (p < %g): %s" % (ALPHA, "; ".join("%s: %s (p %.3g)" % x for x in real)))
    else:
        print("no real difference at p < %g on %d paired episodes" % (ALPHA, cmp.matched))
    if args.out:
        out = Path(args.out).expanduser()
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".json").write_text(json.dumps(cmp.to_json(), indent=2) + "\n", encoding="utf-8")
        out.with_suffix(".md").write_text(md, encoding="utf-8")
        print("wrote %s and %s" % (out.with_suffix(".json"), out.with_suffix(".md")))
    return 0


def main_route(args: argparse.Namespace) -> int:
    from inference.routefile import write_qgc_wpl
    from sitl.world import load_town, to_inference_route

    town = load_town(args.town)
    route = resolve_route(town, args.route)
    out = Path(args.out).expanduser()
    write_qgc_wpl(out, to_inference_route(route))
    print("wrote %s: %d waypoints, %.0f m, commands %s" % (out, len(route.waypoints), route.length_m,
                                                           " ".join(c.name for c in route.commands) or "-"))
    if args.expert_json:
        import json
        from dataclasses import asdict

        from inference.config import load_vehicle_config
        from sitl.expert import drive_reference
        from sitl.vehicle import VehicleParams

        cfg = load_vehicle_config(args.vehicle, [])
        ref = drive_reference(town, route, VehicleParams(), speed_limit_mps=cfg.limits.speed_limit_mps,
                              throttle_cap=cfg.limits.throttle_cap, control_dt_s=1.0 / cfg.loop_rate_hz,
                              goal_radius_m=cfg.route.acceptance_radius_m)
        Path(args.expert_json).expanduser().write_text(json.dumps(dict(asdict(ref), route_length_m=round(
            route.length_m, 2)), indent=2) + "\n", encoding="utf-8")
        print("expert: %s in %.1f s (%.2f m/s) -> %s" % (ref.outcome, ref.time_s, ref.mean_speed_mps, args.expert_json))
    return 0


def main_map(args: argparse.Namespace) -> int:
    import cv2

    from sitl.render import TEXEL_M, town_texture
    from sitl.weather import get_weather
    from sitl.world import load_town

    town = load_town(args.town)
    tex, _ = town_texture(town, get_weather(args.weather))
    img = tex.levels[0]
    h, w = img.shape[:2]
    scale = min(1.0, float(args.max_px) / max(h, w))
    if scale < 1.0:
        img = cv2.resize(img, (max(1, int(w * scale)), max(1, int(h * scale))), interpolation=cv2.INTER_AREA)
    hh, ww = img.shape[:2]
    m_per_px = TEXEL_M * w / ww
    out = Path(args.out).expanduser()
    out.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out / "map.png"), img)
    meta = {"home_lat_deg": town.home_lat_deg, "home_lon_deg": town.home_lon_deg, "origin_east_m": tex.x0,
            "origin_north_m": tex.y1 - hh * m_per_px, "m_per_px": m_per_px, "width_px": ww, "height_px": hh}
    (out / "map.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    print("wrote %s and %s" % (out / "map.png", out / "map.json"))
    return 0


def _main(argv: List[str]) -> int:
    if not argv or (argv[0] not in SUBCOMMANDS and argv[0] not in ("-h", "--help")):
        argv = ["run"] + list(argv)
    if argv[:2] == ["bench", "compare"]:
        setup_logging(0)
        return main_compare(list(argv[2:]))
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    if args.cmd == "collect":
        from sitl.collect import main_collect

        return main_collect(args)
    return {"run": main_run, "bench": main_bench, "route": main_route, "map": main_map,
            "shadow": main_shadow}[args.cmd](args)


def main_shadow(args: argparse.Namespace) -> int:
    """``sitl shadow``: prints the report's verdict; exit 0 when nothing stands out, 1 otherwise."""
    from inference.config import load_vehicle_config
    from inference.policy import Policy
    from sitl.shadow_sim import shadow_episode
    from sitl.tasks import make_tasks
    from sitl.weather import get_weather
    from sitl.world import load_town

    cfg = load_vehicle_config(args.vehicle, args.overrides)
    town = load_town(args.town)
    tasks = [t for t in make_tasks(town, "corl2017", per_task=max(3, args.index + 1)) if t.name == args.task]
    if not tasks:
        raise UserError("--task %s: no such CoRL 2017 task in %s (straight, one_turn, navigation, navigation_dynamic)"
                        % (args.task, town.name))
    if not 0 <= args.index < len(tasks):
        raise UserError("--index %d: %s has %d %s pairs" % (args.index, town.name, len(tasks), args.task))
    policy = Policy(args.model, cfg.policy)
    policy.warmup()
    out = Path(args.out).expanduser()
    doc = shadow_episode(town, get_weather(args.weather), tasks[args.index], policy, cfg, out,
                         model_name=str(args.model))
    for name, c in doc["per_command"].items():
        print("%-9s %4d steps  steer within %.2f: %3.0f %%  bias %+.3f  throttle error %.3f"
              % (name, c["steps"], doc["steer_agree_within"], 100 * c["steer_agreement"], c["steer_bias"],
                 c["throttle_mae"]))
    for line in doc["verdict"] or ["nothing stands out: the model agrees with the expert within the report's bounds"]:
        print(line)
    print("report: %s" % (out / "report.html"))
    return 0 if doc["ready"] else 1


def main(argv: Optional[List[str]] = None) -> int:
    return run_cli("sitl", _main, argv)


if __name__ == "__main__":
    sys.exit(main())
