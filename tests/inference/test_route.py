"""inference.route: the command from GPS waypoints, on simulated drives at real-world places.

Property tests are derandomized (the same examples every run, so a shared CI never flakes); a wider
search (300-1000 random examples per property) passed while developing.

Drives are generated here: the truck goes along the route polyline (or cuts each corner with a smooth
curve), at a constant speed, GPS at 10 Hz, optional white GPS noise (2 m horizontal RMS, pessimistic:
real receivers' errors are correlated and slower) and dropouts. Every loop is bounded by the sample count.
"""
import dataclasses
import math
import random
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_bridge.errors import UserError
from firmware_bridge.types import MissionItem, Telemetry
from inference.config import RouteConfig
from inference.geodesy import LocalFrame
from inference.route import (
    FixedCommand,
    RouteFollower,
    describe,
    gcs_values,
    load_route_source,
    replay,
    telemetry_from_sample,
)
from inference.routefile import Route, Waypoint, route_to_mission
from inference.types import Command, CommandCode

F, L, R, S = CommandCode.FOLLOW, CommandCode.LEFT, CommandCode.RIGHT, CommandCode.STRAIGHT
CFG = RouteConfig()
GPS_HZ = 10.0

PLACES = {
    "zurich": (47.3769, 8.5417),
    "sydney": (-33.8688, 151.2093),
    "quito": (-0.1807, -78.4678),
    "fiji_antimeridian": (-16.8, 179.9998),
    "tromso": (69.6492, 18.9553),
}


def make_route(origin, pts, cmds=None) -> Tuple[Route, LocalFrame]:
    frame = LocalFrame(*origin)
    wps = []
    for i, (e, n) in enumerate(pts):
        lat, lon = frame.to_geodetic(e, n)
        wps.append(Waypoint(lat, lon, 0.0, (cmds or {}).get(i), f"wp {i}"))
    return Route(tuple(wps), source="test route"), frame


def _path(pts, fillet_m: float) -> Tuple[List[Tuple[float, float]], List[float]]:
    """Dense polyline of the driven path: the route, each corner cut by a quadratic Bezier; and for each
    point its progress along the route polyline (the first half of a cut corner on the leg in, the
    second half on the leg out), the reference the follower's own progress is compared with."""
    cum = [0.0]
    for k in range(1, len(pts)):
        cum.append(cum[-1] + math.dist(pts[k - 1], pts[k]))

    def on_leg(k, p, lo, hi):
        a, b = pts[k], pts[k + 1]
        length = math.dist(a, b)
        along = ((p[0] - a[0]) * (b[0] - a[0]) + (p[1] - a[1]) * (b[1] - a[1])) / length
        return cum[k] + min(max(along, lo), hi if hi is not None else length)

    cut = [0.0] * len(pts)
    for k in range(1, len(pts) - 1):
        a, b, c = pts[k - 1], pts[k], pts[k + 1]
        h1 = math.atan2(b[1] - a[1], b[0] - a[0])
        h2 = math.atan2(c[1] - b[1], c[0] - b[0])
        turn = abs((h2 - h1 + math.pi) % (2 * math.pi) - math.pi)
        l_in, l_out = math.dist(a, b), math.dist(b, c)
        cut[k] = min(fillet_m * math.tan(min(turn, 3.0) / 2.0), 0.45 * l_in, 0.45 * l_out) if fillet_m else 0.0
    dense: List[Tuple[float, float]] = []
    ref: List[float] = []
    for k in range(len(pts) - 1):
        a, b = pts[k], pts[k + 1]
        length = math.dist(a, b)
        ux, uy = (b[0] - a[0]) / length, (b[1] - a[1]) / length
        s0, s1 = cut[k], length - cut[k + 1]
        steps = max(1, int((s1 - s0) / 0.05))
        for i in range(steps):
            d = s0 + (s1 - s0) * i / steps
            dense.append((a[0] + ux * d, a[1] + uy * d))
            ref.append(cum[k] + d)
        if k + 1 < len(pts) - 1 and cut[k + 1] > 0:
            c = pts[k + 2]
            l2 = math.dist(b, c)
            p0 = (b[0] - ux * cut[k + 1], b[1] - uy * cut[k + 1])
            p2 = (b[0] + (c[0] - b[0]) / l2 * cut[k + 1], b[1] + (c[1] - b[1]) / l2 * cut[k + 1])
            for i in range(40):
                t = i / 40.0
                p = ((1 - t) ** 2 * p0[0] + 2 * (1 - t) * t * b[0] + t * t * p2[0],
                     (1 - t) ** 2 * p0[1] + 2 * (1 - t) * t * b[1] + t * t * p2[1])
                dense.append(p)
                ref.append(on_leg(k, p, 0.0, None) if i < 20 else on_leg(k + 1, p, 0.0, None))
    dense.append(pts[-1])
    ref.append(cum[-1])
    return dense, ref


