"""Issue 17 item 6: liveness is any message from the autopilot; one or two lost heartbeats (30 % loss)
never release, silence still does within heartbeat_timeout_s, and lost heartbeats alone within
HEARTBEAT_STATE_MAX_AGE_S."""
from fb_peer import Rig

from firmware_bridge.link import HEARTBEAT_STATE_MAX_AGE_S
from firmware_bridge.types import Controls


def engaged_rig(**kw):
    r = Rig(**kw)
    r.ap.armed = True
    r.connect()
    assert r.link.engagement() == (True, "engaged")
    return r


def drive(r, seconds, dt_s=0.05):
    """send_controls every dt_s (the drive loop's rate); returns the number of released steps."""
    released = 0
    for _ in range(int(round(seconds / dt_s))):
        r.pump(dt_s, dt_s=0.01)
        released += not r.link.send_controls(Controls(steer=0.1, throttle=0.2, engaged=True)).engaged
    return released


def test_one_lost_heartbeat_does_not_release():
    r = engaged_rig()
    drop = {"on": True}
    r.b.drop_filter = lambda data: drop["on"] and data[:1] == b"\xfd" and data[7:10] == b"\x00\x00\x00"  # HEARTBEAT
    assert drive(r, 2.6) == 0  # two heartbeats lost in a row, telemetry flowing
    assert r.link.stats().reconnects == 0


def test_thirty_percent_loss_each_way_no_needless_release():
    r = engaged_rig(peer_kw=dict(seed=3))
    r.a.drop_rate = r.b.drop_rate = 0.3
    r.a._rng.seed(11)
    r.b._rng.seed(12)
    assert drive(r, 15.0) == 0
    assert r.link.stats().reconnects == 0


def test_silence_releases_within_the_timeout():
    r = engaged_rig()
    r.ap.heartbeat_enabled = r.ap.telemetry_enabled = False
    t = 0.0
    while r.link.engagement()[0]:
        r.pump(0.01)
        t += 0.01
    assert r.link.engagement() == (False, "link lost")
    assert r.link.cfg.heartbeat_timeout_s - 0.11 <= t <= r.link.cfg.heartbeat_timeout_s + 0.02


def test_heartbeats_alone_lost_release_after_the_state_age():
    r = engaged_rig()
    r.ap.heartbeat_enabled = False  # telemetry keeps coming, armed/mode goes stale
    t = 0.0
    while r.link.engagement()[0] and t < 10:
        r.pump(0.01)
        t += 0.01
    assert HEARTBEAT_STATE_MAX_AGE_S - 1.0 <= t <= HEARTBEAT_STATE_MAX_AGE_S + 0.02
    assert r.link.engagement() == (False, "link lost")
    r.ap.heartbeat_enabled = True
    r.pump(1.1)
    assert r.link.engagement()[0]


def test_reconnect_counted_once_after_real_silence():
    r = engaged_rig()
    r.ap.heartbeat_enabled = r.ap.telemetry_enabled = False
    r.pump(3.0)
    r.ap.heartbeat_enabled = r.ap.telemetry_enabled = True
    r.pump(1.5)
    assert r.link.stats().reconnects == 1
    assert r.link.engagement()[0]
