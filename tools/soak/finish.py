"""After a soak (or from the ``run.json`` it left, ``--report-from``): the report assembled from
what the run wrote, plotted and written (``report.json``, ``report.md``), the summary and the
verdict printed, and the exit status (:mod:`teleop.tools.soak`). No threads, no processes.
"""

from __future__ import annotations

import argparse
import csv
import datetime as _dt
import json
import math
import shlex
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from teleop.shared.config import ConfigError
from teleop.shared.runtime.cli import UsageError
from teleop.shared.side import SIDES
from teleop.tools.demo import collect_summary, format_table
from teleop.tools.machine import machine_description
from teleop.tools.soak.plots import plot_all
from teleop.tools.soak.report import _f, build_report, report_markdown
from teleop.tools.soak.thresholds import Thresholds, configured_loss, load_thresholds, loss_models, profile_path
from teleop.tools.tables import file_listing, text_table


def report_from(directory: Path, thresholds: str | None) -> int:
    """Rebuild report.json / report.md / plots of a finished soak from what it left in ``directory``."""
    try:
        run = json.loads((directory / "run.json").read_text())
    except (OSError, ValueError) as exc:
        raise UsageError(f"{directory}: no run.json ({exc})") from None
    args = argparse.Namespace(**run["args"])
    args.out = str(directory)
    th = load_thresholds(thresholds if thresholds is not None else args.thresholds)
    conf = configured_loss(profile_path(args.profile))
    resources: list[dict[str, float]] = []
    if (directory / "resources.csv").exists():
        with open(directory / "resources.csv", newline="") as fh:
            resources = [
                {k: float(v) if v not in ("", None) else math.nan for k, v in row.items()} for row in csv.DictReader(fh)
            ]
    report = assemble(args, th, conf, directory, run, resources)
    return finish(args, directory, report, run["interrupted"], rebuilt=True)


def finish(
    args: argparse.Namespace, out: Path, report: Mapping[str, Any], interrupted: bool, *, rebuilt: bool = False
) -> int:
    """Print the summary table, the verdict and the files written (``rebuilt``: only the report's); the exit status."""
    profile = args.profile
    print(format_table(collect_summary(out)))
    probe = report.get("probe") or {}
    pl = probe.get("lateness_us") or {}
    print(
        f"idle probe: lateness p50 / p99 / max {_f(pl.get('p50'))} / {_f(pl.get('p99'))} / {_f(pl.get('max'))} us, "
        f"missed {probe.get('missed_ticks')}"
    )
    print(
        text_table(
            ["check", "result", "note"],
            [[c["name"], c["status"], c["note"]] for c in report["checks"]],
            align="lll",
            indent="  ",
        )
    )
    verdict = "PASSED" if report["passed"] else f"FAILED ({len(report['failures'])} check(s))"
    names = ["report.json", "report.md", *report.get("plots", [])]
    if not rebuilt:  # a run also leaves the probe's, the sampler's and the daemons' files
        names += ["resources.csv", "run.json", "probe.json", "probe.npz", "probe.log"] + [
            f"{side}{suffix}" for side in SIDES for suffix in (".npz", ".chunks", ".summary.json", ".log")
        ]
    print(f"teleop-soak: {profile} for {args.duration:g} s {verdict}; wrote {file_listing(out, names)}")
    print(f"teleop-soak: read {out}/report.md first (its Checks table says what held)")
    if interrupted:
        print("teleop-soak: interrupted; the report covers what ran", file=sys.stderr)
        return 130
    return 0 if report["passed"] else 1


