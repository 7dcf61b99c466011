"""The fault matrix (issue 17, "Keep them closed"): the real drive loop against a fault-injecting autopilot
endpoint and camera server, in real time. Each row asserts the reaction and its time bound, measured at
the endpoint (when the autopilot received the release / the first engaged override): release within
REACT_S (0.5 s) of the fault, engaged again within RECOVER_S (1 s) of the fault clearing.

With BRANCHPILOT_FAULTS_REPORT=FILE each row appends its measured times as a JSON line (the README table
"Faults and how drive reacts" is made from that file).
"""
import random
import time

import pytest
from fault_endpoint import HOLD, MANUAL, FlakyMjpeg
from fault_rig import MODEL, REACT_S, RECOVER_S, DriveRig, record
from pymavlink.dialects.v20 import ardupilotmega as mav

from firmware_bridge.link import HEARTBEAT_STATE_MAX_AGE_S
from firmware_bridge.safety import NeutralReason

pytestmark = pytest.mark.skipif(not MODEL.exists(), reason="tests/data/probe_cil.onnx missing")


def released(o):
    return o.released


def engaged(o):
    return o.engaged


@pytest.fixture
def rig():
    r = DriveRig()
    try:
        r.wait_engaged()
        r.settle(0.3)
        yield r
    finally:
        r.close()


def fault_and_clear(rig, start, clear, hold_s, row):
    """Inject, check release within REACT_S and nothing engaged while the fault lasts, clear, check
    re-engagement within RECOVER_S. Returns (release_s, reengage_s)."""
    t_fault = time.monotonic()
    start()
    rig.settle(hold_s)
    rel = rig.ep.first(t_fault, released)
    assert rel is not None and rel <= REACT_S, (row, rel, rig.link.engagement())
    assert not [o for o in rig.ep.since(t_fault + rel) if o.engaged], row
    t_clear = time.monotonic()
    clear()
    rig.settle(RECOVER_S + 0.5)
    back = rig.ep.first(t_clear, engaged)
    assert back is not None and back <= RECOVER_S, (row, back, rig.link.engagement())
    record(row, release_s=rel, reengage_s=back)
    return rel, back


# ---------------------------------------------------------------- the link

def test_autopilot_silent(rig):
    def start():
        rig.ep.silent = True

    def clear():
        rig.ep.silent = False

    fault_and_clear(rig, start, clear, 2.5, "autopilot silent (heartbeat and telemetry lost)")


def test_heartbeats_alone_lost(rig):
    """Telemetry keeps flowing: the link is alive, but armed/mode are only as good as the last heartbeat."""
    t_fault = time.monotonic()
    rig.ep.hb_enabled = False
    rig.settle(HEARTBEAT_STATE_MAX_AGE_S + 1.2)
    rel = rig.ep.first(t_fault, released)
    assert rel is not None and HEARTBEAT_STATE_MAX_AGE_S - 1.0 <= rel <= HEARTBEAT_STATE_MAX_AGE_S + REACT_S
    t_clear = time.monotonic()
    rig.ep.hb_enabled = True
    rig.settle(RECOVER_S + 0.5)
    back = rig.ep.first(t_clear, engaged)
    assert back is not None and back <= RECOVER_S
    record("heartbeats alone lost, telemetry flowing", release_s=rel, reengage_s=back)


@pytest.mark.parametrize("armed", [True, False], ids=["armed", "disarmed"])
def test_autopilot_restart(rig, armed):
    t_fault = time.monotonic()
    t_back = rig.ep.restart(2.0, armed=armed)  # a new UDP port, as a restarted SITL
    rig.settle(2.0)
    rel = rig.ep.first(t_fault, released)
    assert rel is not None and rel <= REACT_S
    back = rig.ep.first(t_back, engaged)
    if armed:
        assert back is not None and back <= RECOVER_S, rig.link.engagement()
        assert not [o for o in rig.ep.since(t_fault + rel) if o.t < t_back and o.engaged]
    else:
        assert back is None, "engaged a disarmed autopilot"
    # The count is the link's, not a time bound: on a loaded CI machine the first datagram of the new
    # autopilot can be processed after the 2 s window, so wait for it (the bounds above are the timed part).
    deadline = time.monotonic() + 5.0
    while rig.link.stats().reconnects == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert rig.link.stats().reconnects == 1, (rig.link.stats(), rig.ep.frames_out, rig.ep.port,
                                              getattr(rig.transport, "foreign_dropped", None))
    record("autopilot restart, comes back %s (new UDP port)" % ("armed" if armed else "disarmed"),
           release_s=rel, reengage_s=back if armed else "never (disarmed)")


