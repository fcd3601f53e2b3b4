"""The supervisor's live status of a station daemon: events, status lines and records, feedback.

:class:`LiveStatus` is a part (a mixin) of :class:`teleop.shared.runtime.daemon.StationDaemon` whose
methods run on the **asyncio main loop** (the supervisor): mode-change lines, status lines, the
status record once a second, the operator's feedback (20 Hz), one line when the peer disagrees.

Thread ownership: the supervisor owns the console, ``mode_changes``, ``status_published``,
``failures`` / ``said`` and the :class:`LiveSchedule`; of the tick thread's it reads only what was
handed over (``_snapshot``, ``_feedback``: immutable; ``_mode_events``: a queue) and asks for a
fresh snapshot through ``_snapshot_wanted``.
"""

from __future__ import annotations

import json
import math
import os
import queue
import socket
import threading
import time
from collections.abc import Mapping
from typing import Any

from teleop.shared.core.coupling import CouplingMode
from teleop.shared.core.scenario import Scenario
from teleop.shared.runtime.cli import fail_line
from teleop.shared.runtime.daemon_cli import StationSettings
from teleop.shared.runtime.daemon_tick import LiveSnapshot
from teleop.shared.runtime.station_transport import StationTransport
from teleop.shared.runtime.status import (
    Console,
    ModeChange,
    encode_status,
    mode_change_line,
    status_figures,
    status_line,
    status_record,
)
from teleop.shared.runtime.transport.interface import TransportClosedError

_HOST = socket.gethostname()


class LiveSchedule:
    """When the supervisor next publishes the status ``record`` (every second), prints a status
    ``line`` (every ``line_every`` s, 0: never) and sends the operator ``feedback`` (20 Hz)."""

    LEAD_S = 0.06  # ask the tick for a snapshot this long before it is due (the loop turns every 50 ms)

    def __init__(self, now: float, line_every: float, *, feedback: bool) -> None:
        self.period = {"record": 1.0, "line": line_every, "feedback": 0.05}
        self.next_at = {
            "record": now + 1.0,
            "line": now + line_every if line_every > 0 else math.inf,
            "feedback": now if feedback else math.inf,
        }
        self.prev: dict[str, LiveSnapshot | None] = {"record": None, "line": None}

    def snapshot_soon(self, now: float) -> bool:
        return now >= min(self.next_at["record"], self.next_at["line"]) - self.LEAD_S

    def due(self, what: str, now: float) -> bool:
        """Whether ``what`` is due; if so its next time moves a period on (from now when late by more)."""
        due, period = self.next_at[what], self.period[what]
        if now < due:
            return False
        self.next_at[what] = due + period if due + period > now else now + period
        return True

    def figures(self, what: str, snap: LiveSnapshot, now: float) -> dict[str, Any] | None:
        """The figures since the last ``what`` (record, line) when it is due and ``snap`` is new to it."""
        if snap is self.prev[what] or not self.due(what, now):
            return None
        figures = status_figures(self.prev[what], snap)
        self.prev[what] = snap
        return figures


