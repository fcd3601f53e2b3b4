"""``teleop-demo``: both daemons as real processes on this host, over Zenoh (loopback, or two network namespaces).

What it starts and leaves in DIR: ``--help``; each daemon's progress comes from the status lines in its
log, ``recording.rrd`` (``--viewer save``) is merged from both stations'. Placing, starting and
watching the daemons: :mod:`teleop.tools.pair`.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path
from typing import Any

from teleop.shared.runtime.cli import (
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    EXIT_OK,
    UsageError,
    check_number,
    command_parser,
    prepare_run_dir,
    run_command,
    stop_on_sigterm,
    wants_debug,
    writable_dir,
)
from teleop.shared.runtime.ros2_publisher import add_ros2_args, ros2_flags, ros2_settings_from_args, router_conflict
from teleop.shared.side import SIDES
from teleop.tools.pair import (
    DEFAULT_PORT,
    KEY_FILE,
    Display,
    PairWatch,
    add_live_args,
    check_live_args,
    held_signals,
    last_error_line,
    placement_for,
    placement_words,
    progress_line,
    resolve_network,
    start_pair,
    station_progress,
    tidy_start,
)
from teleop.tools.tables import file_listing, fmt_number, text_table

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
    "late_start_s",
)


def collect_summary(out: Path) -> dict[str, Any]:
    summary: dict[str, Any] = {}
    for side in SIDES:
        path = out / f"{side}.summary.json"
        if path.exists():
            full = json.loads(path.read_text())
            summary[side] = {k: full.get(k) for k in SUMMARY_KEYS} | {
                k: full.get(k) for k in ("exit_reason", "exit_code", "failures", "coupling", "cpu_percent", "memory_mb")
            }
        else:
            summary[side] = {"error": f"{side} wrote no summary (see {side}.log)"}
    return summary


def format_table(summary: dict[str, Any]) -> str:
    rows = [
        ("ticks", lambda s: fmt_number(s["ticks"])),
        ("started late (s)", lambda s: fmt_number(s["late_start_s"], 2)),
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
        for side in SIDES:
            s = summary.get(side, {})
            try:
                cells.append(get(s))
            except (KeyError, TypeError):
                cells.append("-")
        table.append(cells)
    return text_table(["", "local", "remote"], table)


def build_parser() -> argparse.ArgumentParser:
    p = command_parser(
        "teleop-demo",
        "Both daemons as real processes, over Zenoh: teleop-remote listening, teleop-local connecting, with an "
        "agreed start, a fresh pair key and session per run. Leaves in --out each station's trace "
        "(local.npz, remote.npz), summary.json, the daemons' logs, the paper-style figures and, with --viewer "
        "save, recording.rrd. A daemon that stops early stops the other: exit 1 naming it.",
        [
            "teleop-demo --scenario paper-law2 --duration 35 --out out/demo",
            "teleop-demo --hosts two --router --viewer none   # root: network namespaces",
        ],
    )
    p.add_argument("--scenario", default="paper-law2", help="scenario name or path (default paper-law2)")
    p.add_argument(
        "--duration", type=float, help="seconds of station time (default: the scenario's, 35 s for the paper's)"
    )
    p.add_argument("--viewer", default="save", help="spawn | save[=PATH] | connect=URL | none (default save)")
    p.add_argument("--session", help="Zenoh key prefix teleop/NAME/... (default: a fresh name per run)")
    p.add_argument(
        "--out", default="out/demo", help="output directory, emptied first if an earlier run made it (default out/demo)"
    )
    p.add_argument("--force", action="store_true", help="empty --out even if it holds files no teleop run made")
    p.add_argument(
        "--port",
        type=int,
        help=f"TCP port the remote (or the router, on PORT+1) listens on (default {DEFAULT_PORT}, or a free one when taken)",
    )
    p.add_argument("--debug", action="store_true", help="show tracebacks with errors")
    p.add_argument(
        "--hosts",
        choices=("one", "two"),
        default="one",
        help="one: both on loopback; two: two network namespaces joined by veth (root, ip netns) (default one)",
    )
    p.add_argument(
        "--router",
        action="store_true",
        help="go through a teleop-router (on PORT+1; in a third namespace with --hosts two)",
    )
    p.add_argument(
        "--mcap",
        nargs="?",
        const="",
        metavar="FILE",
        help="at the end, also write the traces as an MCAP file of ROS 2 messages, as teleop-export does "
        "(default FILE: OUT/recording.mcap; docs/ROS2.md)",
    )
    add_live_args(p)
    add_ros2_args(p)
    return p


def demo_ros2(args: argparse.Namespace, scenario: Any, say: Any) -> list[str]:
    """``--ros2*`` checked for the pair (one line each), the daemons' flags for them ([] without ``--ros2``);
    and the pair kept off the ROS router's port: a default port that is the router's becomes a free one,
    an explicit ``--port`` that is refused."""
    from teleop.shared.runtime.daemon_cli import StationSettings, rate_flag
    from teleop.tools.pair import free_port

    tick_hz = rate_flag(args.rate) if getattr(args, "rate", None) is not None else StationSettings.from_config(
        scenario.station, "station").rate_hz  # fmt: skip
    ros2 = ros2_settings_from_args(args, tick_hz, None)
    if ros2 is None:
        return []
    if args.hosts != "one":
        raise UsageError("--ros2 needs --hosts one (the namespaces' daemons cannot reach this host's ROS router)")
    port = args.port if args.port is not None else DEFAULT_PORT
    pair = f"tcp/127.0.0.1:{port + 1 if args.router else port}"
    if router_conflict(ros2.router, listen=[pair], connect=[]):
        if args.port is not None:
            raise UsageError(f"--port {args.port}: the pair would listen on {pair}, the ROS router's endpoint "
                             f"(--ros2-router {ros2.router}); pick another --port")  # fmt: skip
        args.port = free_port()
        if say is not None:
            say(f"teleop-demo: --ros2-router {ros2.router} is the pair's default port; the pair uses {args.port}")
    return ros2_flags(ros2)


def mcap_target(args: argparse.Namespace) -> Path | None:
    """Where ``--mcap [FILE]`` writes (None: not asked for)."""
    value = getattr(args, "mcap", None)
    if value is None:
        return None
    return Path(value) if value else Path(args.out) / "recording.mcap"


def recording_target(path: Path | None, out: Path) -> Path:
    """Where ``--viewer save[=PATH]`` merges to: PATH (an ``.rrd``), PATH/recording.rrd, or OUT's."""
    if path is None:
        return out / "recording.rrd"
    return path if path.suffix == ".rrd" else path / "recording.rrd"


