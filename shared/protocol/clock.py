"""Clock-offset estimation from NTP-style ping-pong samples (pure math, no I/O).

The client sends a PING at ``t0`` (its clock); the server receives it at ``t1`` and answers
at ``t2`` (server clock); the client receives the PONG at ``t3`` (its clock). With a true
offset ``theta`` (``server = client + theta``) and one-way delays ``d_fwd``, ``d_back`` >= 0:

    offset = ((t1 - t0) + (t2 - t3)) / 2 = theta + (d_fwd - d_back) / 2
    delay  = (t3 - t0) - (t2 - t1)       = d_fwd + d_back

so every sample satisfies ``|offset - theta| <= delay / 2``: low-delay samples are the
trustworthy ones. Positive offset: the server's clock is ahead of the client's.

The clocks are the stations' monotonic clocks (seconds). The estimator assumes the offset is
constant over its window; two hosts' monotonic clocks drift by some ppm, which over a window
of 64 samples at a few Hz is tens of microseconds.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class ClockSample:
    """One ping-pong exchange: ``t0`` / ``t3`` client send / receive times on the client clock,
    ``t1`` / ``t2`` server receive / send times on the server clock [s]."""

    t0: float
    t1: float
    t2: float
    t3: float

    @property
    def offset(self) -> float:
        """Estimated ``server - client`` clock offset [s]: ``((t1 - t0) + (t2 - t3)) / 2``."""
        return ((self.t1 - self.t0) + (self.t2 - self.t3)) * 0.5

    @property
    def delay(self) -> float:
        """Round-trip network delay [s], server processing excluded: ``(t3-t0) - (t2-t1)``."""
        return (self.t3 - self.t0) - (self.t2 - self.t1)


DELAY_ROUNDING_S = 1e-9  # round-trip delays down to -1 ns are float rounding of a zero delay


class OffsetEstimator:
    """Clock offset: the median offset of the ``keep`` lowest-delay samples among the last
    ``window`` (the median resists a low delay hiding a strong asymmetry).

    Uncertainty: each sample bounds ``|offset_i - theta| <= delay_i / 2``, so the estimate ``m``
    is within ``min_i |m - offset_i| + delay_i / 2`` of the true offset: a guaranteed bound (for
    non-negative one-way delays and a constant offset), unlike ``min_delay / 2 + spread / 2``
    (delays 0, D, D with offsets theta, theta + D/2, theta + D/2 put the median D/2 off).
    """

    __slots__ = ("window", "keep", "_samples")

    def __init__(self, window: int = 64, keep: int = 8) -> None:
        """
        Args:
            window: number of most recent samples considered (>= 1).
            keep: number of lowest-delay samples whose offsets are averaged by median
                (1 <= keep <= window).
        """
        if window < 1 or not 1 <= keep <= window:
            raise ValueError(f"need window >= 1 and 1 <= keep <= window, got {window}, {keep}")
        self.window = window
        self.keep = keep
        self._samples: deque[tuple[float, float]] = deque(maxlen=window)  # (delay, offset)

    def __len__(self) -> int:
        return len(self._samples)

    def reset(self) -> None:
        """Forget all samples (e.g. when the peer restarted: new epoch, new clock)."""
        self._samples.clear()

    def add(self, sample: ClockSample) -> bool:
        """Add one exchange. Returns False (and ignores it) if its times are not finite or
        its delay is negative beyond float rounding (inconsistent times)."""
        delay = sample.delay
        offset = sample.offset
        if not (math.isfinite(delay) and math.isfinite(offset) and delay >= -DELAY_ROUNDING_S):
            return False
        delay = max(delay, 0.0)  # a zero-delay exchange can come out at -1e-17 s
        self._samples.append((delay, offset))
        return True

    def estimate(self) -> tuple[float, float] | None:
        """``(offset_s, uncertainty_s)``: ``server = client + offset_s``, with the true offset
        within ``offset_s +- uncertainty_s``; None before the first sample."""
        samples = self._samples
        if not samples:
            return None
        kept = sorted(samples)[: self.keep]
        offsets = sorted(o for _, o in kept)
        n = len(offsets)
        mid = n // 2
        m = offsets[mid] if n % 2 else 0.5 * (offsets[mid - 1] + offsets[mid])
        uncertainty = min(abs(m - o) + 0.5 * d for d, o in samples)
        return m, uncertainty


class AgeGuard:
    """Refuses peer states too old when they arrived (pure; the tick thread's).

    A state's transport age at arrival, on this station's clock, is ``t_arrival + offset -
    t_release`` (s; ``offset`` peer minus own, the :class:`OffsetEstimator`'s; ``t_release`` the
    sender's release time, which the MAC covers). ``t_release - t_sample`` is the delay the state
    went through before it left (the scenario's emulated delay and the sender's queueing): it is
    not counted against the state; on a real link with no emulation ``t_release`` is ``t_sample``
    and the whole age counts. A state whose transport age exceeds ``max_age`` (s) is refused
    (``too_old_at_arrival``); without an offset estimate every state is refused (``no_offset``):
    the station cannot tell a fresh sample from one a stalled receiver or a flood held back, so it
    does not couple. A state that arrived more than ``max_age`` *before* its release
    (``from_the_future``) says the offset is wrong by that much, so its age cannot be vouched for
    either: refused. ``max_admitted_s`` is the largest transport age let through (s),
    ``max_total_s`` the largest ``t_arrival + offset - t_sample`` let through (delay included).
    """

    __slots__ = ("max_age", "admitted", "too_old_at_arrival", "from_the_future", "no_offset", "max_admitted_s",
                 "max_total_s", "max_refused_s")  # fmt: skip

    def __init__(self, max_age: float) -> None:
        if not (math.isfinite(max_age) and max_age > 0.0):
            raise ValueError(f"max_age must be a positive number of seconds, got {max_age!r}")
        self.max_age = max_age
        self.admitted = 0
        self.too_old_at_arrival = 0
        self.from_the_future = 0
        self.no_offset = 0
        self.max_admitted_s = -math.inf
        self.max_total_s = -math.inf
        self.max_refused_s = -math.inf

    def admit(self, t_arrival: float, t_sample: float, t_release: float, offset: float | None) -> bool:
        """Whether a state (sender times ``t_sample`` <= ``t_release``, s) that arrived at
        ``t_arrival`` (own clock, s) is fresh enough to use; counted either way."""
        if offset is None:
            self.no_offset += 1
            return False
        age = t_arrival + offset - t_release
        if not age <= self.max_age:  # NaN refused too
            self.too_old_at_arrival += 1
            if age > self.max_refused_s:
                self.max_refused_s = age
            return False
        if age < -self.max_age:  # an offset this wrong vouches for nothing
            self.from_the_future += 1
            return False
        self.admitted += 1
        if age > self.max_admitted_s:
            self.max_admitted_s = age
        total = t_arrival + offset - t_sample
        if total > self.max_total_s:
            self.max_total_s = total
        return True

    def stats(self) -> dict[str, float | int | None]:
        """The counts and the largest ages (ms; None before any) for summaries and the live status."""

        def ms(v: float) -> float | None:
            return None if v == -math.inf else round(v * 1e3, 3)

        return {"max_sample_age_s": self.max_age, "admitted": self.admitted,
                "too_old_at_arrival": self.too_old_at_arrival, "from_the_future": self.from_the_future,
                "no_offset": self.no_offset,
                "max_admitted_age_ms": ms(self.max_admitted_s), "max_admitted_total_age_ms": ms(self.max_total_s),
                "max_refused_age_ms": ms(self.max_refused_s)}  # fmt: skip
