"""The station daemon: a sans-I/O station under a real clock, over an injected transport.

Both ``teleop-local`` and ``teleop-remote`` are this runner, handed their station class by
their ``__main__`` (nothing in ``shared/`` imports a station). Threads (who owns what:
:class:`StationDaemon`, :mod:`teleop.shared.runtime.station_transport`):

* **tick thread** (:mod:`teleop.shared.runtime.pacing`): absolute deadlines on the monotonic clock, sleep
  then spin; per tick it drains the arrival-stamped inbox, calls ``station.step`` (the
  station's only door: it returns a :class:`~teleop.shared.core.station.StepResult`), times the samples
  the record says were accepted as new, publishes the record's outbox, keeps the row.
* **receiver thread**: blocks on the subscriber, stamps each sample's arrival time, refuses
  what fails the length, version or MAC check before building anything, lets through only
  states of the adopted peer epoch and hands ``(t_arrival, StateMsg)`` to a bounded deque
  the tick drains.
* **clock threads**: on the clock key, outside the delay emulation: the session handshake
  (the peer's epoch is adopted only when it proves the pair key, and only if it runs what
  this station runs: :mod:`teleop.shared.protocol.handshake`) and the NTP-style ping-pong
  (:mod:`teleop.shared.protocol.clock`), so one-way figures can be corrected across hosts.
* **asyncio main loop**: the lifecycle (start-up, supervision, shutdown, in the manner of
  uvicorn's server), signals (SIGINT/SIGTERM -> graceful stop), trace chunks handed over by
  the tick and written every ``chunk_s``, telemetry stats from the tick's snapshots; the
  live status (:mod:`teleop.shared.runtime.status`): one line per coupling mode change (events the tick
  pushes on a queue), a status line on a terminal or every ``--status-every`` seconds, the
  status record on ``teleop/<session>/<side>/status`` once a second, the operator's
  feedback; the real-time settings (:mod:`teleop.shared.runtime.realtime`), applied once the tick started.
* **operator receiver thread** (local station with ``--operator zenoh``): stamps the
  external set-points' arrivals; the tick hands them to the station's ``step``.

Lifecycle: everything is opened inside one ``ExitStack`` and closed in reverse on every path.
Exit codes (:mod:`teleop.shared.runtime.cli`): 0 clean stop, 1 a failure while running (the tick thread
died, the transport was lost, a trace write failed: the run goes on controlling where it
can and says so at the end), 2 bad configuration or a start-up error, one line each.

Station time ``t`` (s) is the scenario's time: ``clock() - t_origin`` where ``clock`` is
``time.perf_counter`` (CLOCK_MONOTONIC, shared by processes on one host) plus an injectable
offset, and ``t_origin`` is the agreed start (``--start-at``, or this process's start).
Traces store absolute station time (``t_origin + t``) in ``t``, scenario time in ``t_scenario``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import json
import math
import os
import queue
import signal
import socket
import sys
import threading
import time
import tomllib
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import psutil
from teleop.shared.config import ConfigError, check_keys, field_spec, get_table, load
from teleop.shared.core.coupling import CouplingMode, effective_limits
from teleop.shared.core.operator_input import SOURCES as OPERATOR_SOURCES
from teleop.shared.core.operator_input import ExternalOperator, OperatorInputParams
from teleop.shared.core.scenario import Scenario, load_scenario
from teleop.shared.core.trace import ChunkedTraceWriter, rows_to_arrays
from teleop.shared.histogram import Histogram, percentiles
from teleop.shared.protocol.handshake import agreement_for, describe_agreement
from teleop.shared.protocol.wire import AGREEMENT_FIELDS, Authenticator, encode_state, make_state, new_epoch
from teleop.shared.runtime import realtime
from teleop.shared.runtime.cli import (
    EXIT_FAILED,
    EXIT_OK,
    UsageError,
    fail_line,
    run_command,
    wants_debug,
    writable_dir,
)
from teleop.shared.runtime.keys import auth_from_args
from teleop.shared.runtime.pacing import Ticker, TickerThread, TickSnapshot, TickStats
from teleop.shared.runtime.realtime import RealtimeSettings
from teleop.shared.runtime.security import add_security_args, transport_from_args
from teleop.shared.runtime.station_transport import StationTransport
from teleop.shared.runtime.status import (
    Console,
    ModeChange,
    NullConsole,
    encode_status,
    mode_change_line,
    mode_reason,
    status_figures,
    status_line,
    status_record,
)
from teleop.shared.runtime.transport import Transport, TransportClosedError, TransportLike, add_transport_args


def _realtime(raw: Any, path: str, current: RealtimeSettings) -> RealtimeSettings:
    if not isinstance(raw, Mapping):
        raise ConfigError(path, f"expected a table, got {type(raw).__name__}")
    return RealtimeSettings.from_config(raw, path, current)


@dataclass(frozen=True, slots=True)
class StationSettings:
    """Run-time settings of one daemon (``[station]`` of the scenario or ``--station-config``;
    :func:`teleop.shared.config.describe` prints them). The ``coupling`` and ``safety``
    sub-tables are the station's own (:data:`STATION_SUBTABLES`)."""

    rate_hz: float = field_spec(1000.0, unit="Hz", ge=10.0, le=10000.0, help="tick rate; the plant step is 1 / rate_hz")
    spin_us: float = field_spec(100.0, unit="us", ge=0.0, le=10000.0, help="busy-wait before each deadline")
    duration: float = field_spec(0.0, unit="s", ge=0.0, help="stop after this much station time; 0 runs until "
        "signalled")  # fmt: skip
    out: str = field_spec("", help="directory for <side>.npz, its chunks and <side>.summary.json (empty: none)")
    trace_decimation: int = field_spec(1, ge=1, help="keep every n-th tick in the trace (1: all)")
    chunk_s: float = field_spec(1.0, unit="s", ge=0.05, help="seconds of trace per chunk file")
    clock_offset: float = field_spec(0.0, unit="s", ge=-60.0, le=60.0, help="added to this station's clock: an "
        "injectable skew for tests")  # fmt: skip
    clock_sync_hz: float = field_spec(20.0, unit="Hz", ge=0.1, le=1000.0, help="ping rate of the clock-offset exchange")
    inbox_capacity: int = field_spec(256, unit="messages", ge=1, help="bounded receive queue; the oldest are "
        "dropped beyond it")  # fmt: skip
    viewer: str = field_spec("none", help="rerun viewer: none, save[=PATH], spawn, connect=URL")
    switch_interval_us: float = field_spec(200.0, unit="us", ge=10.0, help="the interpreter's GIL switch interval, "
        "small so the tick thread gets the GIL soon after waking")  # fmt: skip
    max_disk_mb: float = field_spec(2048.0, unit="MiB", ge=1.0, le=1e7, help="disk budget of the trace chunks, and "
        "separately of the saved recording segments; beyond it the oldest are deleted")  # fmt: skip
    status_every: float = field_spec(0.0, unit="s", ge=0.0, le=3600.0, help="print a status line this often (0: "
        "every second on a terminal, never otherwise)")  # fmt: skip
    realtime: RealtimeSettings = field_spec(RealtimeSettings(), parse=_realtime, help="[station.realtime]: "
        "SCHED_FIFO priority, CPU affinity, memory locking (nothing by default)")  # fmt: skip
    operator: OperatorInputParams = field_spec(OperatorInputParams(), help="[station.operator]: where the local "
        "station's operator comes from (the scenario's script by default)")  # fmt: skip

    @classmethod
    def from_config(cls, table: Mapping[str, Any], where: str, base: StationSettings | None = None) -> StationSettings:
        """Parse a ``[station]`` table over ``base`` (defaults when None)."""
        return load(cls, table, where, base=base, extra=STATION_SUBTABLES)


