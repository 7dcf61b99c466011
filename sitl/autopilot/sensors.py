"""SimAutopilot, sensors: the GPS (SIM_GPS_HZ samples with SIM_GPS_LAG_MS lag and SIM_GPS_NOISE) and the
EKF's position estimate built on it. Updated once per autopilot step, after the vehicle moved.

Owns the truth history that spans the GPS lag, the latest sample, the next sample time and the noise
generator; reads the vehicle's state and the SIM_GPS_* parameters from the core.
"""
import random
from collections import deque
from typing import Deque, Optional, Tuple

from sitl.autopilot.base import Core, GpsSample

_Truth = Tuple[int, float, float, float, float]  # t_ns, east_m, north_m, vel_east_mps, vel_north_mps


class Sensors:
    """See the module docstring. ``gps`` is the newest sample (None before the first)."""

    def __init__(self, core: Core, seed: int) -> None:
        self._core = core
        self._rng = random.Random(seed)
        self._truth: Deque[_Truth] = deque()
        self.gps: Optional[GpsSample] = None
        self._next_gps_ns = core.boot_ns

    def has_3d_fix(self) -> bool:
        return self.gps is not None and self.gps.fix_type >= 3

    def truth_at(self, t_ns: int) -> Optional[_Truth]:
        """The recorded true state nearest before ``t_ns`` (the history spans the GPS lag)."""
        best = None
        for rec in self._truth:
            if rec[0] <= t_ns:
                best = rec
            else:
                break
        return best if best is not None else (self._truth[0] if self._truth else None)

    def update(self, now: int) -> bool:
        """Record the truth and take a GPS sample when one is due; True when this step sampled a 3D fix."""
        p = self._core.params
        s = self._core.vehicle.state
        ve, vn = s.velocity_enu_mps
        self._truth.append((now, s.x_m, s.y_m, ve, vn))
        lag_ns = int(max(0, p.get("SIM_GPS_LAG_MS", 100)) * 1e6)
        while len(self._truth) > 2 and self._truth[1][0] <= now - lag_ns - 100_000_000:
            self._truth.popleft()
        if now < self._next_gps_ns:
            return False
        hz = max(1.0, min(20.0, p.get("SIM_GPS_HZ", 5)))
        self._next_gps_ns = max(self._next_gps_ns + int(1e9 / hz), now)
        if p.int("SIM_GPS_DISABLE", 0) or now - self._core.boot_ns < p.get("SIM_GPS_LOCKTIME", 0) * 1e9:
            self.gps = GpsSample(now, now, 0.0, 0.0, 0.0, 0.0, 1, 0)
            return False
        past = self.truth_at(now - lag_ns)
        assert past is not None  # the history holds at least this step's record
        sigma = max(0.0, p.get("SIM_GPS_NOISE", 0.0))
        ne = self._rng.gauss(0.0, sigma) if sigma else 0.0
        nn = self._rng.gauss(0.0, sigma) if sigma else 0.0
        self.gps = GpsSample(now, past[0], past[1] + ne, past[2] + nn, past[3], past[4], 3,
                             p.int("SIM_GPS_NUMSATS", 10))
        return True

    def estimate_enu(self, now: int) -> Optional[Tuple[float, float]]:
        """The EKF's position: the newest GPS fix moved by the (IMU-sensed) true motion since it was
        measured, so GLOBAL_POSITION_INT has the GPS noise but neither its lag nor its 5 Hz steps."""
        g = self.gps
        if g is None or g.fix_type < 3:
            return None
        s = self._core.vehicle.state
        past = self.truth_at(g.measured_t_ns)
        dx, dy = (s.x_m - past[1], s.y_m - past[2]) if past else (0.0, 0.0)
        return g.east_m + dx, g.north_m + dy