class LiveStatus:
    """The live-status methods of :class:`~teleop.shared.runtime.daemon.StationDaemon` (which
    makes every attribute below in its ``__init__``; see the module doc for who owns what)."""

    # the daemon's, read-only here
    side: str
    peer: str
    prog: str
    session: str
    epoch: int
    scenario: Scenario
    settings: StationSettings
    agreement_values: Mapping[str, Any]
    net: StationTransport | None
    realtime_report: dict[str, Any] | None
    _row_at: dict[str, int]
    _wall_start: float
    # the supervisor's
    console: Console
    failures: list[str]
    said: set[str]
    mode_changes: list[dict[str, Any]]
    status_published: int
    _mismatch_said: tuple[str, ...]
    # handed over by the tick thread (see the module doc)
    _mode_events: queue.SimpleQueue[ModeChange]
    _snapshot_wanted: threading.Event
    _snapshot: LiveSnapshot | None
    _feedback: tuple[tuple[float, ...], str] | None

    def clock(self) -> float:
        raise NotImplementedError  # the daemon's station time

    def _check_agreement(self, status: Mapping[str, Any]) -> None:
        """Say once, on stderr and in ``failures``, when the peer runs something else (main loop)."""
        mismatch = tuple(status.get("mismatch") or ())
        if not mismatch or mismatch == self._mismatch_said:
            return
        self._mismatch_said = mismatch
        ours = ", ".join(f"{k} {v}" for k, v in self.agreement_values.items() if k in mismatch or k == "law")
        line = (f"the {self.peer} station disagrees on {', '.join(mismatch)}: refusing to couple "
                f"(ours: {ours}; start both with the same scenario, --rate and --start-at)")  # fmt: skip
        self.failures.append(line)
        self.said.add(line)
        fail_line(f"teleop-{self.side}", line)

    @property
    def status_every_s(self) -> float:
        """Seconds between status lines: ``status_every``, or 1 s on a terminal, else 0 (none)."""
        return self.settings.status_every or (1.0 if self.console.tty else 0.0)

    def _say_events(self) -> None:
        """Supervisor: print the mode changes the tick pushed (one line each), keep them."""
        while not self._mode_events.empty():
            ev = self._mode_events.get()
            if len(self.mode_changes) < 1000:
                self.mode_changes.append({"t": ev.t, "old": ev.old, "new": ev.new, "reason": ev.reason,
                                          "peer_epoch": ev.peer_epoch})  # fmt: skip
            if ev.new.startswith("operator:"):
                was = f" (was {ev.old})" if ev.old else ""
                self.console.event(f"{self.prog}: operator {ev.new.split(':', 1)[1]}{was} at {ev.t:.3f} s: {ev.reason}")
            else:
                self.console.event(mode_change_line(self.prog, ev, self.peer))

    def _live(self, live: LiveSchedule, now: float) -> None:
        """Supervisor, every loop turn: events, status record and line, operator feedback."""
        self._say_events()
        if live.snapshot_soon(now):
            self._snapshot_wanted.set()  # fresh by the time it is due
        snap = self._snapshot
        if snap is not None and self.clock() - snap.t < 2.0 * LiveSchedule.LEAD_S:  # fresh
            if (figures := live.figures("record", snap, now)) is not None:
                self._publish_status(figures, snap)
            if (figures := live.figures("line", snap, now)) is not None:
                self.console.status(status_line(self.prog, figures))
        if live.due("feedback", now):
            self._publish_feedback()

    def _publish_status(self, figures: Mapping[str, Any], snap: LiveSnapshot) -> None:
        net = self.net
        if net is None:
            return
        tick = (self.realtime_report or {}).get("tick") or {}
        rec = status_record(figures, side=self.side, session=self.session, epoch=self.epoch,
                            scenario=self.scenario.name, dof=self.scenario.dof, uptime_s=time.perf_counter() - self._wall_start,
                            extra={"operator": self.settings.operator.source if self.side == "local" else None,
                                   "operator_state": snap.operator_state,
                                   "peer_epoch": None if snap.peer_epoch is None else f"{snap.peer_epoch:016x}",
                                   "scheduling": f"{tick.get('policy')} {tick.get('priority')}" if tick else "default",
                                   "pid": os.getpid(), "host": _HOST})  # fmt: skip
        try:
            net.publish_status(encode_status(rec))
            self.status_published += 1
        except (TransportClosedError, ValueError):
            pass  # a lost transport is the tick's to report

    def _publish_feedback(self) -> None:
        """Supervisor: the operator's feedback from the tick's last row (felt torque tau_l, mode)."""
        feedback, net, at = self._feedback, self.net, self._row_at
        if feedback is None or net is None or "tau_l" not in at:
            return
        row, state = feedback

        def joints(name: str) -> list[float] | None:
            """The n joint values of column ``name``, None unless all are finite."""
            values = row[at[name] : at[name] + self.scenario.dof]
            return list(values) if all(math.isfinite(v) for v in values) else None

        doc = {"t": row[0], "mode": CouplingMode(int(row[at["mode_l"]])).label, "q": joints("q_l"),
               "tau": joints("tau_l"), "tau_h": joints("tau_h"), "setpoint": joints("setpoint"), "operator": state}  # fmt: skip
        try:
            net.publish_feedback(json.dumps(doc, separators=(",", ":")).encode())
        except TransportClosedError:
            pass
