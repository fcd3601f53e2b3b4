"""``teleop-fleet``: N independent pairs of station daemons through a Zenoh router (or a two-router
mesh), measured as the fleet grows; see its ``--help`` and docs/FLEET.md.

Running one size: :mod:`teleop.tools.fleet.run`; the figures and the report: :mod:`teleop.tools.fleet.report`.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import shlex
import sys
from dataclasses import replace
from typing import Any

from teleop.shared.runtime.cli import (
    EXIT_FAILED,
    EXIT_OK,
    UsageError,
    command_parser,
    float_flag,
    int_flag,
    prepare_run_dir,
    run_command,
    stop_on_sigterm,
    wants_debug,
)

PROG = "teleop-fleet"
MAX_PAIRS = 32


def build_parser() -> argparse.ArgumentParser:
    p = command_parser(
        PROG,
        "N independent pairs of station daemons (each its own session and pair key, real processes) through "
        "one Zenoh router or a two-router mesh, the stations clients of the router(s), beside an idle probe "
        "and a fleet console (teleop-status --watch --fleet). Router a is SIGKILLed and restarted during the run "
        "(--router-restart-at). Writes report.md, report.json and plots of RTT, missed ticks and CPU against N "
        "into --out, each size's daemons' logs and summaries in OUT/pairs-N/.",
        [
            "teleop-fleet --pairs 2 --duration 10",
            "teleop-fleet --sweep 1,2,4 --rate 1000 --routers 2 --out out/fleet",
            "teleop-fleet --pairs 2 --churn-every 5 --duration 30   # also a no-churn run of the same size",
        ],
        epilog="Exit status: 0 every daemon ran to its end, 1 one failed (named), 2 bad usage.",
    )
    p.add_argument("--pairs", default="2", metavar="N", help=f"pairs to run, 1-{MAX_PAIRS} (default 2)")
    p.add_argument("--sweep", metavar="LIST", help="sizes to run one after another into one report, e.g. 1,2,4 "
                   "(default: --pairs alone)")  # fmt: skip
    p.add_argument("--rate", default="1000", metavar="HZ", help="every daemon's tick rate, 10-10000 Hz (default 1000)")
    p.add_argument("--routers", default="1", metavar="1|2", help="one router, or a two-router mesh (locals on router "
                   "a, remotes on router b) (default 1)")  # fmt: skip
    p.add_argument("--duration", default="20", metavar="S", help="seconds of station time per size (default 20)")
    p.add_argument(
        "--out", default="out/fleet", help="output directory, emptied first if a run made it (default out/fleet)"
    )
    p.add_argument("--force", action="store_true", help="empty --out even if it holds files no teleop run made")
    p.add_argument("--station-mode", default="client", choices=("client", "peer"), help="stations as clients of the "
                   "router(s), or as peers that meet through them and link directly (gossip) (default client)")  # fmt: skip
    p.add_argument("--router-restart-at", metavar="S", help="SIGKILL router a at this station time and start it again "
                   "(0: never; default: 60%% of --duration when that leaves 2 s after --router-down, else never)")  # fmt: skip
    p.add_argument("--router-down", default="1", metavar="S", help="seconds router a stays down (default 1)")
    p.add_argument("--churn-every", default="0", metavar="S", help="SIGKILL pair 0's remote and restart it this "
                   "often, after a run of the same size without churn (neither restarts the router; 0: no churn; default 0)")  # fmt: skip
    p.add_argument("--isolation-check", action="store_true", help="also run an intruder: a remote station with pair "
                   "0's key on the last pair's session (needs 2 pairs or more); the report says what each refused")  # fmt: skip
    p.add_argument("--variants", metavar="LIST", help="A/B: also run each size with each of these changes, one at "
                   f"a time, interleaved: {', '.join(VARIANTS)} (e.g. peer,mesh; default: none)")  # fmt: skip
    p.add_argument("--repeat", default="1", metavar="K", help="run the sizes (and variants) K times, interleaved "
                   "(default 1)")  # fmt: skip
    p.add_argument("--low-latency-router", action="store_true", help="the routers on Zenoh's one-thread runtime")
    p.add_argument("--no-console", action="store_true", help="run no teleop-status console beside the fleet")
    p.add_argument("--scenario", default="paper-law2", help="every pair's scenario (default paper-law2)")
    p.add_argument("--debug", action="store_true", help="show tracebacks with errors")
    return p


#: ``--variants``: each one change against the run's own settings (FleetPlan field, value).
VARIANTS: dict[str, tuple[str, Any]] = {"peer": ("station_mode", "peer"), "mesh": ("routers", 2), "one-router": ("routers", 1),
            "low-latency": ("low_latency_router", True)}  # fmt: skip


def variants_from(text: str | None) -> list[str]:
    """``--variants peer,mesh`` as names of :data:`VARIANTS` (each once)."""
    if text is None:
        return []
    names = [t.strip() for t in str(text).split(",")]
    bad = [n for n in names if n not in VARIANTS]
    if bad or not names:
        raise UsageError(f"--variants {text}: each must be one of {', '.join(VARIANTS)}")
    return list(dict.fromkeys(names))


def sizes_from(text: str | None, pairs: int) -> list[int]:
    """``--sweep 1,2,4`` as sizes (each 1..MAX_PAIRS), else ``[pairs]``."""
    if text is None:
        return [pairs]
    parts = [t.strip() for t in str(text).split(",")]
    if not parts or any(not t for t in parts):
        raise UsageError(f"--sweep {text}: give sizes separated by commas, e.g. 1,2,4")
    return [int_flag(t, "--sweep", low=1, high=MAX_PAIRS) for t in parts]


def plans_from_args(args: argparse.Namespace) -> list[Any]:
    """The sizes to run as :class:`~teleop.tools.fleet.run.FleetPlan` s (checked: one line each)."""
    from teleop.shared.core.scenario import load_scenario
    from teleop.shared.runtime.daemon_cli import rate_flag
    from teleop.tools.fleet.run import FleetPlan

    pairs = int_flag(args.pairs, "--pairs", low=1, high=MAX_PAIRS)
    sizes = sizes_from(args.sweep, pairs)
    rate = rate_flag(args.rate)
    routers = int_flag(args.routers, "--routers", low=1, high=2)
    duration = float_flag(args.duration, "--duration", low=3.0, high=24 * 3600.0)
    down = float_flag(args.router_down, "--router-down", low=0.0, high=60.0)
    if args.router_restart_at is None:  # 60 % into the run, if that leaves 2 s to reconnect in
        restart = 0.6 * duration if 0.6 * duration + down <= duration - 2.0 else 0.0
    else:
        restart = float_flag(args.router_restart_at, "--router-restart-at", low=0.0, high=duration)
    if restart and restart + down > duration - 2.0:
        raise UsageError(f"--router-restart-at {restart:g} with --router-down {down:g} leaves under 2 s of the "
                         f"{duration:g} s run to reconnect in")  # fmt: skip
    churn = float_flag(args.churn_every, "--churn-every", low=0.0, high=3600.0)
    if churn and churn < 2.0:
        raise UsageError(f"--churn-every must be 0 (none) or >= 2 s, got {churn:g}")
    if churn and churn > duration - 3.0:
        raise UsageError(f"--churn-every {churn:g} leaves no restart in a {duration:g} s run")
    if args.isolation_check and max(sizes) < 2:
        raise UsageError("--isolation-check needs 2 pairs or more (the intruder takes pair 0's key to another pair)")
    load_scenario(args.scenario)  # a bad scenario stops here, before any process starts
    base = FleetPlan(pairs=1, rate_hz=rate, routers=routers, duration_s=duration, scenario=args.scenario,
                     station_mode=args.station_mode, router_restart_at_s=restart, router_down_s=down,
                     low_latency_router=args.low_latency_router, console=not args.no_console,
                     isolation_check=args.isolation_check)  # fmt: skip
    variants = variants_from(args.variants)
    repeat = int_flag(args.repeat, "--repeat", low=1, high=20)
    plans = [
        replace(base, pairs=n, repeat=k if repeat > 1 else 0)
        if name == "base"
        else replace(
            base, pairs=n, variant=name, repeat=k if repeat > 1 else 0, **{VARIANTS[name][0]: VARIANTS[name][1]}
        )
        for k in range(repeat)
        for n in sizes
        for name in ("base", *variants)
    ]
    if churn:  # each size without churn, then with it; neither restarts the router (one change at a time)
        plans = [
            replace(q, router_restart_at_s=0.0) for plan in plans for q in (plan, replace(plan, churn_every_s=churn))
        ]
    return plans


def run_fleet(args: argparse.Namespace, argv: list[str] | None) -> int:
    from teleop.tools.fleet.report import added_figures, churn_compare, render_markdown, size_figures, write_plots
    from teleop.tools.fleet.run import run_size
    from teleop.tools.machine import machine, machine_description

    plans = plans_from_args(args)
    out = prepare_run_dir(args.out, force=args.force)
    stop_on_sigterm()
    started = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
    loadavg = [round(x, 2) for x in os.getloadavg()]
    sizes = []
    for plan in plans:
        d = out / plan.dir_name
        d.mkdir(parents=True, exist_ok=True)
        sizes.append(size_figures(run_size(plan, d)))
        f = sizes[-1]["fleet"]
        print(f"{PROG}: {plan.pairs} pair(s): RTT p50/p99 {f['rtt_p50_us'] or 0:.0f}/{f['rtt_p99_us'] or 0:.0f} us, "
              f"missed max {100 * (f['missed_share_max'] or 0):.2f}%, router CPU {f['router_cpu_mean'] or 0:.0f}%"
              + (f"; FAILED: {sizes[-1]['failed']}" if sizes[-1]["failed"] else ""), flush=True)  # fmt: skip
    added_figures(sizes)
    doc: dict[str, Any] = {
        "command": shlex.join([PROG, *(sys.argv[1:] if argv is None else argv)]),
        "machine": machine_description(),
        "machine_figures": machine(),
        "started": started,
        "loadavg": loadavg,
        "sizes": sizes,
    }
    for k, s in enumerate(sizes):
        if s["plan"]["churn_every_s"] and k > 0:
            doc["churn_compare"] = churn_compare(sizes[k - 1], s)
    doc["plots"] = write_plots(sizes, out)
    (out / "report.json").write_text(json.dumps(doc, indent=2, default=str))
    (out / "report.md").write_text(render_markdown(doc))
    print(f"{PROG}: wrote {out}/report.md, report.json, {', '.join(doc['plots'])}")
    failed = [s["failed"] for s in sizes if s["failed"]]
    for line in failed:
        print(f"{PROG}: FAILED: {line}", file=sys.stderr)
    return EXIT_FAILED if failed else EXIT_OK


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_command(PROG, lambda: run_fleet(args, argv), debug=wants_debug(argv))
