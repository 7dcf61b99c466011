"""Signing, garbage and truncated frames, the tlog, and the whole link over real UDP sockets."""
import hashlib
import threading
import time

import pytest
from fb_peer import FakeAutopilot, Rig
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as m
from waiting import wait_until

from firmware_bridge import mavlink_helpers as mh
from firmware_bridge.config import ChannelConfig, LinkConfig
from firmware_bridge.errors import UserError
from firmware_bridge.link import VehicleLink
from firmware_bridge.signing import load_key, passphrase_to_key
from firmware_bridge.transport import open_transport
from firmware_bridge.types import Controls

KEY = hashlib.sha256(b"branchpilot test").digest()


# ---------------------------------------------------------------- signing

def test_key_file_raw_or_passphrase(tmp_path):
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    assert load_key(raw) == KEY
    phrase = tmp_path / "phrase.key"
    phrase.write_text("correct horse battery staple\n")
    assert load_key(phrase) == hashlib.sha256(b"correct horse battery staple").digest()
    (tmp_path / "empty.key").write_text("\n")
    with pytest.raises(UserError, match="empty.key: empty"):
        load_key(tmp_path / "empty.key")
    with pytest.raises(UserError, match="missing.key: cannot read"):
        load_key(tmp_path / "missing.key")


def test_passphrase_hash_matches_mavproxy():
    signing = pytest.importorskip("MAVProxy.modules.mavproxy_signing")
    assert passphrase_to_key("s3cret") == signing.SigningModule.passphrase_to_key(None, "s3cret")


def signed_rig(tmp_path, peer_key=KEY):
    keyfile = tmp_path / "link.key"
    keyfile.write_bytes(KEY)
    r = Rig(link_kw=dict(signing_key_file=str(keyfile)), peer_kw=dict(key=peer_key))
    r.ap.armed = True
    return r


def test_signed_link_works_and_signs_everything(tmp_path):
    r = signed_rig(tmp_path).connect()  # the peer rejects unsigned frames, so connecting proves signing
    assert r.link.send_controls(Controls(steer=0.5, throttle=0.1, engaged=True)).engaged
    r.pump(0.05)
    assert r.ap.overrides == {1: 1700, 3: 1540}
    assert r.ap.received and all(msg.get_signed() for _, msg in r.ap.received)
    assert r.ap.mav.signing.reject_count == 0


def test_unsigned_autopilot_is_not_heard(tmp_path):
    r = signed_rig(tmp_path, peer_key=None)
    with pytest.raises(UserError, match="missing or wrong signature"):
        r.link.connect(timeout_s=0.5)
    assert r.link.stats().signature_rejects > 0
    assert r.link.engagement()[0] is False


def test_unsigned_sender_cannot_engage_or_steer(tmp_path):
    r = signed_rig(tmp_path).connect()
    r.ap.armed = False
    r.pump(1.1)
    assert r.link.engagement() == (False, "not armed")
    # an intruder speaks as the autopilot (system 1), unsigned: "armed, MANUAL, switch on"
    intruder = mh.new_codec(r.b, 1, 1)
    before = r.link.stats().signature_rejects
    for _ in range(5):
        intruder.send(m.MAVLink_heartbeat_message(m.MAV_TYPE_GROUND_ROVER, m.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                  m.MAV_MODE_FLAG_SAFETY_ARMED | 1, 0, m.MAV_STATE_ACTIVE, 3))
        intruder.send(m.MAVLink_rc_channels_message(0, 18, *([1900] * 18), 200))
    r.link.poll()
    assert r.link.stats().signature_rejects >= before + 10
    assert not r.link.telemetry().armed
    assert not r.link.send_controls(Controls(steer=1.0, throttle=0.5, engaged=True)).engaged
    # and an unsigned companion cannot steer a signing autopilot
    r.ap.armed = True
    rogue = mh.new_codec(r.a, 255, 191)
    rogue.send(m.MAVLink_rc_channels_override_message(1, 1, 2000, 65535, 2000, 65535, 65535, 65535, 65535, 65535))
    r.pump(0.05)
    assert r.ap.overrides == {}


