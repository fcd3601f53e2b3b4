"""SIGTERM while a station daemon is still starting: a clean stop, never death by the signal.

The orchestrators (``teleop-demo``, ``teleop-soak``: :mod:`teleop.tools.pair`) stop a daemon with
SIGTERM when its peer died, and that daemon may still be starting: importing numpy, numba,
zenoh (1-2 s of a loaded VM), reading its configuration, opening its session. Until the
daemon's asyncio handler is up, Python's default action would kill it (exit -15, no line).
Two stages close that window, each a handler run on the main thread:

* :func:`stop_at_once`, the entry points' first statement (before the heavy imports): nothing
  is open yet, so the handler says one line on stderr and exits 0 (a signal is a clean stop,
  :data:`teleop.shared.runtime.cli.EXIT_OK`) at once.
* :func:`defer_stop`, from :func:`teleop.shared.runtime.daemon.main_for` on (things are built
  that must be closed): the handler only records the signal; the daemon takes it with
  :func:`take_pending_stop` once its own handler is installed and stops before its first tick
  (its summary says ``exit_reason`` SIGTERM).

What is left: the interpreter's own start and the package's ``__init__`` (tens of ms) before
:func:`stop_at_once` runs. Only the standard library is imported here: it runs first.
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
