# Over 600 lines on purpose: one thread (the asyncio supervisor) owns all of it; splitting it spells its state twice.
"""The station daemon: a sans-I/O station under a real clock, over an injected transport.

Both ``teleop-local`` and ``teleop-remote`` are this runner, handed their station class by their
``__main__``. Its parts: this module (the supervisor: lifecycle, trace, live status, summary,
:func:`main_for`; one module, as one thread owns all of it), :mod:`~teleop.shared.runtime.daemon_tick`
(the tick thread's work), :mod:`~teleop.shared.runtime.daemon_cli` (the command line, :class:`StationSettings`).
Threads and who owns what: :class:`StationDaemon`, docs/ARCHITECTURE.md; everything is opened in
one ``ExitStack`` and closed in reverse on every path. Exit codes (:mod:`teleop.shared.runtime.cli`):
0 clean stop, 1 a failure while running (said at the end), 2 bad configuration or start-up error.

Station time ``t`` (s) is ``time.perf_counter() + offset - t_origin``: ``t_origin`` is the agreed
start (``--start-at``, or ``--start-at-file``'s once both daemons are ready; one passed before the
tick could start is said once, ``late_start_s``), or this process's own (0.5 s after it is built,
later if its start-up took longer). Traces store ``t_origin + t`` in ``t``, ``t`` in ``t_scenario``.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import itertools
import json
import math
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import psutil
from teleop.shared.config import ConfigError
from teleop.shared.core.compiled_station import CompiledStation, station_schema
from teleop.shared.core.coupling import CouplingMode, effective_limits
from teleop.shared.core.operator_input import ExternalOperator, SetpointGate
from teleop.shared.core.ros2_operator import Ros2SetpointGate
from teleop.shared.core.scenario import Scenario, load_scenario
from teleop.shared.core.trace import ChunkedTraceWriter, rows_to_arrays
from teleop.shared.histogram import percentiles
from teleop.shared.protocol.handshake import agreement_for, describe_agreement
from teleop.shared.protocol.wire import AGREEMENT_FIELDS, Authenticator, new_epoch
from teleop.shared.runtime import realtime
from teleop.shared.runtime.cli import EXIT_FAILED, EXIT_OK, UsageError, fail_line, run_command, wants_debug
from teleop.shared.runtime.daemon_cli import (
    StationSettings,
    build_parser,
    check_start_at,
    rearm_running,
    settings_from_args,
    station_config_doc,
    wait_for_start,
    with_station_config,
)
from teleop.shared.runtime.daemon_tick import LiveSnapshot, TickWork, merge_link_counters
from teleop.shared.runtime.early_signals import defer_stop, stop_pending, take_pending_stop
from teleop.shared.runtime.keys import auth_from_args
from teleop.shared.runtime.pacing import Ticker, TickerThread
from teleop.shared.runtime.ros2_publisher import OperatorFeed, Ros2Sink, ros2_settings_from_args, with_ros2
from teleop.shared.runtime.security import transport_from_args
from teleop.shared.runtime.station_transport import StationTransport
from teleop.shared.runtime.status import (
    Console,
    NullWriter,
    encode_status,
    mode_change_line,
    status_figures,
    status_line,
    status_record,
)
from teleop.shared.runtime.tick_sources import GcPauses, ThreadCounters
from teleop.shared.runtime.transport.interface import TransportClosedError, TransportLike, operator_key
from teleop.shared.runtime.transport.zenoh_transport import Transport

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


class StationDaemon(TickWork):
    """One station process: the station under a real clock, its transport, trace and telemetry.

    The ``side``'s station (``station_factory``: :class:`CompiledStation` or one like it) is built here with the daemon's epoch and
    period; ``transport`` is unopened (Zenoh, or the tests' in-memory hub), opened and closed here;
    ``start_at`` is the agreed start on the monotonic clock (s; None: 0.5 s from now); ``telemetry``
    a sink (``append(row)``, ``append_stats(t, stats)``, ``close()``) or None; ``console`` where the
    live lines go (None: nowhere); ``auth`` the pair's authenticator (:mod:`teleop.shared.runtime.keys`).

    Thread ownership (nothing else is shared):

    * **tick thread** (:class:`~teleop.shared.runtime.daemon_tick.TickWork`): the station, the tick
      statistics and latency histograms, the trace rows being filled; it hands over full chunks
      (``_chunks``), mode changes (``_mode_events``), a :class:`LiveSnapshot` when asked
      (``_snapshot_wanted``) and the operator's ``_feedback`` (immutable, one reference each).
    * **asyncio main loop** (the supervisor: the methods here): the lifecycle, trace writer, summary,
      ``failures`` / ``said``, console, ``mode_changes``, status and feedback publishing (on its
      :class:`LiveSchedule`), ``realtime_report``; it publishes the
      clock offset for the tick as one immutable float (``_offset``) and reads the tick thread's
      objects only after that thread has ended.
    * ``exit_reason`` is set once, by whoever stops the run first, under ``_stop_lock``.
    """

    def __init__(
        self,
        side: str,
        scenario: Scenario,
        settings: StationSettings,
        transport: TransportLike,
        *,
        session: str,
        start_at: float | None = None,
        telemetry: Any = None,
        console: Console | None = None,
        auth: Authenticator,
        station_factory: Callable[..., CompiledStation] = CompiledStation,
    ) -> None:
        self.side = side
        self.peer = "remote" if self.side == "local" else "local"
        self.scenario = scenario
        self.settings = settings
        self.transport = transport
        self.session = session
        self.offset = settings.clock_offset
        self.t_origin = time.perf_counter() + 0.5 if start_at is None else start_at
        self.own_origin = start_at is None  # this process's own choice: nobody else keeps it
        self.period = 1.0 / settings.rate_hz
        self.epoch = new_epoch()
        self.auth = auth
        self.agreement = agreement_for(scenario, rate_hz=settings.rate_hz, time_origin=start_at)
        self.agreement_values = describe_agreement(scenario, rate_hz=settings.rate_hz, time_origin=start_at)
        self.said: set[str] = set()  # failure lines already printed while running
        self._mismatch_said: tuple[str, ...] = ()
        # the station: one compiled step a tick (its state, as its arrays, the tick thread's)
        self.station = station_factory(scenario, side, epoch=self.epoch, dt=self.period)
        self.schema = self.station.schema  # its columns are n wide (n = the scenario's joints)
        self.telemetry = telemetry
        self.stop_event = threading.Event()
        self._stop_lock = threading.Lock()
        self.exit_reason = "running"
        self.failures: list[str] = []  # runtime failures (exit 1), one line each; main loop only
        self.tracebacks: list[str] = []
        TickWork.__init__(self, settings)  # the tick thread's state and the hand-over points
        # supervisor's
        self.net: StationTransport | None = None
        self.writer: ChunkedTraceWriter | None = None
        self.trace_write_errors = 0
        self.rearm_requests = 0
        self._net_final: tuple[tuple[float, float] | None, dict[str, Any]] = (None, {})
        self._session_final: dict[str, Any] = {}
        self.rss_mb = {"rss_start": math.nan, "rss_end": math.nan, "rss_max": math.nan}
        self.late_start_s = 0.0  # how long after the agreed start the tick began (s); set at start-up
        self.gc_pauses: GcPauses | None = None  # set at start-up (tick_sources: who owns what)
        self.tick_counters: ThreadCounters | None = None
        self.proc = psutil.Process()
        # the live status, real time and the external operator (owners: see the class doc)
        self.prog = f"teleop-{self.side}"
        self.console = console if console is not None else Console(NullWriter(), NullWriter(), tty=False)
        self.mode_changes: list[dict[str, Any]] = []  # supervisor's
        self.status_published = 0
        self.realtime_report: dict[str, Any] | None = None
        self._wall_start = time.perf_counter()
        starts = itertools.accumulate((width for _, width in self.schema), initial=0)
        self._row_at = {name: i for (name, _), i in zip(self.schema, starts, strict=False)}
        self._err_index = self._row_at.get(f"e_{self.side[0]}")
        self.operator: ExternalOperator | None = None
        self.operator_feed: OperatorFeed | None = None  # --operator ros2: the Ros2Sink's subscriptions fill it
        if settings.operator.source in ("zenoh", "ros2"):
            if self.side != "local":
                raise ConfigError(
                    "station.operator.source", f"the {self.side} station has no operator; only teleop-local takes one"
                )
            arms = {"remote": scenario.remote.arm, "local": scenario.local.arm}
            gate = SetpointGate(settings.operator, arms, auth=auth.derived("operator"),
                                key_expr=operator_key(session, "setpoint"), q0=scenario.local.q0)  # fmt: skip
            if settings.operator.source == "ros2":  # over mutual TLS only (main_for refuses it otherwise)
                gate = Ros2SetpointGate(settings.operator, arms, q0=scenario.local.q0)
                self.operator_feed = OperatorFeed("ros2:operator")
            self.operator = ExternalOperator(settings.operator, gate)
            self.station.use_external_operator(self.operator)

    # time ---------------------------------------------------------------------------------
    def clock(self) -> float:
        """Station time (s): monotonic clock plus injected offset, minus the agreed origin."""
        return time.perf_counter() + self.clock_base()

    def clock_base(self) -> float:
        """Station time minus ``time.perf_counter()`` (s), one snapshot (any thread): the receivers
        derive every time of one message from one snapshot, so the origin moving at start-up cannot
        put them on two clocks (issue 25's race: t2 before t1, negative, a dead receiver)."""
        return self.offset - self.t_origin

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
        """Open everything (each registered on ``stack``, closed in reverse) and start the tick."""
        s = self.settings
        sys.setswitchinterval(s.switch_interval_us * 1e-6)
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, self.request_stop, sig.name)
            stack.callback(loop.remove_signal_handler, sig)
        stack.callback(signal.signal, signal.SIGUSR1, signal.SIG_IGN)  # after the handler goes: still ignored
        loop.add_signal_handler(signal.SIGUSR1, self.request_rearm)  # an operator's explicit re-arm
        stack.callback(loop.remove_signal_handler, signal.SIGUSR1)
        early = take_pending_stop()  # a SIGTERM while main_for was starting (early_signals.defer_stop)
        if early is not None:
            self.console.warning(f"{self.prog}: {early} while starting: stopping before the first tick")
            self.request_stop(early)
        if self.telemetry is not None:
            stack.callback(self._close_quietly, self.telemetry.close, "the telemetry sink")
        if s.out:
            self.writer = ChunkedTraceWriter(Path(s.out) / f"{self.side}.npz", self.schema,
                                             meta={"t_origin": self.t_origin}, max_mb=s.max_disk_mb)  # fmt: skip
        net = StationTransport(self.transport, session=self.session, side=self.side, base=self.clock_base,
                               epoch=self.epoch, clock_sync_hz=s.clock_sync_hz, inbox_capacity=s.inbox_capacity,
                               auth=self.auth, agreement=self.agreement,
                               operator=None if self.operator is None else self.operator.gate,
                               operator_feed=self.operator_feed, receive=s.receive)  # fmt: skip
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
        if now > 0.0 and self.own_origin:  # a start-up slower than the 0.5 s this process gave itself
            self.t_origin += now + 0.01  # its own origin moves: tick 0 is 10 ms from now, not late
            now = self.clock()
        ticker.start(phase if now < 0.0 else math.ceil(now / self.period) * self.period + phase)
        self.late_start_s = max(0.0, now)
        if now > 0.0:  # the start-up took longer than the lead: station time begins later, said once
            self.console.warning(f"{self.prog}: warning: ready {now:.2f} s after the agreed start: "
                                 f"station time begins at {now:.2f} s, not 0; give the pair a longer lead")  # fmt: skip
        # The tick stops on the grid at the duration, at the same station time as the peer:
        # neither side then ticks on after the other has gone (a spurious peer_dead hold).
        thread = TickerThread(
            ticker, self._on_tick, self.stop_event, self.tick_stats, name="tick", until=s.duration or None
        )
        self._sample_rss(reset=True)
        self.gc_pauses = GcPauses(thread.name)
        self.gc_pauses.install()
        stack.callback(self.gc_pauses.remove)
        thread.start()
        self.tick_counters = ThreadCounters(thread.native_id)
        self.tick_counters.sample()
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
            self._sample_rss(reset=True)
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
        live = LiveSchedule(time.perf_counter(), self.status_every_s, feedback=self.operator is not None)
        while not self.stop_event.is_set():
            await asyncio.sleep(0.05)
            self._live(live, time.perf_counter())
            est = net.clock_estimate()
            self._offset = None if est is None else est[0]  # None again after the peer restarted
            self._check_agreement(net.session_status())
            if net.lost:
                self.failures.append("the transport was lost (its subscriptions closed under the station)")
                self.request_stop("transport lost")
                break
            if (failure := net.failure) is not None:  # the tick holds and stops publishing already
                self.failures.append(failure)
                self.request_stop("receiver stopped")
                break
            if not thread.is_alive():
                if thread.reached_until:
                    self.request_stop("duration")
                break
            while not self._chunks.empty():
                chunk = self._chunks.get()
                await loop.run_in_executor(None, self._write_rows, chunk)
                self._free_chunks.put(chunk)  # written (copied into arrays): the tick may fill it again
            if time.perf_counter() >= next_stats:
                next_stats += s.chunk_s
                self._sample_rss()
                if self.tick_counters is not None:
                    self.tick_counters.sample()
                snap = self.live_snapshot()
                if self.telemetry is not None and snap is not None:
                    self.telemetry.append_stats(snap.t, snap.as_stats())

    def _shutdown(self, thread: TickerThread) -> None:
        """After the tick thread ended: its error, the last rows, the trace file."""
        if self.tick_counters is not None:
            self.tick_counters.sample()  # the last reading while the thread may still be there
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
            failure = self.net.failure
            if failure is not None and failure not in self.failures:  # it stopped during the last turn
                self.failures.append(failure)
            self._net_final = (self.net.clock_estimate(), self.net.counters())
            self._session_final = self.net.session_status()
            self._check_agreement(self._session_final)
        while not self._chunks.empty():
            self._write_rows(self._chunks.get())
        self._write_rows(self._rows[: self._filled])  # the tick thread has ended: its last chunk, as far as filled
        self._filled = 0
        if self.writer is not None:
            try:
                self.writer.finalise()
            except OSError as exc:
                self.failures.append(f"cannot finish the trace {self.writer.base}: {exc.strerror or exc}")

    async def run(self) -> dict[str, Any]:
        """Start, supervise, stop; the summary (``exit_code`` inside). Raises :class:`StartupError`
        or ``OSError`` when it cannot start (nothing left open); runtime failures go to ``failures``."""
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

    # live status (supervisor) ----------------------------------------------------------------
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
                                   "age_guard": snap.link.get("age_guard"),
                                   "dropped": {k: {n: v for n, v in r.items() if n in ("ring_dropped", "shed")}
                                               for k, r in snap.link.get("receivers", {}).items()},
                                   "peer_epoch": None if snap.peer_epoch is None else f"{snap.peer_epoch:016x}",
                                   "scheduling": f"{tick.get('policy')} {tick.get('priority')}" if tick else "default",
                                   "pid": os.getpid(), "host": _HOST, "via": net.via()})  # fmt: skip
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

    def _sample_rss(self, *, reset: bool = False) -> None:
        """This process's RSS now (MiB) into ``rss_mb``; ``reset``: the run's figures start here."""
        rss = self.proc.memory_info().rss / 2**20
        start, top = (rss, rss) if reset else (self.rss_mb["rss_start"], max(self.rss_mb["rss_max"], rss))
        self.rss_mb = {"rss_start": start, "rss_end": rss, "rss_max": top}

    def _write_rows(self, rows: np.ndarray) -> None:
        """One trace chunk (main loop or its executor); a failed write is counted, control goes on."""
        if not len(rows) or self.writer is None:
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
        coupling = self.station.stats()
        est, counters = self._net_final
        link = merge_link_counters(coupling["link"], counters, self.age_guard.stats())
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
            "telemetry": self.telemetry.stats() if callable(getattr(self.telemetry, "stats", None)) else None,
            "memory_mb": dict(self.rss_mb),
            "cpu_percent": cpu_percent,
            # what can hold the tick up: collections (by thread) and the tick thread's faults and preemptions
            "gc": self.gc_pauses.summary() if self.gc_pauses is not None else {},
            "tick_thread": self.tick_counters.delta() if self.tick_counters is not None else {},
            "t_origin": self.t_origin,
            "late_start_s": self.late_start_s,  # ready this long after the agreed start (s; 0: on time)
            "epoch": self.epoch,
            "session": self.session,
            "scenario": self.scenario.name,
            "settings": asdict(self.settings),
            "realtime": self.realtime_report or {"requested": None, "warnings": []},
            "mode_changes": list(self.mode_changes),
            "operator": self.operator.stats() if self.operator is not None else {"source": "scripted"},
            "status_published": self.status_published,
        }


