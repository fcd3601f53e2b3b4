"""What can hold a daemon's tick up, counted while it runs: garbage collections (their pauses, by the
thread that ran them) and the tick thread's own page faults, CPU time and context switches (the
kernel's figures for that thread: a *preemption* is an involuntary switch, the CPU taken from the tick
by another thread or process; a voluntary one is its own sleep).

Threads: :class:`GcPauses`' callback runs on whichever thread collects; its start time is that
thread's own (``threading.local``) and each pause goes to a bounded deque (appends are atomic), which
the supervisor reads once the tick thread has ended. :class:`ThreadCounters` is the supervisor's: it
reads ``/proc/self/task/<tid>`` of the tick thread while that thread lives and keeps the last reading.
"""

from __future__ import annotations

import collections
import gc
import threading
import time
from typing import Any

PAUSES_KEPT = 100_000


class GcPauses:
    """Every garbage collection's pause while installed (:meth:`install` ... :meth:`remove`)."""

    def __init__(self, tick_thread_name: str) -> None:
        self.tick_thread_name = tick_thread_name
        self._local = threading.local()
        self._pauses: collections.deque[tuple[str, int, float]] = collections.deque(maxlen=PAUSES_KEPT)

    def _callback(self, phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            self._local.t0 = time.perf_counter()
            return
        t0 = getattr(self._local, "t0", None)
        if t0 is not None:
            self._pauses.append((threading.current_thread().name, int(info.get("generation", -1)),
                                 time.perf_counter() - t0))  # fmt: skip

    def install(self) -> None:
        gc.callbacks.append(self._callback)

    def remove(self) -> None:
        if self._callback in gc.callbacks:
            gc.callbacks.remove(self._callback)

    def summary(self) -> dict[str, Any]:
        """Collections by thread, the pauses (ms: max, total), and those on the tick thread."""
        pauses = list(self._pauses)
        by_thread: dict[str, int] = {}
        for name, _, _ in pauses:
            by_thread[name] = by_thread.get(name, 0) + 1
        on_tick = [d for name, _, d in pauses if name == self.tick_thread_name]
        return {
            "collections": len(pauses),
            "by_thread": by_thread,
            "pause_ms_max": round(max((d for _, _, d in pauses), default=0.0) * 1e3, 3),
            "pause_ms_total": round(sum(d for _, _, d in pauses) * 1e3, 3),
            "on_tick_thread": len(on_tick),
            "on_tick_thread_ms_max": round(max(on_tick, default=0.0) * 1e3, 3),
            "full": sum(1 for _, g, _ in pauses if g == 2),
        }


class ThreadCounters:
    """The kernel's counters of one thread (Linux ``/proc``; empty elsewhere): :meth:`sample` while it
    lives, :meth:`delta` since the first sample."""

    def __init__(self, tid: int | None) -> None:
        self.tid = tid
        self._first: dict[str, int] | None = None
        self._last: dict[str, int] | None = None

    def _read(self) -> dict[str, int] | None:
        if self.tid is None:
            return None
        try:
            with open(f"/proc/self/task/{self.tid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            with open(f"/proc/self/task/{self.tid}/status") as f:
                status = dict(line.split(":", 1) for line in f if ":" in line)
        except (OSError, IndexError, ValueError):
            return None
        # after the ")" of comm: state is field 3, minflt 10, majflt 12, utime 14, stime 15 (1-based, man 5 proc)
        return {
            "minor_faults": int(fields[7]),
            "major_faults": int(fields[9]),
            "cpu_ticks": int(fields[11]) + int(fields[12]),
            "voluntary_switches": int(status.get("voluntary_ctxt_switches", "0").strip()),
            "preemptions": int(status.get("nonvoluntary_ctxt_switches", "0").strip()),
        }

    def sample(self) -> None:
        reading = self._read()
        if reading is not None:
            self._first = self._first or reading
            self._last = reading

    def delta(self) -> dict[str, Any]:
        if self._first is None or self._last is None:
            return {}
        import os

        hz = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
        out: dict[str, Any] = {k: self._last[k] - self._first[k] for k in self._last if k != "cpu_ticks"}
        out["cpu_s"] = (self._last["cpu_ticks"] - self._first["cpu_ticks"]) / hz
        return out