def run_demo(
    args: argparse.Namespace,
    *,
    extra_local: list[str] | None = None,
    extra_remote: list[str] | None = None,
    say: Any = None,
    progress: Any = None,
    on_start: Any = None,
) -> tuple[int, dict[str, Any]]:
    """Run the pair; returns (exit code, summary), 1 when a daemon failed. ``on_start(start)``: called
    once both are ready (agreed start, monotonic s); ``progress(line)``: about every second while they
    run. A wrong argument raises ``UsageError`` (or ``ConfigError``) before anything starts.
    """
    if args.duration is not None:
        check_number(args.duration, "--duration", low=0.0, low_open=True, high=7 * 24 * 3600)
    check_live_args(args)
    from teleop.shared.core.scenario import load_scenario
    from teleop.shared.runtime.telemetry.viewer import parse_viewer

    try:
        viewer = parse_viewer(args.viewer)
    except ValueError as exc:
        raise UsageError(str(exc)) from exc
    recording = None
    if viewer.kind == "save" and viewer.path is not None:  # checked before anything runs (--out is, below)
        recording = recording_target(viewer.path, Path(args.out))
        writable_dir(recording.parent, "--viewer save")
    mcap = mcap_target(args)
    if mcap is not None and mcap.parent != Path(args.out):  # OUT itself is checked below
        from teleop.tools.export import check_output

        check_output(mcap)
    scenario = load_scenario(args.scenario)  # a bad scenario stops here, before any process starts
    if args.duration is None:
        args.duration = scenario.duration
    ros2 = demo_ros2(args, scenario, say)
    resolve_network(args, say)
    if ros2:
        extra_local, extra_remote = [*(extra_local or []), *ros2], [*(extra_remote or []), *ros2]
    out = prepare_run_dir(args.out, force=getattr(args, "force", False))
    with placement_for(args) as placement:
        network = placement_words(placement, hosts=args.hosts, router=bool(args.router))
        local, remote, start_at = start_pair(
            args, extra_local=extra_local, extra_remote=extra_remote, placement=placement
        )
        watch = PairWatch({"remote": remote, "local": local}, start_at + args.duration,
                          {side: out / f"{side}.log" for side in SIDES})  # fmt: skip
        deadline = start_at + args.duration + 15.0
        try:
            if on_start is not None:
                on_start(start_at)
            if progress is not None:
                while time.perf_counter() < deadline and watch.check():
                    elapsed = time.perf_counter() - start_at
                    progress(progress_line("teleop-demo", elapsed, args.duration, station_progress(out)))
                    watch.wait(min(deadline, time.perf_counter() + 1.0))
            watch.wait(deadline)
            codes = watch.finish(deadline)
        except KeyboardInterrupt:
            with held_signals():  # a second Ctrl-C or SIGTERM must not cut the stopping short
                for proc in (local, remote):
                    proc.send_signal(signal.SIGINT)
                codes = watch.finish(time.perf_counter() + 5)
            watch.failed, watch.reason = watch.failed or "demo", watch.reason or "interrupted"
    for name in (KEY_FILE, "operator.key", "status.key"):  # the run's keys are of no use after it: not left behind
        (out / name).unlink(missing_ok=True)
    tidy_start(out)
    summary = collect_summary(out)
    summary["exit_codes"] = {side: codes[side] for side in SIDES}
    summary["scenario"] = scenario.name
    summary["session"] = args.session
    summary["port"] = args.port
    summary["duration_s"] = args.duration
    summary["hosts"] = args.hosts
    summary["router"] = bool(args.router)
    summary["network"] = network
    bad = next((s for s in SIDES if codes[s] != 0 or "error" in summary[s]), None)
    ok = watch.failed is None and bad is None
    if watch.failed is None and bad is not None:
        line = last_error_line(out / f"{bad}.log")
        watch.failed, watch.reason = bad, f"the {bad} daemon exited with {codes[bad]}" + (f": {line}" if line else "")
    summary["ok"] = ok
    if not ok:
        summary["failed"] = {"daemon": watch.failed, "reason": watch.reason}
    if args.viewer.startswith("save"):
        # each side's segments (<side>.rrd, <side>.001.rrd, ...) become one recording, written once
        parts = [p for side in SIDES for p in sorted(out.glob(f"{side}.*rrd"), key=_segment_index)
                 if p.name.split(".")[0] == side]  # fmt: skip
        if parts:
            from teleop.tools.recording import merge_recordings

            target = recording or out / "recording.rrd"
            merge_recordings(parts, target)
            summary["recording"] = str(target)
            for part in parts:
                if part.resolve() != target.resolve():
                    part.unlink()
    if ok:
        summary["control"] = judge_control(out, scenario)
    else:  # a failed run's traces are partial: no verdict that could read as success
        summary["control"] = {"verdict": f"verdict: not judged: the run failed ({watch.reason})"}
    if mcap is not None:
        summary["mcap"] = write_mcap(out, mcap, args.session)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    code = EXIT_INTERRUPTED if watch.failed == "demo" else EXIT_OK if ok else EXIT_FAILED
    if code == EXIT_OK and "error" in summary.get("mcap", {}):
        code = EXIT_FAILED  # --mcap asked for and not written: a failure (the traces and summary are kept)
    return code, summary


