"""Cost of rerun telemetry on a 1 kHz tick: step cost and lateness with the sink on vs off.

``python -m teleop.tools.bench.telemetry [--seconds 5] [--repeat 2] [--viewer save] [--switch-interval-us 200]``

Each run drives paper-law2's local station (its remote peer stepped untimed) on a 1 kHz Ticker and
times ``local.step`` + ``sink.append(step.row)``. Modes: ``off`` (no sink); ``thread`` (RerunSink,
rerun in this process); ``process`` (ProcessSink, ``inline=False``: a flusher thread feeds the
worker); ``inline`` (ProcessSink, the daemons' default: ``append`` packs and writes once a flush
interval). Columns: the step, the tick's lateness, ``append`` alone, missed ticks, the flusher's time
a flush, the worker's CPU (% of a core). The modes alternate: compare with the same run's ``off`` rows.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from teleop.remote_station.station import compiled_station
from teleop.shared.core.scenario import load_scenario
from teleop.shared.core.trace import local_schema
from teleop.shared.histogram import percentile
from teleop.shared.runtime.cli import command_parser
from teleop.shared.runtime.pacing import Ticker
from teleop.shared.runtime.telemetry.sinks import RerunSink
from teleop.shared.runtime.telemetry.viewer import parse_viewer
from teleop.shared.runtime.telemetry.worker import ProcessSink

MODES = ("off", "thread", "process", "inline")


def run_mode(seconds: float, *, mode: str, viewer: str, out_dir: Path) -> dict[str, Any]:
    sc = load_scenario("paper-law2")
    local = compiled_station(sc, "local", epoch=1)  # the daemons' stations
    remote = compiled_station(sc, "remote", epoch=2)
    sink: RerunSink | ProcessSink | None = None
    if mode != "off":
        kind, extra = (RerunSink, {}) if mode == "thread" else (ProcessSink, {"inline": mode == "inline"})
        sink = kind.for_scenario("local", "bench-telemetry", sc, schema=local_schema(sc.dof),
                                 viewer=parse_viewer(viewer), out_dir=out_dir, **extra)  # fmt: skip
        time.sleep(1.5)  # let the worker import rerun first (its start-up is not the point)
    worker_cpu0 = _worker_cpu_s(sink)
    n = int(seconds * 1000)
    cost, late, app = np.zeros((3, n))  # s: the timed step, the tick's lateness, the append alone
    ticker = Ticker(0.001)
    clock = time.perf_counter
    to_local: Any = ()
    to_remote: Any = ()
    for i in range(n):
        k, deadline, wake = ticker.wait_next()
        t = k * 0.001
        t0 = clock()
        step = local.step(t, to_local)
        if sink is not None:
            t1 = clock()
            sink.append(step.row)
            app[i] = clock() - t1
        cost[i] = clock() - t0
        late[i] = wake - deadline
        to_local = remote.step(t, to_remote).outbox  # untimed: the peer
        to_remote = step.outbox
    flush: dict[str, Any] = {}
    worker_cpu1 = _worker_cpu_s(sink)
    if worker_cpu0 is not None and worker_cpu1 is not None:
        flush["worker_cpu_pct"] = 100.0 * (worker_cpu1 - worker_cpu0) / seconds
    if sink is not None:
        sink.close()
        flush |= {
            "flushes": sink.flushes,
            "flush_mean_us": 1e6 * sink.flush_s_total / max(sink.flushes, 1),
            "flush_max_us": 1e6 * sink.flush_s_max,
            "rows_sent": sink.rows_sent,
        }

    def pct(a: np.ndarray) -> tuple[float, float, float]:
        us = a * 1e6
        return percentile(us, "p50"), percentile(us, "p99"), percentile(us, "max")

    return {"cost": pct(cost), "late": pct(late), "append": pct(app), "missed": ticker.missed_ticks, **flush}


def _worker_cpu_s(sink: Any) -> float | None:
    """CPU time (user + system, s) the sink's worker process has used so far; None without one."""
    proc = getattr(sink, "proc", None)
    if proc is None:
        return None
    import psutil

    try:
        times = psutil.Process(proc.pid).cpu_times()
    except psutil.Error:
        return None
    return float(times.user + times.system)


