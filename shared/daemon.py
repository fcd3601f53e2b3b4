"""The station daemon: a sans-I/O station under a real clock, over Zenoh, with traces.

Both ``teleop-local`` and ``teleop-remote`` are this runner with a different side. Threads:

* **tick thread** (:mod:`shared.pacing`): absolute deadlines on the monotonic clock, sleep
  then spin; per tick it drains the peer-state inbox, calls ``station.step``, publishes what
  the egress delay line releases, and appends the trace row. Nothing else.
* **receiver thread**: blocks on the Zenoh subscriber, stamps each sample's arrival time and
  hands ``(t_arrival, bytes)`` to a bounded deque the tick drains (the Zenoh callback itself
  runs no Python). The arrival stamp gives the transport latency; the tick's use gives the
  added latency.
* **clock thread**: NTP-style ping-pong with the peer on its own key, outside the delay
  emulation (:mod:`shared.clock`), so one-way figures can be corrected across hosts.
* **asyncio main loop**: supervision, signals (SIGINT/SIGTERM -> graceful stop), trace chunks
  written every second, status, telemetry stats.

Station time ``t`` (s) is the scenario's time: ``clock() - t_origin`` where ``clock`` is
``time.perf_counter`` (CLOCK_MONOTONIC, shared by processes on one host) plus an injectable
offset, and ``t_origin`` is the agreed start (``--start-at``, or this process's start).
Traces store absolute station time (``t_origin + t``) in ``t``, scenario time in ``t_scenario``.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import gc
import json
import math
import os
import signal
import sys
import threading
import time
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import psutil

from shared.clock import ClockSample, OffsetEstimator
from shared.config import ConfigError, check_keys, get_float, get_int, get_str, get_table
from shared.histogram import Histogram
from shared.pacing import Ticker, TickerThread, TickStats
from shared.scenario import Scenario, load_scenario
from shared.security import add_security_args, transport_from_args
from shared.trace import ChunkedTraceWriter, rows_to_arrays
from shared.transport import (
    Transport,
    TransportConfig,
    add_transport_args,
    clock_key,
    liveliness_key,
    state_key,
)
from shared.wire import (
    PING,
    PONG,
    ClockMsg,
    DecodeError,
    StateMsg,
    decode,
    encode_clock,
    encode_state,
    make_state,
    new_epoch,
)

SIDE_CODES = {"local": 0, "remote": 1}


@dataclass(frozen=True, slots=True)
class StationSettings:
    """Run-time settings of one daemon (``[station]`` of the scenario or ``--station-config``).

    Attributes:
        rate_hz: tick rate (Hz); the plant step is 1 / rate_hz.
        spin_us: busy-wait before each deadline (us).
        duration: stop after this many seconds of station time (s); 0 runs until signalled.
        out: directory for ``<side>.npz``, its chunks and ``<side>.summary.json`` ("" = none).
        trace_decimation: keep every n-th tick in the trace (1 = all).
        chunk_s: seconds of trace per chunk file (s).
        clock_offset: added to this station's clock (s): an injectable skew for tests.
        clock_sync_hz: ping rate of the clock-offset exchange (Hz).
        inbox_capacity: bounded receive queue (messages); the oldest are dropped beyond it.
        viewer: rerun viewer spec (``none``, ``save[=PATH]``, ``spawn``, ``connect=URL``).
        switch_interval_us: the interpreter's GIL switch interval (us); small so the tick
            thread gets the GIL soon after waking.
    """

    rate_hz: float = 1000.0
    spin_us: float = 100.0
    duration: float = 0.0
    out: str = ""
    trace_decimation: int = 1
    chunk_s: float = 1.0
    clock_offset: float = 0.0
    clock_sync_hz: float = 20.0
    inbox_capacity: int = 256
    viewer: str = "none"
    switch_interval_us: float = 200.0

    @classmethod
    def from_config(cls, table: Mapping[str, Any], where: str, base: StationSettings | None = None) -> StationSettings:
        """Parse a ``[station]`` table over ``base`` (defaults when None); ``coupling`` is skipped."""
        b = base or cls()
        names = {f for f in cls.__dataclass_fields__}
        check_keys(table, names | {"coupling"}, where)
        return cls(
            rate_hz=get_float(table, "rate_hz", where, default=b.rate_hz, min_value=1.0, max_value=10000.0),
            spin_us=get_float(table, "spin_us", where, default=b.spin_us, min_value=0.0, max_value=10000.0),
            duration=get_float(table, "duration", where, default=b.duration, min_value=0.0),
            out=get_str(table, "out", where, default=b.out),
            trace_decimation=get_int(table, "trace_decimation", where, default=b.trace_decimation, min_value=1),
            chunk_s=get_float(table, "chunk_s", where, default=b.chunk_s, min_value=0.05),
            clock_offset=get_float(table, "clock_offset", where, default=b.clock_offset),
            clock_sync_hz=get_float(table, "clock_sync_hz", where, default=b.clock_sync_hz, min_value=0.1, max_value=1000.0),
            inbox_capacity=get_int(table, "inbox_capacity", where, default=b.inbox_capacity, min_value=1),
            viewer=get_str(table, "viewer", where, default=b.viewer),
            switch_interval_us=get_float(table, "switch_interval_us", where, default=b.switch_interval_us, min_value=10.0),
        )


class StampedInbox:
    """A receiver thread blocking on a Zenoh subscriber; the tick drains ``(t_arrival, bytes)``.

    The deque is bounded (``capacity``): when the tick falls behind, the oldest samples go,
    and are counted in ``overflow``.
    """

    def __init__(self, session: Any, key: str, clock: Callable[[], float], capacity: int) -> None:
        import zenoh

        self._queue: collections.deque[tuple[float, bytes]] = collections.deque(maxlen=capacity)
        self._sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(4 * capacity))
        self._clock = clock
        self.received = 0
        self.overflow = 0
        self._stop = False
        self._thread = threading.Thread(target=self._run, name=f"rx:{key}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        recv, clock, queue = self._sub.recv, self._clock, self._queue
        cap = queue.maxlen or 0
        while not self._stop:
            try:
                sample = recv()
            except Exception:  # the subscriber was undeclared or the session closed
                return
            t = clock()
            if len(queue) >= cap:
                self.overflow += 1
            queue.append((t, sample.payload.to_bytes()))
            self.received += 1

    def drain(self) -> list[tuple[float, bytes]]:
        queue = self._queue
        out = []
        while queue:
            out.append(queue.popleft())
        return out

    def close(self) -> None:
        self._stop = True
        try:
            self._sub.undeclare()
        except Exception:
            pass
        self._thread.join(timeout=1.0)


class ClockSync:
    """Both sides ping each other and answer the other's pings (symmetric NTP exchange).

    ``estimator`` holds offset samples ``peer_clock - own_clock`` (s).
    """

    def __init__(self, session: Any, side: str, session_name: str, clock: Callable[[], float], *, epoch: int, rate_hz: float) -> None:
        import zenoh

        peer = "remote" if side == "local" else "local"
        self.side_code = SIDE_CODES[side]
        self.epoch = epoch
        self.clock = clock
        self.period = 1.0 / rate_hz
        self.estimator = OffsetEstimator(window=64, keep=8)
        self._estimator_lock = threading.Lock()  # added to by the receiver thread, read by the main loop
        self.samples = 0
        self.rejected = 0
        self._pub = session.declare_publisher(
            clock_key(session_name, side), congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME, express=True,
        )
        self._sub = session.declare_subscriber(clock_key(session_name, peer), zenoh.handlers.FifoChannel(256))
        self._seq = 0
        self._stop = threading.Event()
        self._rx = threading.Thread(target=self._receive, name="clock-rx", daemon=True)
        self._tx = threading.Thread(target=self._ping, name="clock-tx", daemon=True)
        self._rx.start()
        self._tx.start()

    def _ping(self) -> None:
        while not self._stop.wait(self.period):
            t0 = self.clock()
            if t0 < 0.0:  # station time starts at the agreed origin; the wire refuses t < 0
                continue
            self._seq += 1
            msg = ClockMsg(PING, self.side_code, self.epoch, self._seq, t0, 0.0, 0.0)
            try:
                self._pub.put(encode_clock(msg))
            except Exception:  # the session closed under us
                return

    def _receive(self) -> None:
        recv = self._sub.recv
        while not self._stop.is_set():
            try:
                sample = recv()
            except Exception:
                return
            t_arrival = self.clock()
            try:
                msg = decode(sample.payload.to_bytes())
            except DecodeError:
                self.rejected += 1
                continue
            if not isinstance(msg, ClockMsg) or msg.side == self.side_code:
                self.rejected += 1
                continue
            if msg.kind == PING and t_arrival >= 0.0:
                pong = ClockMsg(PONG, self.side_code, self.epoch, msg.seq, msg.t0, t_arrival, self.clock())
                try:
                    self._pub.put(encode_clock(pong))
                except Exception:
                    return
            elif msg.kind == PONG and msg.epoch != self.epoch:
                with self._estimator_lock:
                    self.estimator.add(ClockSample(msg.t0, msg.t1, msg.t2, t_arrival))
                self.samples += 1

    def estimate(self) -> tuple[float, float] | None:
        """(offset peer - own, uncertainty) in seconds, or None before any sample."""
        with self._estimator_lock:  # iterating the deque while the receiver appends raises RuntimeError
            return self.estimator.estimate()

    def close(self) -> None:
        self._stop.set()
        for obj in (self._sub, self._pub):
            try:
                obj.undeclare()
            except Exception:
                pass
        self._rx.join(timeout=1.0)
        self._tx.join(timeout=1.0)


def make_station(side: str, scenario: Scenario, *, epoch: int, dt: float) -> Any:
    """The sans-I/O station of ``side`` (imported here so shared/ does not import the stations at load)."""
    if side == "local":
        from local_station.station import LocalStation

        return LocalStation.from_scenario(scenario, epoch=epoch, dt=dt)
    from remote_station.station import RemoteStation

    return RemoteStation.from_scenario(scenario, epoch=epoch, dt=dt)


def percentiles_us(values: Histogram) -> dict[str, float | None]:
    return {k: values.percentile(p) for k, p in (("p50", 50.0), ("p99", 99.0), ("p999", 99.9))} | {"max": values.max}


class StationDaemon:
    """One station process: tick thread, receiver, clock sync, trace, supervision."""

    def __init__(
        self,
        side: str,
        scenario: Scenario,
        settings: StationSettings,
        transport: TransportConfig,
        *,
        start_at: float | None = None,
        telemetry: Any = None,
    ) -> None:
        self.side = side
        self.peer = "remote" if side == "local" else "local"
        self.scenario = scenario
        self.settings = settings
        self.transport_config = transport
        self.offset = settings.clock_offset
        self.t_origin = time.perf_counter() + 0.5 if start_at is None else start_at
        self.period = 1.0 / settings.rate_hz
        self.epoch = new_epoch()
        self.station = make_station(side, scenario, epoch=self.epoch, dt=self.period)
        self.tick_stats = TickStats()
        self.latency = Histogram()  # transport latency, arrival - release, offset-corrected (us)
        self.added = Histogram()  # added latency: the tick that uses a sample minus its release (us)
        self.delay_error = Histogram(signed=True)  # applied - configured emulated delay (us)
        self.rows: list[tuple[float, ...]] = []
        self.stop_event = threading.Event()
        self.telemetry = telemetry
        self._offset_now = 0.0  # latest peer-minus-own clock offset estimate (s)
        self._raw_latency: list[float] = []  # before the first clock estimate (s)
        self.rss_mb = {"rss_start": math.nan, "rss_end": math.nan, "rss_max": math.nan}
        self.proc = psutil.Process()
        self.exit_reason = "running"

    # time ---------------------------------------------------------------------------------
    def clock(self) -> float:
        """Station time (s): monotonic clock plus injected offset, minus the agreed origin."""
        return time.perf_counter() + self.offset - self.t_origin

    # tick ---------------------------------------------------------------------------------
    def _tick(self, k: int, deadline: float) -> None:
        t = deadline  # the ticker runs on station time already
        if self.settings.duration and t >= self.settings.duration:
            # Stop on the grid, at the same station time as the peer: neither side then ticks
            # on after the other has gone (which would record a spurious peer_dead hold).
            self.request_stop("duration")
            return
        station = self.station
        msgs: list[StateMsg] = []
        admit = station.coupling.admit
        offset = self._offset_now
        for t_arr, payload in self.inbox.drain():
            msg = admit(payload)  # decoded and checked; rejections counted
            if msg is None:
                continue
            lat = t_arr - (msg.t_release - offset)
            if self._have_offset:
                self.latency.add(lat * 1e6)
                self.added.add((t - (msg.t_release - offset)) * 1e6)
            elif len(self._raw_latency) < 100_000:
                self._raw_latency.append(lat)
            msgs.append(msg)
        out = station.step(t, msgs)
        if out:
            # Stamp the release when the sample really goes to the network (after this tick's
            # step), so one-way latency is the network's and the emulated delay error includes
            # what the sender's own tick adds.
            put = self.publisher.put
            now = self.clock()
            configured = station.coupling.last_configured_delays
            for m, d in zip(out, configured, strict=True):
                released = max(now, m.t_sample)
                put(encode_state(make_state(m.side, m.epoch, m.seq, m.t_sample, released, m.q, m.dq)))
                self.delay_error.add(((released - m.t_sample) - d) * 1e6)  # applied - configured
        if k % self.settings.trace_decimation == 0:
            self.rows.append(station.row)
            if self.telemetry is not None:
                self.telemetry.append(station.row)

    # lifecycle ----------------------------------------------------------------------------
    def request_stop(self, reason: str) -> None:
        if not self.stop_event.is_set():
            self.exit_reason = reason
            self.stop_event.set()

    async def run(self) -> dict[str, Any]:
        s = self.settings
        sys.setswitchinterval(s.switch_interval_us * 1e-6)
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, self.request_stop, sig.name)
        self.transport = Transport(self.transport_config)
        self.transport.open()
        session = self.transport.session
        name = self.transport_config.session
        self.publisher = self.transport.publisher(state_key(name, self.side))
        self.inbox = StampedInbox(session, state_key(name, self.peer), self.clock, s.inbox_capacity)
        self.token = self.transport.declare_token(liveliness_key(name, self.side))
        self.peer_alive = self.transport.watch_liveliness(liveliness_key(name, self.peer))
        watch_task = asyncio.create_task(self._watch_peer())  # liveliness -> coupling (2nd dead-peer signal)
        self.clock_sync = ClockSync(session, self.side, name, self.clock, epoch=self.epoch, rate_hz=s.clock_sync_hz)
        self._have_offset = False
        writer = None
        if s.out:
            out = Path(s.out)
            out.mkdir(parents=True, exist_ok=True)
            writer = ChunkedTraceWriter(out / f"{self.side}.npz", self.station.schema, meta={"t_origin": self.t_origin})
        gc.collect()
        gc.freeze()  # FIELD_NOTES: a full collection costs 9-15 ms with zenoh/rerun/numpy loaded
        ticker = Ticker(self.period, spin_s=s.spin_us * 1e-6, clock=self.clock)
        # The remote's grid is shifted by half a period: a sample published at a tick arrives
        # ~0.3 ms later and is used at the peer's next tick, half a period on, not a whole one.
        phase = 0.5 * self.period if self.side == "remote" else 0.0
        now = self.clock()  # negative until the agreed origin: tick 0 is due at t = phase
        ticker.start(phase if now < 0.0 else math.ceil(now / self.period) * self.period + phase)
        thread = TickerThread(ticker, self._tick, self.stop_event, self.tick_stats, name="tick", daemon=True)
        rss_start = self.proc.memory_info().rss / 2**20
        self.rss_mb = {"rss_start": rss_start, "rss_end": rss_start, "rss_max": rss_start}
        thread.start()
        cpu_start = self.proc.cpu_times()
        wall_start = time.perf_counter()
        last_chunk = time.perf_counter()
        try:
            while not self.stop_event.is_set():
                await asyncio.sleep(0.05)
                now = self.clock()
                est = self.clock_sync.estimate()
                if est is not None:
                    self._offset_now = est[0]
                    if not self._have_offset:
                        self._promote_raw_latency(est[0])
                        self._have_offset = True
                if s.duration and now >= s.duration:
                    self.request_stop("duration")
                if not thread.is_alive():
                    self.request_stop(f"tick thread ended: {thread.error!r}")
                if time.perf_counter() - last_chunk >= s.chunk_s:
                    last_chunk = time.perf_counter()
                    self._sample_rss()
                    if writer is not None:
                        rows, self.rows = self.rows, []
                        await loop.run_in_executor(None, self._write_chunk, writer, rows)
                    else:
                        self.rows = self.rows[-10_000:]
                    if self.telemetry is not None:
                        self.telemetry.append_stats(now, self._live_stats())
        finally:
            self.stop_event.set()
            watch_task.cancel()
            thread.join(timeout=2.0)
            cpu_end = self.proc.cpu_times()
            wall = time.perf_counter() - wall_start
            self._sample_rss()
            summary = self.summary(cpu_percent=100.0 * ((cpu_end.user + cpu_end.system) - (cpu_start.user + cpu_start.system)) / max(wall, 1e-9))
            if writer is not None:
                self._write_chunk(writer, self.rows)
                self.rows = []
                writer.finalise()
                (Path(s.out) / f"{self.side}.summary.json").write_text(json.dumps(summary, indent=2))
            self.clock_sync.close()
            self.inbox.close()
            self.token.undeclare()
            if self.telemetry is not None:
                self.telemetry.close()
            self.transport.close()
        return summary

    async def _watch_peer(self, period: float = 0.005) -> None:
        """Poll the peer's liveliness token (asyncio loop, not the tick) into ``coupling.peer_alive``.

        Only a token that was seen and then vanished counts as a dead peer: before the first
        sighting the watchdog on message arrival decides alone (a network or access rule that
        hides tokens must not keep the stations from coupling).
        """
        coupling = self.station.coupling
        seen = False
        while not self.stop_event.is_set():
            alive = self.peer_alive.alive
            seen = seen or alive
            coupling.peer_alive = alive or not seen
            await asyncio.sleep(period)

    def _sample_rss(self) -> None:
        rss = self.proc.memory_info().rss / 2**20
        self.rss_mb["rss_end"] = rss
        self.rss_mb["rss_max"] = max(self.rss_mb["rss_max"], rss)

    def _promote_raw_latency(self, offset: float) -> None:
        for lat in self._raw_latency:
            self.latency.add((lat + offset) * 1e6)
        self._raw_latency = []

    def _write_chunk(self, writer: ChunkedTraceWriter, rows: list[tuple[float, ...]]) -> None:
        if not rows:
            return
        arrays = rows_to_arrays(self.station.schema, rows)
        arrays["t_scenario"] = arrays["t"].copy()
        arrays["t"] = arrays["t"] + self.t_origin
        writer.write_arrays(arrays)

    def _live_stats(self) -> dict[str, float]:
        link = self.station.coupling.link
        return {
            "lateness_p99_us": float(self.tick_stats.summary()["lateness_us"]["p99"] or 0.0),
            "missed_ticks": float(self.tick_stats.missed_ticks),
            "received": float(link.received),
            "lost": float(link.lost),
            "rejected": float(link.rejected),
            "reordered": float(link.reordered),
        }

    def summary(self, *, cpu_percent: float) -> dict[str, Any]:
        """The per-station figures of ``summary.json`` (see tools/demo.py for the schema)."""
        ticks = self.tick_stats.summary()
        link = self.station.coupling.link.stats()
        est = self.clock_sync.estimate()
        coupling = self.station.coupling.stats()
        return {
            "side": self.side,
            "exit_reason": self.exit_reason,
            "ticks": ticks["ticks"],
            "rate_hz": ticks["rate_hz"],
            # deadlines passed per second (run + skipped): the grid's own rate, drift-free by construction
            "deadline_rate_hz": (ticks["ticks"] + ticks["missed_ticks"] - 1) / ticks["elapsed_s"] if ticks["elapsed_s"] else None,
            "missed_ticks": ticks["missed_ticks"],
            "lateness_us": ticks["lateness_us"],
            "step_cost_us": ticks["step_cost_us"],
            "link": link | {"inbox_overflow": self.inbox.overflow},
            "transport_latency_us": percentiles_us(self.latency),
            "added_latency_us": percentiles_us(self.added),
            "emulated_delay_error_us": percentiles_us(self.delay_error),
            "clock_offset_us": {
                "estimate": None if est is None else est[0] * 1e6,
                "uncertainty": None if est is None else est[1] * 1e6,
                "samples": self.clock_sync.samples,
                "meaning": "peer clock minus own clock",
            },
            "coupling": {k: v for k, v in coupling.items() if k != "link"},
            "egress": coupling["egress"],
            "memory_mb": dict(self.rss_mb),
            "cpu_percent": cpu_percent,
            "t_origin": self.t_origin,
            "epoch": self.epoch,
            "settings": asdict(self.settings),
        }


# ------------------------------------------------------------------------------------------
# Command line
# ------------------------------------------------------------------------------------------


def build_parser(side: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=f"teleop-{side}",
        description=f"The {side} station daemon: runs its station at a fixed rate over Zenoh.",
    )
    parser.add_argument("--scenario", default="paper-law2", help="scenario name (scenarios/NAME.toml) or path")
    parser.add_argument("--station-config", default=None, help="TOML file with a [station] table over the scenario's (every field: scenarios/station-example.toml)")
    parser.add_argument("--rate", type=float, default=None, help="tick rate (Hz)")
    parser.add_argument("--duration", type=float, default=None, help="stop after S seconds of station time (0: until signalled)")
    parser.add_argument("--out", default=None, help="directory for the trace and summary")
    parser.add_argument("--start-at", type=float, default=None, help="agreed start on the monotonic clock (s), set by teleop-demo")
    parser.add_argument("--clock-offset", type=float, default=None, help="add S seconds to this station's clock (tests)")
    parser.add_argument("--viewer", default=None, help="rerun viewer: none | save[=PATH] | spawn | connect=URL")
    parser.add_argument("--trace-decimation", type=int, default=None, help="keep every n-th tick in the trace")
    add_transport_args(parser)
    add_security_args(parser)
    return parser


def apply_station_config(scenario: Scenario, path: str | os.PathLike[str] | None) -> Scenario:
    """The scenario with the ``[station]`` table of ``path`` (``--station-config``) over its own,
    key by key, ``[station.coupling]`` included; both are validated here (errors name the
    field and the file). See ``scenarios/station-example.toml`` for every field."""
    if not path:
        return scenario
    from shared.coupling import CouplingParams

    try:
        doc = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError("", f"{path}: {exc}") from exc
    try:
        check_keys(doc, {"station"}, "")
        table = get_table(doc, "station", "")
        coupling = dict(get_table(scenario.station, "coupling", "station")) | dict(get_table(table, "coupling", "station"))
        merged = dict(scenario.station) | dict(table) | ({"coupling": coupling} if coupling else {})
        StationSettings.from_config(merged, "station")
        CouplingParams.from_config(coupling, "station.coupling")
    except ConfigError as exc:
        raise ConfigError(exc.field, f"{exc.reason} (in {path})") from exc
    return replace(scenario, station=merged)


def settings_from_args(args: argparse.Namespace, scenario: Scenario) -> StationSettings:
    """Scenario ``[station]`` (with ``--station-config`` applied by :func:`apply_station_config`),
    then flags (each overrides the last)."""
    settings = StationSettings.from_config(scenario.station, "station")
    flags = {
        "rate_hz": args.rate,
        "duration": args.duration,
        "out": args.out,
        "clock_offset": args.clock_offset,
        "viewer": args.viewer,
        "trace_decimation": args.trace_decimation,
    }
    return replace(settings, **{k: v for k, v in flags.items() if v is not None})


def main_for(side: str, argv: list[str] | None = None) -> int:
    """Entry point of ``teleop-<side>``: exit 0 on a clean stop, 2 on a bad configuration."""
    parser = build_parser(side)
    args = parser.parse_args(argv)
    try:
        scenario = apply_station_config(load_scenario(args.scenario), args.station_config)
        settings = settings_from_args(args, scenario)
        transport = transport_from_args(args, side)
        telemetry = None
        if settings.viewer != "none":
            from shared.telemetry import make_sink

            telemetry = make_sink(side, transport.session, scenario, settings)
    except (ConfigError, ValueError) as exc:
        print(f"teleop-{side}: bad configuration: {exc}", file=sys.stderr)
        return 2
    daemon = StationDaemon(side, scenario, settings, transport, start_at=args.start_at, telemetry=telemetry)
    summary = asyncio.run(daemon.run())
    print(json.dumps({"side": side, "exit_reason": summary["exit_reason"], "ticks": summary["ticks"]}), flush=True)
    sys.stderr.flush()
    # Everything is written and the session closed. Leave without interpreter finalisation:
    # a receiver thread still blocked inside Zenoh's recv() at that point aborts the process
    # ("FATAL: exception not rethrown"), which would turn a clean stop into exit code -6.
    os._exit(0)

