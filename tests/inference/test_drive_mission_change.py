"""Issue #17 item 3 (and #16 item 3): a mission changed while the link was down must be re-read and the
route replanned, or the truck stops; it never drives the old route. The drive loop, the real VehicleLink
and the bridge tests' scripted autopilot on a memory pipe, in lockstep on a fake clock (the rig of
test_drive_mavlink). The case that matters: an autopilot restarted with a mission 500 m away, which the
old plan would keep driving toward."""
import math

from fakes import FakeCamera
from pymavlink.dialects.v20 import ardupilotmega as m
from test_drive_mavlink import RATE_HZ, lockstep, rig

from inference.drive import DriveLoop
from inference.route import MissionFollower, load_route_source

LAT0, LON0 = -35.363261, 149.16523  # where the scripted autopilot's truck stands (its GPS)


def _offset(north_m, east_m):
    return (LAT0 + math.degrees(north_m / 6378137.0),
            LON0 + math.degrees(east_m / (6378137.0 * math.cos(math.radians(LAT0)))))


def _mission(*pts):
    return [(m.MAV_CMD_NAV_WAYPOINT, *_offset(n, e)) for n, e in pts]


def test_restart_with_another_mission_replans_and_never_drives_the_old_route():
    cfg, clock, ap, link, pol = rig("probe_cil")
    ap.set_mission(_mission((40.0, 0.0), (40.0, 30.0)), home=(LAT0, LON0))
    route = load_route_source("autopilot", link, cfg.route)
    assert isinstance(route, MissionFollower)
    old = [(w.lat_deg, w.lon_deg) for w in route.route.waypoints]
    loop = DriveLoop(FakeCamera(clock, lambda i: 0.5), pol, route, link, clock, cfg)
    out = lockstep(loop, clock, ap, link, 20)
    assert out[-1][0].sent.engaged and out[-1][0].command.valid
    # The autopilot restarts: 3 s silent, and comes back with a mission 500 m east.
    ap.heartbeat_enabled = ap.telemetry_enabled = False
    out = lockstep(loop, clock, ap, link, int(3.0 * RATE_HZ))
    assert not out[-1][0].sent.engaged  # link lost: released (the bridge's own rule)
    ap.set_mission(_mission((0.0, 500.0), (60.0, 500.0)), home=(LAT0, LON0))
    ap.heartbeat_enabled = ap.telemetry_enabled = True
    after = []
    for _ in range(int(3.0 * RATE_HZ)):
        r, _ov = lockstep(loop, clock, ap, link, 1)[0]
        after.append((r, [(w.lat_deg, w.lon_deg) for w in route.route.waypoints]))
    # never driven on the old route (engaged with a command that is not a stop: braking to a halt is no driving)
    assert not [i for i, (r, wps) in enumerate(after) if r.sent.engaged and not r.stop and wps == old]
    # while it was being re-read: stopped, with the reason
    held = [r for r, wps in after if r.command is not None and "re-reading" in (r.command.reason or "")]
    assert held and all(not r.sent.engaged or r.stop for r in held)
    # then replanned: home -> the new WP1 500 m east, driven engaged within 1 s of the heartbeats' return
    new = [(w.lat_deg, w.lon_deg) for w in route.route.waypoints]
    assert new != old
    assert math.isclose(new[-1][0], _offset(60.0, 500.0)[0], abs_tol=2e-7)
    assert math.isclose(new[-1][1], _offset(60.0, 500.0)[1], abs_tol=2e-7)
    first_engaged = next(i for i, (r, _w) in enumerate(after) if r.sent.engaged)
    assert first_engaged / RATE_HZ <= 1.0
    assert after[-1][0].sent.engaged and not after[-1][0].stop
    assert route.plan.length_m > 500.0


def test_a_cleared_mission_after_a_restart_stops_the_truck():
    cfg, clock, ap, link, pol = rig("probe_cil")
    ap.set_mission(_mission((40.0, 0.0), (40.0, 30.0)), home=(LAT0, LON0))
    route = load_route_source("autopilot", link, cfg.route)
    loop = DriveLoop(FakeCamera(clock, lambda i: 0.5), pol, route, link, clock, cfg)
    assert lockstep(loop, clock, ap, link, 20)[-1][0].sent.engaged
    ap.heartbeat_enabled = ap.telemetry_enabled = False
    lockstep(loop, clock, ap, link, int(3.0 * RATE_HZ))
    ap.set_mission([], home=(LAT0, LON0))  # only home
    ap.heartbeat_enabled = ap.telemetry_enabled = True
    out = lockstep(loop, clock, ap, link, int(3.0 * RATE_HZ))
    assert link.mission_version == 1
    last = out[-1][0]
    assert last.stop and "cannot be driven" in last.command.reason
    assert not any(r.sent.engaged and not r.stop for r, _ in out)