def merge_link_counters(link: Mapping[str, Any], net: Mapping[str, Any]) -> dict[str, Any]:
    """The station's link counters plus what the receiver thread refused before the station
    saw it: ``rejected`` (by reason: length, version, mac, ...), ``stale_epoch``, and
    ``unpaired`` (authentic states of an epoch the handshake did not adopt)."""
    by_reason = dict(link.get("rejected_by_reason", {}))
    for reason, n in net.get("rejected_by_reason", {}).items():
        by_reason[reason] = by_reason.get(reason, 0) + n
    out = dict(link)
    out["rejected"] = link.get("rejected", 0) + sum(net.get("rejected_by_reason", {}).values())
    out["rejected_by_reason"] = by_reason
    out["stale_epoch"] = link.get("stale_epoch", 0) + net.get("stale_epoch", 0)
    out["unpaired"] = net.get("unpaired", 0)
    out["inbox_overflow"] = net.get("inbox_overflow", 0)
    out["receiver_throttled_s"] = net.get("throttled_s", 0.0)  # a flood beyond the receivers' budget
    return out


@dataclass(frozen=True)
class LiveSnapshot:
    """What the tick thread publishes for the supervisor: copies, never written again.

    Attributes:
        t: station time of the snapshot (s).
        ticks: the tick statistics (:class:`~teleop.shared.runtime.pacing.TickSnapshot`).
        link: the link counters (a fresh dict, see :meth:`teleop.shared.protocol.link.LinkReceiver.stats`).
        mode: the coupling mode's name.
        latency: a copy of the transport latency histogram (us), None if not taken.
        error_rad: max |e| of the tick's coordination error (rad), NaN if unknown.
        holds: holds so far.
        peer_epoch: the peer session's epoch, None before its first sample.
        operator_state: the external operator's state (``live``, ``holding``, ...), or None.
    """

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


