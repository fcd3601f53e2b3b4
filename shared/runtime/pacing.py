"""The fixed-rate ticker (absolute deadlines, sleep then spin) and its statistics.

* :class:`Ticker` paces a loop on the grid ``t_k = t_start + k * period_s``: each deadline is
  computed from ``k``, never by adding periods, so there is no drift. It sleeps until
  ``spin_s`` before the deadline (``time.sleep`` overshoots by ~0.1 ms) and busy-spins the
  rest (sub-microsecond p50 on an idle machine).
* :class:`TickStats` records per-tick lateness and step cost: percentiles over the whole run
  from fixed-memory histograms (:mod:`teleop.shared.histogram`, ~2 % bins), and the most recent
  ticks, exactly, in a preallocated ring (for CDF plots).
* :func:`run_ticker_thread` runs a ``step(k, t)`` callback on a dedicated thread.
* :func:`idle_probe` / :class:`ProbeThread` / ``python -m teleop.shared.runtime.pacing --probe SECONDS``:
  the same loop with nothing to do. This VM's vCPUs stall (p99 lateness from 0.2 ms to
  40 ms within an hour), so every timing measurement should be judged against a probe run
  at the same time.

Missed ticks: if a tick wakes a full period or more after its deadline (a stall, or a step
that took longer than a period), the deadlines that have passed in the meantime are skipped
and counted in ``missed_ticks``; the loop runs the latest passed deadline at once and goes
on along the same grid. So no burst of catch-up steps follows a stall, ``k`` and ``t``
always agree (``t = t_start + k * period_s``), a tick's lateness is always below one period,
and ``ticks + missed_ticks`` is the number of deadlines that have passed.

Thread note: the GIL is handed over every ``sys.getswitchinterval()`` (5 ms by default), so
a ticker thread waking while another thread runs Python code can wait that long; see the
``switch_interval_s`` argument of :func:`run_ticker_thread`.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from teleop.shared.histogram import Histogram, percentiles

DEFAULT_CAPACITY = 600_000
"""Ticks kept in the rings of :meth:`TickStats.recent` (for CDF plots): 10 minutes at 1 kHz (2 x 4.8 MB of
float64). Percentiles do not come from the rings: they cover the whole run, from histograms."""


class TickStats:
    """Per-tick lateness and step cost, and missed-tick counts.

    Samples go into two preallocated float64 rings of ``capacity`` entries (the most recent
    ``capacity`` ticks are kept for :meth:`recent`); percentiles come from whole-run
    histograms; counters cover every tick.

    Thread ownership: the thread that calls :meth:`record` (the tick thread) owns this object.
    Another thread never reads it while that thread runs: the owner hands out
    :meth:`snapshot` (an immutable copy) and anyone may summarise that. :meth:`summary` is for
    the owner, or for anyone after the owner has ended.
    """

    __slots__ = ("capacity", "_late", "_cost", "_n", "missed_ticks", "_t_first", "_t_last", "_late_h", "_cost_h")

    def __init__(self, capacity: int = DEFAULT_CAPACITY) -> None:
        """
        Args:
            capacity: ticks kept in the rings for :meth:`recent` (>= 1); percentiles cover every tick.
        """
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self.capacity = capacity
        self._late = np.zeros(capacity, dtype=np.float64)
        self._cost = np.zeros(capacity, dtype=np.float64)
        self._late_h = Histogram()  # whole run, microseconds
        self._cost_h = Histogram()
        self._n = 0
        self.missed_ticks = 0
        self._t_first = 0.0
        self._t_last = 0.0

    @property
    def ticks(self) -> int:
        """Ticks recorded (steps run)."""
        return self._n

    def reset(self) -> None:
        """Forget all samples and counters."""
        self._n = 0
        self.missed_ticks = 0
        self._late_h = Histogram()
        self._cost_h = Histogram()

    def record(self, lateness_s: float, step_cost_s: float, t_wake: float) -> None:
        """Record one tick.

        Args:
            lateness_s: wake time minus deadline [s] (>= 0 with a real clock).
            step_cost_s: time spent in the step [s].
            t_wake: wake time [s, ticker clock], for the rate.
        """
        n = self._n
        i = n % self.capacity
        self._late[i] = lateness_s
        self._cost[i] = step_cost_s
        self._late_h.add(lateness_s * 1e6)
        self._cost_h.add(step_cost_s * 1e6)
        if n == 0:
            self._t_first = t_wake
        self._t_last = t_wake
        self._n = n + 1

    def add_missed(self, n: int) -> None:
        """Count ``n`` skipped deadlines."""
        self.missed_ticks += n

    def snapshot(self) -> TickSnapshot:
        """An immutable copy of the counters and histograms (owner thread only; ~5 us)."""
        return TickSnapshot(
            self._n,
            self.missed_ticks,
            self._t_first,
            self._t_last,
            self.capacity,
            self._late_h.copy(),
            self._cost_h.copy(),
        )

    def summary(self) -> dict[str, Any]:
        """Statistics so far, JSON-serialisable (owner thread, or after it ended).

        Returns:
            ``ticks``, ``missed_ticks``, ``elapsed_s`` (first to last tick),
            ``rate_hz`` (``(ticks - 1) / elapsed_s``: ticks actually run per second),
            ``samples`` (ticks in the ring, see :meth:`recent`), ``lateness_us`` {p50, p99,
            p999, max}, ``step_cost_us`` {p50, p99, max}: percentiles over every tick of the
            run (histogram bins, ~2 %; the max is exact). Statistics are None before any tick.
        """
        return _summary(
            self._n, self.missed_ticks, self._t_first, self._t_last, self.capacity, self._late_h, self._cost_h
        )

    def recent(self) -> tuple[np.ndarray, np.ndarray]:
        """The last ``capacity`` ticks' lateness and step cost (s), oldest first (copies)."""
        n, cap = self._n, self.capacity
        if n <= cap:
            return self._late[:n].copy(), self._cost[:n].copy()
        i = n % cap
        return np.roll(self._late, -i).copy(), np.roll(self._cost, -i).copy()


