"""``teleop-soak``: both daemons for a long run under a network profile, beside an idle probe.

Usage::

    teleop-soak --duration S [--profile NAME] [--hosts one|two] [--out DIR] [--thresholds FILE]
                [--port P] [--session NAME] [--trace-decimation N]
    teleop-soak --report-from DIR [--thresholds FILE]

What it does:

1. Starts ``teleop-remote`` and ``teleop-local`` with the profile's scenario
   (``scenarios/soak-NAME.toml``) through :func:`teleop.tools.demo.start_pair`: on loopback
   (``--hosts one``), or each in its own network namespace joined by a veth bridge
   (``--hosts two``, root only; :mod:`teleop.tools.netns`, removed on exit, Ctrl-C included).
2. Runs an idle sleep-spin probe (:class:`teleop.shared.runtime.pacing.ProbeThread`) in a process of its own
   (so it shares no GIL with anything) over exactly the daemons' ticking window, and samples
   the RSS and CPU of the two daemons and the probe every second (psutil).
3. Shows a progress line while stdout is a terminal, and otherwise logs one every
   ``--progress-every`` seconds (both stations' mode, rate, lateness and |e| from the status
   lines in their logs, and the RSS and CPU of the daemons and the probe).
4. Writes into DIR: ``report.json`` (every figure below), ``report.md``, ``resources.csv``
   (the per-second samples), ``probe.json``/``probe.npz`` and the plots ``latency.png``
   (tick lateness and transport latency), ``loss.png`` (peer-sample staleness and emulated
   delay over time), ``coordination.png`` (|e_l|, |e_r| over time), ``memory.png`` (RSS, CPU);
   the daemons leave ``local.npz``, ``remote.npz``, their summaries and logs beside them.
5. Judges the figures against thresholds (``scenarios/soak-thresholds.toml``, or
   ``--thresholds FILE``) and exits 1 when one is broken (the report says which), 0 when all
   hold, 2 on a usage error, 130 when interrupted (a partial report is still written).

How the two stations are combined: each top-level timing figure (lateness, missed ticks,
transport and added latency) is the worse of the two stations (maximum per figure); the
per-station values are under ``stations.local`` / ``stations.remote``. Transport latency is
measured by the receiver, so ``stations.local.transport_latency_us`` is the remote-to-local
direction. Loss is per direction.
"""

from __future__ import annotations

import argparse
import csv
import datetime as _dt
import json
import math
import os
import shlex
import signal
import subprocess
import sys
import time
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from teleop.shared.config import ConfigError, check_keys, get_float, get_table
from teleop.shared.core.scenario import SCENARIO_DIR, load_scenario
from teleop.shared.runtime.cli import check_number, command_parser, prepare_run_dir, run_command, wants_debug
from teleop.tools.demo import (
    PairWatch,
    add_live_args,
    check_live_args,
    collect_summary,
    format_table,
    placement_for,
    progress_line,
    resolve_network,
    start_pair,
    station_progress,
    stop_process,
)
from teleop.tools.tables import file_listing, markdown_table, text_table

DEFAULT_SOAK_PORT = 7650

SIDES = ("local", "remote")
PEER = {"local": "remote", "remote": "local"}
DIRECTIONS = {"local_to_remote": ("local", "remote"), "remote_to_local": ("remote", "local")}
DEFAULT_THRESHOLDS = SCENARIO_DIR / "soak-thresholds.toml"
LEAD_TIME_S = 3.0  # s between starting the processes and the agreed first tick
GRACE_S = 20.0  # s a daemon may overrun its duration before it is signalled
COUPLED, HOLDING = 2, 3  # teleop.shared.core.coupling's mode codes (the trace's mode columns)
#: Bytes the daemon's TickStats commits per tick until its rings are full (two float64 rings).
TICK_RING_BYTES = 16
MB = 2**20


# ------------------------------------------------------------------------------------------
# Profiles and thresholds
# ------------------------------------------------------------------------------------------


def profile_path(name: str) -> Path:
    """``scenarios/soak-NAME.toml`` (a path to a .toml file is taken as is)."""
    if name.endswith(".toml"):
        return Path(name)
    return SCENARIO_DIR / f"soak-{name}.toml"


def known_profiles() -> list[str]:
    return sorted(p.stem[len("soak-") :] for p in SCENARIO_DIR.glob("soak-*.toml") if p.stem != "soak-thresholds")


@dataclass(frozen=True)
class Thresholds:
    """Pass/fail limits of a soak (see ``scenarios/soak-thresholds.toml`` for each field's meaning)."""

    lateness_p99_ratio: float = 1.5
    quiet_probe_p99_us: float = 200.0
    quiet_lateness_p99_us: float = 300.0
    missed_excess_fraction: float = 0.001
    loss_abs_error: float = 0.01
    transport_p99_us: float = 1000.0
    rss_growth_mb: float = 5.0
    rss_min_duration_s: float = 600.0
    rss_warmup_s: float = 60.0
    warmup_s: float = 5.0
    coordination_default_rad: float = 0.5
    coordination_max_rad: Mapping[str, float] = field(default_factory=dict)

    def coordination_bound(self, profile: str) -> float:
        return float(self.coordination_max_rad.get(profile, self.coordination_default_rad))


def thresholds_from_doc(doc: Mapping[str, Any], base: Thresholds | None = None) -> Thresholds:
    """Parse a thresholds document (the TOML as a dict) over ``base``; errors name the field."""
    b = base or Thresholds()
    check_keys(doc, {"lateness", "missed_ticks", "loss", "transport_latency", "memory", "coordination_error"}, "")

    def num(table: str, key: str, default: float, **kw: Any) -> float:
        return get_float(get_table(doc, table, ""), key, table, default=default, min_value=0.0, **kw)

    for table, keys in (
        ("lateness", {"p99_ratio_to_probe", "quiet_probe_p99_us", "quiet_p99_us"}),
        ("missed_ticks", {"max_excess_fraction"}),
        ("loss", {"max_abs_error"}),
        ("transport_latency", {"p99_us"}),
        ("memory", {"max_growth_mb", "min_duration_s", "warmup_s"}),
        ("coordination_error", {"warmup_s", "default_max_rad", "max_rad"}),
    ):
        check_keys(get_table(doc, table, ""), keys, table)
    coord = get_table(doc, "coordination_error", "")
    per_profile = dict(b.coordination_max_rad)
    bounds = get_table(coord, "max_rad", "coordination_error")
    for name in bounds:
        per_profile[name] = get_float(bounds, name, "coordination_error.max_rad", min_value=0.0, min_exclusive=True)
    return Thresholds(
        lateness_p99_ratio=num("lateness", "p99_ratio_to_probe", b.lateness_p99_ratio),
        quiet_probe_p99_us=num("lateness", "quiet_probe_p99_us", b.quiet_probe_p99_us),
        quiet_lateness_p99_us=num("lateness", "quiet_p99_us", b.quiet_lateness_p99_us),
        missed_excess_fraction=num("missed_ticks", "max_excess_fraction", b.missed_excess_fraction, max_value=1.0),
        loss_abs_error=num("loss", "max_abs_error", b.loss_abs_error, max_value=1.0),
        transport_p99_us=num("transport_latency", "p99_us", b.transport_p99_us),
        rss_growth_mb=num("memory", "max_growth_mb", b.rss_growth_mb),
        rss_min_duration_s=num("memory", "min_duration_s", b.rss_min_duration_s),
        rss_warmup_s=num("memory", "warmup_s", b.rss_warmup_s),
        warmup_s=num("coordination_error", "warmup_s", b.warmup_s),
        coordination_default_rad=num("coordination_error", "default_max_rad", b.coordination_default_rad),
        coordination_max_rad=per_profile,
    )


