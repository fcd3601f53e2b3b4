"""The tick thread's side of a station daemon: the work of one tick and what it hands over.

:class:`TickWork` is a part (a mixin) of :class:`teleop.shared.runtime.daemon.StationDaemon` whose
methods run on the **tick thread** only, once per period: drain the inbox, call ``station.step``
(the station's one door), time the samples it accepted as new, publish its outbox, keep the row.

Before the station sees them, the peer's states pass the sample-age guard
(:class:`~teleop.shared.protocol.clock.AgeGuard`, ``[station.safety] max_sample_age``): one that
arrived too old beyond its emulated delay, or any before the first clock-offset estimate, is refused
and counted, so the station holds (watchdog) rather than couple on data it cannot vouch for. After a
receiver stopped (``StationTransport.failure``) the tick takes nothing and publishes nothing: the
station holds, the peer's watchdog holds it too, and the supervisor stops the run (exit 1).

Thread ownership: the tick thread owns the station, the age guard, the tick statistics, the latency
histograms, the trace chunk being filled (an array the compiled step writes each kept row into) and
what it last saw of the mode and the operator. It hands over, never to touch again, full chunk arrays
on ``_chunks`` (the supervisor hands each back on ``_free_chunks`` once written, and never touches it
again) and mode changes on ``_mode_events`` (queues), a
:class:`LiveSnapshot` in ``_snapshot`` and ``(row, input state)`` in ``_feedback`` (immutable, one
reference each); of the supervisor's it reads ``_offset`` (a float), ``_commands`` and
``_snapshot_wanted``.
"""

from __future__ import annotations

import math
import queue
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from teleop.shared.core.compiled_station import CompiledStation
from teleop.shared.core.coupling import CouplingMode
from teleop.shared.core.operator_input import ExternalOperator
from teleop.shared.core.scenario import Scenario
from teleop.shared.histogram import Histogram
from teleop.shared.protocol.clock import AgeGuard
from teleop.shared.protocol.wire import Authenticator, encode_state, make_state
from teleop.shared.runtime.daemon_cli import StationSettings
from teleop.shared.runtime.pacing import TickSnapshot, TickStats
from teleop.shared.runtime.station_transport import StationTransport
from teleop.shared.runtime.status import ModeChange, mode_reason


def merge_link_counters(link: Mapping[str, Any], net: Mapping[str, Any],
                        age_guard: Mapping[str, Any] | None = None) -> dict[str, Any]:  # fmt: skip
    """The station's link counters plus what the receiver threads refused before the station saw it
    (``rejected`` by reason, ``stale_epoch``, ``unpaired``, ``inbox_overflow``; per key what arrived,
    what the raw rings dropped, what the budgets shed: ``receivers``) and the age guard's counts."""
    by_reason = dict(link.get("rejected_by_reason", {}))
    for reason, n in net.get("rejected_by_reason", {}).items():
        by_reason[reason] = by_reason.get(reason, 0) + n
    out = dict(link)
    out["rejected"] = link.get("rejected", 0) + sum(net.get("rejected_by_reason", {}).values())
    out["rejected_by_reason"] = by_reason
    out["stale_epoch"] = link.get("stale_epoch", 0) + net.get("stale_epoch", 0)
    out["unpaired"] = net.get("unpaired", 0)
    out["inbox_overflow"] = net.get("inbox_overflow", 0)
    out["receivers"] = dict(net.get("receivers", {}))  # a flood shows here: ring_dropped, shed
    out["clock_origin_moved"] = net.get("clock_origin_moved", 0)
    if age_guard is not None:
        out["age_guard"] = dict(age_guard)
    return out


@dataclass(frozen=True)
class LiveSnapshot:
    """What the tick thread publishes for the supervisor at station time ``t`` (s): copies (the tick
    statistics, the link counters, the transport latency histogram in us), the mode's name, max |e|
    (rad, NaN if unknown), holds so far, the peer's epoch and the external operator's state (or None)."""

    t: float
    ticks: TickSnapshot
    link: Mapping[str, Any]
    mode: str
    latency: Histogram | None = None
    error_rad: float = math.nan
    holds: int = 0
    peer_epoch: int | None = None
    operator_state: str | None = None

    def as_stats(self) -> dict[str, float]:
        """The flat numeric figures telemetry plots."""
        return {
            "lateness_p99_us": float(self.ticks.summary()["lateness_us"]["p99"] or 0.0),
            "missed_ticks": float(self.ticks.missed_ticks),
            "received": float(self.link["received"]),
            "lost": float(self.link["lost"]),
            "rejected": float(self.link["rejected"]),
            "reordered": float(self.link["reordered"]),
        }