def drive(frame, pts, speed=2.0, fillet_m=0.0, noise_m=0.0, seed=0, dropouts=(), extra_m=3.0, rate_hz=GPS_HZ,
          bias_m=0.0, bias_tau_s=20.0):
    """GPS samples (lat, lon, speed, course, t) along the route, the true ENU positions, and the true
    progress along the route polyline (= distance driven when no corner is cut). ``dropouts``:
    (t_start_s, t_end_s) windows without a fix. ``noise_m``: white noise, horizontal RMS; ``bias_m``:
    a slowly wandering error (first-order Gauss-Markov, time constant ``bias_tau_s``, horizontal RMS),
    the way a real receiver's error behaves."""
    dense, ref = _path(pts, fillet_m)
    # extend beyond the goal so the goal test has something to see
    (xa, ya), (xb, yb) = dense[-2], dense[-1]
    d = math.dist((xa, ya), (xb, yb))
    for i in range(1, 21):
        dense.append((xb + (xb - xa) / d * extra_m * i / 20, yb + (yb - ya) / d * extra_m * i / 20))
        ref.append(ref[-1] + extra_m / 20)
    cum = [0.0]
    for i in range(1, len(dense)):
        cum.append(cum[-1] + math.dist(dense[i - 1], dense[i]))
    rng = random.Random(seed)
    sigma = noise_m / math.sqrt(2.0)  # per axis, for a horizontal RMS of noise_m
    b_sigma = bias_m / math.sqrt(2.0)
    phi = math.exp(-1.0 / (rate_hz * bias_tau_s))
    bx, by = rng.gauss(0.0, b_sigma), rng.gauss(0.0, b_sigma)
    samples, truth, progress = [], [], []
    ds = speed / rate_hz
    j = 0
    n_samples = int(cum[-1] / ds)
    for i in range(n_samples):
        s = i * ds
        while j + 1 < len(cum) - 1 and cum[j + 1] < s:
            j += 1
        f = (s - cum[j]) / max(cum[j + 1] - cum[j], 1e-9)
        x = dense[j][0] + f * (dense[j + 1][0] - dense[j][0])
        y = dense[j][1] + f * (dense[j + 1][1] - dense[j][1])
        course = math.degrees(math.atan2(dense[j + 1][0] - dense[j][0], dense[j + 1][1] - dense[j][1])) % 360.0
        t = i / rate_hz
        bx = phi * bx + math.sqrt(1.0 - phi * phi) * rng.gauss(0.0, b_sigma)
        by = phi * by + math.sqrt(1.0 - phi * phi) * rng.gauss(0.0, b_sigma)
        if any(a <= t < b for a, b in dropouts):
            lat = lon = float("nan")
        else:
            lat, lon = frame.to_geodetic(x + bx + rng.gauss(0.0, sigma), y + by + rng.gauss(0.0, sigma))
        samples.append((lat, lon, speed, course, t))
        truth.append((x, y))
        progress.append(ref[j] + f * (ref[j + 1] - ref[j]))
    return samples, truth, progress


def transitions(cmds: Sequence[Command]) -> List[Tuple[int, CommandCode]]:
    out = []
    for i, c in enumerate(cmds):
        if not out or out[-1][1] != c.code:
            out.append((i, c.code))
    return out


def codes(cmds):
    return [c for _, c in transitions(cmds)]


def first_stop(cmds) -> Optional[int]:
    return next((i for i, c in enumerate(cmds) if c.stop), None)


def ideal(follower, pts, progress):
    """The noise-free reference: the command at the true progress along the route."""
    return [follower.plan.command_at(s)[0] for s in progress]


def expected_codes(plan) -> List[CommandCode]:
    """The non-FOLLOW blocks a drive shows: manoeuvres in order, touching same-code windows as one."""
    out: List[CommandCode] = []
    prev = None
    for m in plan.manoeuvres:
        if not (out and prev is not None and m.code == prev.code and m.start_m <= prev.end_m):
            out.append(m.code)
        prev = m
    return out


def agreement(cmds, ref) -> float:
    n = min(len(cmds), len(ref))
    return sum(cmds[i].code == ref[i] for i in range(n)) / n


L_RIGHT = [(0.0, 0.0), (0.0, 50.0), (40.0, 50.0)]
L_LEFT = [(0.0, 0.0), (0.0, 50.0), (-40.0, 50.0)]


# --------------------------------------------------------------------------- basic routes

@pytest.mark.parametrize("place", sorted(PLACES))
def test_straight_route_follow_then_goal(place):
    route, frame = make_route(PLACES[place], [(0.0, 0.0), (30.0, 40.0), (60.0, 80.0)])
    follower = RouteFollower(route, CFG)
    samples, _, _ = drive(frame, [(0.0, 0.0), (30.0, 40.0), (60.0, 80.0)])
    cmds = replay(follower, samples)
    stop = first_stop(cmds)
    assert stop is not None and cmds[stop].goal_reached and cmds[stop].reason == "goal reached"
    assert all(c.code == F and not c.stop and c.valid for c in cmds[:stop])
    assert all(math.isinf(c.distance_to_turn_m) for c in cmds)
    # the goal latches: everything after is stop + goal_reached
    assert all(c.stop and c.goal_reached for c in cmds[stop:])
    # inside the 2 m acceptance radius of the 100 m route
    assert samples[stop][4] * 2.0 == pytest.approx(100.0 - CFG.acceptance_radius_m, abs=0.3)