def time_append(out_dir: Path) -> float:
    """ns per ``sink.append(row)`` (the bound deque append), by timeit, flusher idle."""
    import timeit

    sc = load_scenario("paper-law2")
    viewer = parse_viewer("save")
    sink = RerunSink.for_scenario(
        "local", "bench-append", sc, schema=local_schema(sc.dof), viewer=viewer, out_dir=out_dir, flush_interval=1e9
    )
    row = tuple(float(i) for i in range(22))
    n = 100_000
    best = min(timeit.repeat(lambda: sink.append(row), number=n, repeat=5)) / n
    empty = min(timeit.repeat(lambda: None, number=n, repeat=5)) / n
    sink._rows.clear()
    sink.close()
    return (best - empty) * 1e9


def build_parser() -> argparse.ArgumentParser:
    parser = command_parser(
        "python -m teleop.tools.bench.telemetry",
        "Cost of rerun telemetry on a 1 kHz tick: step cost and lateness with the sink on vs off, the runs "
        "alternating.",
        "python -m teleop.tools.bench.telemetry --seconds 5 --repeat 2 --viewer save",
    )
    parser.add_argument("--seconds", type=float, default=5.0, help="seconds per run (s)")
    parser.add_argument("--repeat", type=int, default=2, help="runs per mode, alternating")
    parser.add_argument("--viewer", default="save", help="sink target for the 'on' runs (default: a temporary .rrd)")
    parser.add_argument(
        "--switch-interval-us", type=float, default=200.0, help="GIL switch interval (us), as the daemons"
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    sys.setswitchinterval(args.switch_interval_us * 1e-6)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        append_ns = time_append(Path(tmp) / "timeit")
        for r in range(args.repeat):
            for mode in MODES:
                res = run_mode(args.seconds, mode=mode, viewer=args.viewer, out_dir=Path(tmp) / f"{mode}{r}")
                rows.append((mode, res))
    print(
        f"telemetry cost on a 1 kHz tick (local station of paper-law2, {args.seconds:g} s a run, "
        f"GIL switch interval {args.switch_interval_us:g} us, sink -> {args.viewer})"
    )
    print(f"sink.append alone (timeit, no timer around it): {append_ns:.0f} ns a call")
    print(
        f"{'telemetry':<10} {'step p50':>9} {'p99':>8} {'max':>9} {'late p50':>9} {'p99':>8} {'max':>9}"
        f" {'append p50':>11} {'p99':>6} {'missed':>7} {'flush mean':>11} {'max':>8} {'worker cpu':>11}  (us, %)"
    )
    for mode, res in rows:
        c, la, a = res["cost"], res["late"], res["append"]
        on = mode != "off"
        ap = f"{a[0]:>11.2f} {a[1]:>6.2f}" if on else f"{'-':>11} {'-':>6}"
        fl = f"{res['flush_mean_us']:>11.0f} {res['flush_max_us']:>8.0f}" if on else f"{'-':>11} {'-':>8}"
        cpu = f"{res['worker_cpu_pct']:>10.1f}%" if "worker_cpu_pct" in res else f"{'-':>11}"
        print(
            f"{mode:<10} {c[0]:>9.1f} {c[1]:>8.1f} {c[2]:>9.1f} {la[0]:>9.1f} {la[1]:>8.1f} {la[2]:>9.1f} "
            f"{ap} {res['missed']:>7d} {fl} {cpu}"
        )
    if args.repeat > 1:
        print("median over the runs of each mode:")
        for mode in MODES:
            runs = [res for m, res in rows if m == mode]
            cost, late, app = (np.median([r[key][:2] for r in runs], axis=0) for key in ("cost", "late", "append"))
            missed = np.median([r["missed"] for r in runs])
            extra = f", append p50 {app[0]:.2f} / p99 {app[1]:.2f} us" if mode != "off" else ""
            if mode == "thread":
                extra += f", flush mean {np.median([r['flush_mean_us'] for r in runs]):.0f} us (encode + send here)"
            cpus = [r["worker_cpu_pct"] for r in runs if "worker_cpu_pct" in r]
            if cpus:
                extra += f", worker CPU {np.median(cpus):.1f}% of a core"
            print(
                f"  {mode:<8} step p50 {cost[0]:.1f} / p99 {cost[1]:.1f} us, lateness p50 {late[0]:.1f} / "
                f"p99 {late[1]:.1f} us, missed {missed:.0f}{extra}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