VELOCITY = ("GLOBAL_POSITION_INT", "VFR_HUD")  # the two streams the stale-telemetry rule judges


def test_thirty_percent_loss_each_way(rig):
    """30 % loss each way never releases needlessly. A release is needed when the telemetry really was too old
    where the rule judged it: the autopilot put no velocity on the wire for longer than the timeout (the loss
    itself), or it did but the companion's receive thread had not read it (a starved machine: the truck's
    computer would be just as blind), or the loop itself could not keep its pace (overrun, stale frame: a
    starved machine again, the camera here is synthetic). Any other release is the rule's mistake. On a quiet
    machine none of the three happens (tests/faults/loss_diagnosis.py: 30 % loss leaves velocity gaps <= 0.3 s)."""
    timeout = rig.cfg.limits.telemetry_timeout_s
    releases = []
    step = rig.loop.step

    def judged_step():
        r = step()
        if not r.sent.engaged:
            now = time.monotonic()
            tel = rig.link.telemetry()
            sent = max((rig.ep.delivered.get(t, 0.0) for t in VELOCITY), default=0.0)
            releases.append({"reason": r.reason or str(rig.link.engagement()), "cause": r.cause,
                             "sent_gap_s": round(now - sent, 3),
                             "received_gap_s": round((tel.t_mono_ns - tel.velocity_t_ns) / 1e9, 3)})
        return r

    rig.loop.step = judged_step
    rig.ep.rng.seed(17)
    rig.ep.drop_out = rig.ep.drop_in = 0.3
    t0 = time.monotonic()
    rig.settle(10.0)
    rig.loop.step = step
    got = rig.ep.since(t0)
    gaps = [b.t - a.t for a, b in zip(got, got[1:])]
    starved = (NeutralReason.OVERRUN, NeutralReason.STALE_FRAME, NeutralReason.STALE_AT_SEND)
    needless = [r for r in releases if r["received_gap_s"] <= timeout and r["sent_gap_s"] <= timeout
                and r["cause"] not in starved]
    assert needless == [], "needless releases under 30%% loss: %d, e.g. %s" % (len(needless), needless[:3])
    assert max(gaps) < 0.5  # under ArduPilot's RC_OVERRIDE_TIME: the autopilot never times the override out
    rate = len(got) / 10.0
    assert 11.0 <= rate <= 15.5  # 70 % of 20 Hz arrives
    record("30 % packet loss each way, 10 s", needless_releases=0,
           releases_for_old_telemetry_or_a_starved_loop=len(releases), override_rate_hz=rate,
           max_override_gap_s=max(gaps))


def test_random_bytes_and_truncated_frames(rig):
    rng = random.Random(5)
    frame = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GROUND_ROVER, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 129, 0, 4,
                                          3).pack(rig.ep.codec)
    t0 = time.monotonic()
    end = t0 + 4.0
    while time.monotonic() < end:  # 100 junk datagrams/s from the autopilot's own address
        kind = rng.random()
        if kind < 0.4:
            rig.ep.raw(bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))))
        elif kind < 0.8:
            rig.ep.raw(frame[: rng.randint(1, len(frame) - 1)])
        else:
            rig.ep.raw(b"\xfd" + bytes([rng.randint(0, 255)]) + bytes(rng.getrandbits(8) for _ in range(8)))
        time.sleep(0.01)
    got = rig.ep.since(t0)
    stats = rig.link.stats()
    assert got and all(o.engaged for o in got), "released under garbage: %s" % (rig.released_steps[-5:],)
    assert stats.bad_frames > 50 and stats.handler_errors == 0
    record("random bytes and truncated frames, 100/s for 4 s", releases=0, bad_frames=stats.bad_frames)


