"""SIGTERM while a station daemon is still starting: a clean stop, never death by the signal.

The orchestrators (:mod:`teleop.tools.pair`) stop a daemon with SIGTERM when its peer died, and it
may still be importing numpy, numba, zenoh (1-2 s on a loaded VM) or opening its session, before its
asyncio handler is up. Two handlers, run on the main thread, close that window:
:func:`stop_at_once`, the entry points' first statement (nothing is open yet: one line on stderr,
exit 0 at once), then :func:`defer_stop` from :func:`teleop.shared.runtime.daemon.main_for` on
(things to close exist): the signal is only recorded, and the daemon takes it with
:func:`take_pending_stop` once its own handler is installed and stops before its first tick.
Only the standard library is imported here: it runs first.
"""

from __future__ import annotations

import os
import signal
from types import FrameType

_pending: list[str] = []  # signal names recorded by the deferring handler (main thread)
STOPPED_CLEANLY = 0  # teleop.shared.runtime.cli.EXIT_OK (not imported: this runs before the package's imports)


def stop_at_once(prog: str) -> None:
    """Until :func:`defer_stop`: SIGTERM prints ``PROG: stopped by SIGTERM while starting ...`` and exits 0."""

    def handler(signum: int, frame: FrameType | None) -> None:
        line = f"{prog}: stopped by {signal.Signals(signum).name} while starting (before anything was opened)\n"
        os.write(2, line.encode())
        os._exit(STOPPED_CLEANLY)  # a stop asked for, not a failure; nothing to close (no session, file, thread)

    signal.signal(signal.SIGTERM, handler)


THREAD_STACK_BYTES = 1 << 20
"""Stack of each Python thread of a station (tick, receivers, status, ...): 1 MiB instead of the
8 MiB of ``ulimit -s``, which ``--lock-memory`` pins whole (the threads run Python, numpy and the
compiled kernel: a few tens of KiB deep). docs/BENCHMARKS.md, "What a station holds"."""


def lean_process() -> None:
    """Before numpy is imported (the entry points' second statement): OpenBLAS single-threaded
    (``OPENBLAS_NUM_THREADS=1`` unless set: its worker thread and second 32 MiB buffer held 40 MiB
    that ``--lock-memory`` pinned; a station's matrices are a few joints wide) and the smaller
    thread stacks of :data:`THREAD_STACK_BYTES`."""
    import threading

    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    threading.stack_size(THREAD_STACK_BYTES)


def defer_stop() -> None:
    """From now on SIGTERM is only recorded, for :func:`take_pending_stop` (the daemon's start-up)."""

    def handler(signum: int, frame: FrameType | None) -> None:
        _pending.append(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, handler)


def stop_pending() -> bool:
    """Whether a signal was recorded since :func:`defer_stop` (kept for :func:`take_pending_stop`)."""
    return bool(_pending)


def take_pending_stop() -> str | None:
    """The signal recorded since :func:`defer_stop` (its name), or None; forgets it."""
    if not _pending:
        return None
    name = _pending[0]
    _pending.clear()
    return name