class StationDaemon:
    """One station process: the station under a real clock, its transport, trace and telemetry.

    Args:
        station_cls: the side's station class (``LocalStation`` / ``RemoteStation``), handed
            over by the side's ``__main__``; the daemon builds it with its own epoch and period.
        scenario: the parsed scenario.
        settings: run-time settings (validated).
        transport: an unopened :class:`~teleop.shared.runtime.transport.TransportLike` (Zenoh, or the
            in-memory hub of the tests); the daemon opens and closes it.
        session: the session name (the second chunk of every key).
        start_at: agreed start on the monotonic clock (s); None: this process's start + 0.5 s.
        telemetry: a sink with ``append(row)``, ``append_stats(t, stats)``, ``close()``, or None.
        auth: the pair's :class:`~teleop.shared.protocol.wire.Authenticator` (``teleop.shared.runtime.keys``); the public
            one of :func:`teleop.shared.protocol.wire.insecure` only when the operator said ``--insecure``.
        console: where the live lines go (:class:`~teleop.shared.runtime.status.Console`); None: nowhere
            (they are still kept in ``console.lines``).

    Thread ownership (nothing else is shared; see also :mod:`teleop.shared.runtime.station_transport`):

    * **tick thread**: the station (and through it the coupling, link, law, plant), the
      :class:`~teleop.shared.runtime.pacing.TickStats`, the latency histograms, the rows of the trace chunk
      being filled, the raw latencies kept before the first clock estimate. It hands full
      chunks to ``_chunks`` (a queue) and, when the supervisor asks (``_snapshot_wanted``),
      publishes a :class:`LiveSnapshot` by one reference assignment. It pushes a
      :class:`~teleop.shared.runtime.status.ModeChange` on ``_mode_events`` (a queue) when the coupling
      changes mode (or the external operator's input its state), and, with an external
      operator, leaves each tick's ``(row, input state)`` (an immutable tuple) in ``_feedback``
      by one reference assignment, for the supervisor to send back to the operator.
    * **asyncio main loop** (the supervisor): the lifecycle, the trace writer, the summary,
      ``failures``; it publishes the clock offset for the tick as one immutable float
      (``_offset``, None before the first estimate). It reads the tick thread's objects only
      after that thread has ended. It owns the console, ``mode_changes``, the status and
      feedback publishing and ``realtime_report``.
    * ``exit_reason`` is set once, by whoever stops the run first, under ``_stop_lock``.
    """

    def __init__(
        self,
        station_cls: Any,
        scenario: Scenario,
        settings: StationSettings,
        transport: TransportLike,
        *,
        session: str,
        start_at: float | None = None,
        telemetry: Any = None,
        console: Console | None = None,
        auth: Authenticator,
    ) -> None:
        self.side: str = station_cls.side_name
        self.peer = "remote" if self.side == "local" else "local"
        self.scenario = scenario
        self.settings = settings
        self.transport = transport
        self.session = session
        self.offset = settings.clock_offset
        self.t_origin = time.perf_counter() + 0.5 if start_at is None else start_at
        self.period = 1.0 / settings.rate_hz
        self.epoch = new_epoch()
        self.auth = auth
        self.agreement = agreement_for(scenario, rate_hz=settings.rate_hz, time_origin=start_at)
        self.agreement_values = describe_agreement(scenario, rate_hz=settings.rate_hz, time_origin=start_at)
        self.said: set[str] = set()  # failure lines already printed while running
        self._mismatch_said: tuple[str, ...] = ()
        self.station = station_cls.from_scenario(scenario, epoch=self.epoch, dt=self.period)
        self.schema = self.station.schema  # its columns are n wide (n = the scenario's joints)
        self.telemetry = telemetry
        self.stop_event = threading.Event()
        self._stop_lock = threading.Lock()
        self.exit_reason = "running"
        self.failures: list[str] = []  # runtime failures (exit 1), one line each; main loop only
        self.tracebacks: list[str] = []
        # tick thread's
        self.tick_stats = TickStats()
        self.latency = Histogram()  # transport latency, arrival - release, offset-corrected (us)
        self.added = Histogram()  # added latency: the tick that uses a sample minus its release (us)
        self.delay_error = Histogram(signed=True)  # applied - configured emulated delay (us)
        self._rows: list[tuple[float, ...]] = []
        self._raw_latency: list[float] = []  # arrival - release (s), before the first clock estimate
        self._chunk_rows = max(1, round(settings.chunk_s * settings.rate_hz / settings.trace_decimation))
        # hand-over points
        self._chunks: queue.SimpleQueue[list[tuple[float, ...]]] = queue.SimpleQueue()
        self._snapshot_wanted = threading.Event()
        self._commands: queue.SimpleQueue[str] = queue.SimpleQueue()  # "rearm" (SIGUSR1) -> tick thread
        self._snapshot: LiveSnapshot | None = None
        self._offset: float | None = None
        # supervisor's
        self.net: StationTransport | None = None
        self.writer: ChunkedTraceWriter | None = None
        self.trace_write_errors = 0
        self.rearm_requests = 0
        self._net_final: tuple[tuple[float, float] | None, dict[str, Any]] = (None, {})
        self._session_final: dict[str, Any] = {}
        self.rss_mb = {"rss_start": math.nan, "rss_end": math.nan, "rss_max": math.nan}
        self.proc = psutil.Process()
        self._init_live(console)

    def _init_live(self, console: Console | None) -> None:
        """The live-status, real-time and external-operator parts (see the class doc for owners)."""
        s = self.settings
        self.prog = f"teleop-{self.side}"
        self.console = console if console is not None else NullConsole()
        self._mode_events: queue.SimpleQueue[ModeChange] = queue.SimpleQueue()
        self._mode_seen: CouplingMode | None = None  # tick thread's
        self._operator_seen: str | None = None  # tick thread's
        self._feedback: tuple[tuple[float, ...], str] | None = None  # written by the tick, one reference
        self.mode_changes: list[dict[str, Any]] = []  # supervisor's
        self.status_published = 0
        self.realtime_report: dict[str, Any] | None = None
        self._wall_start = time.perf_counter()
        names = [name for name, _ in self.schema]
        offsets = {}
        i = 0
        for name, width in self.schema:
            offsets[name] = i
            i += width
        self._row_at = offsets
        err = f"e_{self.side[0]}"
        self._err_index = offsets[err] if err in names else None
        self.operator: ExternalOperator | None = None
        if s.operator.source == "zenoh":
            if not hasattr(self.station, "use_external_operator"):
                raise ConfigError(
                    "station.operator.source", f"the {self.side} station has no operator; only teleop-local takes one"
                )
            sc = self.scenario
            self.operator = ExternalOperator(s.operator, {"remote": sc.remote.arm, "local": sc.local.arm})
            self.station.use_external_operator(self.operator)

    # time ---------------------------------------------------------------------------------
    def clock(self) -> float:
        """Station time (s): monotonic clock plus injected offset, minus the agreed origin."""
        return time.perf_counter() + self.offset - self.t_origin

    # tick thread --------------------------------------------------------------------------
    def _on_tick(self, k: int, deadline: float) -> None:
        """The work of one tick (the ticker calls it each period): drain, step the station, publish, trace."""
        t = deadline  # the ticker runs on station time already
        net = self.net
        assert net is not None
        arrived = net.drain()
        rearm = False
        while not self._commands.empty():
            rearm = self._commands.get_nowait() == "rearm" or rearm
        if self.operator is None:
            record = self.station.step(t, [msg for _, msg in arrived], peer_alive=net.peer_alive(), rearm=rearm)
        else:
            record = self.station.step(t, [msg for _, msg in arrived], peer_alive=net.peer_alive(), rearm=rearm,
                                       operator_inbox=net.drain_operator())  # fmt: skip
        offset = self._offset
        if offset is not None and self._raw_latency:
            self._promote_raw_latency(offset)
        for index, t_release in record.accepted:  # only samples the link took as new are timed
            lat = arrived[index][0] - t_release
            if offset is None:
                if len(self._raw_latency) < 100_000:
                    self._raw_latency.append(lat)
            else:
                self.latency.add((lat + offset) * 1e6)
                self.added.add((t - (t_release - offset)) * 1e6)
        if record.outbox:
            # Stamp the release when the sample really goes to the network (after this tick's
            # step), so one-way latency is the network's and the emulated delay error includes
            # what the sender's own tick adds.
            publish, auth = net.publish, self.auth
            now = self.clock()
            for m, d in zip(record.outbox, record.configured_delays, strict=True):
                released = max(now, m.t_sample)
                publish(
                    encode_state(
                        make_state(m.side, m.epoch, m.seq, m.t_sample, released, m.q, m.dq, m.mode, m.hold), auth
                    )
                )
                self.delay_error.add(((released - m.t_sample) - d) * 1e6)  # applied - configured
        if k % self.settings.trace_decimation == 0:
            rows = self._rows
            rows.append(record.row)
            if self.telemetry is not None:
                self.telemetry.append(record.row)
            if len(rows) >= self._chunk_rows:
                self._chunks.put(rows)
                self._rows = []
        coupling = self.station.coupling
        if coupling.mode != self._mode_seen:
            self._mode_changed(t, coupling)
        if self.operator is not None:
            self._feedback = (record.row, self.operator.state)
            if self.operator.state != self._operator_seen:
                self._operator_changed(t)
        if self._snapshot_wanted.is_set():
            self._snapshot_wanted.clear()
            link = merge_link_counters(coupling.link.stats(), net.counters())  # rx ints: read, never written here
            self._snapshot = LiveSnapshot(t, self.tick_stats.snapshot(), link, coupling.mode.label,
                                          self.latency.copy(), self._error_of(record.row), coupling.holds,
                                          coupling.link.epoch, None if self.operator is None else self.operator.state)  # fmt: skip

    def _mode_changed(self, t: float, coupling: Any) -> None:
        """Tick thread: push the coupling's new mode on the event queue."""
        old = None if self._mode_seen is None else self._mode_seen.label
        new = coupling.mode.label
        self._mode_seen = coupling.mode
        reason = mode_reason(old, new, coupling.last_hold_reason)
        latch = getattr(coupling, "latch", None)
        if new == "holding" and latch is not None and latch.latched:
            reason += f" (latched: re-arm with teleop-{self.side} --rearm)"
        self._mode_events.put(ModeChange(t, old, new, reason, coupling.link.epoch))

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
        i = self._err_index
        return math.nan if i is None else max(abs(row[i]), abs(row[i + 1]))

    def _promote_raw_latency(self, offset: float) -> None:
        for lat in self._raw_latency:
            self.latency.add((lat + offset) * 1e6)
        self._raw_latency = []

    # lifecycle ----------------------------------------------------------------------------
    def request_stop(self, reason: str) -> None:
        """Stop the run (any thread); the first reason given is the one reported."""
        with self._stop_lock:
            if not self.stop_event.is_set():
                self.exit_reason = reason
                self.stop_event.set()

    def request_rearm(self) -> None:
        """Re-arm after a reflex (any thread; SIGUSR1): the next tick releases the latch."""
        self.rearm_requests += 1
        self._commands.put("rearm")

    def live_snapshot(self) -> LiveSnapshot | None:
        """The tick thread's latest snapshot (any thread), and ask it for a fresh one."""
        self._snapshot_wanted.set()
        return self._snapshot

    @property
    def exit_code(self) -> int:
        """0 for a clean stop (duration or a signal), 1 when anything failed on the way."""
        clean = self.exit_reason in ("duration", "SIGINT", "SIGTERM")
        return EXIT_OK if clean and not self.failures else EXIT_FAILED

    def _startup(self, stack: contextlib.ExitStack) -> TickerThread:
        """Open everything (each registered on ``stack``, closed in reverse) and start the tick.

        Raises :class:`StartupError` (or ``OSError``) when something cannot be opened.
        """
        s = self.settings
        sys.setswitchinterval(s.switch_interval_us * 1e-6)
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, self.request_stop, sig.name)
            stack.callback(loop.remove_signal_handler, sig)
        stack.callback(signal.signal, signal.SIGUSR1, signal.SIG_IGN)  # after the handler goes: still ignored
        loop.add_signal_handler(signal.SIGUSR1, self.request_rearm)  # an operator's explicit re-arm
        stack.callback(loop.remove_signal_handler, signal.SIGUSR1)
        if self.telemetry is not None:
            stack.callback(self._close_quietly, self.telemetry.close, "the telemetry sink")
        if s.out:
            self.writer = ChunkedTraceWriter(Path(s.out) / f"{self.side}.npz", self.schema,
                                             meta={"t_origin": self.t_origin}, max_mb=s.max_disk_mb)  # fmt: skip
        net = StationTransport(self.transport, session=self.session, side=self.side, clock=self.clock,
                               epoch=self.epoch, clock_sync_hz=s.clock_sync_hz, inbox_capacity=s.inbox_capacity,
                               auth=self.auth, agreement=self.agreement, operator=self.operator is not None)  # fmt: skip
        stack.callback(self._close_quietly, net.close, "the transport")
        net.open()
        self.net = net
        gc.collect()
        gc.freeze()  # a full collection costs 9-15 ms with zenoh/rerun/numpy loaded (docs/BENCHMARKS.md)
        ticker = Ticker(self.period, spin_s=s.spin_us * 1e-6, clock=self.clock, sleep=self._sleep)
        # The remote's grid is shifted by half a period: a sample published at a tick arrives
        # ~0.3 ms later and is used at the peer's next tick, half a period on, not a whole one.
        phase = 0.5 * self.period if self.side == "remote" else 0.0
        now = self.clock()  # negative until the agreed origin: tick 0 is due at t = phase
        ticker.start(phase if now < 0.0 else math.ceil(now / self.period) * self.period + phase)
        # The tick stops on the grid at the duration, at the same station time as the peer:
        # neither side then ticks on after the other has gone (a spurious peer_dead hold).
        thread = TickerThread(ticker, self._on_tick, self.stop_event, self.tick_stats, name="tick", daemon=True,
                              until=s.duration or None)  # fmt: skip
        rss = self.proc.memory_info().rss / 2**20
        self.rss_mb = {"rss_start": rss, "rss_end": rss, "rss_max": rss}
        thread.start()
        stack.callback(self._stop_ticker, thread)
        stack.callback(self.console.close)
        if s.realtime.requested:  # after start-up: the tick runs, the transport is open
            self._apply_realtime(thread)
        return thread

    def _sleep(self, seconds: float) -> None:
        """The ticker's sleep: a long wait (before the agreed start) ends early on a stop."""
        if seconds > 0.05:
            self.stop_event.wait(seconds - 0.01)
            if self.stop_event.is_set():
                return
            seconds = 0.01
        time.sleep(seconds)

    def _apply_realtime(self, thread: TickerThread) -> None:
        """Supervisor: apply ``[station.realtime]`` to the tick and receiver threads, then lock
        memory; warn (one line each) where not allowed; report what took effect."""
        net = self.net
        report = realtime.apply(self.settings.realtime, tick_tid=thread.native_id,
                                receiver_tids=net.receiver_thread_ids() if net is not None else [])  # fmt: skip
        self.realtime_report = report
        if report["memory_locked"]:  # every mapped page is resident now: the run's RSS starts here
            rss = self.proc.memory_info().rss / 2**20
            self.rss_mb = {"rss_start": rss, "rss_end": rss, "rss_max": rss}
        for line in report["warnings"]:
            self.console.warning(f"{self.prog}: warning: {line}")
        self.console.event(f"{self.prog}: realtime {realtime.describe(report)}")

    def _close_quietly(self, close: Any, what: str) -> None:
        """Close a part on the way out; a failure is recorded (exit 1), never lets the summary go."""
        try:
            close()
        except Exception as exc:
            self.failures.append(f"closing {what} failed: {type(exc).__name__}: {exc}")

    def _stop_ticker(self, thread: TickerThread) -> None:
        """Stop and join the tick thread (idempotent: the shutdown and the exit stack both call it)."""
        self.stop_event.set()
        if not thread.is_alive():
            return
        thread.join(timeout=5.0)
        if thread.is_alive() and "the tick thread did not stop within 5 s" not in self.failures:
            self.failures.append("the tick thread did not stop within 5 s")

    async def _main_loop(self, thread: TickerThread) -> None:
        """Supervise until the run stops: clock offset for the tick, trace chunks, telemetry."""
        s = self.settings
        loop = asyncio.get_running_loop()
        net = self.net
        assert net is not None
        next_stats = time.perf_counter() + s.chunk_s
        live = _LiveSchedule(time.perf_counter(), self.status_every_s, feedback=self.operator is not None)
        while not self.stop_event.is_set():
            await asyncio.sleep(0.05)
            self._live(live, time.perf_counter())
            est = net.clock_estimate()
            if est is not None:
                self._offset = est[0]
            self._check_agreement(net.session_status())
            if net.lost:
                self.failures.append("the transport was lost (its subscriptions closed under the station)")
                self.request_stop("transport lost")
                break
            if not thread.is_alive():
                if thread.reached_until:
                    self.request_stop("duration")
                break
            while not self._chunks.empty():
                await loop.run_in_executor(None, self._write_rows, self._chunks.get())
            if time.perf_counter() >= next_stats:
                next_stats += s.chunk_s
                self._sample_rss()
                snap = self.live_snapshot()
                if self.telemetry is not None and snap is not None:
                    self.telemetry.append_stats(snap.t, snap.as_stats())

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

    def _live(self, live: _LiveSchedule, now: float) -> None:
        """Supervisor, every loop turn: events, status record and line, operator feedback."""
        self._say_events()
        if live.snapshot_soon(now):
            self._snapshot_wanted.set()  # fresh by the time it is due
        snap = self._snapshot
        fresh = snap is not None and self.clock() - snap.t < 2.0 * _LiveSchedule.LEAD_S
        if fresh and snap is not live.prev_record and live.record_due(now):
            assert snap is not None
            figures = status_figures(live.prev_record, snap)
            live.prev_record = snap
            self._publish_status(figures, snap)
        if fresh and snap is not live.prev_line and live.line_due(now):
            assert snap is not None
            figures = status_figures(live.prev_line, snap)
            live.prev_line = snap
            self.console.status(status_line(self.prog, figures))
        if live.feedback_due(now):
            self._publish_feedback()

    def _publish_status(self, figures: Mapping[str, Any], snap: LiveSnapshot) -> None:
        net = self.net
        if net is None:
            return
        rt = self.realtime_report
        tick = (rt or {}).get("tick") or {}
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

        def pair(name: str) -> list[float] | None:
            i = at[name]
            a, b = row[i], row[i + 1]
            return [a, b] if math.isfinite(a) and math.isfinite(b) else None

        doc = {"t": row[0], "mode": CouplingMode(int(row[at["mode_l"]])).label, "q": pair("q_l"),
               "tau": pair("tau_l"), "tau_h": pair("tau_h"), "setpoint": pair("setpoint"), "operator": state}  # fmt: skip
        try:
            net.publish_feedback(json.dumps(doc, separators=(",", ":")).encode())
        except TransportClosedError:
            pass

    def _shutdown(self, thread: TickerThread) -> None:
        """After the tick thread ended: its error, the last rows, the trace file."""
        self._stop_ticker(thread)
        self._say_events()
        if thread.reached_until:
            self.request_stop("duration")
            if self.tick_stats.ticks == 0:
                self.failures.append("the run ended before its first tick (the agreed start is past the duration)")
        if thread.error is not None:
            self.failures.append(f"the tick thread died: {type(thread.error).__name__}: {thread.error}")
            self.tracebacks.append(thread.traceback)
            if self.exit_reason in ("running", "duration"):
                self.exit_reason = "tick thread died"
        if self.net is not None:  # the last figures of the link, before it closes
            self._net_final = (self.net.clock_estimate(), self.net.counters())
            self._session_final = self.net.session_status()
            self._check_agreement(self._session_final)
        while not self._chunks.empty():
            self._write_rows(self._chunks.get())
        self._write_rows(self._rows)
        self._rows = []
        if self.writer is not None:
            try:
                self.writer.finalise()
            except OSError as exc:
                self.failures.append(f"cannot finish the trace {self.writer.base}: {exc.strerror or exc}")

    async def run(self) -> dict[str, Any]:
        """Start, supervise, stop; returns the summary (``exit_code`` inside).

        Raises :class:`StartupError` or ``OSError`` when it cannot start (nothing is left
        open). Runtime failures do not raise: they are in ``failures`` and the exit code.
        """
        cpu_start = self.proc.cpu_times()
        wall_start = time.perf_counter()
        with contextlib.ExitStack() as stack:
            thread = self._startup(stack)
            try:
                await self._main_loop(thread)
            finally:
                self._shutdown(thread)
        for problem in getattr(self.telemetry, "problems", ()):  # closed by now: its failures are final
            self.failures.append(problem)
        cpu_end = self.proc.cpu_times()
        wall = time.perf_counter() - wall_start
        self._sample_rss()
        cpu = 100.0 * ((cpu_end.user + cpu_end.system) - (cpu_start.user + cpu_start.system)) / max(wall, 1e-9)
        summary = self.summary(cpu_percent=cpu)
        if self.settings.out:
            path = Path(self.settings.out) / f"{self.side}.summary.json"
            try:
                path.write_text(json.dumps(summary, indent=2))
            except OSError as exc:
                self.failures.append(f"cannot write {path}: {exc.strerror or exc}")
                summary = summary | {"exit_code": self.exit_code, "failures": list(self.failures)}
        return summary

    def _telemetry_stats(self) -> dict[str, Any] | None:
        stats = getattr(self.telemetry, "stats", None)
        return stats() if callable(stats) else None

    def _sample_rss(self) -> None:
        rss = self.proc.memory_info().rss / 2**20
        self.rss_mb["rss_end"] = rss
        self.rss_mb["rss_max"] = max(self.rss_mb["rss_max"], rss)

    def _write_rows(self, rows: list[tuple[float, ...]]) -> None:
        """One trace chunk (main loop or its executor); a failed write is counted, control goes on."""
        if not rows or self.writer is None:
            return
        arrays = rows_to_arrays(self.schema, rows)
        arrays["t_scenario"] = arrays["t"].copy()
        arrays["t"] = arrays["t"] + self.t_origin
        try:
            self.writer.write_arrays(arrays)
        except OSError as exc:
            self.trace_write_errors += 1
            if self.trace_write_errors == 1:
                self.failures.append(f"cannot write the trace under {self.writer.dir}: {exc.strerror or exc}")

    def summary(self, *, cpu_percent: float) -> dict[str, Any]:
        """The per-station figures of ``summary.json`` (after the tick thread ended)."""
        ticks = self.tick_stats.summary()
        coupling = self.station.coupling.stats()
        est, counters = self._net_final
        link = merge_link_counters(coupling["link"], counters)
        session = self._session_final
        mismatch = list(session.get("mismatch") or [])
        heard = session.get("peer_agreement") is not None
        return {
            "side": self.side,
            "exit_reason": self.exit_reason,
            "exit_code": self.exit_code,
            "failures": list(self.failures),
            "ticks": ticks["ticks"],
            "rate_hz": ticks["rate_hz"],
            # deadlines passed per second (run + skipped): the grid's own rate, drift-free by construction
            "deadline_rate_hz": (ticks["ticks"] + ticks["missed_ticks"] - 1) / ticks["elapsed_s"]
            if ticks["elapsed_s"]
            else None,
            "missed_ticks": ticks["missed_ticks"],
            "lateness_us": ticks["lateness_us"],
            "step_cost_us": ticks["step_cost_us"],
            "link": link,
            "transport_latency_us": percentiles(self.latency),
            "added_latency_us": percentiles(self.added),
            "emulated_delay_error_us": percentiles(self.delay_error),
            "clock_offset_us": {
                "estimate": None if est is None else est[0] * 1e6,
                "uncertainty": None if est is None else est[1] * 1e6,
                "samples": counters.get("clock_samples", 0),
                "meaning": "peer clock minus own clock",
            },
            "coupling": {k: v for k, v in coupling.items() if k != "link"},
            "agreement": {
                "ok": (not mismatch and bool(session.get("peer_epoch"))) if heard else None,
                "mismatch": mismatch,
                "fields": list(AGREEMENT_FIELDS),
                "ours": self.agreement_values,
            },
            "auth": {
                "authenticated": self.auth.secure,
                "peer_adopted": bool(session.get("peer_epoch")),
                "peer_adopted_us": bool(session.get("peer_adopted_us")),
                "adopted_at_s": session.get("adopted_at_s"),  # station time (negative: before the start)
                "stale_peer_epochs": session.get("stale_epochs", 0),
                "handshake": session.get("handshake", {}),
                "clock": session.get("clock", {})
                | {"rejected_by_reason": counters.get("clock_rejected_by_reason", {})},
            },
            "safety_limits": effective_limits(self.scenario),
            "egress": coupling["egress"],
            "trace_write_errors": self.trace_write_errors,
            "rearm_requests": self.rearm_requests,
            "trace": None
            if self.writer is None
            else {
                "rows": self.writer.rows,
                "dropped_chunks": self.writer.dropped_chunks,
                "dropped_rows": self.writer.dropped_rows,
                "budget_mb": self.writer.max_mb,
            },
            "telemetry": self._telemetry_stats(),
            "memory_mb": dict(self.rss_mb),
            "cpu_percent": cpu_percent,
            "t_origin": self.t_origin,
            "epoch": self.epoch,
            "session": self.session,
            "scenario": self.scenario.name,
            "settings": asdict(self.settings),
            "realtime": self.realtime_report or {"requested": None, "warnings": []},
            "mode_changes": list(self.mode_changes),
            "operator": self.operator.stats() if self.operator is not None else {"source": "scripted"},
            "status_published": self.status_published,
        }