def test_forged_valid_frames_with_absurd_values():
    r = DriveRig()
    try:
        r.ep.rc[6] = 1000  # the human's switch is off
        r.settle(1.0)
        t0 = time.monotonic()
        end = t0 + 3.0
        chans = list(r.ep.rc) + [65535, 65535]
        while time.monotonic() < end:
            for ch7 in (60000, 1900, 2201, 65534):
                c = list(chans)
                c[6] = ch7
                r.ep.forge(mav.MAVLink_rc_channels_message(0, 16, *c, 200))
            r.ep.forge(mav.MAVLink_global_position_int_message(0, 2147000000, 80000000, 0, 0, 32767, 32767, 0, 0))
            r.ep.forge(mav.MAVLink_vfr_hud_message(463.0, 463.0, 0, 0, 0.0, 0.0))
            time.sleep(0.02)
        assert not [o for o in r.ep.since(t0) if o.engaged], "a forged RC frame engaged the truck"
        tel = r.link.telemetry()
        assert -90 <= tel.lat_deg <= 90 and tel.ground_speed_mps < 60
        assert r.link.stats().implausible_values > 100
        record("forged valid frames: ch7 60000/1900/2201, lat 214.7, 463 m/s; switch really off",
               engaged="never", implausible_dropped=r.link.stats().implausible_values)
    finally:
        r.close()


# ---------------------------------------------------------------- the human's controls

def _state_change(rig, row, set_bad, set_good, is_bad_hb):
    """Mode / arm changes reach the companion in the next heartbeat (1 Hz): the bound runs from that one."""
    t_change = time.monotonic()
    set_bad()
    rig.settle(1.6)
    t_hb = rig.ep.first_heartbeat(t_change, is_bad_hb)
    assert t_hb is not None
    rel = rig.ep.first(t_hb, released)
    assert rel is not None and rel <= REACT_S
    assert not [o for o in rig.ep.since(t_hb + rel) if o.engaged]
    t_clear = time.monotonic()
    set_good()
    rig.settle(1.6)
    t_hb2 = rig.ep.first_heartbeat(t_clear, lambda a, m: not is_bad_hb(a, m))
    back = rig.ep.first(t_hb2, engaged)
    assert back is not None and back <= RECOVER_S
    record(row, release_s=rel, release_from_change_s=(t_hb - t_change) + rel, reengage_s=back,
           reengage_from_change_s=(t_hb2 - t_clear) + back)


def test_mode_change_to_hold_and_back(rig):
    _state_change(rig, "mode MANUAL -> HOLD -> MANUAL",
                  lambda: setattr(rig.ep, "mode", HOLD), lambda: setattr(rig.ep, "mode", MANUAL),
                  lambda armed, mode: mode == HOLD)


def test_disarm_and_rearm(rig):
    _state_change(rig, "disarm -> arm", lambda: setattr(rig.ep, "armed", False),
                  lambda: setattr(rig.ep, "armed", True), lambda armed, mode: not armed)


def test_autonomy_switch_off_and_on(rig):
    fault_and_clear(rig, lambda: rig.ep.rc.__setitem__(6, 1000), lambda: rig.ep.rc.__setitem__(6, 1900), 1.0,
                    "autonomy switch off -> on (RC_CHANNELS at 10 Hz)")


# ---------------------------------------------------------------- the camera

@pytest.mark.parametrize("mode", ["stall", "close", "garbage"])
def test_camera_faults(mode):
    srv = FlakyMjpeg()
    r = DriveRig(camera_url=srv.url)
    try:
        r.wait_engaged()
        r.settle(0.3)

        def start():
            srv.mode = mode

        def clear():
            srv.mode = "ok"

        fault_and_clear(r, start, clear, 2.0, {"stall": "camera stalls (stream open, no frames)",
                                               "close": "camera stream closes and refuses connections",
                                               "garbage": "camera stream answers garbage (BadStatusLine)"}[mode])
        assert r.camera._thread.is_alive()
    finally:
        r.close()
        srv.close()


# ---------------------------------------------------------------- the mission

HOME = (47.3977, 8.5456)
OLD_MISSION = [HOME, (HOME[0] + 0.00036, HOME[1]), (HOME[0] + 0.00036, HOME[1] + 0.0005)]  # 40 m north, then east
NEW_MISSION = [HOME, (HOME[0], HOME[1] + 0.0066), (HOME[0] + 0.0005, HOME[1] + 0.0066)]  # 500 m east, then north