def write_mcap(out: Path, target: Path, session: str) -> dict[str, Any]:
    """``--mcap``: the run's traces as MCAP (:func:`teleop.tools.export.export_run`); what was written, or
    why not (a failed export is the demo's exit 1, after its traces and summary are kept)."""
    from teleop.tools.export import export_run, summary_line

    try:
        result = export_run(out, target, session=session)
    except (UsageError, OSError) as exc:
        return {"error": f"no MCAP written: {exc}"}
    except Exception as exc:  # an export's bug must not lose the run's summary.json
        return {"error": f"no MCAP written: {type(exc).__name__}: {exc}"}
    return {
        "path": str(target),
        "messages": result.messages,
        "seconds": result.seconds,
        "line": summary_line(result, "teleop-demo"),
    }


def _segment_index(path: Path) -> int:
    """0 for ``local.rrd``, n for ``local.00n.rrd`` (a telemetry worker's later segments)."""
    middle = path.name.split(".")[1:-1]
    return int(middle[0]) if middle and middle[0].isdigit() else 0


def judge_control(out: Path, scenario: Any) -> dict[str, Any]:
    """Whether control worked, from both daemons' traces (:func:`teleop.shared.core.metrics.quality_of_views`)."""
    from teleop.shared.core.metrics import quality_of_views
    from teleop.shared.core.trace import load_trace

    try:
        return quality_of_views(load_trace(out / "local.npz"), load_trace(out / "remote.npz"), scenario)
    except (OSError, ValueError, KeyError) as exc:
        return {"verdict": f"verdict: not judged ({exc})"}