def _summary(
    n: int, missed: int, t_first: float, t_last: float, capacity: int, late: Histogram, cost: Histogram
) -> dict[str, Any]:
    elapsed = t_last - t_first if n else 0.0
    return {
        "ticks": n,
        "missed_ticks": missed,
        "elapsed_s": elapsed,
        "rate_hz": (n - 1) / elapsed if n >= 2 and elapsed > 0.0 else None,
        "samples": min(n, capacity),
        "lateness_us": percentiles(late),
        "step_cost_us": percentiles(cost, ("p50", "p99")),
    }


@dataclass(frozen=True)
class TickSnapshot:
    """:class:`TickStats` at one instant, owned by nobody: safe to read from any thread.

    The histograms are private copies; nothing here changes after construction.
    """

    ticks: int
    missed_ticks: int
    t_first: float
    t_last: float
    capacity: int
    lateness_hist: Histogram
    step_cost_hist: Histogram

    def summary(self) -> dict[str, Any]:
        """The same figures as :meth:`TickStats.summary`, at the snapshot's instant."""
        return _summary(
            self.ticks,
            self.missed_ticks,
            self.t_first,
            self.t_last,
            self.capacity,
            self.lateness_hist,
            self.step_cost_hist,
        )


class Ticker:
    """Absolute-deadline pacing: tick ``k`` is due at ``t_start + k * period_s``.

    The clock and sleep function are injectable (a fake clock makes tests deterministic).
    Not thread-safe: one ticker per loop.
    """

    __slots__ = ("period_s", "spin_s", "clock", "sleep", "t_start", "k", "missed_ticks")

    def __init__(
        self,
        period_s: float = 0.001,
        *,
        spin_s: float = 0.0001,
        clock: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        """
        Args:
            period_s: tick period [s], > 0.
            spin_s: busy-wait this long before each deadline instead of sleeping [s], >= 0.
            clock: monotonic clock in seconds (``time.perf_counter``: CLOCK_MONOTONIC on
                Linux, ns resolution).
            sleep: relative sleep in seconds (``time.sleep``).
        """
        if not period_s > 0.0 or not spin_s >= 0.0:
            raise ValueError(f"need period_s > 0 and spin_s >= 0, got {period_s}, {spin_s}")
        self.period_s = float(period_s)
        self.spin_s = float(spin_s)
        self.clock = clock
        self.sleep = sleep
        self.t_start: float | None = None
        self.k = -1  # last tick returned
        self.missed_ticks = 0

    def start(self, t_start: float | None = None) -> None:
        """Anchor the grid: tick 0 is due at ``t_start`` [s] (default: now)."""
        self.t_start = self.clock() if t_start is None else float(t_start)
        self.k = -1
        self.missed_ticks = 0

    def deadline(self, k: int) -> float:
        """Deadline of tick ``k`` [s, ticker clock]."""
        if self.t_start is None:
            raise RuntimeError("ticker not started")
        return self.t_start + k * self.period_s

    def wait_next(self) -> tuple[int, float, float]:
        """Wait for the next deadline (starting the grid now if not started).

        Returns:
            ``(k, deadline, wake_time)``: the tick number, its deadline and the time the wait
            ended [s]; ``0 <= wake_time - deadline < period_s`` (missed deadlines skipped).
        """
        if self.t_start is None:
            self.start()
        t_start = self.t_start
        assert t_start is not None
        period = self.period_s
        clock = self.clock
        k = self.k + 1
        deadline = t_start + k * period
        now = clock()
        wake_at = deadline - self.spin_s
        if now < wake_at:
            self.sleep(wake_at - now)
            now = clock()
        while now < deadline:
            now = clock()
        if now - deadline >= period:
            skip = int((now - deadline) / period)
            while skip > 0 and t_start + (k + skip) * period > now:  # float rounding
                skip -= 1
            k += skip
            self.missed_ticks += skip
            deadline = t_start + k * period
        self.k = k
        return k, deadline, now


class TickerThread(threading.Thread):
    """The thread started by :func:`run_ticker_thread`.

    Attributes:
        ticker: its :class:`Ticker` (read ``t_start`` to map ``k`` to time).
        error: the exception that ended the loop (the step raised), or None; ``stop`` is
            then set. It is kept, not re-raised (no traceback on stderr): whoever joins the
            thread reports it (``traceback`` holds the formatted traceback).
        until: the loop ends before the first deadline at or after this time (ticker clock),
            or None; ``reached_until`` says whether it ended so.
    """

    def __init__(self, ticker: Ticker, step: Callable[[int, float], None],
                 stop: threading.Event, stats: TickStats, *, name: str, daemon: bool,
                 until: float | None = None) -> None:  # fmt: skip
        super().__init__(name=name, daemon=daemon)
        self.ticker = ticker
        self.until = until
        self.reached_until = False
        self.error: BaseException | None = None
        self.traceback = ""
        self._step = step
        self._stop_event = stop
        self._stats = stats

    def run(self) -> None:
        try:
            self.reached_until = _tick_loop(self.ticker, self._step, self._stop_event, self._stats, self.until)
        except BaseException as exc:
            import traceback

            self.error = exc
            self.traceback = traceback.format_exc()
            self._stop_event.set()


def _tick_loop(
    ticker: Ticker,
    step: Callable[[int, float], None],
    stop: threading.Event,
    stats: TickStats,
    until: float | None = None,
) -> bool:
    """Tick until ``stop`` is set (checked after each wait) or a deadline reaches ``until``.

    Returns True when it ended at ``until`` (that deadline is neither stepped nor recorded).
    """
    clock = ticker.clock
    record = stats.record
    is_set = stop.is_set
    while not is_set():
        missed = ticker.missed_ticks
        k, deadline, wake = ticker.wait_next()
        if is_set():
            break
        if until is not None and deadline >= until:
            return True
        step(k, deadline)
        record(wake - deadline, clock() - wake, wake)
        if ticker.missed_ticks != missed:
            stats.add_missed(ticker.missed_ticks - missed)
    return False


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
    daemon: bool = True,
    switch_interval_s: float | None = None,
) -> TickerThread:
    """Start a thread calling ``step(k, t)`` at every tick until ``stop`` is set.

    ``t`` is the tick's deadline on the grid (``t_start + k * period_s`` [s, ``clock``]), not
    the wake time, so a step sees evenly spaced times; lateness (wake - deadline) and step
    cost (wake to step end) go to ``stats``, skipped deadlines to ``stats.missed_ticks``.
    The grid starts when the thread starts (tick 0 at once).

    Args:
        period_s: tick period [s].
        step: the work of one tick; should take well under ``period_s``.
        stop: set it to end the loop (within about one period); set by the thread itself if
            ``step`` raises (see :class:`TickerThread`).
        stats: where lateness and step cost are recorded.
        spin_s: busy-wait before each deadline [s].
        clock, sleep: injectable time source [s] and relative sleep [s].
        name, daemon: thread name and daemon flag.
        switch_interval_s: if given, ``sys.setswitchinterval(switch_interval_s)`` (process
            wide!) so the tick thread gets the GIL sooner after waking (e.g. 0.0002).

    Returns:
        The started :class:`TickerThread`; ``join()`` it after setting ``stop``.
    """
    if switch_interval_s is not None:
        sys.setswitchinterval(switch_interval_s)
    ticker = Ticker(period_s, spin_s=spin_s, clock=clock, sleep=sleep)
    thread = TickerThread(ticker, step, stop, stats, name=name, daemon=daemon)
    thread.start()
    return thread