def test_wrong_key_rejected_but_radio_status_allowed(tmp_path):
    r = signed_rig(tmp_path).connect()
    wrong = mh.new_codec(r.b, 1, 1)
    from firmware_bridge.signing import enable_signing

    enable_signing(wrong, hashlib.sha256(b"wrong").digest())
    wrong.send(m.MAVLink_statustext_message(2, b"forged"))
    unsigned_radio = mh.new_codec(r.b, 51, 68)
    unsigned_radio.send(m.MAVLink_radio_status_message(200, 190, 100, 80, 70, 0, 0))
    before = r.link.stats().signature_rejects
    r.link.poll()
    assert r.link.stats().signature_rejects == before + 1
    assert "forged" not in [t for _, t in r.link.statustexts()]
    assert r.link.stats().messages_received > 0


# ---------------------------------------------------------------- bad input

@settings(max_examples=40, deadline=None)
@given(junk=st.lists(st.binary(min_size=0, max_size=300), max_size=8))
def test_garbage_never_raises_and_link_recovers(junk):
    r = Rig().connect()
    for chunk in junk:
        r.b.write(chunk)
        r.b.write(b"\xfd\x09\x00")  # start of a v2 frame, cut short
    r.link.poll()
    hb0 = r.link.telemetry().heartbeat_t_ns
    # A cut-short frame swallows what follows up to its announced length, so allow for one lost
    # heartbeat: within 3 s (3 heartbeats) the parser must have resynchronised.
    r.pump(3.0)
    assert r.link.telemetry().heartbeat_t_ns > hb0
    assert r.link.stats().handler_errors == 0


def test_truncated_and_corrupted_stream_keeps_telemetry_flowing():
    r = Rig().connect()
    r.b.garbage_rate, r.b.truncate_rate = 0.2, 0.2
    r.ap.gps["sats"] = 7
    r.pump(3.0)
    st_ = r.link.stats()
    assert st_.bad_frames > 0 and st_.handler_errors == 0
    assert r.link.telemetry().satellites == 7 and r.link.telemetry().link_alive


def test_receive_thread_survives_garbage_in_real_time():
    r = Rig(realtime=True)  # real time: the thread runs on its own
    r.ap.start(max_s=10)
    try:
        r.link.start()
        r.link.connect(timeout_s=5)
        stop = threading.Event()

        def spray():
            end = time.monotonic() + 1.0
            while not stop.is_set() and time.monotonic() < end:
                r.b.write(bytes([0xFD, 0x20, 0x01]) + b"\x99" * 7)
                r.b.write(b"\xfe\xff" + bytes(range(60)))
                time.sleep(0.002)

        t = threading.Thread(target=spray)
        t.start()
        t.join(2.0)
        stop.set()
        # The thread still receives: nobody else reads, and new heartbeats keep arriving (1 Hz).
        hb0 = r.link.telemetry().heartbeat_t_ns
        deadline = time.monotonic() + 3.0
        while r.link.telemetry().heartbeat_t_ns == hb0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert r.link.telemetry().heartbeat_t_ns > hb0
        assert r.link.telemetry().link_alive
        assert r.link.stats().bad_frames > 0
    finally:
        r.link.close()
        r.ap.stop()


# ---------------------------------------------------------------- tlog