def load_thresholds(path: str | os.PathLike[str] | None = None) -> Thresholds:
    """The defaults file, then ``path`` over it (each key optional)."""
    th = Thresholds()
    for p in [DEFAULT_THRESHOLDS] + ([Path(path)] if path else []):
        try:
            doc = tomllib.loads(Path(p).read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError("", f"{p}: {exc}") from exc
        th = thresholds_from_doc(doc, th)
    return th


def loss_models(scenario_path: str | os.PathLike[str]) -> dict[str, dict[str, Any]]:
    """Each direction's loss model as described by the channel (``kind``, parameters, ...)."""
    from teleop.shared.protocol.channel import channel_from_config

    scenario = load_scenario(str(scenario_path))
    out: dict[str, dict[str, Any]] = {}
    for name in DIRECTIONS:
        table = scenario.channel.get(name)
        if table is None:
            out[name] = {"kind": "none", "expected_loss": 0.0}
            continue
        line = channel_from_config(table, f"channel.{name}", seed=0, base_dir=str(Path(scenario.path).parent))
        out[name] = dict(line.loss.describe()) | {"expected_loss": float(line.loss.expected_loss)}
    return out


def configured_loss(scenario_path: str | os.PathLike[str]) -> dict[str, float]:
    """Expected loss fraction of each direction's loss model (0 when a direction has none)."""
    return {name: float(m["expected_loss"]) for name, m in loss_models(scenario_path).items()}


def loss_estimate_sd(model: Mapping[str, Any], n: int | None) -> float | None:
    """Standard deviation of a loss fraction measured over ``n`` messages of ``model``.

    Bernoulli: sqrt(p (1 - p) / n). Gilbert-Elliott: the same inflated by (1 + r) / (1 - r),
    r = 1 - p_good_to_bad - p_bad_to_good the lag-one correlation of its state chain (exact for
    loss_good = 0, loss_bad = 1): bursts make a short run's estimate much noisier.
    """
    if not n or n <= 0:
        return None
    kind = model.get("kind")
    p = float(model.get("expected_loss", 0.0))
    if kind == "none" or p <= 0.0:
        return 0.0
    factor = 1.0
    if kind == "gilbert_elliott":
        r = 1.0 - float(model["p_good_to_bad"]) - float(model["p_bad_to_good"])
        factor = (1.0 + r) / (1.0 - r) if r < 1.0 else math.inf
    return math.sqrt(p * (1.0 - p) / n * factor)


# ------------------------------------------------------------------------------------------
# Threshold evaluation (pure)
# ------------------------------------------------------------------------------------------


def _check(checks: list[dict[str, Any]], name: str, status: str, value: Any, limit: Any, note: str) -> None:
    checks.append({"name": name, "status": status, "value": value, "limit": limit, "note": note})


def evaluate(report: Mapping[str, Any], th: Thresholds) -> dict[str, Any]:
    """Judge a report's figures against ``th``. Pure: reads ``report``, returns the verdict.

    Returns:
        ``{"checks": [{name, status (pass | fail | skipped), value, limit, note}, ...],
        "failures": [str, ...], "passed": bool, "machine_quiet": bool | None}``.
        A figure that is missing (None) fails its check, except where the check is skipped.
    """
    checks: list[dict[str, Any]] = []
    probe = report.get("probe") or {}
    probe_p99 = (probe.get("lateness_us") or {}).get("p99")
    quiet = None if probe_p99 is None else probe_p99 <= th.quiet_probe_p99_us

    # daemons running at all
    failed = (report.get("meta") or {}).get("failed")
    if failed:
        _check(checks, f"daemon.{failed['daemon']}", "fail", None, None, failed["reason"])
    for side, code in (report.get("exit_codes") or {}).items():
        if code != 0:
            _check(checks, f"daemon.{side}", "fail", code, 0, f"{side} daemon exited with code {code} (see {side}.log)")
    for side in SIDES:
        if (report.get("stations") or {}).get(side, {}).get("error"):
            _check(checks, f"daemon.{side}", "fail", None, None, report["stations"][side]["error"])

    # tick lateness p99 vs the probe
    late_p99 = (report.get("lateness_us") or {}).get("p99")
    if probe_p99 is None or late_p99 is None:
        _check(checks, "lateness_p99", "fail", late_p99, None, "no probe or no daemon lateness figure")
    else:
        limit = th.lateness_p99_ratio * probe_p99
        how = f"{th.lateness_p99_ratio:g} x probe p99 {probe_p99:.0f} us"
        if quiet and th.quiet_lateness_p99_us > limit:
            limit = th.quiet_lateness_p99_us
            how = f"{th.quiet_lateness_p99_us:g} us (probe p99 {probe_p99:.0f} <= {th.quiet_probe_p99_us:g} us: quiet machine)"
        ok = late_p99 <= limit
        _check(
            checks,
            "lateness_p99",
            "pass" if ok else "fail",
            late_p99,
            limit,
            f"tick lateness p99 {late_p99:.0f} us (worse station) vs limit {how}",
        )

    # missed ticks vs the probe
    missed = report.get("missed_fraction")
    probe_missed = probe.get("missed_fraction")
    if missed is None or probe_missed is None:
        _check(checks, "missed_ticks", "fail", missed, None, "no missed-tick figure from the daemons or the probe")
    else:
        limit = probe_missed + th.missed_excess_fraction
        _check(
            checks,
            "missed_ticks",
            "pass" if missed <= limit else "fail",
            missed,
            limit,
            f"missed fraction {missed:.4%} (worse station) vs probe {probe_missed:.4%} + {th.missed_excess_fraction:.2%}",
        )

    # loss: receiver-measured vs configured, per direction
    loss = report.get("loss") or {}
    for direction in DIRECTIONS:
        conf = (loss.get("configured") or {}).get(direction)
        meas = ((loss.get("measured") or {}).get("receiver") or {}).get(direction)
        if conf is None or meas is None:
            _check(checks, f"loss.{direction}", "fail", meas, conf, f"{direction}: no loss figure")
            continue
        err = abs(meas - conf)
        sd = (loss.get("estimate_sd") or {}).get(direction)
        sd_note = "" if sd is None else f"; sd of the estimate ~{sd:.4f}"
        _check(
            checks,
            f"loss.{direction}",
            "pass" if err <= th.loss_abs_error else "fail",
            meas,
            conf,
            f"{direction}: receiver-measured {meas:.4f} vs configured {conf:.4f} "
            f"(|diff| {err:.4f} <= {th.loss_abs_error:g}{sd_note})",
        )

    # transport latency p99: only judged on a quiet machine
    tl = (report.get("transport_latency_us") or {}).get("p99")
    if tl is None:
        _check(checks, "transport_latency_p99", "fail", None, th.transport_p99_us, "no transport latency figure")
    elif quiet:
        ok = tl <= th.transport_p99_us
        _check(
            checks,
            "transport_latency_p99",
            "pass" if ok else "fail",
            tl,
            th.transport_p99_us,
            f"transport latency p99 {tl:.0f} us (worse direction), machine quiet (probe p99 {probe_p99:.0f} us)",
        )
    else:
        why = "no probe" if probe_p99 is None else f"probe p99 {probe_p99:.0f} us > {th.quiet_probe_p99_us:g} us"
        _check(
            checks,
            "transport_latency_p99",
            "skipped",
            tl,
            th.transport_p99_us,
            f"transport latency p99 {tl:.0f} us reported, not judged: machine not quiet ({why})",
        )

    # memory growth: judged for runs of at least rss_min_duration_s
    duration = float(report.get("duration_s") or 0.0)
    mem = report.get("memory") or {}
    growth = mem.get("rss_growth_after_warmup_net_mb")
    what = f"after the first {th.rss_warmup_s:g} s, net of the tick-statistics rings"
    if growth is None:  # no per-second samples: the daemons' own start and end figures
        growth = mem.get("rss_growth_net_mb")
        what = "daemon start to end, net of the tick-statistics rings"
    if growth is None:
        _check(checks, "rss_growth", "fail", None, th.rss_growth_mb, "no memory figure")
    elif duration < th.rss_min_duration_s:
        _check(
            checks,
            "rss_growth",
            "skipped",
            growth,
            th.rss_growth_mb,
            f"RSS growth {growth:.1f} MiB ({what}) reported, not judged: run of {duration:g} s < {th.rss_min_duration_s:g} s",
        )
    else:
        ok = growth < th.rss_growth_mb
        _check(
            checks,
            "rss_growth",
            "pass" if ok else "fail",
            growth,
            th.rss_growth_mb,
            f"RSS growth {growth:.2f} MiB (worse station, {what}) < {th.rss_growth_mb:g} MiB",
        )

    # coordination error
    profile = str(report.get("profile", ""))
    coord = report.get("coordination_error_rad") or {}
    ce, ce_all = coord.get("max_settled", coord.get("max")), coord.get("max")
    bound = th.coordination_bound(profile)
    if ce is None:
        _check(checks, "coordination_error_max", "fail", None, bound, "no coordination error (traces missing?)")
    else:
        extra = ""
        if "max_settled" in coord:
            extra = (
                f" (while coupled, {coord.get('settle_s', 2.0):g} s clear of holds; over all rows {ce_all:.3f} rad, "
                f"{coord.get('holds', 0)} hold(s))"
            )
        _check(
            checks,
            "coordination_error_max",
            "pass" if ce <= bound else "fail",
            ce,
            bound,
            f"max |e| {ce:.3f} rad after {th.warmup_s:g} s{extra} vs bound {bound:g} rad for profile {profile!r}",
        )

    failures = [f"{c['name']}: {c['note']}" for c in checks if c["status"] == "fail"]
    return {"checks": checks, "failures": failures, "passed": not failures, "machine_quiet": quiet}


# ------------------------------------------------------------------------------------------
# Figures from the summaries, traces and samples
# ------------------------------------------------------------------------------------------


def _worse(values: Sequence[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return max(vals) if vals else None


def _missed_fraction(s: Mapping[str, Any]) -> float | None:
    ticks, missed = s.get("ticks"), s.get("missed_ticks")
    if ticks is None or missed is None or ticks + missed == 0:
        return None
    return missed / (ticks + missed)


def _receiver_loss(link: Mapping[str, Any]) -> float | None:
    """lost / (received - duplicates + lost): the fraction of the sender's sequence numbers never seen."""
    received, lost, dup = link.get("received"), link.get("lost"), link.get("duplicates", 0)
    if received is None or lost is None:
        return None
    distinct = received - (dup or 0)
    return lost / (distinct + lost) if distinct + lost > 0 else None


def coordination_error(
    traces: Mapping[str, Mapping[str, np.ndarray]], warmup_s: float, settle_s: float = 2.0
) -> dict[str, Any]:
    """RMS and max of |e_l| (local trace) and |e_r| (remote trace) after ``warmup_s``.

    RMS is over every joint and kept row; max over joints and rows. ``max_settled`` is the max
    over rows at least ``settle_s`` after either station last was not coupled (holding after a
    link timeout, e.g. when a vCPU stall froze the peer, or ramping back): while one side holds,
    the operator keeps moving the master alone, and the error that piles up then is the hold's,
    not the coupled law's. ``holds`` counts entries into HOLDING after
    the warm-up; ``coupled_fraction`` is the share of kept rows in COUPLED.
    """
    out: dict[str, Any] = {"warmup_s": warmup_s, "settle_s": settle_s, "stations": {}}
    squares: list[np.ndarray] = []
    maxima = []
    settled_maxima = []
    holds_total = 0
    off_times = []  # scenario times at which a station was not coupled (both stations share the origin)
    for side, mode in (("local", "mode_l"), ("remote", "mode_r")):
        tr = traces.get(side) or {}
        if mode in tr and len(tr[mode]):
            t = tr["t_scenario"] if "t_scenario" in tr else tr["t"] - tr["t"][0]
            off_times.append(np.asarray(t)[np.asarray(tr[mode]) != COUPLED])
    off = np.sort(np.concatenate(off_times)) if off_times else np.zeros(0)
    for side, key, mode in (("local", "e_l", "mode_l"), ("remote", "e_r", "mode_r")):
        tr = traces.get(side) or {}
        if key not in tr or len(tr[key]) == 0:
            continue
        t = tr["t_scenario"] if "t_scenario" in tr else tr["t"] - tr["t"][0]
        keep = t >= warmup_s
        e = np.asarray(tr[key])[keep]
        if e.size == 0:
            continue
        rms = float(np.sqrt(np.mean(e**2)))
        mag = np.max(np.abs(e), axis=1) if e.ndim == 2 else np.abs(e)
        mx = float(np.max(mag))
        coupled = holds = mx_settled = None
        if mode in tr:
            m = np.asarray(tr[mode])
            not_coupled = m != COUPLED
            i = np.searchsorted(off, t, side="right")  # off-coupled rows of either station up to t
            last_off = np.where(i > 0, off[np.maximum(i - 1, 0)], -np.inf)
            settled = (~not_coupled & (t - last_off >= settle_s))[keep]
            mx_settled = float(np.max(mag[settled])) if settled.any() else None
            coupled = float(np.mean(~not_coupled[keep]))
            holding = m == HOLDING
            holds = int(np.sum(holding[1:] & ~holding[:-1] & keep[1:]))
            holds_total += holds
            if mx_settled is not None:
                settled_maxima.append(mx_settled)
        out["stations"][side] = {
            "rms": rms,
            "max": mx,
            "max_settled": mx_settled,
            "coupled_fraction": coupled,
            "holds": holds,
            "rows": int(e.shape[0]),
        }
        squares.append((e**2).ravel())
        maxima.append(mx)
    if squares:
        out["rms"] = float(np.sqrt(np.mean(np.concatenate(squares))))
        out["max"] = max(maxima)
    else:
        out["rms"] = out["max"] = None
    out["max_settled"] = max(settled_maxima) if settled_maxima else None
    out["holds"] = holds_total
    return out


def build_report(
    *,
    profile: str,
    duration_s: float,
    summaries: Mapping[str, Mapping[str, Any]],
    traces: Mapping[str, Mapping[str, np.ndarray]],
    probe: Mapping[str, Any] | None,
    configured: Mapping[str, float],
    th: Thresholds,
    exit_codes: Mapping[str, int] | None = None,
    meta: Mapping[str, Any] | None = None,
    resources: Sequence[Mapping[str, float]] = (),
    models: Mapping[str, Mapping[str, Any]] | None = None,
) -> dict[str, Any]:
    """Every figure of ``report.json`` (see the module docstring), then the verdict of :func:`evaluate`.

    ``summaries``: the daemons' ``<side>.summary.json`` contents (a dict with ``error`` when one
    is missing); ``traces``: ``load_trace`` of ``<side>.npz``; ``probe``: the probe process's
    :meth:`TickStats.summary`; ``configured``: :func:`configured_loss`; ``resources``: the soak's
    per-second samples (``t`` since the agreed start, ``<name>_rss_mb``, ``<name>_cpu``);
    ``models``: :func:`loss_models` (for the statistical spread of the measured loss).
    """
    stations: dict[str, Any] = {}
    for side in SIDES:
        s = summaries.get(side) or {"error": f"{side} wrote no summary"}
        if "error" in s:
            stations[side] = {"error": s["error"]}
            continue
        mem = s.get("memory_mb") or {}
        ticks = s.get("ticks") or 0
        ring_mb = min(ticks + (s.get("missed_ticks") or 0), _tick_capacity()) * TICK_RING_BYTES / MB
        growth = None if mem.get("rss_end") is None else mem["rss_end"] - mem["rss_start"]
        link = s.get("link") or {}
        stations[side] = {
            "exit_reason": s.get("exit_reason"),
            "ticks": ticks,
            "rate_hz": s.get("rate_hz"),
            "missed_ticks": s.get("missed_ticks"),
            "missed_fraction": _missed_fraction(s),
            "lateness_us": s.get("lateness_us"),
            "step_cost_us": s.get("step_cost_us"),
            "transport_latency_us": s.get("transport_latency_us"),
            "added_latency_us": s.get("added_latency_us"),
            "emulated_delay_error_us": s.get("emulated_delay_error_us"),
            "link": link,
            "receiver_loss": _receiver_loss(link),
            "egress": s.get("egress"),
            "coupling": s.get("coupling"),
            "memory": {
                "rss_start_mb": mem.get("rss_start"),
                "rss_end_mb": mem.get("rss_end"),
                "rss_max_mb": mem.get("rss_max"),
                "rss_growth_mb": growth,
                "tick_ring_mb": ring_mb,
                "rss_growth_net_mb": None if growth is None else growth - ring_mb,
            },
            "cpu_percent": s.get("cpu_percent"),
            "clock_offset_us": s.get("clock_offset_us"),
            "realtime": s.get("realtime"),
        }
        rate = float((s.get("settings") or {}).get("rate_hz") or 1000.0)  # nominal tick rate
        ticked_s = (ticks + (s.get("missed_ticks") or 0)) / rate  # deadlines passed
        # up to the daemon's last tick (a daemon that died early, or the trace finalised at the end, is not growth)
        stations[side]["memory"] |= sampled_growth(
            resources, side, warmup_s=th.rss_warmup_s, end_s=min(duration_s, ticked_s), rate_hz=rate
        )
    ok = [stations[side] for side in SIDES if "error" not in stations[side]]

    def worse(path: tuple[str, ...]) -> float | None:
        vals = []
        for st in ok:
            v: Any = st
            for k in path:
                v = (v or {}).get(k)
            vals.append(v)
        return _worse(vals)

    pct = ("p50", "p99", "p999", "max")
    measured_egress = {}
    measured_receiver = {}
    for direction, (sender, receiver) in DIRECTIONS.items():
        eg = (stations[sender].get("egress") or {}) if "error" not in stations[sender] else {}
        measured_egress[direction] = eg.get("loss_rate")
        measured_receiver[direction] = (
            stations[receiver].get("receiver_loss") if "error" not in stations[receiver] else None
        )
    probe_fig = None
    if probe:
        probe_fig = {
            "lateness_us": probe.get("lateness_us"),
            "ticks": probe.get("ticks"),
            "missed_ticks": probe.get("missed_ticks"),
            "missed_fraction": _missed_fraction(probe),
            "samples": probe.get("samples"),
        }
    report: dict[str, Any] = {
        "profile": profile,
        "duration_s": duration_s,
        "combine": "top-level timing figures are the worse of the two stations (maximum per figure)",
        "lateness_us": {k: worse(("lateness_us", k)) for k in pct},
        "missed_ticks": worse(("missed_ticks",)),
        "missed_fraction": worse(("missed_fraction",)),
        "transport_latency_us": {k: worse(("transport_latency_us", k)) for k in pct},
        "added_latency_us": {k: worse(("added_latency_us", k)) for k in ("p50", "p99")},
        "loss": {
            "configured": dict(configured),
            "measured": {
                "egress": measured_egress,
                "receiver": measured_receiver,
                "meaning": "egress: the sender's delay line's drop fraction; receiver: lost / (received - duplicates + lost)",
            },
            "model": dict(models or {}),
            "estimate_sd": {
                d: loss_estimate_sd(
                    (models or {}).get(d) or {"kind": "none"},
                    ((stations[snd].get("egress") or {}).get("pushed") if "error" not in stations[snd] else None),
                )
                for d, (snd, _) in DIRECTIONS.items()
            }
            if models
            else {},
        },
        "reordered": sum((st["link"].get("reordered") or 0) for st in ok),
        "duplicates": sum((st["link"].get("duplicates") or 0) for st in ok),
        "rejected": sum((st["link"].get("rejected") or 0) for st in ok),
        "coordination_error_rad": coordination_error(traces, th.warmup_s),
        "memory": {
            "rss_start_mb": worse(("memory", "rss_start_mb")),
            "rss_end_mb": worse(("memory", "rss_end_mb")),
            "rss_growth_mb": worse(("memory", "rss_growth_mb")),
            "rss_growth_net_mb": worse(("memory", "rss_growth_net_mb")),
            "rss_growth_after_warmup_mb": worse(("memory", "rss_growth_after_warmup_mb")),
            "rss_growth_after_warmup_net_mb": worse(("memory", "rss_growth_after_warmup_net_mb")),
            "rss_growth_after_warmup_net_of_probe_mb": worse(("memory", "rss_growth_after_warmup_net_of_probe_mb")),
            "rss_slope_mb_per_h": worse(("memory", "rss_slope_mb_per_h")),
            "warmup_s": th.rss_warmup_s,
            "meaning": "worst station; start/end from the daemons' summaries, after_warmup from the soak's per-second "
            "samples between warmup_s and the end of the duration; net = minus the pages the "
            "tick-statistics rings commit as they fill (16 B a tick for the first 600 000 ticks)",
        },
        "cpu_percent": {side: stations[side].get("cpu_percent") for side in SIDES},
        "clock_offset_us": {side: stations[side].get("clock_offset_us") for side in SIDES},
        "probe": probe_fig,
        "stations": stations,
        "exit_codes": dict(exit_codes or {}),
    }
    if meta:
        report["meta"] = dict(meta)
    verdict = evaluate(report, th)
    report["thresholds"] = asdict(th) | {"coordination_bound_rad": th.coordination_bound(profile)}
    report["checks"] = verdict["checks"]
    report["failures"] = verdict["failures"]
    report["passed"] = verdict["passed"]
    report["machine_quiet"] = verdict["machine_quiet"]
    return report


def sampled_growth(
    resources: Sequence[Mapping[str, float]], side: str, *, warmup_s: float, end_s: float, rate_hz: float
) -> dict[str, float | None]:
    """RSS growth of ``side`` from its first sample at or after ``warmup_s`` to its last before ``end_s``.

    Also the least-squares slope over that span (MiB/h) and the growth net of the tick-statistics
    ring pages committed in it, modelled as 16 B a tick (the daemon ticks at ``rate_hz``) up to the
    ring's 600 000 ticks. numpy asks for transparent huge pages on large arrays, so the ring really
    grows in 2 MiB steps: over a span that ends before the ring is full the model is off by up to
    a huge page per array. As a cross-check, ``rss_growth_after_warmup_net_of_probe_mb`` subtracts
    the idle probe's own growth over the same span instead (it holds the same ring, filled at the
    same rate, but its steps fall at other times: the arrays' alignment differs).
    """
    key = f"{side}_rss_mb"
    pts = [
        (r["t"], r[key]) for r in resources if key in r and math.isfinite(r[key]) and warmup_s <= r["t"] <= end_s - 1.0
    ]
    if len(pts) < 2:
        return {"rss_growth_after_warmup_mb": None, "rss_growth_after_warmup_net_mb": None, "rss_slope_mb_per_h": None}
    t = np.array([p[0] for p in pts])
    rss = np.array([p[1] for p in pts])
    growth = float(rss[-1] - rss[0])
    cap = _tick_capacity()
    ring = (min(t[-1] * rate_hz, cap) - min(t[0] * rate_hz, cap)) * TICK_RING_BYTES / MB
    probe = {
        r["t"]: r["probe_rss_mb"]
        for r in resources
        if math.isfinite(r.get("probe_rss_mb", math.nan)) and r["t"] in (t[0], t[-1])
    }
    net_of_probe = growth - (probe[t[-1]] - probe[t[0]]) if len(probe) == 2 else None
    slope = float(np.polyfit(t, rss, 1)[0] * 3600.0) if t[-1] > t[0] else None
    return {
        "rss_growth_after_warmup_mb": growth,
        "rss_growth_after_warmup_net_mb": growth - ring,
        "rss_ring_model_mb": ring,
        "rss_growth_after_warmup_net_of_probe_mb": net_of_probe,
        "rss_slope_mb_per_h": slope,
        "rss_after_warmup_span_s": float(t[-1] - t[0]),
    }


def _tick_capacity() -> int:
    from teleop.shared.runtime.pacing import DEFAULT_CAPACITY

    return DEFAULT_CAPACITY


def _windows(t: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray]:
    """Start indices of consecutive ``width``-second windows of sorted times, and their centres."""
    if len(t) == 0:
        return np.zeros(0, dtype=int), np.zeros(0)
    edges = np.arange(t[0], t[-1] + width, width)
    starts = np.unique(np.searchsorted(t, edges[:-1]))
    starts = starts[starts < len(t)]
    return starts, t[starts] + 0.5 * width


def stale_fraction(trace: Mapping[str, np.ndarray], seen_key: str, width: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Per window, the share of trace rows whose peer sample in use did not change since the previous row.

    At trace decimation 1 that is the share of ticks without a new (newest-by-sequence) peer
    sample: it rises with loss bursts and stalls. At decimation N a row counts as stale only
    when no new sample came within N ticks.
    """
    t = trace["t_scenario"] if "t_scenario" in trace else trace["t"]
    seen = np.asarray(trace[seen_key])
    if len(t) < 2:
        return np.zeros(0), np.zeros(0)
    same = np.all(seen[1:] == seen[:-1], axis=1).astype(float)
    starts, centres = _windows(t[1:], width)
    return centres, np.add.reduceat(same, starts) / np.diff(np.append(starts, len(same)))


def _windowed(t: np.ndarray, values: np.ndarray, width: float, fn: Any) -> tuple[np.ndarray, np.ndarray]:
    starts, centres = _windows(t, width)
    if len(starts) == 0:
        return centres, np.zeros(0)
    return centres, fn.reduceat(values, starts)


# ------------------------------------------------------------------------------------------
# Plots
# ------------------------------------------------------------------------------------------


def _ccdf_points(p: Mapping[str, Any] | None, n: int | None) -> tuple[list[float], list[float]]:
    """(value, fraction above) pairs from a {p50, p99, p999, max} summary."""
    if not p:
        return [], []
    pairs = [("p50", 0.5), ("p99", 0.01), ("p999", 0.001)]
    xs, ys = [], []
    for k, frac in pairs:
        if p.get(k) is not None:
            xs.append(max(float(p[k]), 0.01))
            ys.append(frac)
    if p.get("max") is not None and n:
        xs.append(max(float(p["max"]), 0.01))
        ys.append(1.0 / n)
    return xs, ys


def _legend(ax: Any) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)


def plot_all(
    report: Mapping[str, Any],
    traces: Mapping[str, Mapping[str, np.ndarray]],
    probe_late_us: np.ndarray | None,
    resources: Sequence[Mapping[str, float]],
    out: Path,
) -> list[str]:
    """Write latency.png, loss.png, coordination.png, memory.png into ``out``; returns the file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    st = report.get("stations", {})
    title = f"soak {report.get('profile')} ({report.get('duration_s'):g} s)"

    # latency.png ------------------------------------------------------------------------
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.8))
    ax = axes[0]
    if probe_late_us is not None and len(probe_late_us):
        x = np.sort(np.maximum(probe_late_us, 0.01))
        y = 1.0 - np.arange(len(x)) / len(x)
        step = max(1, len(x) // 20000)
        ax.loglog(x[::step], y[::step], color="grey", label="idle probe (every tick)")
    for side, color in (("local", "C0"), ("remote", "C1")):
        s = st.get(side) or {}
        xs, ys = _ccdf_points(s.get("lateness_us"), s.get("ticks"))
        if xs:
            ax.loglog(xs, ys, "o-", color=color, label=f"{side} daemon (p50, p99, p99.9, max)")
    ax.set_xlabel("tick lateness (us)")
    ax.set_ylabel("fraction of ticks later")
    ax.set_title("tick lateness, complementary CDF")
    ax.grid(True, which="both", alpha=0.3)
    _legend(ax)
    ax = axes[1]
    if probe_late_us is not None and len(probe_late_us):
        bins = np.logspace(-2, math.log10(max(float(np.max(probe_late_us)), 1.0)) + 0.1, 80)
        ax.hist(np.maximum(probe_late_us, 0.011), bins=bins, color="grey")
        ax.set_xscale("log")
        ax.set_yscale("log")
    ax.set_xlabel("tick lateness (us)")
    ax.set_ylabel("ticks")
    ax.set_title("idle probe lateness histogram")
    ax.grid(True, which="both", alpha=0.3)
    ax = axes[2]
    for side, color in (("local", "C0"), ("remote", "C1")):
        s = st.get(side) or {}
        n = (s.get("link") or {}).get("received")
        xs, ys = _ccdf_points(s.get("transport_latency_us"), n)
        if xs:
            ax.loglog(xs, ys, "o-", color=color, label=f"{PEER[side]} -> {side} transport")
        xs, ys = _ccdf_points(s.get("added_latency_us"), n)
        if xs:
            ax.loglog(xs, ys, "s--", color=color, alpha=0.6, label=f"{PEER[side]} -> {side} added (release to use)")
    ax.set_xlabel("latency (us)")
    ax.set_ylabel("fraction of messages slower")
    ax.set_title("transport latency (daemon percentiles)")
    ax.grid(True, which="both", alpha=0.3)
    _legend(ax)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out / "latency.png", dpi=90)
    plt.close(fig)
    written.append("latency.png")

    # loss.png ---------------------------------------------------------------------------
    fig, axes = plt.subplots(2, 1, figsize=(12, 6.5), sharex=True)
    conf = (report.get("loss") or {}).get("configured") or {}
    for side, seen, delay, color in (("remote", "q_l_seen", "delay_r", "C1"), ("local", "q_r_seen", "delay_l", "C0")):
        tr = traces.get(side) or {}
        direction = f"{PEER[side]}_to_{side}"
        if seen in tr and len(tr[seen]) > 1:
            x, y = stale_fraction(tr, seen)
            axes[0].plot(x, y, color=color, lw=0.8, label=f"{direction}: rows without a new newest peer sample")
            axes[0].axhline(conf.get(direction, 0.0), color=color, ls=":", lw=1, label=f"{direction}: configured loss")
            measured = (((report.get("loss") or {}).get("measured") or {}).get("receiver") or {}).get(direction)
            if measured is not None:
                axes[0].axhline(
                    measured,
                    color=color,
                    ls="--",
                    lw=1,
                    label=f"{direction}: receiver-measured loss, whole run ({measured:.4f})",
                )
        if delay in tr and len(tr[delay]) > 1:
            t = tr["t_scenario"] if "t_scenario" in tr else tr["t"]
            d = np.nan_to_num(np.asarray(tr[delay]) * 1e3, nan=0.0)
            x, lo = _windowed(t, d, 1.0, np.minimum)
            _, hi = _windowed(t, d, 1.0, np.maximum)
            axes[1].fill_between(
                x, lo, hi, color=color, alpha=0.4, label=f"{direction}: emulated delay in use (min-max per s)"
            )
    axes[0].set_ylabel("fraction per 1 s")
    axes[0].set_title(
        "share of trace rows whose peer sample in use is unchanged (decimation "
        f"{(report.get('meta') or {}).get('trace_decimation', 1)}): loss bursts and stalls; with "
        "reordering only a new highest sequence number counts",
        fontsize=9,
    )
    _legend(axes[0])
    axes[0].grid(True, alpha=0.3)
    axes[1].set_ylabel("ms")
    axes[1].set_xlabel("scenario time (s)")
    _legend(axes[1])
    axes[1].grid(True, alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out / "loss.png", dpi=90)
    plt.close(fig)
    written.append("loss.png")

    # coordination.png -------------------------------------------------------------------
    fig, ax = plt.subplots(figsize=(12, 4))
    for side, key, color in (("local", "e_l", "C0"), ("remote", "e_r", "C1")):
        tr = traces.get(side) or {}
        if key in tr and len(tr[key]) > 1:
            t = tr["t_scenario"] if "t_scenario" in tr else tr["t"]
            e = np.max(np.abs(np.asarray(tr[key])), axis=1)
            x, y = _windowed(t, e, 1.0, np.maximum)
            ax.plot(x, y, color=color, lw=0.8, label=f"max |{key}| per 1 s")
            mode = tr.get("mode_l" if side == "local" else "mode_r")
            if mode is not None:
                off = np.asarray(mode) == HOLDING
                xs, ys = _windowed(t, off.astype(float), 1.0, np.maximum)
                if ys.any():
                    ax.plot(
                        xs[ys > 0],
                        np.zeros(int((ys > 0).sum())),
                        "v",
                        color=color,
                        ms=6,
                        label=f"{side} holding in this second (timeout, stall, velocity...)",
                    )
    bound = (report.get("thresholds") or {}).get("coordination_bound_rad")
    if bound:
        ax.axhline(bound, color="red", ls="--", lw=1, label=f"bound {bound:g} rad")
    warm = (report.get("coordination_error_rad") or {}).get("warmup_s")
    if warm:
        ax.axvspan(0, warm, color="grey", alpha=0.2, label="start-up (not judged)")
    ax.set_xlabel("scenario time (s)")
    ax.set_ylabel("rad")
    ax.set_title(f"coordination error, {title}")
    _legend(ax)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "coordination.png", dpi=90)
    plt.close(fig)
    written.append("coordination.png")

    # memory.png -------------------------------------------------------------------------
    if resources:
        fig, axes = plt.subplots(2, 1, figsize=(12, 6), sharex=True)
        t = np.array([r["t"] for r in resources])
        for name, color in (("local", "C0"), ("remote", "C1"), ("probe", "grey")):
            rss = np.array([r.get(f"{name}_rss_mb", np.nan) for r in resources], dtype=float)
            cpu = np.array([r.get(f"{name}_cpu", np.nan) for r in resources], dtype=float)
            if np.isfinite(rss).any():
                axes[0].plot(t, rss, color=color, label=name)
                axes[1].plot(t, cpu, color=color, lw=0.8, label=name)
        axes[0].set_ylabel("RSS (MiB)")
        axes[0].set_title(f"memory and CPU sampled every second by teleop-soak, {title}")
        _legend(axes[0])
        axes[0].grid(True, alpha=0.3)
        axes[1].set_ylabel("CPU (% of one core)")
        axes[1].set_xlabel("time since the agreed start (s)")
        axes[1].grid(True, alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / "memory.png", dpi=90)
        plt.close(fig)
        written.append("memory.png")
    return written


# ------------------------------------------------------------------------------------------
# Markdown
# ------------------------------------------------------------------------------------------


def _f(v: Any, digits: int = 0, unit: str = "") -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}f}{unit}"
    return f"{v}{unit}"