_HOST = socket.gethostname()


class _LiveSchedule:
    """When the supervisor next publishes the status record (every second), prints a status
    line (every ``line_every`` s, 0: never) and sends the operator feedback (20 Hz)."""

    RECORD_S = 1.0
    FEEDBACK_S = 0.05
    LEAD_S = 0.06  # ask the tick for a snapshot this long before it is due (the loop turns every 50 ms)

    def __init__(self, now: float, line_every: float, *, feedback: bool) -> None:
        self.next_record = now + self.RECORD_S
        self.line_every = line_every
        self.next_line = now + line_every if line_every > 0 else math.inf
        self.next_feedback = now if feedback else math.inf
        self.prev_record: LiveSnapshot | None = None
        self.prev_line: LiveSnapshot | None = None

    def snapshot_soon(self, now: float) -> bool:
        return now >= min(self.next_record, self.next_line) - self.LEAD_S

    @staticmethod
    def _advance(due: float, period: float, now: float) -> float:
        """The next due time after one at ``due``: a period on, or a period from now when late by more."""
        nxt = due + period
        return nxt if nxt > now else now + period

    def record_due(self, now: float) -> bool:
        if now < self.next_record:
            return False
        self.next_record = self._advance(self.next_record, self.RECORD_S, now)
        return True

    def line_due(self, now: float) -> bool:
        if now < self.next_line:
            return False
        self.next_line = self._advance(self.next_line, self.line_every, now)
        return True

    def feedback_due(self, now: float) -> bool:
        if now < self.next_feedback:
            return False
        self.next_feedback = self._advance(self.next_feedback, self.FEEDBACK_S, now)
        return True


