"""Percentiles, the project's one helper for them: of a fixed-memory histogram or of samples.

:class:`Histogram`: bins are logarithmic, 100 per decade from 0.01 to 1e9 (so a percentile is
exact to ~2.3 %), plus one bin for zero; ``signed=True`` adds the mirror image for negative
values. Memory is fixed at construction (a soak of hours does not grow), ``add`` costs ~1 us.

:func:`percentiles`: the ``{p50, p99, p999, max}`` summary every report uses, from a histogram or
from a sequence of samples (nearest rank, exact).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

PER_DECADE = 100
LOW, HIGH = 1e-2, 1e9
DECADES = int(round(math.log10(HIGH / LOW)))
NBINS = DECADES * PER_DECADE
_LOG_LOW = math.log10(LOW)


class Histogram:
    """Counts of values (any unit; the project uses microseconds) in log-spaced bins.

    Attributes:
        count: values added. ``max``/``min``: exact extremes (None before any).
    """

    __slots__ = ("signed", "_pos", "_neg", "_zero", "count", "max", "min")

    def __init__(self, *, signed: bool = False) -> None:
        self.signed = signed
        self._pos = np.zeros(NBINS + 1, dtype=np.int64)
        self._neg = np.zeros(NBINS + 1, dtype=np.int64) if signed else None
        self._zero = 0
        self.count = 0
        self.max: float | None = None
        self.min: float | None = None

    def _index(self, magnitude: float) -> int:
        if magnitude < LOW:
            return 0
        i = int((math.log10(magnitude) - _LOG_LOW) * PER_DECADE) + 1
        return i if i <= NBINS else NBINS

    def add(self, value: float) -> None:
        """Count one value (non-finite values are ignored; negatives need ``signed``)."""
        if value != value or value in (math.inf, -math.inf):
            return
        self.count += 1
        if self.max is None or value > self.max:
            self.max = value
        if self.min is None or value < self.min:
            self.min = value
        if value > 0.0:
            self._pos[self._index(value)] += 1
        elif value < 0.0 and self._neg is not None:
            self._neg[self._index(-value)] += 1
        else:
            self._zero += 1

    def _value(self, index: int) -> float:
        """Geometric centre of a bin (bin 0 holds 0 < x < LOW: reported as LOW / 2)."""
        if index == 0:
            return LOW / 2
        lo = _LOG_LOW + (index - 1) / PER_DECADE
        return 10 ** (lo + 0.5 / PER_DECADE)

    def percentile(self, p: float) -> float | None:
        """The p-th percentile (0-100), clamped to the exact min/max; None when empty."""
        if self.count == 0:
            return None
        rank = p / 100.0 * (self.count - 1)
        seen = 0
        order: list[tuple[int, float]] = []
        if self._neg is not None:
            nz = np.nonzero(self._neg)[0][::-1]
            order += [(int(self._neg[i]), -self._value(int(i))) for i in nz]
        if self._zero:
            order.append((self._zero, 0.0))
        nz = np.nonzero(self._pos)[0]
        order += [(int(self._pos[i]), self._value(int(i))) for i in nz]
        for n, v in order:
            seen += n
            if seen > rank:
                assert self.min is not None and self.max is not None
                return min(max(v, self.min), self.max)
        return self.max

    def copy(self) -> Histogram:
        """An independent copy (the counts are copied): a snapshot another thread may read."""
        out = Histogram.__new__(Histogram)
        out.signed = self.signed
        out._pos = self._pos.copy()
        out._neg = None if self._neg is None else self._neg.copy()
        out._zero, out.count, out.max, out.min = self._zero, self.count, self.max, self.min
        return out

    def since(self, earlier: Histogram) -> Histogram:
        """The values added after ``earlier`` (a copy of this histogram taken before): a new
        histogram of the count differences. Its ``min`` / ``max`` are this one's (whole-run
        bounds, not the interval's), so percentiles are exact to the bin as ever."""
        out = self.copy()
        out._pos = self._pos - earlier._pos
        if out._neg is not None and earlier._neg is not None:
            out._neg = out._neg - earlier._neg
        out._zero = self._zero - earlier._zero
        out.count = self.count - earlier.count
        if out.count == 0:
            out.max = out.min = None
        return out


POINTS = {"p50": 50.0, "p99": 99.0, "p999": 99.9}
"""The percentiles reports name, by key."""


def percentile(values: Sequence[float] | np.ndarray, key: str = "p99") -> float:
    """One percentile (``"p50"``, ``"p99"``, ..., ``"max"``) of samples, which must not be empty."""
    value = percentiles(values, () if key == "max" else (key,))[key]
    if value is None:
        raise ValueError("no samples")
    return value


def percentiles(
    values: Histogram | Sequence[float] | np.ndarray, keys: Sequence[str] = ("p50", "p99", "p999")
) -> dict[str, float | None]:
    """``{key: percentile for key in keys} | {"max": ...}`` of a histogram or of samples (any order).

    Samples: the nearest-rank percentile (the sample at index ``round(p / 100 * (n - 1))`` of the
    sorted samples, exact). A histogram: :meth:`Histogram.percentile`. All None when empty.
    """
    if isinstance(values, Histogram):
        return {k: values.percentile(POINTS[k]) for k in keys} | {"max": values.max}
    a = np.asarray(values, dtype=np.float64)
    if a.size == 0:
        return dict.fromkeys((*keys, "max"))
    got = np.percentile(a, [POINTS[k] for k in keys], method="nearest")
    out: dict[str, float | None] = {k: float(v) for k, v in zip(keys, got, strict=True)}
    out["max"] = float(a.max())
    return out