def figures_table(report: Mapping[str, Any]) -> str:
    """The main figures as a markdown table (local, remote, combined, probe)."""
    st = report.get("stations", {})
    probe = report.get("probe") or {}

    def cell(side: str, fn: Any) -> str:
        s = st.get(side) or {}
        if "error" in s:
            return "-"
        try:
            return fn(s)
        except (KeyError, TypeError, AttributeError):
            return "-"

    def pcts(d: Mapping[str, Any] | None, keys: Sequence[str] = ("p50", "p99", "p999", "max")) -> str:
        return " / ".join(_f((d or {}).get(k)) for k in keys)

    mem = report.get("memory") or {}
    coord = report.get("coordination_error_rad") or {}
    rows = [
        ("ticks", lambda s: _f(s["ticks"]), "", _f(probe.get("ticks"))),
        (
            "missed ticks (fraction)",
            lambda s: f"{s['missed_ticks']} ({s['missed_fraction']:.4%})",
            f"{report.get('missed_ticks')} ({_f((report.get('missed_fraction') or 0) * 100, 4)}%)",
            f"{probe.get('missed_ticks')} ({_f((probe.get('missed_fraction') or 0) * 100, 4)}%)",
        ),
        (
            "tick lateness p50 / p99 / p99.9 / max (us)",
            lambda s: pcts(s["lateness_us"]),
            pcts(report.get("lateness_us")),
            pcts(probe.get("lateness_us")),
        ),
        ("step cost p50 / p99 (us)", lambda s: pcts(s["step_cost_us"], ("p50", "p99")), "", ""),
        (
            "transport latency p50 / p99 / p99.9 / max (us), received",
            lambda s: pcts(s["transport_latency_us"]),
            pcts(report.get("transport_latency_us")),
            "",
        ),
        (
            "added latency p50 / p99 (us)",
            lambda s: pcts(s["added_latency_us"], ("p50", "p99")),
            pcts(report.get("added_latency_us"), ("p50", "p99")),
            "",
        ),
        (
            "received / lost / dup / reordered / rejected",
            lambda s: " / ".join(
                str(s["link"].get(k)) for k in ("received", "lost", "duplicates", "reordered", "rejected")
            ),
            f"- / - / {report.get('duplicates')} / {report.get('reordered')} / {report.get('rejected')}",
            "",
        ),
        ("loss measured by this receiver", lambda s: _f(s["receiver_loss"], 4), "", ""),
        ("loss of this sender's egress line", lambda s: _f(s["egress"]["loss_rate"], 4), "", ""),
        (
            "coordination error rms / max / max settled (rad), holds",
            lambda s: "",
            f"{_f(coord.get('rms'), 4)} / {_f(coord.get('max'), 4)} / {_f(coord.get('max_settled'), 4)}, "
            f"{coord.get('holds')}",
            "",
        ),
        (
            "RSS start / end / growth / net (MiB)",
            lambda s: " / ".join(
                _f(s["memory"][k], 1) for k in ("rss_start_mb", "rss_end_mb", "rss_growth_mb", "rss_growth_net_mb")
            ),
            f"- / - / {_f(mem.get('rss_growth_mb'), 1)} / {_f(mem.get('rss_growth_net_mb'), 1)}",
            "",
        ),
        (
            f"RSS growth after {_f(mem.get('warmup_s'), 0)} s: raw / net (MiB), slope (MiB/h)",
            lambda s: (
                f"{_f(s['memory']['rss_growth_after_warmup_mb'], 2)} / {_f(s['memory']['rss_growth_after_warmup_net_mb'], 2)}"
                f" (net of probe {_f(s['memory'].get('rss_growth_after_warmup_net_of_probe_mb'), 2)})"
                f", {_f(s['memory']['rss_slope_mb_per_h'], 1)}"
            ),
            f"{_f(mem.get('rss_growth_after_warmup_mb'), 2)} / {_f(mem.get('rss_growth_after_warmup_net_mb'), 2)}, "
            f"{_f(mem.get('rss_slope_mb_per_h'), 1)}",
            "",
        ),
        ("CPU (% of one core)", lambda s: _f(s["cpu_percent"], 0), "", ""),
        (
            "clock offset (us, peer - own)",
            lambda s: f"{_f(s['clock_offset_us']['estimate'], 0)} +- {_f(s['clock_offset_us']['uncertainty'], 0)}",
            "",
            "",
        ),
    ]
    for side, key in (("local", "e_l"), ("remote", "e_r")):
        c = (coord.get("stations") or {}).get(side)
        if c:
            rows.append((f"|{key}| rms / max (rad), coupled share, holds", lambda s, c=c, side=side: (
                f"{c['rms']:.4f} / {c['max']:.4f}, {_f((c.get('coupled_fraction') or 0) * 100, 1)}%, "
                f"{c.get('holds')} hold(s)") if s is st.get(side) else "",
                "", ""))  # fmt: skip
    return markdown_table(["figure", "local", "remote", "combined (worse)", "idle probe"],
                          [[label, cell("local", fn), cell("remote", fn), combined, pr] for label, fn, combined, pr in rows],
                          align="lrrrr")  # fmt: skip


