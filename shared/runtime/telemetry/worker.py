"""The daemons' sink: :class:`ProcessSink` and its worker process, both ends of one pipe.

:class:`ProcessSink` keeps rerun out of the station's process: its flusher packs the rows and
writes them to a worker (``python -m teleop.shared.runtime.telemetry --worker``, under
SCHED_IDLE) that runs a thread-less :class:`.sinks.RerunSink`; it also keeps the worker's memory
and the save files within budget (rotation). The pipe protocol and the costs: docs/TELEMETRY.md.

Threads
    The tick thread calls ``append`` (a deque append, or in ``inline`` mode the pack-and-write
    itself); the flusher thread owns the pipe, the worker's ``Popen`` and the rotation state;
    ``close`` joins the flusher before it touches them. The worker is single-threaded.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import struct
import subprocess
import sys
import time
from collections.abc import Callable, Collection, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from teleop.shared.core.trace import Schema, flat_width
from teleop.shared.runtime.telemetry.encoder import SideEncoder
from teleop.shared.runtime.telemetry.layout import LIVE_SERIES, Scenario, flatten_stats
from teleop.shared.runtime.telemetry.sinks import BufferedSink, RerunSink, discard
from teleop.shared.runtime.telemetry.viewer import ViewerSpec, disable_analytics, parse_viewer

DEFAULT_SEGMENT_MB = 256.0  # MiB: a save file beyond this is closed and a new segment begun
DEFAULT_WORKER_MB = 400.0  # MiB: a worker whose memory passes this is replaced by a fresh one
DEFAULT_MAX_DISK_MB = 1024.0  # MiB: one station's save files (all segments) beyond this lose the oldest
ROTATION_CHECK_S = 2.0  # s: how often the flusher looks at the worker's memory and the segment's size
WORKER_MODULE = "teleop.shared.runtime.telemetry"  # python -m WORKER_MODULE --worker: a worker (__main__)

FRAME = struct.Struct("<cI")  # kind, payload length
ROWS, STATS = b"R", b"S"


def sink_from_header(h: Mapping[str, Any]) -> RerunSink:
    """The worker's thread-less :class:`.sinks.RerunSink` from its header line (``ProcessSink._header``)."""
    origin, bounds, series = h["origin"], h["bounds"], h["series"]
    return RerunSink(
        h["side"],
        h["session"],
        tuple((str(name), int(width)) for name, width in h["schema"]),
        viewer=parse_viewer(h["viewer"]),
        lengths=[float(v) for v in h["lengths"]],
        wall_x=h["wall_x"],
        draw_hz=h["draw_hz"],
        origin=tuple(origin) if origin is not None else None,
        bounds=((bounds[0][0], bounds[0][1]), (bounds[1][0], bounds[1][1])) if bounds is not None else None,
        series=frozenset(series) if series is not None else None,
        background=False,
    )


def _read_exact(stream: Any, n: int) -> bytes:
    out = bytearray()
    while len(out) < n:
        chunk = stream.read(n - len(out))
        if not chunk:
            raise EOFError
        out += chunk
    return bytes(out)


def read_frame(stream: Any) -> tuple[bytes, bytes]:
    """The next (kind, payload) of the pipe; raises EOFError at its end."""
    kind, length = FRAME.unpack(_read_exact(stream, FRAME.size))
    return kind, _read_exact(stream, length)


