"""``teleop-demo``: both daemons as real processes on this host, over Zenoh on loopback.

Starts ``teleop-remote`` (listening) and ``teleop-local`` (connecting) with an agreed start
time, lets them run for the duration, stops them cleanly (SIGTERM if they overrun), and
leaves in DIR: ``local.npz``, ``remote.npz`` (each station's own view, absolute station
time in ``t``), ``summary.json``, the paper-style figures of :mod:`tools.plot` (``joints.png``,
``errors.png``, ``torques.png``, ``delays.png``, ``contact.png``) and, with ``--viewer save``,
``recording.rrd`` (merged from the stations' ``local.rrd`` / ``remote.rrd``).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tools.tables import file_listing, fmt_number, text_table

SUMMARY_KEYS = (
    "ticks",
    "rate_hz",
    "deadline_rate_hz",
    "missed_ticks",
    "lateness_us",
    "step_cost_us",
    "link",
    "transport_latency_us",
    "added_latency_us",
    "emulated_delay_error_us",
    "clock_offset_us",
)


@dataclass(frozen=True)
class Placement:
    """Where each daemon runs and how it reaches the other (one host, two namespaces, a router)."""

    prefix: dict[str, list[str]] = field(default_factory=lambda: {"local": [], "remote": []})
    net: dict[str, list[str]] = field(default_factory=dict)


def loopback_placement(port: int, router: str | None = None) -> Placement:
    """Both daemons on this host: the remote listens on loopback, or both join a router."""
    if router:
        client = ["--mode", "client", "--connect", router]
        return Placement(net={"local": client, "remote": client})
    endpoint = f"tcp/127.0.0.1:{port}"
    return Placement(net={"local": ["--connect", endpoint], "remote": ["--listen", endpoint]})


def daemon_command(side: str, args: argparse.Namespace, start_at: float, extra: list[str], placement: Placement) -> list[str]:
    viewer = args.viewer
    if viewer == "save" or viewer.startswith("save"):
        viewer = f"save={Path(args.out) / f'{side}.rrd'}"
    return [
        *placement.prefix[side],
        sys.executable, "-m", f"{side}_station",
        "--scenario", args.scenario,
        "--duration", str(args.duration),
        "--out", str(args.out),
        "--session", args.session,
        "--start-at", repr(start_at),
        "--viewer", viewer,
        *placement.net[side],
        *extra,
    ]  # fmt: skip


def start_pair(args: argparse.Namespace, *, extra_local: list[str] | None = None, extra_remote: list[str] | None = None,
               lead_time: float = 2.5, placement: Placement | None = None) -> tuple[subprocess.Popen[bytes], subprocess.Popen[bytes], float]:
    """Start remote then local; both begin ticking ``lead_time`` seconds from now (monotonic)."""
    placement = placement or loopback_placement(args.port)
    start_at = time.perf_counter() + lead_time
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = os.environ | {"RERUN_ANALYTICS": "0", "PYTHONUNBUFFERED": "1"}
    logs = {side: open(out / f"{side}.log", "wb") for side in ("local", "remote")}
    procs = {}
    for side, extra in (("remote", extra_remote), ("local", extra_local)):
        cmd = daemon_command(side, args, start_at, extra or [], placement)
        procs[side] = subprocess.Popen(cmd, stdout=logs[side], stderr=subprocess.STDOUT, env=env)
    return procs["local"], procs["remote"], start_at


def stop_process(proc: subprocess.Popen[bytes], deadline: float) -> int:
    """Wait until ``deadline`` (monotonic), then SIGTERM, then SIGKILL; returns the exit code."""
    try:
        return proc.wait(timeout=max(0.0, deadline - time.perf_counter()))
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=10.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def collect_summary(out: Path) -> dict[str, Any]:
    summary: dict[str, Any] = {}
    for side in ("local", "remote"):
        path = out / f"{side}.summary.json"
        if path.exists():
            full = json.loads(path.read_text())
            summary[side] = {k: full.get(k) for k in SUMMARY_KEYS} | {
                k: full.get(k) for k in ("exit_reason", "coupling", "cpu_percent", "memory_mb")
            }
        else:
            summary[side] = {"error": f"{side} wrote no summary (see {side}.log)"}
    return summary


def format_table(summary: dict[str, Any]) -> str:
    rows = [
        ("ticks", lambda s: fmt_number(s["ticks"])),
        ("rate (Hz)", lambda s: fmt_number(s["rate_hz"], 1)),
        ("missed ticks", lambda s: fmt_number(s["missed_ticks"])),
        ("lateness p50 / p99 / max (us)", lambda s: " / ".join(fmt_number(s["lateness_us"][k], 0) for k in ("p50", "p99", "max"))),
        ("step cost p50 / p99 (us)", lambda s: " / ".join(fmt_number(s["step_cost_us"][k], 0) for k in ("p50", "p99"))),
        ("received / lost / dup / reord / rej", lambda s: " / ".join(fmt_number(s["link"][k]) for k in ("received", "lost", "duplicates", "reordered", "rejected"))),
        ("transport latency p50 / p99 (us)", lambda s: " / ".join(fmt_number(s["transport_latency_us"][k], 0) for k in ("p50", "p99"))),
        ("emulated delay error p99 (us)", lambda s: fmt_number(s["emulated_delay_error_us"]["p99"], 0)),
        ("clock offset (us, peer - own)", lambda s: f"{fmt_number(s['clock_offset_us']['estimate'], 0)} +- {fmt_number(s['clock_offset_us']['uncertainty'], 0)}"),
    ]  # fmt: skip
    table = []
    for label, get in rows:
        cells = [label]
        for side in ("local", "remote"):
            s = summary.get(side, {})
            try:
                cells.append(get(s))
            except (KeyError, TypeError):
                cells.append("-")
        table.append(cells)
    return text_table(["", "local", "remote"], table)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="teleop-demo", description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="paper-law2", help="scenario name or path (default paper-law2)")
    p.add_argument("--duration", type=float, default=20.0, help="seconds of station time (default 20)")
    p.add_argument("--viewer", default="save", help="spawn | save[=PATH] | connect=URL | none (default save)")
    p.add_argument("--session", default="default", help="Zenoh key prefix teleop/NAME/... (default default)")
    p.add_argument("--out", default="out/demo", help="output directory (default out/demo)")
    p.add_argument("--port", type=int, default=7447, help="TCP port the remote (or the router) listens on (default 7447)")
    p.add_argument("--hosts", choices=("one", "two"), default="one",
                   help="one: both on loopback; two: two network namespaces joined by veth (root, ip netns)")
    p.add_argument("--router", action="store_true", help="go through a teleop-router (in a third namespace with --hosts two)")
    return p


@contextmanager
def placement_for(args: argparse.Namespace) -> Iterator[Placement]:
    """The placement of ``--hosts`` / ``--router``; starts and stops a router and namespaces as needed."""
    router_proc = None
    lab = None
    try:
        if args.hosts == "two":
            from tools.netns import NetnsLab

            hosts = ["remote", "local"] + (["router"] if args.router else [])
            lab = NetnsLab(f"tl{args.port % 100000}"[:8], hosts).__enter__()
            prefix = {side: lab.exec_prefix(side) for side in ("local", "remote")}
            if args.router:
                endpoint = f"tcp/{lab.address('router')}:{args.port}"
                router_proc = start_router(endpoint, lab.exec_prefix("router"))
                client = ["--mode", "client", "--connect", endpoint]
                yield Placement(prefix=prefix, net={"local": client, "remote": client})
            else:
                endpoint = f"tcp/{lab.address('remote')}:{args.port}"
                yield Placement(prefix=prefix, net={"local": ["--connect", endpoint], "remote": ["--listen", endpoint]})
        elif args.router:
            endpoint = f"tcp/127.0.0.1:{args.port + 1}"
            router_proc = start_router(endpoint, [])
            yield loopback_placement(args.port, router=endpoint)
        else:
            yield loopback_placement(args.port)
    finally:
        if router_proc is not None:
            router_proc.send_signal(signal.SIGTERM)
            try:
                router_proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                router_proc.kill()
        if lab is not None:
            lab.cleanup()


def start_router(endpoint: str, prefix: list[str]) -> subprocess.Popen[bytes]:
    """``teleop-router --listen ENDPOINT`` (inside a namespace when ``prefix`` says so); waits until it listens."""
    proc = subprocess.Popen([*prefix, sys.executable, "-m", "tools.router", "--listen", endpoint],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)  # fmt: skip
    assert proc.stdout is not None
    deadline = time.perf_counter() + 15.0
    for line in proc.stdout:
        if b"listening" in line or time.perf_counter() > deadline:
            break
    return proc


def run_demo(args: argparse.Namespace, *, extra_local: list[str] | None = None,
             extra_remote: list[str] | None = None) -> tuple[int, dict[str, Any]]:
    """Run the pair; returns (exit code, summary). Exit code 1 when a daemon failed."""
    out = Path(args.out)
    for old in ("local.summary.json", "remote.summary.json", "summary.json"):
        (out / old).unlink(missing_ok=True)
    with placement_for(args) as placement:
        local, remote, start_at = start_pair(args, extra_local=extra_local, extra_remote=extra_remote, placement=placement)
        deadline = start_at + args.duration + 15.0
        try:
            codes = {"local": stop_process(local, deadline), "remote": stop_process(remote, deadline)}
        except KeyboardInterrupt:
            for proc in (local, remote):
                proc.send_signal(signal.SIGINT)
            codes = {"local": stop_process(local, time.perf_counter() + 5), "remote": stop_process(remote, time.perf_counter() + 5)}
    summary = collect_summary(out)
    summary["exit_codes"] = codes
    summary["scenario"] = args.scenario
    summary["duration_s"] = args.duration
    summary["hosts"] = args.hosts
    summary["router"] = bool(args.router)
    if args.viewer.startswith("save"):
        parts = [out / f"{side}.rrd" for side in ("local", "remote") if (out / f"{side}.rrd").exists()]
        if parts:
            from shared.telemetry import merge_recordings

            target = Path(args.viewer.split("=", 1)[1]) if "=" in args.viewer else out / "recording.rrd"
            merge_recordings(parts, target)
            summary["recording"] = str(target)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    ok = all(code == 0 for code in codes.values()) and all("error" not in summary[s] for s in ("local", "remote"))
    return (0 if ok else 1), summary


def demo_figures(out: Path) -> list[str]:
    """The paper-style PNGs of the run in ``out`` (tools.plot.plot_run); their names, [] (and a
    line on stderr) when the traces cannot be read."""
    from tools.plot import plot_run

    try:
        return [f.name for f in plot_run(out)]
    except (OSError, ValueError, KeyError) as exc:
        print(f"teleop-demo: no figures: cannot read the traces in {out} ({exc})", file=sys.stderr)
        return []


def written_files(args: argparse.Namespace, summary: dict[str, Any], figures: list[str]) -> str:
    """``DIR/: summary.json, local.npz, ...``: what this run left in ``args.out`` (the daemons'
    traces, summaries, logs and, with ``--viewer save``, recordings; the figures), and the merged
    recording when it went elsewhere."""
    sides = ("local", "remote")
    suffixes = (".npz", ".chunks", ".summary.json", ".log") + ((".rrd",) if args.viewer.startswith("save") else ())
    names = ["summary.json", *(f"{side}{suffix}" for side in sides for suffix in suffixes)]
    recording = Path(summary["recording"]) if "recording" in summary else None
    if recording is not None and recording.parent == Path(args.out):
        names.append(recording.name)
    listing = file_listing(args.out, [*names, *figures])
    return listing + (f"; {recording}" if recording is not None and recording.parent != Path(args.out) else "")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    code, summary = run_demo(args)
    print(f"teleop-demo: {args.scenario} for {args.duration:g} s, both daemons on this host (loopback)")
    print(format_table(summary))
    figures = demo_figures(Path(args.out))
    print(f"wrote {written_files(args, summary, figures)}")
    if "recording" in summary:
        from shared.telemetry import viewer_hints

        print("\n".join(viewer_hints(summary["recording"])))
    if code:
        print(f"teleop-demo: a daemon failed (exit codes {summary['exit_codes']}); see {args.out}/*.log", file=sys.stderr)
    return code


if __name__ == "__main__":
    raise SystemExit(main())