def _nothing(k: int, t: float) -> None:
    return None


def _probe_capacity(duration_s: float | None, period_s: float) -> int:
    if duration_s is None:
        return DEFAULT_CAPACITY
    return max(1, min(DEFAULT_CAPACITY, int(duration_s / period_s) + 16))


def idle_probe(duration_s: float, period_s: float = 0.001, *, spin_s: float = 0.0001) -> dict[str, Any]:
    """Run a bare sleep-spin tick loop (nothing to do) in this thread for ``duration_s``.

    Returns:
        :meth:`TickStats.summary` plus ``duration_s``, ``period_s``, ``spin_s``: the
        machine's own lateness and missed ticks, the baseline for any timing result.
    """
    if not duration_s >= 0.0:
        raise ValueError("duration_s must be >= 0")
    stats = TickStats(_probe_capacity(duration_s, period_s))
    ticker = Ticker(period_s, spin_s=spin_s)
    ticker.start()
    assert ticker.t_start is not None
    _tick_loop(ticker, _nothing, threading.Event(), stats, until=ticker.t_start + duration_s)
    out = stats.summary()
    out.update(duration_s=duration_s, period_s=period_s, spin_s=spin_s)
    return out


class ProbeThread:
    """An idle probe on its own thread, to run beside something else.

    In the same process it competes for the GIL and so measures what any thread of that
    process gets; to measure the machine alone run ``python -m teleop.shared.runtime.pacing --probe S`` in
    another process. Use as a context manager or ``start()`` / ``stop()``.
    """

    def __init__(
        self,
        period_s: float = 0.001,
        *,
        spin_s: float = 0.0001,
        capacity: int = DEFAULT_CAPACITY,
        name: str = "idle-probe",
    ) -> None:
        self.period_s = period_s
        self.spin_s = spin_s
        self.stats = TickStats(capacity)
        self._stop = threading.Event()
        self._name = name
        self._thread: TickerThread | None = None

    def start(self) -> ProbeThread:
        """Start probing (once)."""
        if self._thread is not None:
            raise RuntimeError("probe already started")
        self._thread = run_ticker_thread(
            self.period_s, _nothing, self._stop, self.stats, spin_s=self.spin_s, name=self._name
        )
        return self

    def stop(self) -> dict[str, Any]:
        """Stop, join and return the summary (with ``period_s`` and ``spin_s``)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        return self.summary()

    def summary(self) -> dict[str, Any]:
        """The summary, after :meth:`stop` (the probe thread owns its stats while it runs)."""
        if self._thread is not None and self._thread.is_alive():
            raise RuntimeError("the probe is running: call stop() first")
        out = self.stats.summary()
        out.update(period_s=self.period_s, spin_s=self.spin_s)
        return out

    def __enter__(self) -> ProbeThread:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m teleop.shared.runtime.pacing --probe SECONDS [--period S] [--spin S]``: print JSON."""
    parser = argparse.ArgumentParser(
        prog="python -m teleop.shared.runtime.pacing",
        description="Idle sleep-spin probe: the machine's own tick lateness and missed ticks.",
    )
    parser.add_argument("--probe", type=float, required=True, metavar="SECONDS", help="probe duration [s]")
    parser.add_argument("--period", type=float, default=0.001, help="tick period [s]")
    parser.add_argument("--spin", type=float, default=0.0001, help="spin before deadline [s]")
    args = parser.parse_args(argv)
    print(json.dumps(idle_probe(args.probe, args.period, spin_s=args.spin), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
