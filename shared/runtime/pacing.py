"""The fixed-rate ticker (absolute deadlines, sleep then spin) and its statistics.

:class:`Ticker` paces a loop on the grid ``t_k = t_start + k * period_s`` (computed from ``k``: no
drift); it sleeps until ``spin_s`` before each deadline and busy-spins the rest. A tick that wakes a
period or more late skips the deadlines passed meanwhile (counted in ``missed_ticks``) and runs the
latest at once: no catch-up burst, ``t = t_start + k * period_s`` always, lateness below one period.
:class:`TickStats` keeps whole-run lateness and step-cost histograms and the recent ticks in a ring.
:func:`idle_probe` / :class:`ProbeThread` / ``python -m teleop.shared.runtime.pacing --probe SECONDS``
run the same loop with nothing to do: this VM's vCPUs stall, so judge timings beside a probe.

Thread note: the GIL is handed over every ``sys.getswitchinterval()`` (5 ms by default), so a waking
ticker thread can wait that long (the daemon sets 200 us).
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from teleop.shared.histogram import Histogram, percentiles

DEFAULT_CAPACITY = 600_000
"""Ticks kept in the rings of :meth:`TickStats.recent`: 10 minutes at 1 kHz (2 x 4.8 MB of float64)."""


class TickStats:
    """Per-tick lateness and step cost: whole-run histograms (us, ~2 % bins), counters, and the
    last ``capacity`` ticks exactly in two preallocated float64 rings (:meth:`recent`).

    Thread ownership: the thread that calls :meth:`record` (the tick thread) owns this object; it
    hands out :meth:`snapshot` (an immutable copy) to others. :meth:`summary` is for the owner, or
    for anyone after the owner has ended.
    """

    __slots__ = ("capacity", "_late", "_cost", "_n", "missed_ticks", "_t_first", "_t_last", "_late_h", "_cost_h")

    def __init__(self, capacity: int = DEFAULT_CAPACITY) -> None:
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

    def record(self, lateness_s: float, step_cost_s: float, t_wake: float) -> None:
        """Record one tick: wake time minus deadline [s], time in the step [s], wake time [s]."""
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
        """Statistics so far, JSON-serialisable (owner thread, or after it ended): see
        :meth:`TickSnapshot.summary`."""
        return self.snapshot().summary()

    def recent(self) -> tuple[np.ndarray, np.ndarray]:
        """The last ``capacity`` ticks' lateness and step cost (s), oldest first (copies)."""
        n, cap = self._n, self.capacity
        if n <= cap:
            return self._late[:n].copy(), self._cost[:n].copy()
        i = n % cap
        return np.roll(self._late, -i).copy(), np.roll(self._cost, -i).copy()


@dataclass(frozen=True)
class TickSnapshot:
    """:class:`TickStats` at one instant (private histogram copies): safe to read from any thread."""

    ticks: int
    missed_ticks: int
    t_first: float
    t_last: float
    capacity: int
    lateness_hist: Histogram
    step_cost_hist: Histogram

    def summary(self) -> dict[str, Any]:
        """``ticks``, ``missed_ticks``, ``elapsed_s`` (first to last tick), ``rate_hz`` (``(ticks - 1)
        / elapsed_s``), ``samples`` (ticks in the ring), ``lateness_us`` {p50, p99, p999, max} and
        ``step_cost_us`` {p50, p99, max} over the whole run (~2 % bins, exact max); None before a tick."""
        n = self.ticks
        elapsed = self.t_last - self.t_first if n else 0.0
        return {
            "ticks": n,
            "missed_ticks": self.missed_ticks,
            "elapsed_s": elapsed,
            "rate_hz": (n - 1) / elapsed if n >= 2 and elapsed > 0.0 else None,
            "samples": min(n, self.capacity),
            "lateness_us": percentiles(self.lateness_hist),
            "step_cost_us": percentiles(self.step_cost_hist, ("p50", "p99")),
        }


class Ticker:
    """Absolute-deadline pacing: tick ``k`` is due at ``t_start + k * period_s`` [s, > 0], busy-waiting
    the last ``spin_s`` [s, >= 0] before each. ``clock`` (monotonic, s) and ``sleep`` are injectable
    (a fake clock makes tests deterministic). Not thread-safe: one per loop."""

    __slots__ = ("period_s", "spin_s", "clock", "sleep", "t_start", "k", "missed_ticks")

    def __init__(
        self,
        period_s: float = 0.001,
        *,
        spin_s: float = 0.0001,
        clock: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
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

    def wait_next(self) -> tuple[int, float, float]:
        """Wait for the next deadline (starting the grid now if not started): ``(k, deadline,
        wake_time)`` [s], ``0 <= wake_time - deadline < period_s``."""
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
    """A daemon thread calling ``step(k, t)`` at every tick of ``ticker`` until ``stop`` is set.

    ``t`` is the tick's deadline (evenly spaced), not the wake time; lateness and step cost go to
    ``stats``. ``until``: the loop ends before the first deadline at or after it (ticker clock),
    then ``reached_until`` is True. ``error``: the exception the step raised (``stop`` is then
    set), kept with its formatted ``traceback`` for whoever joins the thread, not re-raised.
    """

    def __init__(self, ticker: Ticker, step: Callable[[int, float], None],
                 stop: threading.Event, stats: TickStats, *, name: str, until: float | None = None) -> None:  # fmt: skip
        super().__init__(name=name, daemon=True)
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
    """Tick until ``stop`` is set (checked after each wait); True when a deadline reached ``until``
    (that deadline is neither stepped nor recorded)."""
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
        stats.missed_ticks += ticker.missed_ticks - missed
    return False


def _nothing(k: int, t: float) -> None:
    return None


def idle_probe(duration_s: float, period_s: float = 0.001, *, spin_s: float = 0.0001) -> dict[str, Any]:
    """A bare sleep-spin tick loop (nothing to do) in this thread for ``duration_s`` [s]: its
    :meth:`TickStats.summary` (the machine's own lateness) plus ``duration_s``, ``period_s``, ``spin_s``."""
    if not duration_s >= 0.0:
        raise ValueError("duration_s must be >= 0")
    stats = TickStats(max(1, min(DEFAULT_CAPACITY, int(duration_s / period_s) + 16)))
    ticker = Ticker(period_s, spin_s=spin_s)
    ticker.start()
    assert ticker.t_start is not None
    _tick_loop(ticker, _nothing, threading.Event(), stats, until=ticker.t_start + duration_s)
    return stats.summary() | {"duration_s": duration_s, "period_s": period_s, "spin_s": spin_s}


class ProbeThread:
    """An idle probe on its own thread, beside something else (a context manager, or ``start()`` /
    ``stop()``). In one process it competes for the GIL, so it measures what any thread of that
    process gets; for the machine alone run ``python -m teleop.shared.runtime.pacing --probe S``.
    """

    def __init__(self, period_s: float = 0.001, *, spin_s: float = 0.0001, capacity: int = DEFAULT_CAPACITY) -> None:
        self.period_s = period_s
        self.spin_s = spin_s
        self.stats = TickStats(capacity)
        self._stop = threading.Event()
        self._thread: TickerThread | None = None

    def start(self) -> ProbeThread:
        """Start probing (once)."""
        if self._thread is not None:
            raise RuntimeError("probe already started")
        ticker = Ticker(self.period_s, spin_s=self.spin_s)
        self._thread = TickerThread(ticker, _nothing, self._stop, self.stats, name="idle-probe")
        self._thread.start()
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
        return self.stats.summary() | {"period_s": self.period_s, "spin_s": self.spin_s}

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