def test_tlog_is_readable_by_mavutil(tmp_path):
    path = tmp_path / "run.tlog"
    r = Rig(link_kw=dict(tlog=str(path)))
    r.ap.armed = True
    r.connect()
    for _ in range(5):
        r.link.send_controls(Controls(steer=0.1, throttle=0.1, engaged=True))
        r.pump(0.05)
    r.link.close()
    log = mavutil.mavlink_connection(str(path))
    seen = {}
    for _ in range(10000):
        msg = log.recv_match()
        if msg is None:
            break
        seen.setdefault((msg.get_type(), msg.get_srcSystem()), msg)
    assert ("HEARTBEAT", 1) in seen and ("HEARTBEAT", 255) in seen
    assert seen[("RC_CHANNELS_OVERRIDE", 255)].chan1_raw == 1540
    assert ("GLOBAL_POSITION_INT", 1) in seen
    assert abs(seen[("HEARTBEAT", 1)]._timestamp - time.time()) < 60


# ---------------------------------------------------------------- real UDP sockets

def _udp_pair_link(link_side_conn):
    if link_side_conn == "udp":  # the bridge listens (drive --mavlink udp:...), the autopilot sends to it
        link_t = open_transport("udp:127.0.0.1:0")
        ap_t = open_transport(f"udpout:127.0.0.1:{link_t.local_address[1]}")
        return link_t, ap_t, None
    ap_t = open_transport("udp:127.0.0.1:0")  # the autopilot listens; the bridge opens udpout itself
    return None, ap_t, f"udpout:127.0.0.1:{ap_t.local_address[1]}"


@pytest.mark.parametrize("side", ["udp", "udpout"])
def test_udp_end_to_end(side):
    link_t, ap_t, conn = _udp_pair_link(side)
    ap = FakeAutopilot(ap_t, telemetry_period_s=0.05)
    ap.armed = True
    if side == "udp":
        ap.start(max_s=10)
    cfg = LinkConfig(connection=conn or "unused")
    link = VehicleLink(cfg, ChannelConfig(), transport=link_t)
    try:
        link.start()
        if side == "udpout":
            ap.start(max_s=10)  # a listening autopilot answers once our heartbeat reached it
        link.connect(timeout_s=5)
        deadline = time.monotonic() + 2
        while not link.engagement()[0] and time.monotonic() < deadline:
            time.sleep(0.01)
        assert link.engagement() == (True, "engaged")
        n0 = len(ap.messages("RC_CHANNELS_OVERRIDE"))
        for _ in range(10):
            link.send_controls(Controls(steer=-0.5, throttle=0.25, engaged=True))
            time.sleep(0.02)  # the drive loop's pace
        wait_until(lambda: len(ap.messages("RC_CHANNELS_OVERRIDE")) >= n0 + 10, 2.0, "the 10 overrides at the peer")
        got = ap.messages("RC_CHANNELS_OVERRIDE")[n0:]
        assert len(got) == 10
        assert all((g.get_srcSystem(), g.chan1_raw, g.chan3_raw) == (255, 1300, 1600) for g in got)
    finally:
        link.close()

        def released():
            sent = ap.messages("RC_CHANNELS_OVERRIDE")
            return sent and sent[-1].chan1_raw == 0

        try:
            wait_until(released, 2.0, "close() to release the channels at the peer")
        finally:
            ap.stop()
            ap_t.close()


def test_poll_is_a_noop_while_the_thread_reads():
    r = Rig(realtime=True)
    r.ap.start(max_s=5)
    try:
        r.link.start()
        r.link.connect(timeout_s=3)
        assert r.link.poll() == 0
        n = r.link.stats().messages_received
        # the thread keeps receiving
        wait_until(lambda: r.link.stats().messages_received > n, 3.0, "a message received by the thread")
    finally:
        r.link.close()
        r.ap.stop()


# ---------------------------------------------------------------- issue 17 item 5: UDP senders