class ProcessSink(BufferedSink):
    """:class:`RerunSink` in a worker process, so rerun never runs in the station's process.

    The tick's side is the same (``append`` is the deque's append); the flusher thread only packs
    the rows and writes them to the worker's stdin. The worker ignores SIGINT and finishes the
    recording when its stdin closes (:meth:`close`, or this process dying). ``inline=True``: no
    thread at all; ``append`` queues the row and, once ``flush_interval`` of station time has
    passed, packs the queued rows and writes them without blocking (beyond ``max_backlog``
    bytes rows are dropped, counted in ``dropped_rows``). ``segment_mb``, ``worker_mb`` and
    ``max_disk_mb`` (MiB) bound a save file, the worker's memory and all segments on disk
    (:meth:`_maybe_rotate`). Other arguments as :class:`RerunSink`, plus ``python`` (the
    worker's interpreter). Costs of both modes: docs/TELEMETRY.md.
    """

    def __init__(
        self,
        side: str,
        session: str,
        schema: Schema,
        *,
        viewer: ViewerSpec,
        lengths: Sequence[float],
        wall_x: float | None,
        flush_interval: float = 0.03,
        draw_hz: float = 30.0,
        origin: tuple[float, float] | None = None,
        out_dir: str | os.PathLike[str] | None = None,
        bounds: tuple[tuple[float, float], tuple[float, float]] | None = None,
        max_buffer: int = 60_000,
        series: Collection[str] | None = LIVE_SERIES,
        inline: bool = False,
        max_backlog: int = 16 << 20,
        python: str | None = None,
        warn: Callable[[str], None] | None = None,
        segment_mb: float = DEFAULT_SEGMENT_MB,
        worker_mb: float = DEFAULT_WORKER_MB,
        max_disk_mb: float = DEFAULT_MAX_DISK_MB,
    ) -> None:
        super().__init__(side, session, schema, flush_interval=flush_interval, max_buffer=max_buffer, warn=warn)
        self.viewer = viewer.resolve(side=side, out_dir=out_dir, warn=self._warn)
        self.proc: subprocess.Popen[bytes] | None = None
        self._python = python
        self.segment_mb, self.worker_mb, self.max_disk_mb = segment_mb, worker_mb, max_disk_mb
        self.segments: list[Path] = []  # the save files written, oldest first (kept ones)
        self.dropped_segments = 0
        self.rotations = 0
        self.worker_rss_max_mb = 0.0
        self._next_check = time.perf_counter() + ROTATION_CHECK_S
        self._row_struct = struct.Struct("<" + "d" * self.width)
        self.inline = inline
        self.max_backlog = max_backlog
        self.dropped_rows = 0
        self._backlog = bytearray()
        self._t_pump = -math.inf
        if self.viewer.kind == "none":
            return
        SideEncoder(side, schema, lengths=lengths, wall_x=wall_x, draw_hz=draw_hz)  # fail here, not in the worker
        disable_analytics()
        self._header = {  # JSON: what the worker's RerunSink is made of (the viewer is added by _spawn)
            "side": side,
            "session": session,
            "schema": schema,
            "lengths": [float(v) for v in lengths],
            "wall_x": wall_x,
            "origin": origin,
            "bounds": bounds,
            "draw_hz": draw_hz,
            "series": sorted(series) if series is not None else None,
        }
        try:
            self._spawn(self.viewer)
        except OSError as exc:
            self._warn(f"teleop: could not start the {side} telemetry worker ({exc}); telemetry is off")
            self._finish()
            return
        if inline:
            os.set_blocking(self._fd, False)
            self._open = True
            self.append = self._append_inline
        else:
            self._start()

    def _spawn(self, viewer: ViewerSpec) -> None:
        """Start a worker writing to ``viewer`` (the header names it); raises ``OSError``."""
        self.proc = subprocess.Popen(  # the installed package: no PYTHONPATH, no working directory assumed
            [self._python or sys.executable, "-m", WORKER_MODULE, "--worker"],
            stdin=subprocess.PIPE,
        )
        assert self.proc.stdin is not None
        self._fd = self.proc.stdin.fileno()
        with contextlib.suppress(OSError, AttributeError):  # a 1 MiB pipe: ~6 s of rows at 1 kHz
            import fcntl

            fcntl.fcntl(self._fd, getattr(fcntl, "F_SETPIPE_SZ", 1031), 1 << 20)
        self._write(json.dumps(self._header | {"viewer": str(viewer)}).encode() + b"\n")
        if viewer.kind == "save" and viewer.path is not None:
            self.segments.append(viewer.path)

    def _maybe_rotate(self) -> None:
        """Flusher thread, every few seconds: a worker over ``worker_mb`` of memory, or a save file over
        ``segment_mb``, is replaced by a fresh worker writing a new segment (``<side>.001.rrd``, ...);
        beyond ``max_disk_mb`` the oldest segments go. A new process is the only reliable bound on
        rerun's memory (docs/TELEMETRY.md). Not in inline mode (the tick writes there)."""
        now = time.perf_counter()
        if self.inline or now < self._next_check or self.proc is None:
            return
        self._next_check = now + ROTATION_CHECK_S
        import psutil

        try:
            rss = psutil.Process(self.proc.pid).memory_info().rss / 2**20
        except psutil.Error:
            return
        self.worker_rss_max_mb = max(self.worker_rss_max_mb, rss)
        size = _file_mb(self.segments[-1]) if self.segments else 0.0
        if rss < self.worker_mb and size < self.segment_mb:
            return
        if self.segments and size == 0.0:  # the worker has written nothing yet: let it start first
            return
        viewer = self.viewer
        if viewer.kind == "save" and viewer.path is not None:
            base = self.segments[0]
            viewer = ViewerSpec("save", path=base.with_name(f"{base.stem}.{self.rotations + 1:03d}.rrd"))
        self._finish()
        try:
            self._spawn(viewer)
        except OSError as exc:
            self._warn(f"teleop: could not restart the {self.side} telemetry worker ({exc}); telemetry is off")
            self._open = False
            self.append = discard
            return
        self.rotations += 1
        while len(self.segments) > 1 and sum(_file_mb(p) for p in self.segments) > self.max_disk_mb:
            oldest = self.segments.pop(0)
            with contextlib.suppress(OSError):
                oldest.unlink()
            self.dropped_segments += 1

    def stats(self) -> dict[str, Any]:
        """What the sink did (JSON-ready): rows, files, rotations, the worker's peak memory."""
        return {
            "rows_sent": self.rows_sent,
            "dropped_rows": self.dropped_rows,
            "segments": [str(p) for p in self.segments],
            "rotations": self.rotations,
            "dropped_segments": self.dropped_segments,
            "worker_rss_max_mb": self.worker_rss_max_mb,
            "budget_mb": {"segment": self.segment_mb, "worker": self.worker_mb, "disk": self.max_disk_mb},
        }

    def _append_inline(self, row: tuple[float, ...]) -> None:
        """The tick's ``append`` in inline mode: queue, and every flush interval, pack and write."""
        self._rows.append(row)
        try:
            t = row[0]
        except IndexError:  # an empty row (a station before its first step): dropped by flush
            return
        if t - self._t_pump >= self.flush_interval or t < self._t_pump:
            self._t_pump = t
            self.flush()

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[os.write(self._fd, view) :]

    def _send(self, rows: list[tuple[float, ...]], stats: list[tuple[float, Mapping[str, Any]]]) -> None:
        parts = []
        if rows:
            pack = self._row_struct.pack  # 7 us for 30 rows (array('d', chain(...)) takes 22)
            payload = b"".join([pack(*r) for r in rows])
            parts += [FRAME.pack(ROWS, len(payload)), payload]
        if stats:  # their numeric leaves, flattened
            payload = json.dumps([[t, flatten_stats(d)] for t, d in stats]).encode()
            parts += [FRAME.pack(STATS, len(payload)), payload]
        try:
            if self.inline:
                self._push(b"".join(parts), len(rows))
            else:
                self._write(b"".join(parts))
                self._maybe_rotate()
        except OSError as exc:  # the worker died: stop feeding it
            self._open = False
            self.append = discard
            code = self.proc.poll() if self.proc is not None else None
            raise RuntimeError(f"the telemetry worker is gone (exit code {code}): {exc}") from exc

    def _push(self, data: bytes, n_rows: int) -> None:
        """Non-blocking: queue ``data`` behind the backlog (or drop it when the backlog is full)
        and write as much of the backlog as the pipe takes now."""
        backlog = self._backlog
        if len(backlog) + len(data) > self.max_backlog:
            self.dropped_rows += n_rows
            self.rows_sent -= n_rows
        else:
            backlog += data
        if backlog:
            try:
                written = os.write(self._fd, backlog)
            except BlockingIOError:
                return
            del backlog[:written]

    def _finish(self) -> None:
        proc, self.proc = self.proc, None
        if proc is None:
            return
        if self._backlog:  # the rows the pipe did not take yet: now blocking
            with contextlib.suppress(OSError):
                os.set_blocking(self._fd, True)
                self._write(bytes(self._backlog))
            self._backlog.clear()
        with contextlib.suppress(OSError):
            assert proc.stdin is not None
            proc.stdin.close()
        try:
            code = proc.wait(timeout=60.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            code = proc.wait()
        if code != 0:
            self._warn(f"teleop: the {self.side} telemetry worker exited with code {code}")
            self.problems.append(f"the {self.side} telemetry worker exited with code {code} (see its lines above)")


def _file_mb(path: Path) -> float:
    try:
        return path.stat().st_size / 2**20
    except OSError:
        return 0.0


def _lower_priority() -> None:
    """Run the worker on spare CPU only: SCHED_IDLE on Linux (it never preempts the station's
    tick when the station's write wakes it; measured: without it a tick that writes waited
    ~0.1-0.5 ms for the CPU), else the lowest nice level."""
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))  # type: ignore[attr-defined, unused-ignore]
    except (AttributeError, OSError):
        with contextlib.suppress(AttributeError, OSError):
            os.nice(19)


