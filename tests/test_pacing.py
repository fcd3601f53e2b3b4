"""Tests for teleop.shared.runtime.pacing: deterministic fake-clock pacing, missed ticks, a short real run."""

from __future__ import annotations

import json
import random
import threading
import time
from collections.abc import Callable

import pytest
from teleop.shared.runtime import pacing
from teleop.shared.runtime.pacing import ProbeThread, Ticker, TickerThread, TickStats, idle_probe


def run_ticker_thread(
    period_s: float,
    step: Callable[[int, float], None],
    stop: threading.Event,
    stats: TickStats,
    *,
    spin_s: float = 0.0001,
    clock: Callable[[], float] = time.perf_counter,
    sleep: Callable[[float], None] = time.sleep,
    name: str = "ticker",
) -> TickerThread:
    """Start a daemon :class:`TickerThread` on a new grid (tick 0 at once); ``join()`` it after setting ``stop``."""
    ticker = Ticker(period_s, spin_s=spin_s, clock=clock, sleep=sleep)
    thread = TickerThread(ticker, step, stop, stats, name=name)
    thread.start()
    return thread


class FakeClock:
    """Virtual time: each read costs ``read_cost`` s, each sleep oversleeps by ``overshoot``."""

    def __init__(self, t: float = 5000.0, *, read_cost: float = 1e-6, overshoot: float = 5e-5) -> None:
        self.t = t
        self.read_cost = read_cost
        self.overshoot = overshoot
        self.extra_sleep = 0.0  # added to the next sleep only (a stall)
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        self.t += self.read_cost
        return self.t

    def sleep(self, dt: float) -> None:
        assert dt > 0.0
        self.sleeps.append(dt)
        self.t += dt + self.overshoot + self.extra_sleep
        self.extra_sleep = 0.0


def test_no_drift_over_10000_ticks() -> None:
    clock = FakeClock()
    rng = random.Random(1)
    period = 0.001
    ticker = Ticker(period, spin_s=1e-4, clock=clock, sleep=clock.sleep)
    ticker.start(t_start=clock.t)
    t_start = ticker.t_start
    assert t_start is not None
    for i in range(10_000):
        k, deadline, wake = ticker.wait_next()
        assert k == i
        assert deadline == t_start + i * period  # computed from k: no accumulated error
        assert 0.0 <= wake - deadline <= 2e-6  # spun to the deadline, one clock read late
        clock.t += rng.uniform(0.0, 0.0008)  # the step's cost
    assert ticker.missed_ticks == 0
    # It slept (almost) every tick, to spin_s before the deadline.
    assert len(clock.sleeps) > 9000


def test_lazy_start_and_first_tick_immediate() -> None:
    clock = FakeClock(t=1.0)
    ticker = Ticker(0.01, clock=clock, sleep=clock.sleep)
    assert ticker.t_start is None
    k, deadline, wake = ticker.wait_next()
    assert k == 0 and deadline == ticker.t_start and wake >= deadline
    assert clock.sleeps == []


def test_missed_ticks_are_skipped_and_counted() -> None:
    clock = FakeClock(overshoot=0.0)
    period = 0.001
    ticker = Ticker(period, spin_s=1e-4, clock=clock, sleep=clock.sleep)
    ticker.start(t_start=clock.t)
    t_start = ticker.t_start
    assert t_start is not None
    ks = []
    for i in range(200):
        if i == 100:
            clock.extra_sleep = 3.5 * period  # a stall while sleeping before tick 100
        if i == 150:
            clock.t += 10.25 * period  # tick 152's step took 10.25 periods
        k, deadline, wake = ticker.wait_next()
        ks.append(k)
        assert deadline == t_start + k * period
        assert 0.0 <= wake - deadline < period
    # Woke 3.4 periods after deadline 100: 100..102 skipped, 103 runs 0.4 period late.
    assert ks[99:102] == [99, 103, 104]
    # Deadline 153 passed 9.25 periods before the step ended: 153..161 skipped.
    assert ks[149:151] == [152, 162]
    assert ticker.missed_ticks == 3 + 9
    assert ks[-1] == 199 + 12


def test_spin_zero_sleeps_to_deadline() -> None:
    clock = FakeClock(overshoot=0.0, read_cost=0.0)
    ticker = Ticker(0.002, spin_s=0.0, clock=clock, sleep=clock.sleep)
    ticker.start(t_start=clock.t)
    ticker.wait_next()
    clock.t += 0.0005
    k, deadline, wake = ticker.wait_next()
    assert k == 1 and wake == deadline
    assert clock.sleeps == [pytest.approx(0.0015)]


def test_bad_ticker_arguments() -> None:
    for kw in ({"period_s": 0.0}, {"period_s": -1.0}, {"spin_s": -0.1}):
        with pytest.raises(ValueError):
            Ticker(**kw)  # type: ignore[arg-type]


