"""firmware_bridge costs on the drive loop's path (ARCHITECTURE "Timing budget": post-process + safety
< 0.1 ms, MAVLink send < 0.1 ms) and the receive side's cost per telemetry message.

  .venv/bin/python -m bench.run --only firmware_bridge

Everything runs in-process over ``memory_pair`` (no sockets), so the figures are the bridge's own CPU
time: safety layer, engagement check + RC_CHANNELS_OVERRIDE pack + write, and parse + decode per message.
"""
import time
from typing import Callable, Dict, List


def _percentiles_us(fn: Callable[[], object], n: int) -> Dict[str, float]:
    for _ in range(min(200, n)):  # warm-up
        fn()
    samples = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - t0) * 1e6)
    samples.sort()
    return {"n": n, "p50_us": samples[n // 2], "p99_us": samples[int(n * 0.99)], "max_us": samples[-1]}


def _engaged_link():
    from pymavlink.dialects.v20 import ardupilotmega as m

    from firmware_bridge.config import ChannelConfig, LinkConfig
    from firmware_bridge.link import VehicleLink
    from firmware_bridge.mavlink_helpers import new_codec
    from firmware_bridge.rc import SWITCH_CONFIRM_FRAMES, SWITCH_CONFIRM_S
    from firmware_bridge.transport import memory_pair

    a, b = memory_pair()
    link = VehicleLink(LinkConfig(connection="memory"), ChannelConfig(), transport=a)
    peer = new_codec(b, 1, 1)
    peer.send(m.MAVLink_heartbeat_message(m.MAV_TYPE_GROUND_ROVER, m.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                          m.MAV_MODE_FLAG_SAFETY_ARMED | 1, 0, m.MAV_STATE_ACTIVE, 3))
    # The autonomy switch counts as on only once held (firmware_bridge/rc.py): frames over its confirm time.
    frames = SWITCH_CONFIRM_FRAMES + 1
    for i in range(frames):
        peer.send(m.MAVLink_rc_channels_message(0, 18, *([1900] * 18), 200))
        link.poll()
        if i + 1 < frames:
            time.sleep(SWITCH_CONFIRM_S / SWITCH_CONFIRM_FRAMES + 0.01)
    return link, peer, b


def run() -> List[dict]:
    from pymavlink.dialects.v20 import ardupilotmega as m

    from firmware_bridge.config import LimitsConfig
    from firmware_bridge.safety import apply_safety
    from firmware_bridge.types import Controls

    rows = []
    lim = LimitsConfig()
    req, prev = Controls(steer=0.7, throttle=0.9, engaged=True), Controls(steer=0.1, engaged=True)
    p = _percentiles_us(lambda: apply_safety(req, prev, frame_age_s=0.02, telemetry_age_s=0.05, link_alive=True,
                                             limits=lim, dt_s=1 / 30, loop_period_s=1 / 30), 20000)
    rows.append(dict(name="apply_safety", **p, target="p99 < 100 us", met=p["p99_us"] < 100))

    link, peer, b = _engaged_link()
    assert link.engagement()[0], link.engagement()
    ctl = Controls(steer=0.3, throttle=0.2, engaged=True)

    def send():
        link.send_controls(ctl)
        b.read(0.0)  # drain so the pipe does not grow

    p = _percentiles_us(send, 20000)
    rows.append(dict(name="send_controls_rc_override", **p, target="p99 < 100 us", met=p["p99_us"] < 100))

    # receive: one second of telemetry at 10 Hz (5 message types) plus a heartbeat, parsed and decoded
    batch = bytearray()
    for _ in range(10):
        for msg in (
            m.MAVLink_gps_raw_int_message(0, 3, -353632610, 1491652300, 584000, 100, 100, 150, 9000, 12),
            m.MAVLink_global_position_int_message(0, -353632610, 1491652300, 584070, 1000, 0, 150, 0, 9000),
            m.MAVLink_vfr_hud_message(0, 1.5, 90, 20, 584.0, 0.0),
            m.MAVLink_rc_channels_message(0, 18, *([1900] * 18), 200),
            m.MAVLink_sys_status_message(0, 0, 0, 0, 16200, 0, 87, 0, 0, 0, 0, 0, 0),
        ):
            batch += msg.pack(peer)
    n_msgs = 50
    data = bytes(batch)

    def receive():
        b.write(data)
        got = link.poll()
        assert got == n_msgs, got

    p = _percentiles_us(receive, 500)
    rows.append(dict(name="poll_per_message", n=p["n"] * n_msgs, p50_us=p["p50_us"] / n_msgs,
                     p99_us=p["p99_us"] / n_msgs, max_us=p["max_us"] / n_msgs,
                     cpu_pct_at_10hz=p["p50_us"] / 1e6 * 100))
    link.close()
    return rows