def assemble(
    args: argparse.Namespace,
    th: Thresholds,
    conf: Mapping[str, float],
    out: Path,
    run: Mapping[str, Any],
    resources: list[dict[str, float]],
) -> dict[str, Any]:
    """Read what the run left in ``out``, build, plot and write the report (``run``: what run.json holds)."""
    from teleop.shared.core.trace import load_trace

    summaries: dict[str, Any] = {}
    traces: dict[str, Any] = {}
    for side in SIDES:
        p = out / f"{side}.summary.json"
        summaries[side] = (
            json.loads(p.read_text()) if p.exists() else {"error": f"{side} wrote no summary (see {side}.log)"}
        )
        try:
            traces[side] = load_trace(out / f"{side}.npz")
        except (OSError, ValueError):
            traces[side] = {}
    probe = None
    probe_late = None
    if (out / "probe.json").exists():
        probe = json.loads((out / "probe.json").read_text())
        with np.load(out / "probe.npz") as data:
            probe_late = np.asarray(data["lateness_us"], dtype=np.float64)
    command = "teleop-soak " + shlex.join(getattr(args, "argv", None) or [])
    meta = {
        "command": command,
        "date": _dt.datetime.fromtimestamp(run["started"], _dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC"),
        "machine": machine_description(),
        "commit": run.get("commit"),
        "loadavg_end": run.get("loadavg_end"),
        **{k: getattr(args, k) for k in ("hosts", "port", "session")},
        "trace_decimation": run["decimation"],
        "wall_s": run["wall_s"],
        "interrupted": run["interrupted"],
        "requested_duration_s": getattr(args, "requested_duration", args.duration),
        "scenario": str(profile_path(args.profile)),
        "failed": dict(run["failed"]) if run.get("failed") else None,
        "realtime": {k: getattr(args, k, None) for k in ("realtime", "rt_priority", "cpu", "lock_memory")},
    }
    try:
        models = loss_models(profile_path(args.profile))
    except ConfigError:
        models = None
    report = build_report(
        profile=args.profile,
        duration_s=args.duration,
        summaries=summaries,
        traces=traces,
        probe=probe,
        configured=conf,
        th=th,
        exit_codes=run["exit_codes"],
        meta=meta,
        resources=resources,
        models=models,
    )
    notes = [
        "Lateness and missed ticks are judged against the idle probe run in its own process over the same window.",
        "Tick-lateness percentiles of the daemons and of the probe cover the whole run (TickStats histograms, "
        "bins of ~2 %); the probe's CDF plot uses its last 600 000 ticks (its ring); missed ticks count the whole run.",
        "Daemon lateness and transport latency CDFs are drawn from the daemons' percentiles (p50, p99, p99.9, max): "
        "the daemons keep histograms, not per-tick samples; the probe's CDF is per tick.",
        "RSS growth is judged from the soak's per-second samples between the memory warm-up and the daemon's last "
        "tick, net of the tick-statistics ring pages committed meanwhile (teleop.shared.runtime.pacing.TickStats preallocates "
        "2 x 600 000 float64 with np.zeros; the kernel commits the pages, in 2 MiB huge pages, as the first 10 "
        "minutes of ticks fill them, 9.2 MiB), modelled as 16 B a tick; the huge pages make that model exact only "
        "when the ring is empty or full at the ends of the span (else off by up to 2 MiB per array). Cross-check: "
        "the growth net of the idle probe's own growth (it holds the same ring). The raw figures are beside them.",
    ]
    if run["interrupted"]:
        notes.append(
            f"The run was interrupted after {args.duration:g} s of the {meta['requested_duration_s']:g} s asked "
            "for: figures cover only what ran."
        )
    if not report.get("machine_quiet"):
        notes.append(
            "The machine was not quiet (probe p99 above the quiet limit): transport latency p99 is reported, "
            "not judged."
        )
    report["notes"] = notes
    report["plots"] = []
    try:
        report["plots"] = plot_all(report, traces, probe_late, resources, out)
    except Exception as exc:  # a plot must never hide the report
        report["notes"].append(f"plotting failed: {exc!r}")
    if resources:
        keys = sorted({k for r in resources for k in r}, key=lambda k: (k != "t", k))
        with open(out / "resources.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=keys)
            w.writeheader()
            w.writerows(resources)
        report["resources"] = {
            "samples": len(resources),
            "file": "resources.csv",
            "rss_max_mb": {n: _series_max(resources, f"{n}_rss_mb") for n in ("local", "remote", "probe")},
        }
    (out / "report.json").write_text(json.dumps(report, indent=2, default=_json_default))
    (out / "report.md").write_text(report_markdown(report))
    return report


def _series_max(rows: Sequence[Mapping[str, float]], key: str) -> float | None:
    return max((r[key] for r in rows if key in r and math.isfinite(r[key])), default=None)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Mapping):
        return dict(obj)
    raise TypeError(f"not JSON-serialisable: {type(obj).__name__}")
