"""``teleop-sweep``: stability, convergence and transparency maps of a scenario over a grid.

Each ``--vary`` is one axis (one to three) over dotted paths of the scenario's TOML document
(:mod:`.grid`); every point is re-parsed by the scenario loader and run by a :mod:`.runner`
(:mod:`.run`: tasks, results.csv, resume; :mod:`.report`: maps and report.md). docs/SWEEP.md
has the outputs and the metrics. Exit codes: 0 done, 2 usage or configuration error (nothing
run), 130 interrupted (the finished rows are kept; ``--resume`` runs the rest).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, NoReturn

from teleop.shared.core.scenario import LAWS
from teleop.shared.runtime.cli import (
    EXIT_INTERRUPTED,
    UsageError,
    check_number,
    command_parser,
    fail_line,
    prepare_run_dir,
    run_command,
    wants_debug,
    writable_dir,
)
from teleop.tools.sweep.grid import MAX_AXES, parse_vary
from teleop.tools.sweep.run import (
    PHYSICS_OVERRIDES,
    Sweep,
    execute,
    load_sweep,
    physics_note,
    read_results,
    tasks_of,
    write_meta,
    write_point_files,
    write_results,
)
from teleop.tools.sweep.runner import choose_runner

PROG = "teleop-sweep"
SWEEP_FILES = ("results.csv", "results.csv.tmp", "results.parquet", "meta.json.tmp")


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise UsageError(message)


def build_parser() -> argparse.ArgumentParser:
    p = command_parser(
        PROG,
        "Stability, convergence and transparency maps of a scenario over a grid of its numeric fields "
        "(run through the simulator on every core); writes results.csv, meta.json, heat maps and report.md.",
        [
            "teleop-sweep --scenario paper-law2 --vary gains.law2.lam=1:48:8 --vary "
            "'channel.local_to_remote.delay.offset,channel.remote_to_local.delay.offset=0.05:2:8' --log "
            "--duration 20 --out out/sweep",
            "teleop-sweep --scenario paper-law2 --vary gains.law2.lam=1:24:4 --compare law1,law2,pdd --out out/cmp",
        ],
        parser_class=_Parser,
    )
    p.add_argument("--scenario", required=True, help="scenario name (scenarios/NAME.toml) or path")
    p.add_argument("--vary", action="append", required=True, metavar="PATH[,PATH...]=START:STOP:N",
                   help="one axis (repeat for up to 3): dotted paths moving together and their range")  # fmt: skip
    p.add_argument("--log", action="store_true", help="geometric spacing on every axis")
    p.add_argument("--duration", type=float, default=None, help="seconds per run (default: the scenario's)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="processes (default: the cores)")
    p.add_argument("--seeds", type=int, default=1, help="channel seeds per point (scenario.seed, +1, ...)")
    p.add_argument("--physics", default=None, choices=PHYSICS_OVERRIDES, help="override [remote] physics for the "
                   "whole sweep: fast-wall (the compiled wall standing in for pymunk, cross-validated in "
                   "tests/test_fast_wall.py) or model (no wall); either runs in the kernel engine (default: the scenario's own)")  # fmt: skip
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--resume", action="store_true", help="run only the points not yet in DIR/results.csv")
    p.add_argument(
        "--compare", default=None, help="laws side by side, e.g. law1,law2,pdd (default: the scenario's law alone)"
    )
    p.add_argument("--no-plots", action="store_true", help="skip the figures and report.md")
    p.add_argument("--debug", action="store_true", help="tracebacks on errors")
    return p


def _laws(text: str | None) -> list[str] | None:
    if text is None:
        return None
    laws = [w.strip() for w in text.split(",") if w.strip()]
    bad = [w for w in laws if w not in LAWS]
    if not laws or bad:
        raise UsageError(f"--compare: unknown law(s) {', '.join(bad) or '(none given)'} (known: {', '.join(LAWS)})")
    if len(set(laws)) != len(laws):
        raise UsageError(f"--compare: a law named twice in {text!r}")
    return laws


def _prepare_out(out: str, sweep: Sweep, resume: bool) -> Path:
    path = Path(out)
    if resume:
        meta_path = path / "meta.json"
        if not meta_path.exists():
            raise UsageError(f"--resume: {out} holds no sweep (no meta.json); drop --resume to start one")
        try:
            old = json.loads(meta_path.read_text()).get("definition")
        except (OSError, json.JSONDecodeError) as exc:
            raise UsageError(f"--resume: cannot read {meta_path}: {exc}") from exc
        if old != sweep.definition():
            raise UsageError(f"--resume: {out} holds a different sweep (scenario, axes, laws, seeds, duration or physics "
                             f"differ); use another --out or drop --resume")  # fmt: skip
        return writable_dir(path)
    p = prepare_run_dir(path)
    for name in SWEEP_FILES:
        (p / name).unlink(missing_ok=True)
    for sub in ("points", "rerun"):
        if (p / sub).is_dir():
            import shutil

            shutil.rmtree(p / sub)
    return p


def run(args: argparse.Namespace) -> int:
    """The sweep of the parsed arguments (raises UsageError / ConfigError before anything runs)."""
    from teleop import __version__

    check_number(args.jobs, "--jobs", low=1)
    check_number(args.seeds, "--seeds", low=1)
    if args.duration is not None:
        check_number(args.duration, "--duration", low=0.0, low_open=True)
    if len(args.vary) > MAX_AXES:
        raise UsageError(f"--vary given {len(args.vary)} times: at most {MAX_AXES} axes")
    axes = [parse_vary(v, log=args.log) for v in args.vary]
    labels = [p for a in axes for p in a.paths]
    if len(set(labels)) != len(labels):
        raise UsageError("--vary: a path on two axes")
    sweep, scenario = load_sweep(args.scenario, axes, laws=_laws(args.compare), seeds=args.seeds,
                                 duration=args.duration, physics=args.physics)  # fmt: skip
    tasks = tasks_of(sweep)
    out = _prepare_out(args.out, sweep, args.resume)
    runner = choose_runner(scenario, runs=len(tasks), jobs=args.jobs, duration=sweep.duration)
    done = read_results(out / "results.csv", sweep.columns) if args.resume else {}
    done = {k: v for k, v in done.items() if k in {t.id for t in tasks}}
    write_point_files(tasks, out)
    meta: dict[str, Any] = {
        "definition": sweep.definition(),
        "scenario": scenario.name,
        "version": __version__,
        "runner": {"name": runner.name, "why": runner.why, "jobs": args.jobs},
        "physics": physics_note(scenario.remote.physics, args.physics),
        "argv": args.argv,
        "status": "running",
        "started_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    if args.resume:  # keep what the earlier part(s) of this sweep took
        old = json.loads((out / "meta.json").read_text())
        meta["earlier_timings"] = [*old.get("earlier_timings", []), *([old["timings"]] if "timings" in old else [])]
    write_meta(out, meta)
    status, code = "done", 0
    try:
        meta["timings"] = execute(sweep, tasks, runner, args.jobs, out, done)
    except KeyboardInterrupt:
        status, code = "interrupted", EXIT_INTERRUPTED
        print(file=sys.stderr)
    write_results(out / "results.csv", sweep.columns, done)
    meta.update(status=status, runs_done=len(done), runs_total=len(tasks))
    if code == 0:
        from teleop.tools.sweep.report import write_parquet, write_report

        parquet = write_parquet(out / "results.csv")
        meta["parquet"] = parquet is not None
        write_meta(out, meta)
        files = [] if args.no_plots else write_report(sweep, done, out, meta)
        fail_line(PROG, f"wrote {out}/results.csv ({len(done)} rows)" + (", results.parquet" if parquet else "")
                  + f", meta.json, points/, {len(files)} figure/report file(s)")  # fmt: skip
    else:
        write_meta(out, meta)
        fail_line(PROG, f"interrupted: {len(done)} of {len(tasks)} runs in {out}/results.csv; "
                        f"run again with --resume to finish")  # fmt: skip
    return code


def main(argv: list[str] | None = None) -> int:
    raw = list(sys.argv[1:] if argv is None else argv)

    def body() -> int:
        args = build_parser().parse_args(raw)
        args.argv = raw
        return run(args)

    return run_command(PROG, body, debug=wants_debug(raw))
