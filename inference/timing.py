"""Rolling per-stage timings of the drive loop: the last few hundred samples, percentiles on demand."""
import math
from collections import deque
from typing import Deque, List, Tuple

# Rolling window for the per-stage percentiles: 10 s at 30 Hz, long enough for a stable p99.
TIMING_WINDOW = 300


def _percentile(ordered: List[float], q: float) -> float:
    """``numpy.percentile``'s default (linear) method on an already sorted list: no array round trip."""
    pos = (len(ordered) - 1) * q / 100.0
    lo = int(pos)
    hi = min(lo + 1, len(ordered) - 1)
    return ordered[lo] + (ordered[hi] - ordered[lo]) * (pos - lo)


class Rolling:
    """The last ``n`` samples of one timing, in seconds; percentiles on demand (status period, not per step)."""

    def __init__(self, n: int = TIMING_WINDOW) -> None:
        self._d: Deque[float] = deque(maxlen=n)
        self.count = 0
        self.max = 0.0

    def add(self, x: float) -> None:
        if math.isfinite(x):
            self._d.append(x)
            self.count += 1
            self.max = max(self.max, x)

    def pct(self, q: float) -> float:
        return self.pcts(q)[0]

    def pcts(self, *qs: float) -> Tuple[float, ...]:
        """Several percentiles from one sort (a few microseconds for the 300-sample window)."""
        if not self._d:
            return tuple(float("nan") for _ in qs)
        ordered = sorted(self._d)
        return tuple(_percentile(ordered, q) for q in qs)