# ------------------------------------------------------------------------------------------
# Command line
# ------------------------------------------------------------------------------------------

#: Flags that set a :class:`StationSettings` field: (flag, field).
SETTINGS_FLAGS = (
    ("--rate", "rate_hz"),
    ("--duration", "duration"),
    ("--out", "out"),
    ("--clock-offset", "clock_offset"),
    ("--viewer", "viewer"),
    ("--trace-decimation", "trace_decimation"),
    ("--max-disk", "max_disk_mb"),
)


def build_parser(side: str) -> argparse.ArgumentParser:
    peer = "remote" if side == "local" else "local"
    parser = argparse.ArgumentParser(
        prog=f"teleop-{side}",
        description=f"The {side} station daemon: runs its station at a fixed rate over Zenoh, "
        f"coupled to teleop-{peer}.",
        epilog="Exit status: 0 clean stop, 1 a failure while running, 2 bad configuration or a "
        "start-up error (one line on stderr; --debug adds the traceback). "
        f"Example: teleop-{side} --scenario paper-law2 --duration 20 --out out/{side}",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--scenario", default="paper-law2", help="scenario name (scenarios/NAME.toml) or path")
    parser.add_argument(
        "--station-config",
        default=None,
        help="TOML file with a [station] table over the scenario's (every field: scenarios/station-example.toml)",
    )
    parser.add_argument(
        "--rate", type=float, default=None, help="tick rate, 10-10000 Hz (scenario's [station], else 1000)"
    )
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        help="stop after S > 0 seconds of station time (default: until signalled)",
    )
    parser.add_argument("--out", default=None, help="directory for the trace and summary (created; must be writable)")
    parser.add_argument(
        "--start-at", type=float, default=None, help="agreed start on the monotonic clock (s), set by teleop-demo"
    )
    parser.add_argument(
        "--clock-offset", type=float, default=None, help="add S seconds to this station's clock (tests)"
    )
    parser.add_argument("--viewer", default=None, help="rerun viewer: none | save[=PATH] | spawn | connect=URL")
    parser.add_argument("--trace-decimation", type=int, default=None, help="keep every n-th tick in the trace (n >= 1)")
    parser.add_argument(
        "--max-disk",
        type=float,
        default=None,
        metavar="MB",
        help="disk budget of the trace, and of the saved recording (MiB each; oldest dropped first; default 2048)",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks with errors")
    parser.add_argument("--rearm", action="store_true",
                        help=f"re-arm the running teleop-{side} daemons on this host (of --session, if given) "
                        "after a safety reflex latched them (sends SIGUSR1), then exit")  # fmt: skip
    add_live_args(parser, side)
    add_transport_args(parser)
    add_security_args(parser)
    return parser


STATION_SUBTABLES = ("coupling", "safety")


def station_config_doc(path: str | None) -> Mapping[str, Any]:
    """The ``[station]`` table of a ``--station-config`` file (empty without one)."""
    if not path:
        return {}
    try:
        doc = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError("", f"{path}: {exc}") from exc
    check_keys(doc, {"station"}, "")
    return get_table(doc, "station", "")


def with_station_config(scenario: Scenario, station: Mapping[str, Any]) -> Scenario:
    """The scenario with a ``--station-config``'s ``[station.coupling]`` / ``[station.safety]``
    applied over its own, key by key, and checked (an unknown key is refused)."""
    from dataclasses import replace

    from teleop.shared.core.coupling import CouplingParams
    from teleop.shared.core.safety import SafetyParams

    merged = dict(scenario.station)
    for name in STATION_SUBTABLES:
        if name in station:
            merged[name] = dict(get_table(scenario.station, name, "station")) | dict(
                get_table(station, name, "station")
            )
    CouplingParams.from_config(get_table(merged, "coupling", "station"), "station.coupling")
    SafetyParams.from_config(get_table(merged, "safety", "station"), "station.safety")
    return replace(scenario, station=merged)


def add_live_args(parser: argparse.ArgumentParser, side: str) -> None:
    """Real-time scheduling, status lines and (local side) the operator's source."""
    g = parser.add_argument_group("real-time scheduling and live status")
    g.add_argument(
        "--rt-priority",
        default=None,
        metavar="N",
        help="run the tick thread SCHED_FIFO at priority N (1-99), the receiver at N-1 "
        "(needs root or CAP_SYS_NICE; a warning otherwise) [station.realtime] priority",
    )
    g.add_argument(
        "--cpu",
        default=None,
        metavar="LIST",
        help="pin the tick thread to these CPUs, e.g. 1 or 0,2-3 [station.realtime] cpus",
    )
    g.add_argument(
        "--lock-memory",
        action="store_true",
        default=None,
        help="mlockall after start-up (needs root or CAP_IPC_LOCK) [station.realtime] lock_memory",
    )
    g.add_argument(
        "--status-every",
        default=None,
        metavar="S",
        help="print a status line every S seconds (default: every second on a terminal, else only mode changes)",
    )
    if side == "local":
        g.add_argument(
            "--operator",
            default=None,
            metavar="SOURCE",
            help="scripted (the scenario's set-points) or zenoh (set-points on "
            "teleop/<session>/operator/setpoint, e.g. from teleop-operator) [station.operator] source",
        )


def _int_flag(value: str, flag: str) -> int:
    try:
        return int(value)
    except ValueError:
        raise UsageError(f"{flag} must be an integer, got {value!r}") from None


def _float_flag(value: str, flag: str) -> float:
    try:
        return float(value)
    except ValueError:
        raise UsageError(f"{flag} must be a number, got {value!r}") from None


def live_settings_from_args(args: argparse.Namespace, settings: StationSettings) -> StationSettings:
    """``--rt-priority``, ``--cpu``, ``--lock-memory``, ``--status-every``, ``--operator`` over ``settings``."""
    from dataclasses import replace

    from teleop.shared.runtime.cli import check_number

    rt = settings.realtime
    if getattr(args, "rt_priority", None) is not None:
        n = _int_flag(args.rt_priority, "--rt-priority")
        lo, hi = realtime.PRIORITY_RANGE
        if not lo <= n <= hi:
            raise UsageError(f"--rt-priority must be {lo}-{hi} (a SCHED_FIFO priority), got {n}")
        rt = replace(rt, priority=n)
    if getattr(args, "cpu", None) is not None:
        try:
            rt = replace(rt, cpus=realtime.parse_cpu_list(args.cpu, "--cpu"))
        except ConfigError as exc:
            raise UsageError(f"--cpu {args.cpu}: {exc.reason}") from exc
    if getattr(args, "lock_memory", None):
        rt = replace(rt, lock_memory=True)
    settings = replace(settings, realtime=rt)
    if getattr(args, "status_every", None) is not None:
        every = _float_flag(args.status_every, "--status-every")
        check_number(every, "--status-every", low=0.0, low_open=True, high=3600.0)
        settings = replace(settings, status_every=every)
    source = getattr(args, "operator", None)
    if source is not None:
        if source not in OPERATOR_SOURCES:
            raise UsageError(f"--operator must be one of {', '.join(OPERATOR_SOURCES)}, got {source!r}")
        settings = replace(settings, operator=replace(settings.operator, source=source))
    return settings


def settings_from_args(args: argparse.Namespace, scenario: Scenario) -> StationSettings:
    """Scenario ``[station]``, then ``--station-config``, then flags (each overrides the last).

    Every value is validated (a flag's error names the flag); ``--out`` must be writable.
    """
    settings = StationSettings.from_config(scenario.station, "station")
    if args.station_config:
        settings = StationSettings.from_config(station_config_doc(args.station_config), "station", settings)
    for flag, name in SETTINGS_FLAGS:
        value = getattr(args, flag[2:].replace("-", "_"))
        if value is None:
            continue
        if name == "duration" and value <= 0:
            raise UsageError(f"--duration must be > 0 s, got {value:g} (leave it out to run until signalled)")
        try:
            settings = StationSettings.from_config({name: value}, "", settings)
        except ConfigError as exc:
            raise UsageError(f"{flag} {exc.reason}") from exc
    settings = live_settings_from_args(args, settings)
    if settings.out:
        writable_dir(settings.out, "--out")
    kind, _, target = settings.viewer.partition("=")
    if kind.strip() == "save" and target.strip():
        path = Path(target.strip())
        writable_dir(path.parent if path.suffix == ".rrd" else path, "--viewer save")
    return settings


def check_start_at(start_at: float, duration: float, *, lead_max: float = 60.0) -> None:
    """``--start-at`` (monotonic s) must be finite, at most ``lead_max`` ahead, and leave a run."""
    now = time.perf_counter()
    if not math.isfinite(start_at):
        raise UsageError(f"--start-at must be a finite time on the monotonic clock, got {start_at}")
    if start_at > now + lead_max:
        raise UsageError(f"--start-at {start_at:.3f} is {start_at - now:.0f} s ahead (at most {lead_max:g} s; "
                         "it is on the monotonic clock, time.perf_counter(), not wall-clock time)")  # fmt: skip
    if duration and start_at + duration <= now:
        raise UsageError(
            f"--start-at {start_at:.3f} with --duration {duration:g} ended {now - start_at - duration:.1f} s ago"
        )


def rearm_running(side: str, session: str | None) -> int:
    """SIGUSR1 to every running ``teleop-<side>`` daemon of this host (of ``session``, if given)."""
    me = os.getpid()
    found = []
    for proc in psutil.process_iter(["pid", "cmdline"]):
        cmd = proc.info.get("cmdline") or []
        if proc.info["pid"] == me or "--rearm" in cmd:
            continue
        is_side = f"{side}_station" in cmd or any(Path(c).name == f"teleop-{side}" for c in cmd[:2])
        if not is_side or (session is not None and not _has_session(cmd, session)):
            continue
        try:
            proc.send_signal(signal.SIGUSR1)
            found.append(proc.info["pid"])
        except psutil.Error:
            continue
    if not found:
        raise UsageError(
            f"no running teleop-{side} daemon" + (f" of session {session}" if session else "") + " on this host"
        )
    print(f"teleop-{side}: re-arm sent to pid {', '.join(map(str, found))}", flush=True)
    return EXIT_OK


def _has_session(cmd: list[str], session: str) -> bool:
    return (
        any(a == "--session" and b == session for a, b in zip(cmd, cmd[1:], strict=False))
        or f"--session={session}" in cmd
    )


def main_for(side: str, station_cls: Any, argv: list[str] | None = None) -> int:
    """Entry point of ``teleop-<side>`` (the side's ``__main__`` hands over its station class).

    Exit 0 on a clean stop, 1 on a failure while running, 2 on a bad configuration or a
    start-up error (:mod:`teleop.shared.runtime.cli`).
    """
    prog = f"teleop-{side}"
    signal.signal(signal.SIGUSR1, signal.SIG_IGN)  # a re-arm before the handler is up must not kill the station
    debug = wants_debug(argv)
    args = build_parser(side).parse_args(argv)
    result: dict[str, Any] = {}

    def body() -> int:
        if args.rearm:
            return rearm_running(side, args.session)
        scenario = with_station_config(load_scenario(args.scenario), station_config_doc(args.station_config))
        settings = settings_from_args(args, scenario)
        config = transport_from_args(args, side)
        if args.start_at is not None:
            check_start_at(args.start_at, settings.duration)
        if settings.viewer != "none":
            from teleop.shared.runtime.telemetry import parse_viewer

            try:
                parse_viewer(settings.viewer)  # a bad --viewer is named before the key is looked at
            except ValueError as exc:
                raise UsageError(str(exc)) from exc
        auth = auth_from_args(args, config.session, prog=prog)
        daemon = StationDaemon(station_cls, scenario, settings, Transport(config), session=config.session,
                               start_at=args.start_at, console=Console(), auth=auth)  # fmt: skip
        if settings.viewer != "none":  # last: nothing after it can fail before run() owns it
            from teleop.shared.runtime.telemetry import make_sink

            try:
                daemon.telemetry = make_sink(
                    side, config.session, scenario, settings, schema=station_cls.schema_for(scenario.dof)
                )
            except ValueError as exc:  # a bad --viewer value, named in the message
                raise UsageError(str(exc)) from exc
        summary = asyncio.run(daemon.run())
        result.update(summary)
        for line in daemon.failures:
            if line not in daemon.said:  # said when it happened
                fail_line(prog, line)
        if debug:
            for tb in daemon.tracebacks:
                sys.stderr.write(tb)
        return daemon.exit_code

    code = run_command(prog, body, debug=debug)
    if result:
        print(json.dumps({"side": side, "exit_reason": result["exit_reason"], "ticks": result["ticks"],
                          "exit_code": code}), flush=True)  # fmt: skip
    sys.stdout.flush()
    sys.stderr.flush()
    # Everything is written and the session closed. Leave without interpreter finalisation:
    # a receiver thread still blocked inside Zenoh's recv() at that point aborts the process
    # ("FATAL: exception not rethrown"), which would turn a clean stop into exit code -6.
    os._exit(code)
