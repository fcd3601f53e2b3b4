"""Viewer memory over a long run: both daemons stream live into one headless rerun viewer.

``python -m teleop.tools.bench.viewer --duration 600 --memory-limit 500MB``: the native viewer headless
(software rendering) with a memory limit, ``teleop-demo --viewer connect=...`` for the duration, the
viewer's RSS (its process group) sampled; JSON out. The memory must level off at the limit.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil
from teleop.shared.runtime.cli import command_parser
from teleop.shared.runtime.telemetry.viewer import disable_analytics, rerun_executable
from teleop.shared.side import SIDES
from teleop.tools.demo import build_parser as demo_parser
from teleop.tools.demo import run_demo


def group_rss_mb(pid: int) -> float:
    """RSS (MiB) of a process and all its children (the venv's rerun is a wrapper)."""
    try:
        root = psutil.Process(pid)
        procs = [root, *root.children(recursive=True)]
    except psutil.NoSuchProcess:
        return float("nan")
    total = 0
    for p in procs:
        with contextlib.suppress(psutil.NoSuchProcess):
            total += p.memory_info().rss
    return total / 2**20


def build_parser() -> argparse.ArgumentParser:
    parser = command_parser(
        "python -m teleop.tools.bench.viewer",
        "Viewer memory over a long run: both daemons stream live into one headless rerun viewer, whose "
        "resident memory is sampled.",
        "python -m teleop.tools.bench.viewer --duration 600 --memory-limit 500MB",
    )
    parser.add_argument("--duration", type=float, default=600.0, help="seconds of live streaming (default 600)")
    parser.add_argument("--memory-limit", default="500MB", help="the viewer's --memory-limit (default 500MB)")
    parser.add_argument(
        "--server-memory-limit",
        default="100MB",
        help="the buffer of the viewer's embedded gRPC server (--server-memory-limit, default 100MB)",
    )
    parser.add_argument("--port", type=int, default=9879, help="the viewer's gRPC port")
    parser.add_argument("--out", default="out/bench-viewer", help="run directory")
    parser.add_argument("--every", type=float, default=5.0, help="RSS sampling period (s)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cli = rerun_executable()
    if cli is None:
        print("bench-viewer: the rerun CLI is not installed", file=sys.stderr)
        return 2
    disable_analytics()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, CI="1", WGPU_BACKEND=os.environ.get("WGPU_BACKEND", "vulkan"))
    log = open(out / "viewer.log", "wb")
    viewer = subprocess.Popen(
        [cli, "--headless", "--port", str(args.port), "--memory-limit", args.memory_limit,
         "--server-memory-limit", args.server_memory_limit, "--hide-welcome-screen"],
        env=env, stdout=log, stderr=log, start_new_session=True,
    )  # fmt: skip
    samples: list[tuple[float, float]] = []
    stop = threading.Event()
    t0 = time.perf_counter()

    def sample() -> None:
        while not stop.wait(args.every):
            samples.append((time.perf_counter() - t0, group_rss_mb(viewer.pid)))

    sampler = threading.Thread(target=sample, daemon=True)
    try:
        time.sleep(3.0)
        if viewer.poll() is not None:
            print(
                f"bench-viewer: the headless viewer exited ({viewer.returncode}); see {out}/viewer.log", file=sys.stderr
            )
            return 1
        sampler.start()
        url = f"rerun+http://127.0.0.1:{args.port}/proxy"
        demo = demo_parser().parse_args(
            ["--duration", str(args.duration), "--viewer", f"connect={url}", "--out", str(out), "--port", "17670",
             "--session", "bench-viewer"]
        )  # fmt: skip
        code, summary = run_demo(demo)
    finally:
        stop.set()
        with contextlib.suppress(ProcessLookupError):  # the group is gone when the viewer failed to start
            os.killpg(viewer.pid, signal.SIGKILL)
        viewer.wait()
    rss = [m for _, m in samples]
    half = [m for t, m in samples if t >= args.duration / 2]
    result = {
        "duration_s": args.duration,
        "memory_limit": args.memory_limit,
        "server_memory_limit": args.server_memory_limit,
        "demo_exit": code,
        "viewer_rss_mb": {
            "first": rss[0] if rss else None,
            "max": max(rss) if rss else None,
            "last": rss[-1] if rss else None,
            "growth_second_half": (half[-1] - half[0]) if len(half) >= 2 else None,
        },
        "samples": samples,
        "daemons": {side: {k: summary[side].get(k) for k in ("lateness_us", "missed_ticks")} for side in SIDES},
    }
    (out / "viewer_memory.json").write_text(json.dumps(result, indent=2))
    print(json.dumps({k: v for k, v in result.items() if k != "samples"}, indent=2))
    return 0 if code == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
