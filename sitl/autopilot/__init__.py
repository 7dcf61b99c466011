"""The simulated Pixhawk (``SimAutopilot``), made of parts that each own their state:

* core.py: ``SimAutopilot``: construction, links, the message dispatch table, commands (arming, modes),
  HOME, ``step``; it builds the parts below and gives each the shared ``Core`` and the parts it reads;
* sensors.py: ``Sensors``: the GPS and the EKF's position estimate;
* rc_failsafe.py: ``RcFailsafe``: RC input, overrides, the mode switch, GCS and radio failsafes;
* missions.py: ``Missions``: the mission protocol (mission, fence, rally) and AUTO's progress;
* navigation.py: ``Navigator`` (AUTO / RTL / GUIDED targets) and ``Control`` (mode -> servo outputs -> vehicle);
* parameters.py: ``Parameters``: the parameter protocol;
* streams.py: ``Streams``: per-link message rates and the messages published;
* base.py: ``Core`` (clock, parameters, links, vehicle, frame, armed, mode, HOME, STATUSTEXT), the mode
  tables, protocol constants and small types the parts share.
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