def test_autopilot_restart_with_another_mission():
    """Contract: within 0.5 s of the new mission being seen drive is released or follows a replanned route;
    it never drives the old route (routes' MissionFollower replans or stops, issue 17 item 3)."""
    from inference.route import load_route_source

    r = DriveRig(route=lambda link, cfg: load_route_source("autopilot", link, cfg.route),
                 endpoint_kw=dict(mission=OLD_MISSION))
    try:
        r.wait_engaged(10.0)
        r.settle(0.5)
        v0 = r.link.mission_version
        t_fault = time.monotonic()
        t_back = r.ep.restart(2.0, armed=True, mission=NEW_MISSION)
        t_seen = None
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and t_seen is None:
            if r.link.mission_version != v0:
                t_seen = time.monotonic()
            time.sleep(0.005)
        assert t_seen is not None, "the new mission was never seen"
        r.settle(2.0)
        rel = r.ep.first(t_fault, released)
        assert rel is not None and rel <= REACT_S
        # Nothing engaged from the release until the new mission was known (the old route is not driven) ...
        assert not [o for o in r.ep.since(t_fault + rel) if o.engaged and o.t < t_seen]
        # ... and anything engaged after it drives the replanned route.
        later = [o for o in r.ep.since(t_seen) if o.engaged]
        wps = [(round(w.lat_deg, 6), round(w.lon_deg, 6)) for w in r.route.route.waypoints]
        if later:
            assert wps[-2:] == [(round(a, 6), round(b, 6)) for a, b in NEW_MISSION[1:]], wps
        record("autopilot restart with another mission (500 m away)", release_s=rel,
               mission_seen_after_back_s=t_seen - t_back,
               reaction="replanned, drives the new route" if later else "stopped (route stop), released")
    finally:
        r.close()


# ---------------------------------------------------------------- second round (issue 27)

def test_slow_model(rig):
    """A model that takes 0.3 s a call at 20 Hz (the stale limit is 3 periods, 0.15 s): every command is
    judged at the send, so none leaves engaged; fast again, it drives again."""
    fast = rig.policy.predict

    def slow(*a, **kw):
        time.sleep(0.3)
        return fast(*a, **kw)

    def start():
        rig.policy.predict = slow

    def clear():
        rig.policy.predict = fast

    t_fault = time.monotonic()
    fault_and_clear(rig, start, clear, 2.5, "model takes 0.3 s a call at 20 Hz (stale limit 0.15 s)")
    reasons = {why.split(":")[0] for t, why in rig.released_steps if t > t_fault}
    assert "stale at send" in reasons, reasons


def test_truck_rolls_backwards_under_forward_throttle(rig):
    """What a mismatched channels.throttle.reversed does on a real truck: forward throttle, backwards motion
    (course south, heading north). Latched: it never engages again in this run."""
    t_fault = time.monotonic()
    rig.ep.vx = -150  # 1.5 m/s south, heading north: backwards
    rig.settle(1.5)
    rel = rig.ep.first(t_fault, released)
    # 0.5 m at 1.5 m/s is 0.33 s of telemetry at 10 Hz after the first backwards report
    assert rel is not None and rel <= REACT_S + 0.3, rel
    rig.ep.vx = 100
    rig.settle(1.5)
    assert not [o for o in rig.ep.since(t_fault + rel) if o.engaged]
    reason = rig.released_steps[-1][1]
    assert "backwards under forward throttle" in reason and "RC3_REVERSED" in reason
    record("truck moves backwards under forward throttle (a reversed flag that does not match the ESC)",
           release_s=rel, reengage_s="never (latched for the run)")


def test_telemetry_from_another_component_of_the_autopilots_system():
    """RC_CHANNELS with the switch on and a position at 10, 10 from component 2 of system 1, while the real
    switch (component 1) is off: nothing from component 2 reaches the vehicle state."""
    r = DriveRig()
    try:
        r.ep.rc[6] = 1000  # the human's switch is off
        r.settle(1.0)
        forger = mav.MAVLink(None, srcSystem=1, srcComponent=2)
        chans = list(r.ep.rc) + [65535, 65535]
        chans[6] = 1900
        t0 = time.monotonic()
        while time.monotonic() < t0 + 3.0:
            for msg in (mav.MAVLink_rc_channels_message(0, 16, *chans, 200),
                        mav.MAVLink_global_position_int_message(0, 100000000, 100000000, 0, 0, 100, 0, 0, 0)):
                r.ep.raw(msg.pack(forger))
                forger.seq = (forger.seq + 1) % 256
            time.sleep(0.02)
        assert not [o for o in r.ep.since(t0) if o.engaged], "component 2's RC frame engaged the truck"
        tel = r.link.telemetry()
        assert abs(tel.lat_deg - r.ep.lat) < 1e-4 and abs(tel.lon_deg - r.ep.lon) < 1e-4
        dropped = r.link.stats().foreign_component
        assert dropped > 200
        record("RC_CHANNELS (switch on) and a position at 10, 10 from component 2 of the autopilot's system",
               engaged="never", position="unchanged", dropped=dropped)
    finally:
        r.close()
