"""``python -m teleop.tools.bench.worker_memory --seconds 600``: a save-mode telemetry worker over a long run.

Feeds a ProcessSink (``--viewer save``, the daemons' default) one station's rows at 1 kHz and samples,
every 10 s, the current worker's RSS and the segments' disk use. Prints JSON: the samples, the slopes
(MiB/min, least squares after the first minute), rotations and dropped segments.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import psutil
from teleop.local_station.station import LOCAL_SCHEMA
from teleop.shared.core.scenario import load_scenario
from teleop.shared.runtime.cli import command_parser
from teleop.shared.runtime.telemetry.viewer import parse_viewer
from teleop.shared.runtime.telemetry.worker import (
    DEFAULT_MAX_DISK_MB,
    DEFAULT_SEGMENT_MB,
    DEFAULT_WORKER_MB,
    ProcessSink,
)


def run(seconds: float, out: Path, *, segment_mb: float, worker_mb: float, max_disk_mb: float) -> dict:
    sc = load_scenario("paper-law2")
    sink = ProcessSink.for_scenario("local", "bench-worker-memory", sc, schema=LOCAL_SCHEMA,
                                    viewer=parse_viewer(f"save={out}"), segment_mb=segment_mb,
                                    worker_mb=worker_mb, max_disk_mb=max_disk_mb)  # fmt: skip
    samples: list[dict[str, Any]] = []
    start = time.perf_counter()
    next_sample = start
    k = 0
    try:
        while (now := time.perf_counter()) - start < seconds:
            k += 1
            sink.append((k * 1e-3, *[0.1 * (k % 100)] * 21))
            if k % 1000 == 0:
                sink.append_stats(k * 1e-3, {"lateness_p99_us": 100.0, "received": float(k)})
            if now >= next_sample:
                next_sample += 10.0
                rss = None
                with contextlib.suppress(psutil.Error):
                    rss = psutil.Process(sink.proc.pid).memory_info().rss / 2**20 if sink.proc else None
                disk = sum(p.stat().st_size for p in out.glob("local*.rrd")) / 2**20
                samples.append({"t_s": round(now - start, 1), "worker_rss_mb": rss, "disk_mb": round(disk, 2)})
            time.sleep(max(0.0, start + k * 1e-3 - time.perf_counter()))
    finally:
        sink.close()

    def slope(key: str) -> float | None:
        pts = [(s["t_s"], s[key]) for s in samples if s["t_s"] >= 60 and s[key] is not None]
        if len(pts) < 3:
            return None
        t, v = np.array(pts).T
        return float(np.polyfit(t / 60.0, v, 1)[0])

    return {"seconds": seconds, "samples": samples, "worker_rss_slope_mb_per_min": slope("worker_rss_mb"),
            "disk_slope_mb_per_min": slope("disk_mb"), **sink.stats()}  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    p = command_parser(
        "python -m teleop.tools.bench.worker_memory",
        "A save-mode telemetry worker over a long run (the daemons' default sink): its memory and the "
        "recording's disk use, sampled.",
        "python -m teleop.tools.bench.worker_memory --seconds 600",
    )
    p.add_argument("--seconds", type=float, default=600.0, help="length of the run (s)")
    p.add_argument("--segment-mb", type=float, default=DEFAULT_SEGMENT_MB, help="recording segment size (MiB)")
    p.add_argument("--worker-mb", type=float, default=DEFAULT_WORKER_MB, help="the worker's memory budget (MiB)")
    p.add_argument("--max-disk-mb", type=float, default=DEFAULT_MAX_DISK_MB, help="disk budget of the recording (MiB)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        result = run(args.seconds, Path(tmp), segment_mb=args.segment_mb, worker_mb=args.worker_mb,
                     max_disk_mb=args.max_disk_mb)  # fmt: skip
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