def written_files(out: Path, summary: dict[str, Any]) -> list[str]:
    """The files of a run that exist, for the closing line."""
    names = [
        "summary.json",
        *(f"{side}{suffix}" for side in SIDES for suffix in (".npz", ".chunks", ".summary.json", ".log", ".rrd")),
    ]
    found = [n for n in names if (out / n).exists()]
    for key in ("recording", "mcap"):
        value = summary.get(key)
        path = value.get("path") if isinstance(value, dict) else value
        if isinstance(path, str) and Path(path).exists():
            found.append(str(Path(path).relative_to(out)) if Path(path).is_relative_to(out) else path)
    return found


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> int:
        stop_on_sigterm()
        display = Display(sys.stdout.isatty(), every=5.0, width=220)
        code, summary = run_demo(args, say=lambda line: print(line, file=sys.stderr, flush=True), progress=display.show)
        display.close()
        print(
            f"teleop-demo: {summary['scenario']} for {args.duration:g} s, {summary['network']}, session {args.session}"
        )
        print(format_table(summary))
        out = Path(args.out)
        from teleop.tools.plot import plot_run

        try:
            figures = [f.name for f in plot_run(out)]
        except (OSError, ValueError, KeyError) as exc:
            print(f"teleop-demo: no figures: cannot read the traces in {out} ({exc})", file=sys.stderr)
            figures = []
        print(f"wrote {file_listing(out, [*written_files(out, summary), *figures])}")
        print(summary["control"]["verdict"])
        if "mcap" in summary:
            print(summary["mcap"].get("line") or f"teleop-demo: {summary['mcap']['error']}",
                  file=sys.stdout if "line" in summary["mcap"] else sys.stderr)  # fmt: skip
        if "recording" in summary:
            from teleop.shared.runtime.telemetry.viewer import viewer_hints

            print("\n".join(viewer_hints(summary["recording"])))
        if code and "failed" in summary:  # (else only --mcap failed: its line is above)
            print(f"teleop-demo: FAILED: {summary['failed']['reason']} (see {out}/{summary['failed']['daemon']}.log)",
                  file=sys.stderr)  # fmt: skip
        return code

    return run_command("teleop-demo", body, debug=wants_debug(argv))


if __name__ == "__main__":
    raise SystemExit(main())