def checks_table(report: Mapping[str, Any]) -> str:
    """The checks as a markdown table (cells escaped: notes such as ``max |e| ...`` stay one cell)."""
    marks = {"pass": "pass", "fail": "**FAIL**", "skipped": "not judged"}
    return markdown_table(
        ["check", "result", "note"],
        [[c["name"], marks[c["status"]], c["note"]] for c in report.get("checks", [])],
        align="lll",
    )


def report_markdown(report: Mapping[str, Any]) -> str:
    meta = report.get("meta") or {}
    verdict = "PASSED" if report.get("passed") else "FAILED"
    conf = (report.get("loss") or {}).get("configured") or {}
    lines = [
        f"# Soak report: profile `{report.get('profile')}`, {report.get('duration_s'):g} s - {verdict}",
        "",
        f"- command: `{meta.get('command', '')}`",
        f"- date: {meta.get('date', '')}; code: {meta.get('commit') or '-'}; hosts: {meta.get('hosts', 'one')}; "
        f"trace decimation {meta.get('trace_decimation', 1)}",
        f"- machine: {meta.get('machine', '')}",
        f"- configured loss: local->remote {conf.get('local_to_remote', 0):.4f}, "
        f"remote->local {conf.get('remote_to_local', 0):.4f}",
        f"- machine quiet (probe p99 <= {report.get('thresholds', {}).get('quiet_probe_p99_us', 200):g} us): "
        f"{report.get('machine_quiet')}",
        "",
        "## Checks",
        "",
        checks_table(report),
        "",
        "## Figures",
        "",
        "Top-level figures are the worse of the two stations; each station's transport latency is "
        "that of the messages it received (so local = remote-to-local).",
        "",
        figures_table(report),
        "",
        "## Plots",
        "",
    ]
    for name in report.get("plots", []):
        lines.append(f"![{name}]({name})")
    if report.get("notes"):
        lines += ["", "## Notes", ""] + [f"- {n}" for n in report["notes"]]
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------
# Running
# ------------------------------------------------------------------------------------------


