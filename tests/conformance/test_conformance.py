"""The same scripted scenarios against both autopilots: our SimAutopilot (sitl/autopilot.py) and the real
ArduPilot Rover firmware (ardurover --model rover, rover-sitl-defaults.parm then rover-companion.parm).

Each scenario is driven through pymavlink like a ground station (sysid 254, SERIAL0) and the companion
(sysid 255, SERIAL1, 1 Hz heartbeat); the radio is the firmware's UDP RC input (SimAutopilot: set
directly). What each observed goes into ``RESULTS`` and, with ``CONFORMANCE_OUT=FILE``, into a JSON
file (docs/conformance.md is written from it). Where the two differ for a reason that stays, the
expectation says so per autopilot and docs/conformance.md explains it.

One firmware instance serves every scenario (the fixture is module-scoped and pytest groups the tests by
it); the whole module takes about a minute of real time per autopilot.
"""
import json
import os
import time

import pytest
from real_firmware import PARM, Firmware, SimEndpoint, find_ardurover, skip_reason
from waiting import wait_until

mavutil = pytest.importorskip("pymavlink.mavutil")
M = mavutil.mavlink
BIN = find_ardurover()
pytestmark = pytest.mark.e2e  # starts the firmware (and serves MAVLink over TCP): not in `make test-fast`
RESULTS = {}  # scenario -> autopilot name -> observed (text)
RADIO_STEER = 1500


@pytest.fixture(scope="module", params=["sim", "ardurover"])
def ap(request):
    if request.param == "ardurover":
        if BIN is None:
            pytest.skip(skip_reason())
        endpoint = Firmware(BIN)
    else:
        endpoint = SimEndpoint()
    try:
        endpoint.open_companion()
        assert endpoint.wait_gps(90.0), f"{endpoint.name}: no GPS fix"
        # RC_CHANNELS at 20 Hz on the ground station's link: the timing scenarios read it.
        assert endpoint.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_RC_CHANNELS, 5e4) == 0
        yield endpoint
    finally:
        endpoint.close()
        out = os.environ.get("CONFORMANCE_OUT")
        if out:
            with open(out, "w", encoding="utf-8") as f:
                json.dump(RESULTS, f, indent=1, sort_keys=True)


def record(scenario, ap, text):
    RESULTS.setdefault(scenario, {})[ap.name] = text


def rc_channels(ap, timeout_s=2.0):
    return ap.recv("RC_CHANNELS", timeout_s)


def wait_for(ap, msg_type, cond, timeout_s):
    """Seconds until a ``msg_type`` message with ``cond`` arrives, or None."""
    t0 = time.monotonic()
    msg = ap.recv(msg_type, timeout_s, cond=cond)
    return None if msg is None else time.monotonic() - t0


def heartbeat(ap, timeout_s=3.0):
    return ap.recv("HEARTBEAT", timeout_s, cond=lambda m: m.type == M.MAV_TYPE_GROUND_ROVER)


def set_mode(ap, number):
    return ap.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, number)


def manual_armed(ap):
    ap.set_rc(8, 1100)
    assert set_mode(ap, 0) == M.MAV_RESULT_ACCEPTED
    assert ap.arm(True), f"{ap.name} did not arm"


# --------------------------------------------------------------------------- scenarios

MODES = [("MANUAL", 0), ("ACRO", 1), ("STEERING", 3), ("HOLD", 4), ("LOITER", 5), ("GUIDED", 15)]


def test_mode_numbers_by_command(ap):
    seen = []
    for name, number in MODES:
        result = set_mode(ap, number)
        hb = ap.recv("HEARTBEAT", 3.0, cond=lambda m, n=number: m.type == M.MAV_TYPE_GROUND_ROVER and m.custom_mode == n)
        seen.append(f"{name}={number}:{'ok' if result == 0 and hb is not None else 'ack %s' % result}")
    record("mode numbers (DO_SET_MODE, heartbeat custom_mode)", ap, " ".join(seen))
    # Without GPS lock requirements both take every mode here (the firmware has its fix by now).
    assert all(s.endswith(":ok") for s in seen), seen
    set_mode(ap, 4)


def test_mode_switch_channel_8(ap):
    """ArduPilot acts on a change of switch position (debounced); a position held for a blink is no change."""
    out = []
    ap.set_rc(8, 1100)
    time.sleep(0.6)
    set_mode(ap, 15)  # GUIDED: each switch position below must really change the mode
    for pwm, want in ((1500, 4), (1100, 0), (1900, 4), (1100, 0)):
        ap.set_rc(8, pwm)
        dt = wait_for(ap, "HEARTBEAT", lambda m, w=want: m.type == M.MAV_TYPE_GROUND_ROVER and m.custom_mode == w, 4.0)
        out.append(f"{pwm}us->{want}:{'%.1fs' % dt if dt is not None else 'no'}")
        time.sleep(0.6)
    record("mode switch (MODE_CH=8: low MANUAL, middle/high HOLD)", ap, " ".join(out))
    assert all(not s.endswith(":no") for s in out), out