def test_udp_listen_locks_onto_the_autopilot_and_ignores_other_senders():
    import socket

    link_t = open_transport("udp:127.0.0.1:0")
    port = link_t.local_address[1]
    ap_t = open_transport(f"udpout:127.0.0.1:{port}")
    ap = FakeAutopilot(ap_t, telemetry_period_s=0.05)
    ap.armed = True
    ap.start(max_s=10)
    link = VehicleLink(LinkConfig(connection="unused"), ChannelConfig(), transport=link_t)
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    junk.bind(("127.0.0.1", 0))
    junk.setblocking(False)
    stolen = 0
    try:
        link.start()
        link.connect(timeout_s=5)
        n0 = len(ap.messages("RC_CHANNELS_OVERRIDE"))
        end = time.monotonic() + 2.0
        next_junk = 0.0
        while time.monotonic() < end:  # the drive loop at 20 Hz, a junk sender at 20 datagrams/s
            if time.monotonic() >= next_junk:
                junk.sendto(b"\x00junk" * 4, ("127.0.0.1", port))
                next_junk = time.monotonic() + 0.05
            link.send_controls(Controls(steer=0.1, throttle=0.1, engaged=True))
            try:
                while True:
                    junk.recvfrom(65535)
                    stolen += 1
            except BlockingIOError:
                pass
            time.sleep(0.05)
        wait_until(lambda: len(ap.messages("RC_CHANNELS_OVERRIDE")) - n0 >= 36, 2.0,
                   "36 of the ~40 overrides at the autopilot",
                   detail=lambda: len(ap.messages("RC_CHANNELS_OVERRIDE")) - n0)
        got = len(ap.messages("RC_CHANNELS_OVERRIDE")) - n0
    finally:
        link.close()
        ap.stop()
        ap_t.close()
        junk.close()
    assert stolen == 0
    assert got >= 36  # ~40 sent in 2 s; all of them reached the autopilot
    assert link_t.foreign_dropped >= 30


def test_udp_listen_relocks_after_the_autopilot_restarts_on_a_new_port():
    link_t = open_transport("udp:127.0.0.1:0")
    port = link_t.local_address[1]
    first = open_transport(f"udpout:127.0.0.1:{port}")
    ap = FakeAutopilot(first, telemetry_period_s=0.05)
    ap.armed = True
    ap.start(max_s=10)
    link = VehicleLink(LinkConfig(connection="unused", heartbeat_timeout_s=0.3), ChannelConfig(), transport=link_t)
    try:
        link.start()
        link.connect(timeout_s=5)
        assert link_t.relock_after_s == 0.3
        ap.stop()
        first.close()
        second = open_transport(f"udpout:127.0.0.1:{port}")  # a new ephemeral port
        ap2 = FakeAutopilot(second, telemetry_period_s=0.05)
        ap2.armed = True
        ap2.start(max_s=10)
        deadline = time.monotonic() + 4
        while link_t.peer[1] != second.local_address[1] and time.monotonic() < deadline:
            time.sleep(0.02)
        assert link_t.peer[1] == second.local_address[1]
        link.send_controls(Controls(steer=0.0, throttle=0.0, engaged=False))
        wait_until(lambda: ap2.messages("RC_CHANNELS_OVERRIDE"), 2.0, "the release at the restarted autopilot")
    finally:
        link.close()
        ap.stop()
        try:
            ap2.stop()
            second.close()
        except NameError:
            pass


def test_frames_swallowed_by_a_corrupt_header_are_recovered():
    r = Rig().connect()
    r.ap.telemetry_enabled = False
    r.pump(0.2)
    texts = [m.MAVLink_statustext_message(6, b"after junk %d" % i) for i in range(5)]
    r.b.write(b"\xfd\xff" + bytes(8))  # a v2 header announcing 255 bytes of payload
    for t in texts:
        r.ap.send(t)
    r.ap.send(m.MAVLink_statustext_message(6, b"x" * 50))
    r.ap.send(m.MAVLink_statustext_message(6, b"y" * 50))
    r.ap.send(m.MAVLink_statustext_message(6, b"z" * 50))
    r.link.poll()
    got = [t for _, t in r.link.statustexts()]
    assert [t for t in got if t.startswith("after junk")] == ["after junk %d" % i for i in range(5)]
    assert r.link.stats().bad_frames >= 1 and r.link.stats().handler_errors == 0