class TickWork:
    """The tick-thread methods of :class:`~teleop.shared.runtime.daemon.StationDaemon`: its own
    state and the hand-over points are made here, the daemon's (below) by the daemon; see the module
    doc for who owns what."""

    # the daemon's, read-only here
    side: str
    settings: StationSettings
    scenario: Scenario
    station: CompiledStation
    auth: Authenticator
    telemetry: Any
    operator: ExternalOperator | None
    net: StationTransport | None
    _err_index: int | None

    def __init__(self, settings: StationSettings) -> None:
        # the tick thread's
        self.tick_stats = TickStats()
        self.latency = Histogram()  # transport latency, arrival - release, offset-corrected (us)
        self.added = Histogram()  # added latency: the tick that uses a sample minus its release (us)
        self.delay_error = Histogram(signed=True)  # applied - configured emulated delay (us)
        self._chunk_rows = max(1, round(settings.chunk_s * settings.rate_hz / settings.trace_decimation))
        self._rows = np.zeros((self._chunk_rows, self.station.width))  # the chunk the step writes rows into
        self._filled = 0  # its rows written
        self._mode_seen: CouplingMode | None = None
        self._operator_seen: str | None = None
        # hand-over points (see the module doc)
        self._chunks: queue.SimpleQueue[np.ndarray] = queue.SimpleQueue()
        self._free_chunks: queue.SimpleQueue[np.ndarray] = queue.SimpleQueue()  # written chunks, handed back
        self._mode_events: queue.SimpleQueue[ModeChange] = queue.SimpleQueue()
        self._commands: queue.SimpleQueue[str] = queue.SimpleQueue()  # "rearm" (SIGUSR1) from the supervisor
        self._snapshot_wanted = threading.Event()
        self._snapshot: LiveSnapshot | None = None
        self._feedback: tuple[tuple[float, ...], str] | None = None  # written by the tick, one reference
        self._offset: float | None = None  # the supervisor's clock offset estimate (s), one float
        self.age_guard = AgeGuard(self.station.safety.max_sample_age)

    def clock(self) -> float:
        raise NotImplementedError  # the daemon's station time

    def _on_tick(self, k: int, deadline: float) -> None:
        """The work of one tick (the ticker calls it each period): drain, step the station, publish, trace."""
        t = deadline  # the ticker runs on station time already
        net = self.net
        assert net is not None
        offset = self._offset
        guard = self.age_guard
        if net.failure is None:
            arrived = [(ta, m) for ta, m in net.drain() if guard.admit(ta, m.t_sample, m.t_release, offset)]
        else:  # a receiver stopped: nothing it let through (or not) can be vouched for
            arrived = []
        rearm = False
        while not self._commands.empty():
            rearm = self._commands.get_nowait() == "rearm" or rearm
        operator_inbox = () if self.operator is None else net.drain_operator()
        keep = k % self.settings.trace_decimation == 0
        record = self.station.step(t, [msg for _, msg in arrived], peer_alive=net.peer_alive(), rearm=rearm,
                                   operator_inbox=operator_inbox, rows=self._rows if keep else None,
                                   r=self._filled)  # fmt: skip
        if offset is not None:  # else nothing was admitted (the age guard): nothing to time
            for index, t_release in record.accepted:  # only samples the link took as new are timed
                self.latency.add((arrived[index][0] - t_release + offset) * 1e6)
                self.added.add((t - (t_release - offset)) * 1e6)
        if record.outbox and net.failure is None:
            # Stamp the release when the sample really goes to the network (after this tick's
            # step), so one-way latency is the network's and the emulated delay error includes
            # what the sender's own tick adds.
            # Under this run's key (none before the handshake: the peer could not check it, nothing is sent).
            publish, auth = net.publish, net.run_auth()
            now = self.clock()
            for m, d in zip(record.outbox, record.configured_delays, strict=True):
                released = max(now, m.t_sample)
                if auth is not None:
                    state = make_state(
                        m.side, m.epoch, m.seq, m.t_sample, released, m.q, m.dq, m.mode, m.hold, m.energy
                    )
                    publish(encode_state(state, auth))
                self.delay_error.add(((released - m.t_sample) - d) * 1e6)  # applied - configured
        if keep:  # the step wrote the row into the chunk: a full chunk is handed over as it is
            if self.telemetry is not None:
                self.telemetry.append(record.row)
            self._filled += 1
            if self._filled == self._chunk_rows:
                self._chunks.put(self._rows)
                try:  # a chunk the supervisor has written and handed back: its pages are already there
                    self._rows = self._free_chunks.get_nowait()
                except queue.Empty:
                    self._rows = np.zeros_like(self._rows)
                self._filled = 0
        station = self.station
        mode = station.mode
        if mode != self._mode_seen:
            self._mode_changed(t, station)
        if self.operator is not None:
            self._feedback = (record.row, self.operator.state)
            if self.operator.state != self._operator_seen:
                self._operator_changed(t)
        if self._snapshot_wanted.is_set():
            self._snapshot_wanted.clear()
            link = merge_link_counters(station.link_stats(), net.counters(), guard.stats())  # rx ints: read only
            self._snapshot = LiveSnapshot(t, self.tick_stats.snapshot(), link, mode.label,
                                          self.latency.copy(), self._error_of(record.row), station.holds,
                                          station.peer_epoch, None if self.operator is None else self.operator.state)  # fmt: skip

    def _mode_changed(self, t: float, station: CompiledStation) -> None:
        """Tick thread: push the station's new coupling mode on the event queue."""
        old = None if self._mode_seen is None else self._mode_seen.label
        new = station.mode.label
        self._mode_seen = station.mode
        reason = mode_reason(old, new, station.last_hold_reason)
        if new == "holding" and station.latched:
            reason += f" (latched: re-arm with teleop-{self.side} --rearm)"
        self._mode_events.put(ModeChange(t, old, new, reason, station.peer_epoch))

    def _operator_changed(self, t: float) -> None:
        """Tick thread: push the external operator input's new state on the event queue."""
        op = self.operator
        assert op is not None
        old, self._operator_seen = self._operator_seen, op.state
        why = {"missing": "no set-point received yet: no operator torque",
               "live": "set-points arriving: the spring tracks them",
               "holding": f"no set-point for {op.params.stale_after:g} s: holding the last one",
               "released": f"no set-point for {op.params.release_after:g} s: spring released"}[op.state]  # fmt: skip
        self._mode_events.put(ModeChange(t, old, f"operator:{op.state}", why, None))

    def _error_of(self, row: tuple[float, ...]) -> float:
        """max_j |e_j| of the row's coordination error (rad; all n joints), NaN without one."""
        i = self._err_index
        return math.nan if i is None else max(abs(v) for v in row[i : i + self.scenario.dof])