def git_commit() -> str | None:
    """``git describe --always --dirty`` of the code that runs (None outside a git checkout)."""
    root = Path(__file__).resolve().parents[1]
    if not (root / ".git").exists():  # an installed package: its version says what runs
        return None
    try:
        proc = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=root,
                              capture_output=True, text=True, timeout=10)  # fmt: skip
    except (OSError, subprocess.TimeoutExpired):
        return None
    return proc.stdout.strip() or None if proc.returncode == 0 else None


def machine_description() -> str:
    from teleop.tools.bench import machine

    m = machine()
    return f"{m['cpu']}, {m['cores']} CPUs, Python {m['python']}, {m['kernel']}"


def probe_worker(seconds: float, start_at: float | None, out: Path) -> int:
    """Child process: wait for ``start_at`` (monotonic), probe for ``seconds``, write probe.json / probe.npz."""
    from teleop.shared.runtime.pacing import ProbeThread

    if start_at is not None:
        delay = start_at - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
    # the daemons' TickStats ring (600 000 ticks): the same RSS growth as the daemons' rings
    probe = ProbeThread(capacity=_tick_capacity())
    stop = {"now": False}

    def on_signal(signum: int, frame: Any) -> None:
        stop["now"] = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    probe.start()
    end = time.perf_counter() + seconds
    while not stop["now"] and time.perf_counter() < end:
        time.sleep(min(0.2, max(0.0, end - time.perf_counter())))
    summary = probe.stop()
    late = probe.stats.recent()[0] * 1e6  # the last ``capacity`` ticks, oldest first
    np.savez(out.with_suffix(".npz"), lateness_us=late.astype(np.float32))
    summary["duration_s"] = seconds
    out.with_suffix(".json").write_text(json.dumps(summary, indent=2))
    return 0