def main_for(side: str, argv: list[str] | None = None, *,
             station_factory: Callable[..., CompiledStation] = CompiledStation) -> int:  # fmt: skip
    """Entry point of ``teleop-<side>`` (the side's ``__main__`` hands over how its station is built)."""
    prog = f"teleop-{side}"
    defer_stop()  # a SIGTERM before run() installs its handler: recorded, the daemon stops before its first tick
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
        if args.start_at is not None and args.start_at_file is not None:
            raise UsageError("give --start-at or --start-at-file, not both")
        if args.start_at is not None:
            check_start_at(args.start_at, settings.duration)
        if settings.viewer != "none":
            from teleop.shared.runtime.telemetry.viewer import parse_viewer

            try:
                parse_viewer(settings.viewer)  # a bad --viewer is named before the key is looked at
            except ValueError as exc:
                raise UsageError(str(exc)) from exc
        if settings.operator.source == "zenoh" and getattr(args, "insecure", False) and not config.enable_mtls:
            raise UsageError("--operator zenoh needs the pair key (--key-file: set-points must carry the operator key's "
                             "MAC, teleop-keys --derive operator) or mutual TLS (--tls-dir): refusing unauthenticated "
                             "set-points")  # fmt: skip
        ros2 = ros2_settings_from_args(args, settings.rate_hz, config, side)  # None without --ros2
        if settings.operator.source == "ros2" and (ros2 is None or ros2.tls is None):
            raise UsageError("--operator ros2 needs --ros2-tls-dir: ROS 2 messages carry no MAC, so set-points are taken "
                             "only over mutual TLS to the ROS router (--ros2 DOMAIN --ros2-router tls/HOST:PORT "
                             "--ros2-tls-dir DIR)")  # fmt: skip
        auth = auth_from_args(args, config.session, prog=prog)
        start_at = args.start_at
        if args.start_at_file is not None:  # started up: say so, and wait for the pair's agreed start
            start_at = wait_for_start(Path(args.start_at_file), side, stop_pending=stop_pending)
            if start_at is None:
                print(f"{prog}: stopped by SIGTERM while waiting for the agreed start", file=sys.stderr, flush=True)
                return EXIT_OK
            check_start_at(start_at, settings.duration, flag=f"the start in --start-at-file {args.start_at_file}")
        daemon = StationDaemon(side, scenario, settings, Transport(config), session=config.session,
                               station_factory=station_factory,
                               start_at=start_at, console=Console(), auth=auth)  # fmt: skip
        if settings.viewer != "none":  # last: nothing after it can fail before run() owns it
            from teleop.shared.runtime.telemetry.worker import make_sink

            try:
                daemon.telemetry = make_sink(
                    side, config.session, scenario, settings, schema=station_schema(side, scenario.dof)
                )
            except ValueError as exc:  # a bad --viewer value, named in the message
                raise UsageError(str(exc)) from exc
        if ros2 is not None:  # its own thread and Zenoh session; closed with the telemetry
            schema = station_schema(side, scenario.dof)
            ros = Ros2Sink(side, config.session, schema, ros2, operator=daemon.operator_feed)
            daemon.telemetry = with_ros2(daemon.telemetry, ros.start())
        summary = asyncio.run(daemon.run())
        defer_stop()  # run() removed its handler (SIG_DFL again): a late SIGTERM must not turn the exit into -15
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
    if modules_out := os.environ.get("TELEOP_DEBUG_MODULES"):  # a debug hook: what this process imported
        with contextlib.suppress(OSError):  # (tests/test_station_memory.py), written as it ends
            Path(modules_out).write_text("\n".join(sorted(sys.modules)) + "\n")
    sys.stdout.flush()
    sys.stderr.flush()
    # Everything is written and the session closed. Leave without interpreter finalisation:
    # a receiver thread still blocked inside Zenoh's recv() at that point aborts the process
    # ("FATAL: exception not rethrown"), which would turn a clean stop into exit code -6.
    os._exit(code)