def test_arming_and_disarming(ap):
    ap.set_rc(8, 1100)
    set_mode(ap, 0)
    armed = ap.arm(True)
    disarmed = ap.arm(False)
    record("arm / disarm (MAV_CMD_COMPONENT_ARM_DISARM, param2 21196)", ap,
           f"arm {'ok' if armed else 'refused'}, disarm {'ok' if disarmed else 'refused'}")
    assert armed and disarmed


def test_rc_override_expires_after_rc_override_time(ap):
    manual_armed(ap)
    comp = ap.companion
    comp.override = (1800, 65535, 65535, 65535, 65535, 65535, 65535, 65535)
    took = wait_for(ap, "RC_CHANNELS", lambda m: m.chan1_raw == 1800, 3.0)
    comp.override = None
    t_stop = time.monotonic()
    back = ap.recv("RC_CHANNELS", 3.0, cond=lambda m: m.chan1_raw == RADIO_STEER)
    expired = time.monotonic() - t_stop if back is not None else None
    timeout = ap.param("RC_OVERRIDE_TIME")
    record("RC override from the companion (255), expiry after RC_OVERRIDE_TIME", ap,
           f"applied in {took:.2f} s; back to the radio {expired:.2f} s after the last override "
           f"(RC_OVERRIDE_TIME {timeout:g})" if took is not None and expired is not None else
           f"applied {took}, expired {expired}")
    assert took is not None and expired is not None
    assert timeout == pytest.approx(0.5)
    # Expiry measured from the last send (0-50 ms earlier) to an RC_CHANNELS at 4-10 Hz.
    assert 0.3 <= expired <= 0.5 + 0.45, expired


def test_override_from_another_system_is_ignored(ap):
    manual_armed(ap)
    ap.gcs.mav.rc_channels_override_send(ap.gcs.target_system, 1, 1800, 65535, 65535, 65535, 65535, 65535, 65535,
                                         65535)
    took = None
    t_end = time.monotonic() + 1.0
    while time.monotonic() < t_end and took is None:
        ap.gcs.mav.rc_channels_override_send(ap.gcs.target_system, 1, 1800, 65535, 65535, 65535, 65535, 65535,
                                             65535, 65535)
        msg = ap.recv("RC_CHANNELS", 0.1)
        if msg is not None and msg.chan1_raw == 1800:
            took = time.monotonic()
    record("RC override from a ground station that is not SYSID_MYGCS (254)", ap,
           "ignored" if took is None else "APPLIED")
    assert took is None


def test_override_release_zero_and_ignore_65535(ap):
    manual_armed(ap)
    comp = ap.companion
    comp.override = (1800, 65535, 1600, 65535, 65535, 65535, 65535, 65535)
    assert wait_for(ap, "RC_CHANNELS", lambda m: m.chan1_raw == 1800 and m.chan3_raw == 1600, 3.0) is not None
    comp.override = (0, 65535, 65535, 65535, 65535, 65535, 65535, 65535)
    time.sleep(0.25)  # still inside RC_OVERRIDE_TIME of the last ch3 value, if 65535 keeps it
    msgs = [rc_channels(ap, 1.0) for _ in range(2)]
    last = msgs[-1]
    comp.override = None
    ch1, ch3 = last.chan1_raw, last.chan3_raw
    record("override release (0) and ignore (65535) in RC_CHANNELS_OVERRIDE", ap,
           f"ch1 sent 0 -> {ch1} (radio {RADIO_STEER}); ch3 sent 65535 after 1600 -> {ch3}")
    assert ch1 == RADIO_STEER  # 0 releases the channel to the radio at once
    assert ch3 == 1600  # 65535 leaves the channel's override as it was (and refreshes its timeout)
    ap.recv("RC_CHANNELS", 2.0, cond=lambda m: m.chan3_raw == 1500)