class Progress:
    """A one-line progress display on a terminal; otherwise (``log_every`` > 0) one log line
    every ``log_every`` seconds with both stations' status (read from their logs in ``out``)."""

    def __init__(
        self, total: float, label: str, enabled: bool, *, log_every: float = 0.0, out: Path | None = None
    ) -> None:
        self.total = total
        self.label = label
        self.enabled = enabled
        self.log_every = log_every
        self.out = out
        self._next_log = log_every
        self._shown = False

    def log_line(self, elapsed: float, sample: Mapping[str, float]) -> str:
        """``teleop-soak [###...] 60/600 s | local coupled 1000 Hz late 95 us |e| 0.0041 | remote ... | RSS ...``."""
        stations = station_progress(self.out) if self.out is not None else {}
        line = progress_line("teleop-soak", elapsed, self.total, stations)
        rss = [f"{n} {sample[f'{n}_rss_mb']:.0f} MiB {sample.get(f'{n}_cpu', 0):.0f}%" for n in ("local", "remote", "probe")
               if math.isfinite(sample.get(f"{n}_rss_mb", math.nan))]  # fmt: skip
        return line + (" | " + ", ".join(rss) if rss else "")

    def update(self, elapsed: float, sample: Mapping[str, float]) -> None:
        if not self.enabled:
            if self.log_every > 0 and elapsed >= self._next_log:
                self._next_log += self.log_every * max(1, math.floor((elapsed - self._next_log) / self.log_every) + 1)
                print(self.log_line(elapsed, sample), flush=True)
            return
        frac = min(1.0, max(0.0, elapsed / self.total)) if self.total > 0 else 1.0
        width = 28
        bar = "#" * int(frac * width) + "." * (width - int(frac * width))
        parts = []
        for name in ("local", "remote", "probe"):
            rss = sample.get(f"{name}_rss_mb")
            if rss is not None and math.isfinite(rss):
                parts.append(f"{name} {rss:.0f} MiB {sample.get(f'{name}_cpu', 0):.0f}%")
        when = f"{max(0.0, elapsed):6.0f}/{self.total:g} s" if elapsed <= self.total else "stopping"
        line = f"\r{self.label} [{bar}] {when}  " + "  ".join(parts)
        sys.stdout.write(line[:160].ljust(100))
        sys.stdout.flush()
        self._shown = True

    def close(self) -> None:
        if self._shown:
            sys.stdout.write("\n")
            sys.stdout.flush()


