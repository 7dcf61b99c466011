"""The simulated Pixhawk (``SimAutopilot``), one module per concern:

* core.py: construction, links, receive, commands (arming, modes), sensors (GPS), home, ``step``;
* streams.py: per-link message rates and the messages published;
* parameters.py: the parameter protocol;
* missions.py: the mission protocol (mission, fence, rally);
* rc_failsafe.py: RC input, overrides, the mode switch, GCS and radio failsafes;
* navigation.py: control (mode -> servo outputs -> vehicle) and the AUTO / RTL / GUIDED navigator;
* base.py: the mode tables, protocol constants and small types they share.
"""
from sitl.autopilot.base import (
    DATA_STREAMS,
    DEFAULT_RATES_HZ,
    MODE_NUMBERS,
    MODES,
    Clock,
    GpsSample,
    RcTransmitter,
    SimClock,
    load_signing_key,
    parse_rc_assignments,
)
from sitl.autopilot.core import SimAutopilot

__all__ = [
    "DATA_STREAMS", "DEFAULT_RATES_HZ", "MODE_NUMBERS", "MODES", "Clock", "GpsSample", "RcTransmitter", "SimAutopilot",
    "SimClock", "load_signing_key", "parse_rc_assignments",
]