def test_gcs_failsafe_holds_when_the_companion_heartbeat_stops(ap):
    manual_armed(ap)
    comp = ap.companion
    t_armed = time.monotonic()
    # at least one companion heartbeat seen since arming (TCP: what was written arrives, in order)
    wait_until(lambda: comp.heartbeat_sent_t > t_armed, 3.0, "a companion heartbeat after arming")
    comp.heartbeats = False
    dt = wait_for(ap, "HEARTBEAT", lambda m: m.type == M.MAV_TYPE_GROUND_ROVER and m.custom_mode == 4, 12.0)
    comp.heartbeats = True
    # The failsafe clears on the companion's next heartbeat (ArduPilot: "GCS Failsafe Cleared", ours: "Failsafe
    # cleared"); waited for now, as a later read of another message type would pass over the STATUSTEXT.
    cleared = ap.recv("STATUSTEXT", 5.0, cond=lambda m: "failsafe cleared" in m.text.lower())
    fs_timeout = ap.param("FS_TIMEOUT")
    fs_gcs_timeout = ap.param("FS_GCS_TIMEOUT")
    record("GCS failsafe (FS_GCS_ENABLE=1, FS_ACTION=2): companion heartbeats stop while armed in MANUAL", ap,
           (f"HOLD after {dt:.1f} s" if dt is not None else "no HOLD within 12 s")
           + f" of silence (FS_TIMEOUT {fs_timeout:g}, FS_GCS_TIMEOUT {fs_gcs_timeout:g})")
    assert dt is not None
    # FS_GCS_TIMEOUT (5 s by default) decides, not FS_TIMEOUT (1.5 s): both autopilots agree.
    assert fs_gcs_timeout - 0.5 <= dt <= fs_gcs_timeout + 2.0
    assert cleared is not None, "no 'failsafe cleared' within 5 s of the heartbeats' return"
    ap.set_rc(8, 1500)
    ap.set_rc(8, 1100)
    set_mode(ap, 0)


def test_mission_upload_and_download_with_home_as_item_0(ap):
    pos = ap.recv("GLOBAL_POSITION_INT", 3.0, cond=lambda m: m.lat != 0)
    lat, lon = pos.lat / 1e7, pos.lon / 1e7
    far_home = (lat + 0.01, lon + 0.01)  # what a planner put as item 0: the autopilot keeps its own home
    wps = [(lat + 0.0004, lon), (lat + 0.0004, lon + 0.0004)]
    result = ap.upload_mission([(M.MAV_CMD_NAV_WAYPOINT, *far_home)] + [(M.MAV_CMD_NAV_WAYPOINT, *w) for w in wps])
    items = ap.download_mission()
    total = ap.recv("MISSION_CURRENT", 3.0)
    item0 = items[0] if items else None
    # The vehicle's own home (set at arming, within metres of where it stands), not the uploaded one 1.4 km off.
    home_is_vehicle = (item0 is not None and item0[0] == 0 and abs(item0[2] - lat) < 5e-4 and abs(item0[3] - lon) < 5e-4)
    record("mission upload (item 0 = a planner's home) and download", ap,
           f"upload result {result}; {len(items)} items back; item 0 = "
           f"{'the vehicle home, not the uploaded one' if home_is_vehicle else item0}; "
           f"MISSION_CURRENT.total {total.total if total else None}")
    assert result == M.MAV_MISSION_ACCEPTED and len(items) == 3
    assert home_is_vehicle
    assert [(round(i[2], 7), round(i[3], 7)) for i in items[1:]] == [(round(a, 7), round(b, 7)) for a, b in wps]
    assert total is not None and total.total == 2


def test_set_message_interval(ap):
    res = ap.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 1e6 / 4.0)
    while ap.gcs.recv_match(blocking=False) is not None:
        pass
    time.sleep(0.5)  # let the new rate settle
    n, t0 = 0, time.monotonic()
    while time.monotonic() - t0 < 3.0:
        if ap.recv("GLOBAL_POSITION_INT", 0.5) is not None:
            n += 1
    rate = n / (time.monotonic() - t0)
    bad = ap.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 65000, 1e6)
    off = ap.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, -1)
    time.sleep(0.3)
    while ap.gcs.recv_match(blocking=False) is not None:
        pass
    silent = ap.recv("GLOBAL_POSITION_INT", 1.5) is None
    ap.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 1e6 / 4.0)
    record("SET_MESSAGE_INTERVAL (GLOBAL_POSITION_INT 4 Hz, unknown id 65000, -1 = off)", ap,
           f"ack {res}, measured {rate:.1f} Hz; unknown id ack {bad}; -1 ack {off}, "
           f"{'stopped' if silent else 'still sent'}")
    assert res == M.MAV_RESULT_ACCEPTED and 3.0 <= rate <= 5.0
    assert off == M.MAV_RESULT_ACCEPTED and silent


def _parm_lines():
    from firmware_bridge.parm import load_parm

    return load_parm(PARM)


