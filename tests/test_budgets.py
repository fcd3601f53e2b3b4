"""Logging never outgrows its budget: trace chunks and recording segments drop their oldest,
telemetry workers are replaced before their memory grows without bound (short CI versions;
the 10-minute slope is a benchmark figure in docs/BENCHMARKS.md)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from teleop.local_station.station import LOCAL_SCHEMA
from teleop.shared.core.scenario import load_scenario
from teleop.shared.core.trace import ChunkedTraceWriter, load_trace
from teleop.shared.runtime.telemetry import worker
from teleop.shared.runtime.telemetry.viewer import parse_viewer
from teleop.shared.runtime.telemetry.worker import ProcessSink
from teleop.tools.recording import summarize_recording


def test_trace_chunks_beyond_the_budget_drop_the_oldest(tmp_path: Path) -> None:
    schema = (("t", 1), ("x", 2))
    writer = ChunkedTraceWriter(tmp_path / "local.npz", schema, max_mb=0.05)  # ~50 kB
    for k in range(20):
        t = np.arange(k * 1000, (k + 1) * 1000) * 1e-3
        writer.write_arrays({"t": t, "x": np.zeros((1000, 2))})  # ~24 kB a chunk
    assert writer.dropped_chunks >= 17 and writer.dropped_rows == 1000 * writer.dropped_chunks
    kept = sum(p.stat().st_size for p in writer.dir.glob("0*.npz"))
    assert kept <= 0.05 * 2**20
    trace = load_trace(writer.finalise())
    assert len(trace["t"]) == writer.rows and trace["t"][-1] == pytest.approx(19.999)  # the newest kept
    assert np.all(np.diff(trace["t"]) > 0)


@pytest.mark.timing
@pytest.mark.multiprocess
def test_the_telemetry_worker_rotates_segments_within_its_disk_budget(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Tiny budgets so it happens within seconds: segments rotate, the oldest are deleted, the
    kept ones are readable recordings, and the rows keep flowing across rotations."""
    sc = load_scenario("paper-law2")
    sink = ProcessSink.for_scenario("local", "budget", sc, schema=LOCAL_SCHEMA, viewer=parse_viewer(f"save={tmp_path}"),
                                    segment_mb=0.5, max_disk_mb=1.2, flush_interval=0.03)  # fmt: skip
    monkeypatch.setattr(worker, "ROTATION_CHECK_S", 0.2)
    try:
        row = [0.1] * sum(w for _, w in LOCAL_SCHEMA)
        start = time.perf_counter()
        k = 0
        # Until the budget has acted (two rotations, a segment dropped) and rows came after that, not for
        # a fixed time: the worker runs under SCHED_IDLE, so on a busy VM it writes (and rotates) slower.
        after: int | None = None  # rows_sent when the budget had acted
        while time.perf_counter() - start < 40.0:
            for _ in range(50):
                k += 1
                sink.append((k * 1e-3, *row[1:]))
            time.sleep(0.01)
            st = sink.stats()
            if after is None and st["rotations"] >= 2 and st["dropped_segments"] >= 1:
                after = st["rows_sent"]
            elif after is not None and st["rows_sent"] > after + 500:
                break
    finally:
        sink.close()
    stats = sink.stats()
    assert stats["rotations"] >= 2 and stats["dropped_segments"] >= 1, stats
    files = sorted(tmp_path.glob("local*.rrd"))
    assert [str(p) for p in files] == sorted(stats["segments"])
    sizes = {p.name: p.stat().st_size for p in files}
    assert sum(sizes.values()) <= (1.2 + 0.5 + 0.5) * 2**20, (sizes, stats)  # budget + the open segment's overshoot
    for p in files:
        assert summarize_recording(p)["entities"], p


@pytest.mark.multiprocess
def test_a_worker_past_its_memory_budget_is_replaced(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """worker_mb below what a rerun worker needs at all: each check replaces it, rows keep coming."""
    sc = load_scenario("paper-law2")
    monkeypatch.setattr(worker, "ROTATION_CHECK_S", 0.5)
    try:
        sink = ProcessSink.for_scenario("local", "budget-mem", sc, schema=LOCAL_SCHEMA,
                                        viewer=parse_viewer(f"save={tmp_path}"), worker_mb=1.0)  # fmt: skip
        # Until two replacements were seen, not for a fixed time: each new worker's start-up
        # (importing rerun, ~1-3 s on a loaded VM) is what paces the rotations.
        # Then until rows reached the newest worker too: a worker closed before any row came has
        # only the static scene in its segment (stopping at the second rotation lost that race).
        start = time.perf_counter()
        k = 0
        newest: tuple[int, int] | None = None  # (rotations, rows_sent) when the newest worker was first seen
        while time.perf_counter() - start < 40.0:
            k += 1
            sink.append((k * 1e-3, *([0.2] * (sum(w for _, w in LOCAL_SCHEMA) - 1))))
            time.sleep(0.001)
            st = sink.stats()
            if st["rotations"] >= 2:
                if newest is None or newest[0] != st["rotations"]:
                    newest = (st["rotations"], st["rows_sent"])
                elif st["rows_sent"] > newest[1]:
                    break
    finally:
        sink.close()
    stats = sink.stats()
    assert stats["rotations"] >= 2 and stats["worker_rss_max_mb"] > 1.0, stats
    assert all(summarize_recording(p)["entities"] for p in tmp_path.glob("local*.rrd"))
