"""Plausibility of decoded autopilot values (pure functions): a value no real sensor reports is dropped at
the bridge boundary, so it never reaches the route, the speed limit or a recording.

A forged or corrupted frame with a valid CRC (unsigned link) can carry anything; the bridge keeps the
last plausible value instead, and its age grows, so the stale-telemetry and stale-GPS rules take over.
"""
import math

# Far above any ground vehicle (a 1/5 truck tops out near 25 m/s; full-size rovers far below 60 m/s) and
# far below what a corrupted or forged frame can hold (hundreds of m/s: tests/faults sends such frames).
MAX_GROUND_SPEED_MPS = 60.0


def position_ok(lat_deg: float, lon_deg: float) -> bool:
    """A latitude/longitude on the earth."""
    if not (math.isfinite(lat_deg) and math.isfinite(lon_deg)):
        return False
    return -90.0 <= lat_deg <= 90.0 and -180.0 <= lon_deg <= 180.0


def speed_ok(speed_mps: float) -> bool:
    return math.isfinite(speed_mps) and 0.0 <= speed_mps <= MAX_GROUND_SPEED_MPS


def finite_or_nan(x: float) -> float:
    return float(x) if math.isfinite(x) else math.nan