@pytest.mark.parametrize("place", sorted(PLACES))
@pytest.mark.parametrize("pts,turn", [(L_RIGHT, R), (L_LEFT, L)], ids=["right", "left"])
def test_l_turn_window(place, pts, turn):
    route, frame = make_route(PLACES[place], pts)
    follower = RouteFollower(route, CFG)
    assert [m.code for m in follower.plan.manoeuvres] == [turn]
    samples, _, driven = drive(frame, pts)
    cmds = replay(follower, samples)
    assert codes(cmds) == [F, turn, F]
    (i_on, _), (i_off, _) = transitions(cmds)[1:]
    # on turn_lead_m before the corner at 50 m, off turn_exit_m after it (0.2 m per GPS sample)
    assert driven[i_on] == pytest.approx(50.0 - CFG.turn_lead_m, abs=0.25)
    assert driven[i_off] == pytest.approx(50.0 + CFG.turn_exit_m, abs=0.25)
    # distance to the turn counts down to 0 at the corner
    assert cmds[0].distance_to_turn_m == pytest.approx(50.0, abs=0.3)
    assert cmds[i_on].distance_to_turn_m == pytest.approx(CFG.turn_lead_m, abs=0.3)
    assert agreement(cmds, ideal(follower, pts, driven)) >= 0.99


def test_corner_cutting_truck_still_gets_its_turn():
    # The truck turns on a curve of ~6 m radius and never comes within 2 m of the corner waypoint.
    route, frame = make_route(PLACES["zurich"], L_RIGHT)
    follower = RouteFollower(route, CFG)
    samples, truth, driven = drive(frame, L_RIGHT, fillet_m=6.0)
    assert min(math.dist(p, (0.0, 50.0)) for p in truth) > CFG.acceptance_radius_m
    cmds = replay(follower, samples)
    assert codes(cmds) == [F, R, F]
    stop = first_stop(cmds)
    assert cmds[stop].goal_reached
    i_on, i_off = transitions(cmds)[1][0], transitions(cmds)[2][0]
    # on before the curve starts (6 m before the corner), off after it ends on the exit leg
    assert truth[i_on][1] == pytest.approx(50.0 - CFG.turn_lead_m, abs=0.5)
    assert truth[i_off][0] >= CFG.turn_exit_m - 0.5


def test_u_shaped_route_two_turns():
    pts = [(0.0, 0.0), (0.0, 50.0), (20.0, 50.0), (20.0, 0.0)]
    route, frame = make_route(PLACES["sydney"], pts)
    follower = RouteFollower(route, CFG)
    assert [m.code for m in follower.plan.manoeuvres] == [R, R]
    samples, _, driven = drive(frame, pts)
    cmds = replay(follower, samples)
    assert codes(cmds) == [F, R, F, R, F]
    assert agreement(cmds, ideal(follower, pts, driven)) >= 0.99
    assert cmds[first_stop(cmds)].goal_reached


def test_tight_u_turn_is_one_manoeuvre():
    # Two corners 4 m apart (< turn_merge_m): one 180 deg left turn.
    pts = [(0.0, 0.0), (0.0, 40.0), (-4.0, 40.0), (-4.0, 0.0)]
    route, frame = make_route(PLACES["quito"], pts)
    follower = RouteFollower(route, CFG)
    (m,) = follower.plan.manoeuvres
    assert m.code == L and m.angle_deg == pytest.approx(-180.0, abs=1e-6)
    assert (m.start_m, m.end_m) == (pytest.approx(40.0 - CFG.turn_lead_m), pytest.approx(44.0 + CFG.turn_exit_m))
    samples, _, _ = drive(frame, pts, fillet_m=1.5)
    cmds = replay(follower, samples)
    assert codes(cmds) == [F, L, F]
    assert cmds[first_stop(cmds)].goal_reached


def test_closely_spaced_waypoints():
    # A corner drawn with three clicks 1.5 m apart (30 deg each), densely sampled straights,
    # and a gentle bend (60 m radius, a point every 2 m): one RIGHT, the bend is FOLLOW.
    pts = [(0.0, float(n)) for n in range(0, 40)]
    corner = [(0.0, 40.0)]
    h = 0.0
    for _ in range(3):
        h += math.radians(30.0)
        corner.append((corner[-1][0] + 1.5 * math.sin(h), corner[-1][1] + 1.5 * math.cos(h)))
    pts += corner
    x0, y0 = pts[-1]
    pts += [(x0 + d, y0) for d in range(1, 30)]
    x0, y0 = pts[-1]
    r = 60.0
    pts += [(x0 + r * math.sin(a / 30.0), y0 - r * (1 - math.cos(a / 30.0))) for a in range(1, 16)]
    route, frame = make_route(PLACES["zurich"], pts)
    follower = RouteFollower(route, CFG)
    assert [m.code for m in follower.plan.manoeuvres] == [R]
    assert follower.plan.manoeuvres[0].angle_deg == pytest.approx(90.0, abs=1e-6)
    samples, _, driven = drive(frame, pts)
    cmds = replay(follower, samples)
    assert codes(cmds) == [F, R, F]
    assert agreement(cmds, ideal(follower, pts, driven)) >= 0.99
    assert cmds[first_stop(cmds)].goal_reached