def main() -> int:
    """The :class:`ProcessSink` worker (``--worker``): a header line, then frames on stdin, until EOF."""
    import signal

    if sys.argv[1:] != ["--worker"]:
        print(f"usage: python -m {WORKER_MODULE} --worker  (the ProcessSink worker; reads stdin)", file=sys.stderr)
        return 2
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the parent closes us
    _lower_priority()
    stream = sys.stdin.buffer
    sink = sink_from_header(json.loads(stream.readline()))
    width = flat_width(sink.schema)
    try:
        while True:
            try:
                kind, payload = read_frame(stream)
            except EOFError:
                break
            if not sink.enabled:
                continue  # keep draining so the station never blocks on a full pipe
            if kind == ROWS:
                block = np.frombuffer(payload, dtype="<f8").reshape(-1, width)
                sink.send_block(block)
                sink.rows_sent += len(block)
            elif kind == STATS:
                sink.send_block(None, [(float(t), d) for t, d in json.loads(payload)])
    finally:
        sink.close()
    return 0


def make_sink(
    side: str, session: str, scenario: Scenario, settings: Any, *, schema: Schema, isolate: bool = True
) -> RerunSink | ProcessSink | None:
    """The daemon's sink for rows of ``schema``, from ``settings.viewer`` (a ``--viewer`` string, a bad
    one raises ValueError) and ``settings.out`` (the run directory, "" for none); None when telemetry
    is off. ``isolate`` (default): a :class:`ProcessSink`; else a :class:`RerunSink` in-process."""
    spec = parse_viewer(str(getattr(settings, "viewer", "none") or "none"))
    if spec.kind == "none":
        return None
    out = getattr(settings, "out", "") or None
    cls: type[RerunSink] | type[ProcessSink] = ProcessSink if isolate else RerunSink
    budget = {"max_disk_mb": float(settings.max_disk_mb)} if isolate and hasattr(settings, "max_disk_mb") else {}
    sink = cls.for_scenario(side, session, scenario, schema=schema, viewer=spec, out_dir=out, **budget)
    return sink if sink.enabled else None
