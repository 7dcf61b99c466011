"""Mode tables and unit conversions, checked against pymavlink's own (independently maintained) tables."""
import math
import random

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as m

from firmware_bridge import mavlink_helpers as mh


def test_rover_modes_match_pymavlink():
    assert mh.ROVER_MODES == mavutil.mode_mapping_rover
    for num, name in mh.ROVER_MODES.items():
        assert mh.mode_name(m.MAV_AUTOPILOT_ARDUPILOTMEGA, num) == name
        assert mh.mode_number(m.MAV_AUTOPILOT_ARDUPILOTMEGA, name.lower()) == (num, 0)
    assert mh.mode_name(m.MAV_AUTOPILOT_ARDUPILOTMEGA, 99) == "MODE(99)"


def test_px4_modes_match_pymavlink_decoder():
    for name, (main, sub) in mh.PX4_MODE_NUMBERS.items():
        custom = mh.px4_custom_mode(main, sub)
        assert mavutil.interpret_px4_mode(0, custom) == name
        assert mh.mode_name(m.MAV_AUTOPILOT_PX4, custom) == name
        assert mh.mode_number(m.MAV_AUTOPILOT_PX4, name) == (main, sub)
    assert mh.mode_number(m.MAV_AUTOPILOT_PX4, "HOLD") is None


def test_conversions():
    assert mh.deg_e7(-353632610) == -35.363261
    assert mh.to_deg_e7(149.16523) == 1491652300
    assert mh.cdeg_or_nan(35999) == 359.99 and math.isnan(mh.cdeg_or_nan(65535))
    assert mh.enum_name("MAV_TYPE", m.MAV_TYPE_GROUND_ROVER) == "GROUND_ROVER"
    assert mh.enum_name("MAV_TYPE", 250) == "250"


# ---- FramePacker: the same bytes as pymavlink's message objects

def _pymavlink_frame(cls, values, seq, sysid=255, compid=190):
    mav = mh.new_codec(None, sysid, compid)
    mav.seq = seq
    return cls(*values).pack(mav)


@pytest.mark.parametrize("seed", range(5))
def test_frame_packer_matches_pymavlink_rc_override(seed):
    rng = random.Random(seed)
    cls = m.MAVLink_rc_channels_override_message
    packer = mh.FramePacker(cls)
    for _ in range(200):
        # include the release/ignore values and all-zero channels, which exercise payload truncation
        chans = [rng.choice([0, mh.UINT16_MAX, mh.UINT16_MAX - 1, rng.randint(800, 2200)]) for _ in range(18)]
        values = [rng.randint(0, 255), rng.randint(0, 255)] + chans
        seq = rng.randint(0, 255)
        mav = mh.new_codec(None, 255, 190)
        mav.seq = seq
        assert packer.pack(mav, *values) == _pymavlink_frame(cls, values, seq)


def test_frame_packer_matches_pymavlink_manual_control_and_named_float():
    rng = random.Random(7)
    mc = mh.FramePacker(m.MAVLink_manual_control_message)
    nf = mh.FramePacker(m.MAVLink_named_value_float_message)
    mav = mh.new_codec(None, 1, 191)
    for seq in range(256):
        mav.seq = seq
        v = [rng.randint(0, 255), mh.INT16_MAX, rng.randint(-1000, 1000), rng.randint(-1000, 1000), mh.INT16_MAX, 0]
        # fewer values than fields: the extension fields are 0, as pymavlink's defaults
        assert mc.pack(mav, *v) == _pymavlink_frame(m.MAVLink_manual_control_message, v, seq, 1, 191)
        name = "".join(rng.choice("abcdefghij_") for _ in range(rng.randint(1, 10))).encode()
        w = [rng.randint(0, 2 ** 32 - 1), name, rng.choice([0.0, -1.5, rng.uniform(-1e6, 1e6)])]
        assert nf.pack(mav, *w) == _pymavlink_frame(m.MAVLink_named_value_float_message, w, seq, 1, 191)


def test_frame_packer_frames_parse_back():
    packer = mh.FramePacker(m.MAVLink_rc_channels_override_message)
    tx = mh.new_codec(None, 255, 190)
    rx = mh.new_codec(None, 1, 1)
    chans = [1500, 1600] + [mh.UINT16_MAX] * 6 + [0] * 10
    msgs = []
    for seq in (0, 1, 255):
        tx.seq = seq
        msgs.extend(rx.parse_buffer(packer.pack(tx, 1, 1, *chans)) or [])
    assert [m.get_seq() for m in msgs] == [0, 1, 255]
    assert all(m.get_type() == "RC_CHANNELS_OVERRIDE" and m.chan1_raw == 1500 and m.chan2_raw == 1600
               and m.chan3_raw == mh.UINT16_MAX and m.chan9_raw == 0 for m in msgs)


def test_frame_packer_refuses_array_messages():
    with pytest.raises(ValueError, match="array fields"):
        mh.FramePacker(m.MAVLink_gps_rtcm_data_message)  # uint8_t data[180]


def test_parse_resync_recovers_frames_behind_corrupt_headers():
    import random

    from pymavlink.dialects.v20 import ardupilotmega as m

    from firmware_bridge.mavlink_helpers import new_codec, parse_resync

    class Sink:
        def write(self, b):
            pass

    tx = m.MAVLink(Sink(), 1, 1)
    rng = random.Random(5)
    hb = m.MAVLink_heartbeat_message(10, 3, 129, 0, 4, 3).pack(tx)
    counts = {}
    for resync in (False, True):
        rx = new_codec(None, 255, 191)
        parse = (lambda d, rx=rx: parse_resync(rx, d)) if resync else (lambda d, rx=rx: rx.parse_buffer(d) or [])
        got = sent = 0
        for i in range(600):
            k = rng.random()
            if k < 0.4:
                junk = bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300)))
            elif k < 0.8:
                junk = hb[:rng.randint(1, len(hb) - 1)]  # truncated frame
            else:
                junk = b"\xfd" + bytes(rng.getrandbits(8) for _ in range(9))  # a random v2 header
            got += sum(x.get_type() == "STATUSTEXT" for x in parse(junk))
            if i % 3 == 0:
                sent += 1
                got += sum(x.get_type() == "STATUSTEXT"
                           for x in parse(m.MAVLink_statustext_message(6, b"real %d" % i).pack(tx)))
        got += sum(x.get_type() == "STATUSTEXT" for x in parse(bytes(600)))  # completes a header still waiting
        counts[resync] = (sent, got)
    assert counts[True][1] == counts[True][0]  # every real frame, whatever junk came before it
    assert counts[False][1] < 0.6 * counts[False][0]  # pymavlink alone loses those swallowed by a bad header
