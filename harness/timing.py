"""Timing figures of a real-time run (latency, lateness, jitter) in constant memory.

A node serves for as long as it is left running: keeping every value (a plant step every 1 ms is
3.6 million values an hour) would grow without bound. `TimingFigures` counts the magnitudes into
log-spaced bins instead, RESOLUTION wide (relative) from 1 us up: p50 and p99 within that
resolution, max and count exact, in a fixed 15 KiB however long the run.
"""

import math

import numpy as np

FLOOR = 1e-6  # s: magnitudes below this share the first bin (reported as 0)
CEILING = 1e4  # s: magnitudes above this share the last bin
RESOLUTION = 0.005  # relative width of a bin
_RATIO = math.log1p(RESOLUTION)
BINS = 2 + math.ceil(math.log(CEILING / FLOOR) / _RATIO)


class TimingFigures:
    """Magnitudes of signed times in seconds; `figures()` reports them in ms."""

    def __init__(self):
        self.counts = np.zeros(BINS, dtype=np.int64)
        self.count = 0
        self.max = 0.0

    def add(self, seconds: float) -> None:
        """Count |seconds|; a non-finite value is not a time and is left out."""
        magnitude = abs(seconds)
        if not math.isfinite(magnitude):
            return
        self.counts[self._bin(magnitude)] += 1
        self.count += 1
        self.max = max(self.max, magnitude)

    @staticmethod
    def _bin(magnitude: float) -> int:
        if magnitude < FLOOR:
            return 0
        return min(1 + int(math.log(magnitude / FLOOR) / _RATIO), BINS - 1)

    def _quantile(self, q: float) -> float:
        """The q-quantile [s]: the geometric middle of the bin holding it, at most the max."""
        k = int(np.searchsorted(np.cumsum(self.counts), q * self.count))
        if k == 0:
            return 0.0
        return min(FLOOR * math.exp((k - 0.5) * _RATIO), self.max)

    def figures(self) -> dict | None:
        """p50, p99 and max in ms, and the count; None when nothing was counted."""
        if not self.count:
            return None
        return {"p50": self._quantile(0.5) * 1e3, "p99": self._quantile(0.99) * 1e3, "max": self.max * 1e3,
                "count": self.count}


class SuccessiveDifferences(TimingFigures):
    """The magnitudes of the differences between successive values (`follow`): a period's jitter."""

    def __init__(self):
        super().__init__()
        self._last = math.nan

    def follow(self, seconds: float) -> None:
        """Count this value's difference from the one before (the first has none)."""
        self.add(seconds - self._last)
        self._last = seconds