def test_route_crossing_itself():
    # A loop: north, east, south, then west across the first leg and on: the legs cross at (0, 20).
    pts = [(0.0, 0.0), (0.0, 40.0), (30.0, 40.0), (30.0, 20.0), (-30.0, 20.0)]
    route, frame = make_route(PLACES["tromso"], pts)
    follower = RouteFollower(route, CFG)
    assert [m.code for m in follower.plan.manoeuvres] == [R, R, R]
    samples, _, driven = drive(frame, pts)
    legs = []
    cmds = []
    for sample in samples:
        cmds.extend(replay(follower, [sample], t0_ns=1_000_000_000))
        legs.append(follower.status.leg)
    assert legs == sorted(legs)  # never jumps back or ahead at the crossing
    # crossing the first leg at (0, 20) while on the last leg does not confuse it
    i_cross = min(range(len(samples)), key=lambda i: abs(driven[i] - (40 + 30 + 20 + 30)))
    assert legs[i_cross] == 3
    assert codes(cmds) == [F, R, F, R, F, R, F]
    assert agreement(cmds, ideal(follower, pts, driven)) >= 0.99


def test_closed_loop_ends_only_after_the_lap():
    # Start and goal are the same place: the goal is not "reached" at the start.
    pts = [(0.0, 0.0), (0.0, 40.0), (30.0, 40.0), (30.0, 0.0), (0.0, 0.0)]
    route, frame = make_route(PLACES["sydney"], pts)
    follower = RouteFollower(route, CFG)
    samples, _, progress = drive(frame, pts, fillet_m=3.0)
    cmds = replay(follower, samples)
    stop = first_stop(cmds)
    assert cmds[stop].goal_reached and progress[stop] > 135.0
    assert codes(cmds[:stop]) == [F, R, F, R, F, R, F]


def test_overlapping_windows_hand_over_at_the_corner():
    # Right, then left 6 m later (> turn_merge_m, < lead + exit): the left takes over after the right corner.
    pts = [(0.0, 0.0), (0.0, 40.0), (6.0, 40.0), (6.0, 80.0)]
    route, _ = make_route(PLACES["zurich"], pts)
    plan = RouteFollower(route, CFG).plan
    a, b = plan.manoeuvres
    assert (a.code, b.code) == (R, L)
    assert a.end_m == b.start_m == pytest.approx(40.0)  # max(corner of a, 46 - lead) = 40
    assert plan.command_at(39.9)[0] == R and plan.command_at(40.1)[0] == L


def test_explicit_follow_does_not_swallow_a_nearby_corner():
    # A bend marked FOLLOW 3 m before an unmarked 90 deg corner: the corner is still a RIGHT.
    pts = [(0.0, 0.0), (0.0, 30.0), (0.5, 33.0), (0.5, 36.0), (30.0, 36.0)]
    route, _ = make_route(PLACES["zurich"], pts, {2: F})
    plan = RouteFollower(route, CFG).plan
    assert [(m.code, m.first_wp) for m in plan.manoeuvres] == [(R, 3)]


def test_explicit_commands_override_geometry():
    # STRAIGHT at a waypoint where the route does not bend; FOLLOW at a corner that is only a bend in the road.
    pts = [(0.0, 0.0), (0.0, 30.0), (0.0, 60.0), (30.0, 60.0)]
    route, frame = make_route(PLACES["sydney"], pts, {1: S, 2: F})
    follower = RouteFollower(route, CFG)
    assert [m.code for m in follower.plan.manoeuvres] == [S]
    samples, _, driven = drive(frame, pts)
    cmds = replay(follower, samples)
    assert codes(cmds) == [F, S, F]
    assert math.isinf(cmds[0].distance_to_turn_m)  # STRAIGHT is no turn; the FOLLOW corner neither


# --------------------------------------------------------------------------- noise, dropouts, stale data

@pytest.mark.parametrize("seed", range(6))
def test_gps_noise_2m_does_not_flicker(seed):
    pts = [(0.0, 0.0), (0.0, 50.0), (40.0, 50.0), (40.0, 100.0)]
    route, frame = make_route(PLACES["zurich"], pts)
    follower = RouteFollower(route, CFG)
    samples, truth, driven = drive(frame, pts, noise_m=2.0, seed=seed, fillet_m=3.0)
    cmds = replay(follower, samples)
    stop = first_stop(cmds)
    assert stop is not None and cmds[stop].goal_reached
    assert codes(cmds[:stop]) == [F, R, F, L, F]  # exactly the ideal changes: no flicker
    (i1, _), (i2, _), (i3, _), (i4, _) = transitions(cmds[:stop])[1:]
    # the windows move by less than the noise: on ~lead before the corners, off ~exit after
    assert truth[i1][1] == pytest.approx(50.0 - CFG.turn_lead_m, abs=2.0)
    assert truth[i3][0] == pytest.approx(40.0 - CFG.turn_lead_m, abs=2.0)
    assert truth[i2][0] == pytest.approx(CFG.turn_exit_m, abs=2.0)
    assert truth[i4][1] == pytest.approx(50.0 + CFG.turn_exit_m, abs=2.0)
    assert all(not c.stop for c in cmds[:stop])
    assert not any("off route" in c.reason for c in cmds)


