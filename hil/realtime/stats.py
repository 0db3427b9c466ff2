"""Fixed-size run statistics: the loop's figures for a run of any length in constant memory.

A run of hours cannot keep one array row per period (a day at T = 2 ms is 43 million
periods). Everything the end-of-run summary reports is accumulated per period into objects
whose size is fixed when the loop is built, before the drive is enabled:

- :class:`LogHistogram`: a latency sketch with log-spaced buckets, 1 % wide, from 0.1 µs to
  100 s (2084 ``int`` counters, about 17 kB as a numpy array at the end). Percentiles are
  read back to within half a bucket (±0.5 %) and clamped to the exact minimum and maximum,
  which are kept on the side.
- :class:`RunningStats`: count, mean and variance by Welford's update, sum of squares (RMS)
  and the extremes of a signal.

Why not the ``hdrhistogram`` package (the usual choice for latency): it is a pure-Python
implementation that records integers (the values would have to be scaled to ns first), and
every ``record_value`` runs several Python-level calls; the period budget of the loop is tens
of µs. One ``math.log`` and one list increment per sample here cost a fraction of a µs, need
no dependency, and the accuracy (2 significant digits, the same as an HDR histogram with
``significant_figures=2``) is what a latency p99 needs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from drivers.errors import ParameterError

__all__ = ["LogHistogram", "RunningStats"]


class LogHistogram:
    """Counts of non-negative durations in log-spaced buckets of relative width ``growth - 1``.

    Parameters
    ----------
    lo_s, hi_s : float
        Range of the buckets, s. Values below ``lo_s`` (including 0 and negative values)
        count in the first bucket, values above ``hi_s`` in the last; the exact extremes are
        kept separately, so ``max`` is never approximated.
    growth : float
        Ratio of consecutive bucket edges (1.01: 1 % buckets).
    """

    __slots__ = ("_counts", "_inv_log_growth", "_last", "_log_lo", "count", "growth", "hi_s",
                 "lo_s", "max_s", "min_s")

    def __init__(self, lo_s: float = 1e-7, hi_s: float = 100.0, growth: float = 1.01) -> None:
        if not (0.0 < lo_s < hi_s) or not growth > 1.0:
            raise ParameterError("LogHistogram: need 0 < lo_s < hi_s and growth > 1")
        self.lo_s = lo_s
        self.hi_s = hi_s
        self.growth = growth
        self._log_lo = math.log(lo_s)
        self._inv_log_growth = 1.0 / math.log(growth)
        nbuckets = math.ceil(math.log(hi_s / lo_s) * self._inv_log_growth) + 1
        self._last = nbuckets - 1
        self._counts: list[int] = [0] * nbuckets
        self.count = 0
        self.min_s = math.inf
        self.max_s = -math.inf

    @property
    def buckets(self) -> int:
        """Number of buckets (fixed at construction)."""
        return self._last + 1

    def record(self, value_s: float) -> None:
        """Count one sample (a NaN is ignored). O(1), allocates nothing that stays."""
        if not value_s == value_s:  # NaN
            return
        self.count += 1
        if value_s < self.min_s:
            self.min_s = value_s
        if value_s > self.max_s:
            self.max_s = value_s
        if value_s <= self.lo_s:
            k = 0
        else:
            k = int((math.log(value_s) - self._log_lo) * self._inv_log_growth) + 1
            if k > self._last:
                k = self._last
        self._counts[k] += 1

    def counts(self) -> NDArray[np.int64]:
        """The bucket counts (a new array)."""
        return np.array(self._counts, dtype=np.int64)

    def _bucket_value(self, k: int) -> float:
        """A representative value of bucket k: the geometric centre of its edges."""
        if k == 0:
            return self.lo_s
        return math.exp(self._log_lo + (k - 0.5) / self._inv_log_growth)

    def quantile(self, q: float) -> float:
        """The q-quantile (0 <= q <= 1) to within half a bucket; NaN without samples."""
        if self.count == 0:
            return math.nan
        if q <= 0.0:
            return self.min_s
        if q >= 1.0:
            return self.max_s
        rank = q * self.count
        seen = 0
        for k, c in enumerate(self._counts):
            seen += c
            if seen >= rank and c:
                return min(max(self._bucket_value(k), self.min_s), self.max_s)
        return self.max_s  # pragma: no cover - the counts add up to count

    def percentiles_us(self) -> dict[str, float]:
        """Median, p99, p99.9 and max in µs (the keys of
        :func:`hil.realtime.scheduling.percentiles_us`)."""
        return {
            "median_us": self.quantile(0.5) * 1e6,
            "p99_us": self.quantile(0.99) * 1e6,
            "p999_us": self.quantile(0.999) * 1e6,
            "max_us": self.max_s * 1e6 if self.count else math.nan,
        }


@dataclass(slots=True)
class RunningStats:
    """Count, Welford mean and variance, sum of squares and extremes of a stream of floats.

    Non-finite samples are counted in ``nonfinite`` and otherwise ignored.
    """

    count: int = 0
    mean: float = 0.0
    m2: float = 0.0
    sum_sq: float = 0.0
    min: float = math.inf
    max: float = -math.inf
    nonfinite: int = 0

    def add(self, x: float) -> None:
        """One sample (O(1))."""
        if not math.isfinite(x):
            self.nonfinite += 1
            return
        self.count += 1
        delta = x - self.mean
        self.mean += delta / self.count
        self.m2 += delta * (x - self.mean)
        self.sum_sq += x * x
        if x < self.min:
            self.min = x
        if x > self.max:
            self.max = x

    @property
    def rms(self) -> float:
        """Root mean square; NaN without samples."""
        return math.sqrt(self.sum_sq / self.count) if self.count else math.nan

    @property
    def std(self) -> float:
        """Population standard deviation; NaN without samples."""
        return math.sqrt(self.m2 / self.count) if self.count else math.nan

    @property
    def max_abs(self) -> float:
        """max |x|; NaN without samples."""
        return max(abs(self.min), abs(self.max)) if self.count else math.nan