def test_tick_stats_summary_and_ring() -> None:
    stats = TickStats(capacity=100)
    s = stats.summary()
    assert s["ticks"] == 0 and s["rate_hz"] is None and s["lateness_us"]["p50"] is None
    for i in range(250):  # wraps the ring twice and a half
        stats.record(lateness_s=i * 1e-6, step_cost_s=2e-6, t_wake=10.0 + i * 0.001)
    stats.missed_ticks += 4
    s = stats.summary()
    assert s["ticks"] == 250 and s["missed_ticks"] == 4 and s["samples"] == 100
    assert s["rate_hz"] == pytest.approx(1000.0)
    assert s["elapsed_s"] == pytest.approx(0.249)
    # Percentiles cover the whole run (histogram bins of ~2.3 %): lateness 0..249 us.
    assert s["lateness_us"]["max"] == pytest.approx(249.0)
    assert s["lateness_us"]["p50"] == pytest.approx(124.5, rel=0.03)
    assert 240.0 < s["lateness_us"]["p99"] <= s["lateness_us"]["p999"] <= 249.0
    assert s["step_cost_us"] == pytest.approx({"p50": 2.0, "p99": 2.0, "max": 2.0}, rel=0.03)
    # the ring keeps the last 100 ticks exactly, oldest first
    late, cost = stats.recent()
    assert late.tolist() == pytest.approx([i * 1e-6 for i in range(150, 250)])
    json.dumps(s)
    with pytest.raises(ValueError):
        TickStats(0)


def test_thread_with_fake_clock_is_deterministic() -> None:
    clock = FakeClock(overshoot=0.0)
    stop = threading.Event()
    stats = TickStats(capacity=1000)
    seen: list[tuple[int, float]] = []

    def step(k: int, t: float) -> None:
        seen.append((k, t))
        clock.t += 2.5e-3 if k == 20 else 1e-4  # tick 20 overruns by 1.5 periods
        if len(seen) == 500:
            stop.set()

    th = run_ticker_thread(0.001, step, stop, stats, clock=clock, sleep=clock.sleep)
    th.join(timeout=10.0)
    assert not th.is_alive() and th.error is None
    t_start = th.ticker.t_start
    assert t_start is not None
    assert len(seen) == 500 and stats.ticks == 500
    assert stats.missed_ticks == th.ticker.missed_ticks == 1
    assert [k for k, _ in seen[19:23]] == [19, 20, 22, 23]
    assert all(t == t_start + k * 0.001 for k, t in seen)
    s = stats.summary()
    assert s["step_cost_us"]["p50"] == pytest.approx(101.0, abs=1.0)  # 100 us + a clock read
    assert s["lateness_us"]["max"] < 1000.0


def test_thread_reports_step_error() -> None:
    stop = threading.Event()
    calls = [0]

    def step(k: int, t: float) -> None:
        calls[0] += 1  # not k == 3: on a real clock tick 3 may be skipped
        if calls[0] == 3:
            raise RuntimeError("boom")

    hooked: list[object] = []
    old_hook = threading.excepthook
    threading.excepthook = hooked.append  # the thread keeps its error: nothing reaches the hook
    try:
        th = run_ticker_thread(0.001, step, stop, TickStats(16), name="failing")
        th.join(timeout=5.0)
    finally:
        threading.excepthook = old_hook
    assert isinstance(th.error, RuntimeError) and stop.is_set()
    assert "boom" in th.traceback and not hooked


@pytest.mark.timing
def test_real_thread_short_run() -> None:
    stop = threading.Event()
    stats = TickStats(capacity=2000)
    count = [0]

    def step(k: int, t: float) -> None:
        count[0] += 1

    th = run_ticker_thread(0.001, step, stop, stats)
    threading.Event().wait(0.3)
    stop.set()
    th.join(timeout=5.0)
    assert not th.is_alive() and th.error is None
    s = stats.summary()
    assert s["ticks"] == count[0]
    # Sanity only: the VM stalls; timing goals live in the benchmarks.
    assert 150 <= s["ticks"] + s["missed_ticks"] <= 400
    assert s["ticks"] >= 50
    assert 0.0 <= s["lateness_us"]["p50"] < 1000.0


@pytest.mark.timing
def test_idle_probe_and_probe_thread() -> None:
    r = idle_probe(0.3, 0.001)
    assert 280 <= r["ticks"] + r["missed_ticks"] <= 301
    assert r["ticks"] >= 50 and r["period_s"] == 0.001
    assert r["lateness_us"]["max"] < 1000.0  # missed deadlines are skipped, never queued
    with ProbeThread(0.001) as probe:
        threading.Event().wait(0.1)
        with pytest.raises(RuntimeError):  # the probe thread owns its stats while it runs
            probe.summary()
    final = probe.summary()
    assert final["ticks"] >= 1
    assert 50 <= final["ticks"] + final["missed_ticks"] <= 200
    with pytest.raises(ValueError):
        idle_probe(-1.0)


def test_cli_prints_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert pacing.main(["--probe", "0.05", "--period", "0.002"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["period_s"] == 0.002 and out["duration_s"] == 0.05
    assert 15 <= out["ticks"] + out["missed_ticks"] <= 26