@pytest.mark.parametrize("seed", range(4))
def test_wandering_gps_error_2m_shifts_windows_but_never_flickers(seed):
    # A receiver's real error: 2 m RMS that wanders over tens of seconds, plus 0.5 m of jitter.
    pts = [(0.0, 0.0), (0.0, 50.0), (40.0, 50.0), (40.0, 100.0)]
    route, frame = make_route(PLACES["sydney"], pts)
    follower = RouteFollower(route, CFG)
    samples, _, progress = drive(frame, pts, noise_m=0.5, bias_m=2.0, seed=seed, fillet_m=3.0)
    cmds = replay(follower, samples)
    stop = first_stop(cmds)
    assert stop is not None and cmds[stop].goal_reached
    assert codes(cmds[:stop]) == [F, R, F, L, F]
    assert not any(c.stop for c in cmds[:stop])
    ref = ideal(follower, pts, progress)
    # each boundary moves by the error along the route at that moment: at most ~3 sigma = 4.2 m per axis
    for (i_cmd, code), (i_ref, code_ref) in zip(transitions(cmds[:stop])[1:], transitions(
            [Command(code=c) for c in ref[:stop]])[1:]):
        assert code == code_ref
        assert abs(progress[i_cmd] - progress[i_ref]) <= 4.5


def test_short_dropout_holds_the_last_command():
    route, frame = make_route(PLACES["zurich"], L_RIGHT)
    follower = RouteFollower(route, CFG)
    # 1.5 s without a fix (< gps_hold_s = 2 s) while approaching the turn, 44-47 m along
    samples, _, driven = drive(frame, L_RIGHT, dropouts=[(22.0, 23.5)])
    cmds = replay(follower, samples)
    lost = [i for i, s in enumerate(samples) if math.isnan(s[0])]
    assert lost
    assert all(not cmds[i].stop and cmds[i].code == R and "holding" in cmds[i].reason for i in lost)
    assert codes(cmds) == [F, R, F]
    assert cmds[first_stop(cmds)].goal_reached


def test_long_dropout_stops_after_the_hold_then_recovers():
    pts = [(0.0, 0.0), (0.0, 100.0)]
    route, frame = make_route(PLACES["sydney"], pts)
    follower = RouteFollower(route, CFG)
    samples, _, _ = drive(frame, pts, dropouts=[(10.0, 15.0)])
    cmds = replay(follower, samples)
    t = [s[4] for s in samples]
    last_fix = max(i for i in range(len(t)) if t[i] < 10.0)
    stops = [i for i, c in enumerate(cmds) if c.stop and not c.goal_reached]
    # the stale threshold is not reached before the hold ends: the stop comes gps_hold_s after the last fix
    assert t[stops[0]] - t[last_fix] == pytest.approx(CFG.gps_hold_s, abs=0.11)
    assert all(t[i] < 15.0 for i in stops)
    assert "no GPS fix" in cmds[stops[0]].reason and not cmds[stops[0]].valid
    assert follower.status.state == "goal"
    assert not cmds[stops[-1] + 1].stop  # recovers when the fix is back


def test_stale_position_counts_as_no_fix():
    pts = [(0.0, 0.0), (0.0, 100.0)]
    route, frame = make_route(PLACES["zurich"], pts)
    follower = RouteFollower(route, CFG)
    lat, lon = frame.to_geodetic(0.0, 10.0)
    t0 = 5_000_000_000
    tel = telemetry_from_sample(lat, lon, 2.0, 0.0, t0)
    assert not follower.command(tel, t0).stop
    # the same fix, never updated: fix_type still 3, position ages
    frozen = dataclasses.replace(tel, t_mono_ns=t0)
    later = t0 + int((CFG.gps_stale_s + 0.5) * 1e9)
    cmd = follower.command(dataclasses.replace(frozen, gps_t_ns=later), later)
    assert not cmd.stop and "GPS position stale" in cmd.reason  # held
    much_later = t0 + int((CFG.gps_stale_s + CFG.gps_hold_s + 1.0) * 1e9)
    cmd = follower.command(dataclasses.replace(frozen, gps_t_ns=much_later), much_later)
    # hold counts from the last fresh fix, which was at t0 + gps_stale_s at the latest
    assert cmd.stop and not cmd.valid and follower.status.state == "gps_lost"


def test_waiting_for_first_fix_is_not_a_stop():
    route, _ = make_route(PLACES["zurich"], L_RIGHT)
    follower = RouteFollower(route, CFG)
    cmd = follower.command(Telemetry(), 1_000_000_000)
    assert not cmd.valid and not cmd.stop and "waiting" in cmd.reason
    assert follower.status.state == "waiting"