def _sample(procs: Mapping[str, Any], popens: Mapping[str, subprocess.Popen[bytes]], t: float) -> dict[str, float]:
    import psutil

    row: dict[str, float] = {"t": t}
    for name, p in procs.items():
        try:
            if popens[name].poll() is not None:  # exited (a zombie until waited for)
                raise psutil.NoSuchProcess(p.pid)
            row[f"{name}_rss_mb"] = p.memory_info().rss / MB
            row[f"{name}_cpu"] = p.cpu_percent(interval=None)
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            row[f"{name}_rss_mb"] = math.nan
            row[f"{name}_cpu"] = math.nan
    return row


class _Terminated(Exception):
    pass


def _raise_terminated(signum: int, frame: Any) -> None:
    raise _Terminated()


def run_soak(args: argparse.Namespace) -> int:
    profile = args.profile
    path = profile_path(profile)
    if not path.exists():
        print(f"teleop-soak: unknown profile {profile!r} (known: {', '.join(known_profiles())})", file=sys.stderr)
        return 2
    try:
        th = load_thresholds(args.thresholds)
        conf = configured_loss(path)
    except ConfigError as exc:
        print(f"teleop-soak: bad configuration: {exc}", file=sys.stderr)
        return 2
    if args.hosts == "two":
        from teleop.tools.netns import netns_unavailable_reason

        if hasattr(os, "geteuid") and os.geteuid() != 0:
            print("teleop-soak: --hosts two needs root (it creates network namespaces with ip netns)", file=sys.stderr)
            return 2
        reason = netns_unavailable_reason()
        if reason:
            print(f"teleop-soak: --hosts two unavailable: {reason}", file=sys.stderr)
            return 2
    decimation = args.trace_decimation or (1 if args.duration <= 120 else 10)
    demo_args = argparse.Namespace(
        scenario=str(path),
        duration=args.duration,
        out=args.out,
        session=args.session,
        viewer="none",
        port=args.port,
        hosts=args.hosts,
        router=False,
        realtime=args.realtime,
        rt_priority=args.rt_priority,
        cpu=args.cpu,
        lock_memory=args.lock_memory,
        status_every=args.status_every,
    )
    resolve_network(
        demo_args, lambda line: print(line, file=sys.stderr), default_port=DEFAULT_SOAK_PORT, prog="teleop-soak"
    )
    args.session, args.port = demo_args.session, demo_args.port
    out = prepare_run_dir(args.out, force=args.force)
    extra = ["--trace-decimation", str(decimation)]
    import psutil

    old_term = signal.signal(signal.SIGTERM, _raise_terminated)
    interrupted = False
    resources: list[dict[str, float]] = []
    codes: dict[str, int] = {}
    watch: PairWatch | None = None
    probe_proc = None
    started = time.time()
    start_at = None
    stopped_at = None
    try:
        with placement_for(demo_args) as placement:
            local, remote, start_at = start_pair(
                demo_args, extra_local=extra, extra_remote=extra, lead_time=LEAD_TIME_S, placement=placement
            )
            probe_proc = subprocess.Popen(
                [sys.executable, "-m", "teleop.tools.soak", "--probe-worker", str(args.duration),
                 "--probe-start-at", repr(start_at), "--probe-out", str(out / "probe")],
                stdout=subprocess.DEVNULL, stderr=open(out / "probe.log", "wb"),
            )  # fmt: skip
            procs = {}
            popens = {"local": local, "remote": remote, "probe": probe_proc}
            for name, p in popens.items():
                try:
                    procs[name] = psutil.Process(p.pid)
                    procs[name].cpu_percent(interval=None)
                except psutil.NoSuchProcess:
                    pass
            progress = Progress(args.duration, f"soak {profile}", sys.stdout.isatty(),
                                log_every=args.progress_every, out=out)  # fmt: skip
            deadline = start_at + args.duration + GRACE_S
            next_sample = time.perf_counter() + 1.0
            watch = PairWatch({"remote": remote, "local": local}, start_at + args.duration,
                              {side: out / f"{side}.log" for side in SIDES})  # fmt: skip
            try:
                while time.perf_counter() < deadline and watch.check():
                    time.sleep(max(0.0, min(0.25, next_sample - time.perf_counter())))
                    now = time.perf_counter()
                    if now >= next_sample:
                        next_sample += 1.0
                        if now >= start_at:
                            row = _sample(procs, popens, now - start_at)
                            resources.append(row)
                            progress.update(now - start_at, row)
            except (KeyboardInterrupt, _Terminated):
                interrupted = True
                for p in (local, remote, probe_proc):
                    if p.poll() is None:
                        p.send_signal(signal.SIGINT)
            finally:
                progress.close()
            stopped_at = time.perf_counter()
            end = stopped_at + (10.0 if interrupted else 0.0)
            codes = {"local": stop_process(local, end), "remote": stop_process(remote, end)}
            if watch.failed is not None:  # fail fast: one daemon ended early, the other was stopped
                print(f"teleop-soak: FAILED: {watch.reason} (see {out}/{watch.failed}.log)", file=sys.stderr)
                if probe_proc.poll() is None:
                    probe_proc.send_signal(signal.SIGTERM)
            probe_code = stop_process(probe_proc, time.perf_counter() + (5.0 if interrupted else 30.0))
            if probe_code != 0:
                print(f"teleop-soak: probe process exited with {probe_code} (see {out}/probe.log)", file=sys.stderr)
    except (KeyboardInterrupt, _Terminated):
        interrupted = True
    finally:
        signal.signal(signal.SIGTERM, old_term)
    wall = time.time() - started
    if interrupted:  # judge what ran, not what was asked for
        ran = 0.0 if start_at is None else max(0.0, (stopped_at or time.perf_counter()) - start_at)
        args.requested_duration = args.duration
        args.duration = round(min(args.duration, ran), 3)
    run = {
        "args": {k: v for k, v in vars(args).items() if not k.startswith("probe")},
        "exit_codes": codes,
        "failed": None if watch is None or watch.failed is None else {"daemon": watch.failed, "reason": watch.reason},
        "decimation": decimation,
        "interrupted": interrupted,
        "started": started,
        "wall_s": wall,
        "commit": git_commit(),
        "loadavg_end": [round(x, 2) for x in os.getloadavg()],
    }
    (out / "run.json").write_text(json.dumps(run, indent=2))
    report = assemble(args, th, conf, out, codes, resources, decimation=decimation, interrupted=interrupted,
                      started=started, wall_s=wall, commit=run["commit"], loadavg_end=run["loadavg_end"],
                      failed=run["failed"])  # fmt: skip
    return finish(args, out, report, interrupted)


