"""The live sinks' shared machinery (:class:`BufferedSink`) and the in-process sink (:class:`RerunSink`).

Threads
    The tick thread owns nothing here but the call to ``append`` (the row deque's own
    ``append``, ~20-30 ns, atomic) and ``append_stats``; the flusher thread (``rerun-sink-S``)
    owns the rerun recording stream and the counters (``rows_sent``, ``flushes``, ...);
    ``close`` (any thread) joins the flusher first and then flushes under the same lock.

What :class:`RerunSink` costs a tick thread of the same process (why the daemons use the
worker's ``ProcessSink``): docs/TELEMETRY.md.
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Collection, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Self

import numpy as np
from teleop.shared.core.trace import Schema, flat_width
from teleop.shared.runtime.telemetry.encoder import SideEncoder, rerun_module, send
from teleop.shared.runtime.telemetry.layout import (
    APPLICATION_ID,
    LIVE_SERIES,
    Scenario,
    check_side,
    default_blueprint,
    joint_count,
    live_series,
    recording_id_for,
    side_layout,
)
from teleop.shared.runtime.telemetry.viewer import (
    SPAWN_SERVER_MEMORY_LIMIT,
    ViewerSpec,
    disable_analytics,
    rerun_executable,
    say,
)

if TYPE_CHECKING:
    import rerun as rr
    import rerun.blueprint as rrb


def discard(row: tuple[float, ...]) -> None:
    """The ``append`` of a closed or disabled sink."""
    return None


class BufferedSink:
    """What both sinks share: the tick-side buffers (``append`` is the row deque's own, no lock),
    the flusher thread (every ``flush_interval`` it hands the rows to :meth:`_send`), the close."""

    viewer: ViewerSpec  # where the rows go, resolved by each sink's __init__

    def __init__(
        self,
        side: str,
        session: str,
        schema: Schema,
        *,
        flush_interval: float,
        max_buffer: int,
        warn: Callable[[str], None] | None,
    ) -> None:
        check_side(side)
        if not schema or schema[0][0] != "t":
            raise ValueError("schema must start with the time column 't'")
        if not (flush_interval > 0.0 and math.isfinite(flush_interval)):
            raise ValueError(f"flush_interval must be finite and > 0 s, got {flush_interval}")
        self.side = side
        self.session = session
        self.schema = schema
        self.width = flat_width(schema)
        self.flush_interval = flush_interval
        self.recording_id = recording_id_for(session)
        self._warn = warn if warn is not None else say
        self._rows: deque[tuple[float, ...]] = deque(maxlen=max_buffer)
        self._stats: deque[tuple[float, Mapping[str, Any]]] = deque(maxlen=max_buffer)
        self._stop = threading.Event()
        self._lock = threading.Lock()  # one flush at a time (thread vs close)
        self._thread: threading.Thread | None = None
        self._open = False
        self._errors = 0
        self.problems: list[str] = []  # what went wrong, one line each (the daemon reports them)
        self.append: Callable[[tuple[float, ...]], None] = discard
        self.rows_sent = 0
        self.flushes = 0
        self.flush_s_total = 0.0  # time the flusher spent per flush, summed (s)
        self.flush_s_max = 0.0

    @classmethod
    def for_scenario(
        cls,
        side: str,
        session: str,
        scenario: Scenario,
        *,
        schema: Schema,
        viewer: ViewerSpec,
        out_dir: str | os.PathLike[str] | None = None,
        **kwargs: Any,
    ) -> Self:
        """The sink of one station of a scenario (``schema``: the station's row schema)."""
        layout = side_layout(side, scenario)
        kwargs.setdefault("series", live_series(scenario))  # the passivity layer's too when it is on
        make: Callable[..., Self] = cls  # each sink's __init__ takes viewer and out_dir; this one does not
        return make(side, session, schema=schema, viewer=viewer, out_dir=out_dir, **layout, **kwargs)

    @property
    def path(self) -> Path | None:
        """The ``.rrd`` file written (``save``: by this process or by the worker), else None."""
        return self.viewer.path if self.viewer.kind == "save" else None

    def _start(self, background: bool = True) -> None:
        self._open = True
        self.append = self._rows.append
        if background:
            self._thread = threading.Thread(target=self._run, name=f"rerun-sink-{self.side}", daemon=True)
            self._thread.start()

    @property
    def enabled(self) -> bool:
        """Whether data goes anywhere (False for ``none``, a failed spawn, a closed sink)."""
        return self._open

    def append_stats(self, t: float, stats: Mapping[str, Any]) -> None:
        """Queue station statistics at station time ``t`` (s): a (nested) mapping whose numeric
        leaves become ``/S/stats/<key/...>`` series (strings are skipped). Any rate."""
        if self._open:
            self._stats.append((t, stats))

    def _run(self) -> None:
        while not self._stop.wait(self.flush_interval):
            self.flush()

    def flush(self) -> int:
        """Send what is buffered now; returns the number of rows sent. Thread-safe."""
        with self._lock:
            if not self._open:
                return 0
            buf, sbuf = self._rows, self._stats
            rows = [buf.popleft() for _ in range(len(buf))]
            stats = [sbuf.popleft() for _ in range(len(sbuf))]
            width = self.width
            rows = [r for r in rows if len(r) == width]
            if not rows and not stats:
                return 0
            start = time.perf_counter()
            try:
                self._send(rows, stats)
            except Exception as exc:  # telemetry must never take the station down
                self._errors += 1
                if self._errors == 1:
                    self.problems.append(f"telemetry ({self.side}) failed to send: {exc}")
                if self._errors <= 3:
                    self._warn(f"teleop: rerun telemetry ({self.side}) failed to send: {exc!r}")
                return 0
            spent = time.perf_counter() - start
            self.flushes += 1
            self.flush_s_total += spent
            self.flush_s_max = max(self.flush_s_max, spent)
            self.rows_sent += len(rows)
            return len(rows)

    def _send(self, rows: list[tuple[float, ...]], stats: list[tuple[float, Mapping[str, Any]]]) -> None:
        raise NotImplementedError

    def _finish(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        """Flush everything, stop the thread, finish the recording (file footer). Idempotent."""
        self.append = discard
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=10.0)
        if self._open:
            self.flush()
        with self._lock:
            self._open = False
            self._finish()  # idempotent: also reaps a worker that died

    def __enter__(self) -> Any:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class RerunSink(BufferedSink):
    """Streams one station's rows to rerun from a background thread of this process.

    The tick calls :meth:`append` and :meth:`append_stats`; every ``flush_interval`` (s) the flusher
    sends the buffered rows (the series every row, the scene at ``draw_hz`` frames per second of
    station time) into its own ``rr.RecordingStream``. A real-time daemon uses ``ProcessSink``.

    Args:
        side, session: the entity tree root; the session names the recording (one id in both processes).
        schema: the station's rows (``LOCAL_SCHEMA`` / ``REMOTE_SCHEMA``), ``t`` first.
        viewer, out_dir: where the data goes; ``save`` without a path and the no-display fallback
            write into ``out_dir``.
        lengths, wall_x, origin: the arm's n link lengths, the wall's x in the remote base frame or
            None, the base in the scene (m; :func:`.layout.side_layout` gives all three).
        bounds, blueprint: the scene's (x, y) ranges for the default blueprint; both stations send the same.
        max_buffer: rows kept when the flusher falls behind (the oldest are dropped).
        series: the row columns plotted (default :data:`LIVE_SERIES`; None: every column).
        background: start the flusher (False: the caller calls :meth:`flush` or :meth:`send_block`).
        warn: where messages go (default stderr).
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
        blueprint: rrb.Blueprint | None = None,
        max_buffer: int = 60_000,
        series: Collection[str] | None = LIVE_SERIES,
        background: bool = True,
        warn: Callable[[str], None] | None = None,
    ) -> None:
        super().__init__(side, session, schema, flush_interval=flush_interval, max_buffer=max_buffer, warn=warn)
        self._encoder = SideEncoder(
            side, schema, lengths=lengths, wall_x=wall_x, origin=origin, draw_hz=draw_hz, series=series
        )
        self.viewer = viewer.resolve(side=side, out_dir=out_dir, warn=self._warn)
        self.rec: rr.RecordingStream | None = None
        if self.viewer.kind == "none":
            return
        disable_analytics()
        rec = rerun_module().RecordingStream(APPLICATION_ID, recording_id=self.recording_id, send_properties=True)
        self.viewer = self._attach(rec, blueprint or default_blueprint(bounds=bounds, joints=joint_count(schema)))
        if self.viewer.kind == "none":
            return
        rec.send_recording_name(session)
        self._encoder.log_static(rec)
        self.rec = rec
        self._start(background)

    def _attach(self, rec: rr.RecordingStream, blueprint: rrb.Blueprint) -> ViewerSpec:
        """Connect ``rec`` to the (resolved) viewer; returns what was done."""
        spec = self.viewer
        if spec.kind == "save":
            assert spec.path is not None
            spec.path.parent.mkdir(parents=True, exist_ok=True)
            rec.save(spec.path, default_blueprint=blueprint)
        elif spec.kind == "connect":
            rec.connect_grpc(spec.url, default_blueprint=blueprint)
        elif spec.kind == "spawn":
            try:
                rerun_module().spawn(
                    memory_limit=spec.memory_limit,
                    server_memory_limit=SPAWN_SERVER_MEMORY_LIMIT,
                    executable_path=rerun_executable(),
                    default_blueprint=blueprint,
                    recording=rec,
                )
            except Exception as exc:  # no rerun executable, viewer failed to start
                self._warn(f"teleop: --viewer spawn failed for the {self.side} station ({exc}); telemetry is off")
                return ViewerSpec("none")
        return spec

    def _send(self, rows: list[tuple[float, ...]], stats: list[tuple[float, Mapping[str, Any]]]) -> None:
        self.send_block(np.asarray(rows, dtype=np.float64) if rows else None, stats)

    def send_block(self, block: np.ndarray | None, stats: Sequence[tuple[float, Mapping[str, Any]]] = ()) -> None:
        """Encode and send rows ``block`` (N, row width) and stats samples now (flusher side),
        handing the GIL over (``time.sleep(0)``) before each native call."""
        rec = self.rec
        if rec is None:
            return
        if block is not None:
            send(rec, self._encoder.columns(block), time.sleep)
        if stats:
            send(rec, self._encoder.stats_columns(stats), time.sleep)

    def _finish(self) -> None:
        rec, self.rec = self.rec, None
        if rec is not None:
            rec.flush(timeout_sec=10.0)
            rec.disconnect()