def test_repeated_telemetry_between_gps_updates():
    # The drive loop runs at 30 Hz, GPS at 10 Hz: the same position stamp arrives three times.
    route, frame = make_route(PLACES["quito"], L_LEFT)
    follower = RouteFollower(route, CFG)
    samples, _, _ = drive(frame, L_LEFT)
    cmds = []
    for lat, lon, v, c, t in samples:
        t_ns = 1_000_000_000 + int(t * 1e9)
        tel = telemetry_from_sample(lat, lon, v, c, t_ns)
        for k in range(3):
            now = t_ns + k * 33_000_000
            cmds.append(follower.command(dataclasses.replace(tel, t_mono_ns=now), now))
    assert codes(cmds) == [F, L, F]
    assert cmds[first_stop(cmds)].goal_reached


# --------------------------------------------------------------------------- off route, course, speed

def _drift(frame, offsets):
    """Drive north along x = offset(t) at 2 m/s: samples for the given lateral offsets per sample."""
    out = []
    for i, dx in enumerate(offsets):
        lat, lon = frame.to_geodetic(dx, 0.2 * i)
        out.append((lat, lon, 2.0, 0.0, i / GPS_HZ))
    return out


def test_off_route_warns_then_stops_after_confirm_then_recovers(caplog):
    pts = [(0.0, 0.0), (0.0, 200.0)]
    route, frame = make_route(PLACES["zurich"], pts)
    follower = RouteFollower(route, CFG)
    confirm = int(CFG.off_route_confirm_s * GPS_HZ)
    offsets = [0.0] * 20 + [7.0] * 20 + [14.0] * (confirm // 2) + [7.0] * 10 + [14.0] * (confirm + 15) + [0.0] * 30
    with caplog.at_level("WARNING", logger="inference.route"):
        cmds = replay(follower, _drift(frame, offsets))
    assert all(not c.stop for c in cmds[:20])
    warn = cmds[35]
    assert not warn.stop and warn.reason.startswith("off route")
    assert any("off route" in r.message for r in caplog.records)
    # a short excursion beyond the limit (< off_route_confirm_s) does not stop
    assert not any(c.stop for c in cmds[:40 + confirm // 2 + 10])
    stops = [i for i, c in enumerate(cmds) if c.stop]
    assert stops and "off route" in cmds[stops[0]].reason and not cmds[stops[0]].valid
    start_far = 40 + confirm // 2 + 10
    # the filter needs a few fixes to reach 14 m; the stop comes confirm_s after it passes 12 m
    assert confirm <= stops[0] - start_far <= confirm + 6
    assert not cmds[-1].stop  # back on the route


def test_driving_against_the_route_is_reported(caplog):
    pts = [(0.0, 0.0), (0.0, 100.0)]
    route, frame = make_route(PLACES["tromso"], pts)
    follower = RouteFollower(route, CFG)
    # starts 4 m along the route facing south and drives back towards the start at 1 m/s
    samples = []
    for i in range(40):
        lat, lon = frame.to_geodetic(0.0, 4.0 - 0.1 * i)
        samples.append((lat, lon, 1.0, 180.0, i / GPS_HZ))
    with caplog.at_level("WARNING", logger="inference.route"):
        cmds = replay(follower, samples)
    assert "against the route" not in cmds[10].reason
    assert "driving against the route" in cmds[-1].reason and not cmds[-1].stop
    assert any("against the route" in r.message for r in caplog.records)


def test_course_ignored_when_slow():
    pts = [(0.0, 0.0), (0.0, 100.0)]
    route, frame = make_route(PLACES["sydney"], pts)
    follower = RouteFollower(route, CFG)
    lat, lon = frame.to_geodetic(0.0, 10.0)
    # standing still, course garbage (pointing backwards): position must not be extrapolated
    for i in range(20):
        t = 1_000_000_000 + i * 100_000_000
        follower.command(telemetry_from_sample(lat, lon, 0.1, 180.0, t), t)
    st_slow = follower.status
    assert st_slow.north_m == pytest.approx(10.0, abs=1e-6)
    assert math.isnan(st_slow.heading_error_deg)
    # moving: course is used (prediction) and the heading error is reported
    for i in range(20, 25):
        t = 1_000_000_000 + i * 100_000_000
        lat, lon = frame.to_geodetic(0.0, 10.0 + (i - 19) * 0.2)
        follower.command(telemetry_from_sample(lat, lon, 2.0, 10.0, t), t)
    assert follower.status.heading_error_deg == pytest.approx(10.0, abs=1e-6)


@pytest.mark.parametrize("glitch_enu", [(30.0, 20.0), (0.0, 95.0), (40.0, 50.0), None],
                         ids=["side", "ahead_past_the_goal", "on_the_exit_leg", "lat_lon_0_0"])
def test_single_gps_glitch_is_ignored(glitch_enu):
    # One fix far off (30 m aside, far ahead along the leg, on the exit leg past the turn, or the
    # (0, 0) of a receiver glitch) must neither skip the turn, nor reach the goal, nor stop the truck.
    route, frame = make_route(PLACES["zurich"], L_RIGHT)
    follower = RouteFollower(route, CFG)
    samples, _, _ = drive(frame, L_RIGHT)
    lat, lon = frame.to_geodetic(*glitch_enu) if glitch_enu else (0.0, 0.0)
    samples[100] = (lat, lon) + samples[100][2:]  # 20 m along the first leg
    cmds = replay(follower, samples)
    assert codes(cmds) == [F, R, F]
    stop = first_stop(cmds)
    assert stop > 400 and cmds[stop].goal_reached


def test_a_real_jump_is_taken_after_three_fixes():
    # The truck is carried 40 m to the side (or the route is wrong): after three consistent fixes the
    # filter believes it, and the off-route stop follows.
    pts = [(0.0, 0.0), (0.0, 100.0)]
    route, frame = make_route(PLACES["zurich"], pts)
    follower = RouteFollower(route, CFG)
    offsets = [0.0] * 20 + [40.0] * 40
    cmds = replay(follower, _drift(frame, offsets))
    assert not any(c.stop for c in cmds[:20 + 2])
    assert follower.status.off_route_m == pytest.approx(40.0, abs=0.5)
    stop = first_stop(cmds)
    assert stop is not None and "off route" in cmds[stop].reason
    assert stop - 22 == pytest.approx(CFG.off_route_confirm_s * GPS_HZ, abs=1.5)


# --------------------------------------------------------------------------- sources

class FakeLink:
    """A MissionSource (inference/interfaces.py) in full: the mission it was given, never changing."""

    mission_version = 0
    mission_recheck_pending = False

    def __init__(self, items):
        self.items = items
        self.calls = []

    def download_mission(self, timeout_s=30.0, navigation_only=True, include_home=False):
        self.calls.append({"navigation_only": navigation_only, "include_home": include_home})
        if navigation_only:
            return [i for i in self.items if i.command == 16]
        return list(self.items)

    def mission_items(self):
        return list(self.items)

    def engagement(self):
        return True, "engaged"


def _mission():
    route, _ = make_route(PLACES["zurich"], [(0.0, 0.0), (0.0, 30.0), (0.0, 60.0)], {1: S})
    return route_to_mission(route)


def test_load_route_source_autopilot_reads_command_marks():
    link = FakeLink(_mission())
    src = load_route_source("autopilot", link, CFG)
    assert link.calls == [{"navigation_only": False, "include_home": True}]
    assert [m.code for m in src.plan.manoeuvres] == [S]


def test_load_route_source_errors_and_other_specs(tmp_path):
    with pytest.raises(UserError, match="needs the vehicle link"):
        load_route_source("autopilot", None, CFG)
    with pytest.raises(UserError, match="no mission"):
        load_route_source("autopilot", FakeLink([]), CFG)
    with pytest.raises(UserError, match="no such route file"):
        load_route_source(str(tmp_path / "missing.csv"), None, CFG)
    fixed = load_route_source("fixed:left", None, CFG)
    assert isinstance(fixed, FixedCommand) and fixed.command(Telemetry(), 7).code == L
    path = tmp_path / "r.csv"
    path.write_text("47.3769,8.5417\n47.3773,8.5417\n47.3773,8.5422\n")
    assert [m.code for m in load_route_source(str(path), None, CFG).plan.manoeuvres] == [R]


def test_route_of_one_waypoint_is_refused():
    route, _ = make_route(PLACES["zurich"], [(0.0, 0.0)])
    with pytest.raises(UserError, match="at least 2 waypoints"):
        RouteFollower(route, CFG)


def test_fixed_command():
    src = FixedCommand("STRAIGHT")
    cmd = src.command(Telemetry(), 42)
    assert (cmd.code, cmd.t_mono_ns, cmd.stop, cmd.valid) == (S, 42, False, True)
    with pytest.raises(UserError):
        FixedCommand("UP")


def test_mission_items_type_used():
    # route_to_mission produces MissionItems the bridge can upload as they are.
    assert all(isinstance(i, MissionItem) for i in _mission())


# --------------------------------------------------------------------------- properties

@st.composite
def routes(draw):
    lat = draw(st.floats(-70.0, 70.0))
    lon = draw(st.one_of(st.floats(-180.0, 180.0), st.floats(179.99, 180.0), st.floats(-180.0, -179.99)))
    n = draw(st.integers(2, 5))
    heading = draw(st.floats(0.0, 2 * math.pi))
    pts = [(0.0, 0.0)]
    for k in range(n):
        if k:
            # turns away from the merge/threshold boundaries (those have their own tests)
            turn = draw(st.one_of(st.floats(-150.0, -40.0), st.floats(-20.0, 20.0), st.floats(40.0, 150.0)))
            heading += math.radians(turn)
        length = draw(st.floats(25.0, 60.0))
        pts.append((pts[-1][0] + length * math.sin(heading), pts[-1][1] + length * math.cos(heading)))
    return (lat, lon), pts


@settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(routes())
def test_property_commands_match_the_noise_free_reference(case):
    origin, pts = case
    route, frame = make_route(origin, pts)
    follower = RouteFollower(route, CFG)
    samples, _, driven = drive(frame, pts)
    cmds = replay(follower, samples)
    stop = first_stop(cmds)
    assert stop is not None and cmds[stop].goal_reached
    ref = ideal(follower, pts, driven)
    assert agreement(cmds[:stop], ref[:stop]) >= 0.98
    # every turn of the route is announced, in order, and nothing else
    assert [c for c in codes(cmds[:stop]) if c != F] == expected_codes(follower.plan)


@settings(max_examples=15, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(routes(), st.integers(0, 10_000))
def test_property_noise_never_flickers_or_stops(case, seed):
    origin, pts = case
    route, frame = make_route(origin, pts)
    follower = RouteFollower(route, CFG)
    samples, _, progress = drive(frame, pts, noise_m=2.0, seed=seed, fillet_m=3.0)
    cmds = replay(follower, samples)
    stop = first_stop(cmds)
    assert stop is not None and cmds[stop].goal_reached
    assert all(not c.stop for c in cmds[:stop])
    # boundaries move by about the filtered noise: most fixes still agree with the reference
    assert agreement(cmds[:stop], ideal(follower, pts, progress)[:stop]) >= 0.9
    assert [c for c in codes(cmds[:stop]) if c != F] == expected_codes(follower.plan)


def test_status_line_and_ground_station_values():
    assert describe(Command(code=L, distance_to_turn_m=6.24)) == "LEFT in 6.2 m"
    assert describe(Command(code=F, distance_to_turn_m=35.2)) == "FOLLOW (turn in 35 m)"
    assert describe(Command(code=F)) == "FOLLOW"
    assert describe(Command(code=F, stop=True, goal_reached=True, reason="goal reached")) == "STOP (goal reached)"
    assert describe(Command(code=F, valid=False, reason="waiting for a GPS fix")) == \
        "FOLLOW (invalid: waiting for a GPS fix)"
    vals = dict(gcs_values(Command(code=R, distance_to_turn_m=3.5)))
    assert vals == {"bp_cmd": 4.0, "bp_turn_m": 3.5, "bp_rstop": 0.0}
    assert all(len(name) <= 10 for name in vals)  # NAMED_VALUE_FLOAT name limit
    assert dict(gcs_values(Command(stop=True)))["bp_turn_m"] == -1.0


@settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(routes(), st.floats(0.5, 3.0), st.floats(0.0, 0.05), st.integers(0, 10_000))
def test_property_densified_route_has_the_same_turns(case, step_m, jitter_frac, seed):
    # The same route drawn with a waypoint every step_m and digitising jitter (up to 5 % of the spacing,
    # i.e. bends of up to ~10 deg at the finest spacing): the same turns, each announced from the same
    # place to within a step.
    origin, pts = case
    rng = random.Random(seed)
    jitter_m = jitter_frac * step_m
    dense = [pts[0]]
    for a, b in zip(pts[:-1], pts[1:]):
        n = max(1, int(math.dist(a, b) / step_m))
        for i in range(1, n + 1):
            f = i / n
            j = (rng.uniform(-jitter_m, jitter_m), rng.uniform(-jitter_m, jitter_m)) if i < n else (0.0, 0.0)
            dense.append((a[0] + f * (b[0] - a[0]) + j[0], a[1] + f * (b[1] - a[1]) + j[1]))
    coarse = RouteFollower(make_route(origin, pts)[0], CFG).plan
    fine = RouteFollower(make_route(origin, dense)[0], CFG).plan
    assert [m.code for m in fine.manoeuvres] == [m.code for m in coarse.manoeuvres]
    for mc, mf in zip(coarse.manoeuvres, fine.manoeuvres):
        assert mf.start_m == pytest.approx(mc.start_m, abs=step_m + 0.2)


def test_route_preview_cli(capsys):
    from inference.route import main

    path = Path(__file__).resolve().parent.parent / "data" / "routes" / "zurich_mission_planner.waypoints"
    assert main([str(path), "--vehicle", "sim"]) == 0
    out = capsys.readouterr().out
    # A mission: home (item 0) is wp 0 of the preview, the file's 4 waypoints follow it.
    assert "5 waypoints" in out and "(home)" in out and "home (mission item 0)" in out
    assert "STRAIGHT" in out and "explicit" in out and "RIGHT    at wp 3 (+90 deg)" in out
    assert main([str(path.parent / "missing.csv")]) == 2
    assert "error: " in capsys.readouterr().err


@pytest.mark.parametrize("name", ["zurich_mission_planner.waypoints", "sydney_qgc.waypoints", "sydney_qgc.plan",
                                  "fiji_antimeridian.geojson", "zurich_points.geojson", "quito_u_route.csv",
                                  "zurich_plain.csv"])
def test_every_fixture_drives_to_its_goal(name):
    path = Path(__file__).resolve().parent.parent / "data" / "routes" / name
    follower = load_route_source(str(path), None, CFG)
    plan = follower.plan
    samples, _, _ = drive(plan.frame, plan.xy, fillet_m=2.0)
    cmds = replay(follower, samples)
    stop = first_stop(cmds)
    assert stop is not None and cmds[stop].goal_reached, describe(cmds[-1])
    assert [c for c in codes(cmds[:stop]) if c != F] == expected_codes(plan)