def report_from(directory: Path, thresholds: str | None) -> int:
    """Rebuild report.json / report.md / plots of a finished soak from what it left in ``directory``."""
    try:
        run = json.loads((directory / "run.json").read_text())
    except (OSError, ValueError) as exc:
        print(f"teleop-soak: {directory}: no run.json ({exc})", file=sys.stderr)
        return 2
    args = argparse.Namespace(**run["args"])
    args.out = str(directory)
    try:
        th = load_thresholds(thresholds if thresholds is not None else args.thresholds)
        conf = configured_loss(profile_path(args.profile))
    except ConfigError as exc:
        print(f"teleop-soak: bad configuration: {exc}", file=sys.stderr)
        return 2
    resources: list[dict[str, float]] = []
    if (directory / "resources.csv").exists():
        with open(directory / "resources.csv", newline="") as fh:
            resources = [
                {k: float(v) if v not in ("", None) else math.nan for k, v in row.items()} for row in csv.DictReader(fh)
            ]
    report = assemble(
        args,
        th,
        conf,
        directory,
        run["exit_codes"],
        resources,
        decimation=run["decimation"],
        interrupted=run["interrupted"],
        started=run["started"],
        wall_s=run["wall_s"],
        commit=run.get("commit"),
        loadavg_end=run.get("loadavg_end"),
        failed=run.get("failed"),
    )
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
    codes: Mapping[str, int],
    resources: list[dict[str, float]],
    *,
    decimation: int,
    interrupted: bool,
    started: float,
    wall_s: float,
    commit: str | None = None,
    loadavg_end: list[float] | None = None,
    failed: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """Read what the run left in ``out``, build, plot and write the report (``failed``: the
    daemon the run's watch saw end early, and why)."""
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
        "date": _dt.datetime.fromtimestamp(started, _dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC"),
        "machine": machine_description(),
        "commit": commit,
        "loadavg_end": loadavg_end,
        "hosts": args.hosts,
        "port": args.port,
        "session": args.session,
        "trace_decimation": decimation,
        "wall_s": wall_s,
        "interrupted": interrupted,
        "requested_duration_s": getattr(args, "requested_duration", args.duration),
        "scenario": str(profile_path(args.profile)),
        "failed": dict(failed) if failed else None,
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
        exit_codes=codes,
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
    if interrupted:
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
    vals = [r[key] for r in rows if key in r and math.isfinite(r[key])]
    return max(vals) if vals else None


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Mapping):
        return dict(obj)
    raise TypeError(f"not JSON-serialisable: {type(obj).__name__}")


def soak_section(report: Mapping[str, Any]) -> str:
    """A markdown section of a soak report for docs/BENCHMARKS.md."""
    meta = report.get("meta") or {}
    verdict = "passed" if report.get("passed") else "failed: " + "; ".join(report.get("failures", []))
    return "\n".join(
        [
            f"Command: `{meta.get('command', '')}` ({meta.get('date', '')}, code {meta.get('commit') or '-'}, "
            f"hosts: {meta.get('hosts', 'one')}, trace decimation {meta.get('trace_decimation', 1)}, load average at "
            f"the end {meta.get('loadavg_end')}). Verdict: {verdict}.",
            "",
            checks_table(report),
            "",
            figures_table(report),
        ]
    )


EXIT_STATUS = (
    "exit status: 0 every threshold held; 1 one broke (report.md names it); 2 a usage or configuration "
    "error; 130 interrupted (a partial report is still written)"
)


def build_parser() -> argparse.ArgumentParser:
    p = command_parser(
        "teleop-soak",
        "Both daemons for a long run under a network profile, beside an idle probe; writes "
        "report.md / report.json, plots and traces into --out, and judges them against thresholds.",
        ["teleop-soak --duration 600 --profile jitter-loss --out out/soak", "teleop-soak --report-from out/soak"],
        epilog=EXIT_STATUS,
    )
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument(
        "--duration", type=float, default=None, metavar="S", help="run a soak of S seconds of station time (> 0)"
    )
    what.add_argument("--report-from", default=None, metavar="DIR",
                      help="instead of running, rebuild the report of a finished soak in DIR (its run.json) with "
                           "the current thresholds")  # fmt: skip
    p.add_argument("--profile", default="jitter-loss", metavar="NAME",
                   help=f"network profile: scenarios/soak-NAME.toml ({', '.join(known_profiles())}) or a .toml path "
                        "(default jitter-loss)")  # fmt: skip
    p.add_argument("--hosts", choices=("one", "two"), default="one",
                   help="one: both daemons on loopback; two: two network namespaces joined by veth (root, ip netns) "
                        "(default one)")  # fmt: skip
    p.add_argument(
        "--out",
        default="out/soak",
        metavar="DIR",
        help="output directory, emptied first if an earlier run made it (default out/soak)",
    )
    p.add_argument("--force", action="store_true", help="empty --out even if it holds files no teleop run made")
    p.add_argument(
        "--thresholds",
        default=None,
        metavar="FILE",
        help="TOML file whose keys override scenarios/soak-thresholds.toml (default: that file alone)",
    )
    p.add_argument(
        "--port",
        type=int,
        default=None,
        metavar="P",
        help=f"TCP port the remote listens on (default {DEFAULT_SOAK_PORT}, or a free one when taken)",
    )
    p.add_argument(
        "--session",
        default=None,
        metavar="NAME",
        help="Zenoh key prefix teleop/NAME/... (default: a fresh name per run)",
    )
    p.add_argument(
        "--trace-decimation",
        type=int,
        default=None,
        metavar="N",
        help="keep every N-th tick in the traces (default 1 up to 120 s, else 10)",
    )
    p.add_argument("--debug", action="store_true", help="show tracebacks with errors")
    p.add_argument(
        "--progress-every",
        type=float,
        default=10.0,
        metavar="S",
        help="when stdout is not a terminal, log a progress line every S seconds (default 10; 0: none)",
    )
    add_live_args(p, operator=False)
    return p


def probe_parser() -> argparse.ArgumentParser:
    """The probe child's own command line (``run_soak`` starts it; not for users)."""
    p = argparse.ArgumentParser(prog="teleop-soak --probe-worker")
    p.add_argument("--probe-worker", type=float, required=True, metavar="S")
    p.add_argument("--probe-start-at", type=float, default=None)
    p.add_argument("--probe-out", required=True)
    return p


def main(argv: list[str] | None = None) -> int:
    raw = list(sys.argv[1:] if argv is None else argv)
    if "--probe-worker" in raw:
        probe = probe_parser().parse_args(raw)
        return probe_worker(probe.probe_worker, probe.probe_start_at, Path(probe.probe_out))
    parser = build_parser()
    args = parser.parse_args(raw)
    if args.report_from:
        return report_from(Path(args.report_from), args.thresholds)
    args.argv = raw

    def body() -> int:
        check_number(args.duration, "--duration", low=0.0, low_open=True)
        if args.trace_decimation is not None:
            check_number(args.trace_decimation, "--trace-decimation", low=1)
        check_number(args.progress_every, "--progress-every", low=0.0)
        check_live_args(args)
        return run_soak(args)

    return run_command("teleop-soak", body, debug=wants_debug(raw))


if __name__ == "__main__":
    raise SystemExit(main())
