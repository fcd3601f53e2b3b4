"""Tests for teleop.shared.protocol.clock: NTP-style offset estimation on synthetic clocks."""

from __future__ import annotations

import math
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from teleop.shared.protocol.clock import ClockSample, OffsetEstimator


def exchange(t: float, theta: float, d_fwd: float, d_back: float, proc: float) -> ClockSample:
    """A ping at true time ``t``; client clock = true time, server clock = true + theta."""
    t0 = t
    t1 = t + d_fwd + theta
    t2 = t1 + proc
    t3 = t + d_fwd + proc + d_back
    return ClockSample(t0, t1, t2, t3)


def test_sample_formulas() -> None:
    s = exchange(100.0, theta=0.3, d_fwd=0.002, d_back=0.001, proc=0.0005)
    assert s.delay == pytest.approx(0.003)
    assert s.offset == pytest.approx(0.3 + 0.0005)
    assert abs(s.offset - 0.3) <= s.delay / 2


def test_empty_and_invalid() -> None:
    est = OffsetEstimator()
    assert est.estimate() is None
    assert not est.add(ClockSample(0.0, math.nan, 0.0, 1.0))
    assert not est.add(ClockSample(0.0, 0.0, 2.0, 1.0))  # negative delay
    assert len(est) == 0 and est.estimate() is None
    for w, k in ((0, 1), (8, 0), (8, 9)):
        with pytest.raises(ValueError):
            OffsetEstimator(window=w, keep=k)


@pytest.mark.parametrize("theta", [0.3, -12.345, 0.0])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_known_offset_with_random_asymmetric_delays(theta: float, seed: int) -> None:
    rng = random.Random(seed)
    est = OffsetEstimator(window=64, keep=8)
    t = 1000.0
    for i in range(200):
        # Forward path slower and heavier-tailed than the way back.
        d_fwd = 0.0002 + rng.expovariate(1 / 0.002)
        d_back = 0.0001 + rng.expovariate(1 / 0.0005)
        if rng.random() < 0.05:  # an occasional stall
            d_fwd += rng.uniform(0.01, 0.05)
        assert est.add(exchange(t, theta, d_fwd, d_back, proc=rng.uniform(0.0, 0.0003)))
        t += 0.1
        if i >= 8:
            result = est.estimate()
            assert result is not None
            offset, unc = result
            assert abs(offset - theta) <= 1e-3
            assert abs(offset - theta) <= unc + 1e-12
            assert 0.0 <= unc <= 2e-3
    assert len(est) == 64


def test_constant_asymmetry_is_covered_by_uncertainty() -> None:
    est = OffsetEstimator()
    for i in range(64):
        est.add(exchange(10.0 + i, theta=-12.345, d_fwd=0.002, d_back=0.0001, proc=0.0))
    result = est.estimate()
    assert result is not None
    offset, unc = result
    assert offset == pytest.approx(-12.345 + 0.00095)
    assert unc == pytest.approx(0.00105)
    assert abs(offset + 12.345) <= unc


def test_bound_holds_where_half_spread_heuristic_fails() -> None:
    # Kept delays 0, D, D with offsets theta, theta + D/2, theta + D/2 (max asymmetry).
    big_d = 0.004
    est = OffsetEstimator(window=3, keep=3)
    est.add(exchange(1.0, theta=0.0, d_fwd=0.0, d_back=0.0, proc=0.0))
    est.add(exchange(2.0, theta=0.0, d_fwd=big_d, d_back=0.0, proc=0.0))
    est.add(exchange(3.0, theta=0.0, d_fwd=big_d, d_back=0.0, proc=0.0))
    result = est.estimate()
    assert result is not None
    offset, unc = result
    assert offset == pytest.approx(big_d / 2)
    assert abs(offset) <= unc + 1e-15
    assert unc > 0.0 / 2 + (big_d / 2) / 2  # more than min_delay / 2 + spread / 2 gives


def test_window_forgets_old_samples() -> None:
    est = OffsetEstimator(window=4, keep=2)
    for i in range(4):
        est.add(exchange(float(i), theta=1.0, d_fwd=0.0001, d_back=0.0001, proc=0.0))
    for i in range(4):  # the peer's clock moved: only the new samples count
        est.add(exchange(10.0 + i, theta=2.0, d_fwd=0.001, d_back=0.001, proc=0.0))
    result = est.estimate()
    assert result is not None and result[0] == pytest.approx(2.0)
    est.reset()
    assert est.estimate() is None


delays = st.floats(min_value=0.0, max_value=0.1)


@settings(max_examples=200, deadline=None)
@given(
    theta=st.floats(min_value=-1e3, max_value=1e3),
    legs=st.lists(st.tuples(delays, delays, st.floats(0.0, 0.01)), min_size=1, max_size=80),
    keep=st.integers(1, 8),
)
def test_true_offset_always_within_uncertainty(theta: float, legs: list[tuple[float, float, float]], keep: int) -> None:
    est = OffsetEstimator(window=32, keep=keep)
    for i, (d_fwd, d_back, proc) in enumerate(legs):
        est.add(exchange(100.0 + i, theta, d_fwd, d_back, proc))
    result = est.estimate()
    assert result is not None
    offset, unc = result
    # Slack for float rounding of times around 1e3 s.
    assert abs(offset - theta) <= unc + 1e-9