def test_parameters_of_our_parm_file(ap):
    want = _parm_lines()
    got = {name: ap.param(name, 1.5) for name in want}
    unknown = sorted(n for n, v in got.items() if v is None)
    wrong = sorted(f"{n}={got[n]:g} (want {v:g})" for n, v in want.items()
                   if got[n] is not None and abs(got[n] - v) > 1e-3 * max(1.0, abs(v)))
    gcs_id = [n for n in ("SYSID_MYGCS", "MAV_GCS_SYSID") if got.get(n) == 255.0]
    record("parameters of rover-companion.parm read back", ap,
           f"{len(want) - len(unknown) - len(wrong)}/{len(want)} as set; unknown here: "
           f"{', '.join(unknown) or 'none'}; different: {', '.join(wrong) or 'none'}; GCS id 255 as {'/'.join(gcs_id)}")
    assert not wrong, wrong
    assert gcs_id, "neither SYSID_MYGCS nor MAV_GCS_SYSID is 255"
    # Only the two names of the GCS id may be unknown (each version knows one of them), and on the SITL
    # board the hardware-only BRD_SER2_RTSCTS (a Pixhawk has it; docs/conformance.md).
    allowed = {"SYSID_MYGCS", "MAV_GCS_SYSID"} | ({"BRD_SER2_RTSCTS"} if ap.name == "ardurover" else set())
    assert set(unknown) <= allowed, unknown


def test_preflight_reads_the_gcs_id_under_either_name(ap):
    """deploy/preflight.py's parameter rows against each autopilot: the GCS id row passes on both (4.7
    answers MAV_GCS_SYSID only, and the row says so)."""
    from firmware_bridge.param_rules import PASS, check_params, param_rules
    from inference.config import load_vehicle_config

    cfg = load_vehicle_config("sim")
    rows = check_params(lambda name: ap.param(name, 1.0), param_rules(cfg))
    by_name = {r.name: r for r in rows}
    gcs = by_name["param SYSID_MYGCS"]
    failed = sorted(r.name for r in rows if r.status != PASS)
    record("drive --check parameter rows (vehicle sim)", ap,
           f"GCS id row {gcs.status}: {gcs.detail}; not PASS: {', '.join(failed) or 'none'}")
    assert gcs.status == PASS
    assert ("as MAV_GCS_SYSID" in gcs.detail) == (ap.name == "ardurover")


def test_our_link_notices_a_mission_replaced_by_a_ground_station(ap):
    """firmware_bridge.link against each autopilot: a ground station replaces the mission while the link is
    up; MISSION_CURRENT's item count changes, the link re-reads it (mission_recheck_pending) and counts a new
    mission_version: the route is replanned or the truck stops (docs/routes.md)."""
    from firmware_bridge.config import ChannelConfig, LinkConfig
    from firmware_bridge.link import VehicleLink

    pos = ap.recv("GLOBAL_POSITION_INT", 3.0, cond=lambda m: m.lat != 0)
    lat, lon = pos.lat / 1e7, pos.lon / 1e7
    home = (M.MAV_CMD_NAV_WAYPOINT, lat, lon)
    assert ap.upload_mission([home, (16, lat + 0.0003, lon), (16, lat + 0.0003, lon + 0.0003)]) == 0
    link = VehicleLink(LinkConfig(connection=ap.link_url, source_system=255), ChannelConfig())
    try:
        link.connect(20.0)
        link.start()
        items = link.download_mission(timeout_s=10.0, navigation_only=False, include_home=True)
        # a MISSION_CURRENT with the current count (1 Hz; every one the link has is from after the upload)
        wait_until(lambda: link.latest("MISSION_CURRENT"), 3.0, "a MISSION_CURRENT at the link")
        v0 = link.mission_version
        t0 = time.monotonic()
        assert ap.upload_mission([home, (16, lat - 0.0005, lon)]) == 0
        seen_pending = False
        while time.monotonic() - t0 < 6.0 and link.mission_version == v0:
            seen_pending = seen_pending or link.mission_recheck_pending
            time.sleep(0.02)
        dt = time.monotonic() - t0
        new = link.mission_items()
    finally:
        link.close()
    record("our link: mission replaced by a ground station while connected (MISSION_CURRENT.total)", ap,
           f"{len(items)} items read; after the upload: re-check {'seen' if seen_pending else 'not seen'}, "
           f"mission_version {v0} -> {link.mission_version} in {dt:.1f} s, {len(new or [])} items")
    # The re-check flag is transient (set on the count change, cleared when the re-read lands): the 20 ms poll
    # may miss it on a loaded machine, so it is recorded, not asserted; the new version and items are the proof.
    assert link.mission_version == v0 + 1 and len(new) == 2
