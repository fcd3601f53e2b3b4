"""The figures of a soak (``report.json``) from the daemons' summaries, traces and the soak's
per-second samples, and their markdown (``report.md``, the section of docs/BENCHMARKS.md)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from typing import Any

import numpy as np
from teleop.shared.core.coupling import CouplingMode
from teleop.shared.runtime.pacing import DEFAULT_CAPACITY
from teleop.shared.side import SIDES
from teleop.tools.soak.judging import evaluate
from teleop.tools.soak.thresholds import DIRECTIONS, Thresholds, loss_estimate_sd
from teleop.tools.tables import markdown_table

#: Bytes the daemon's TickStats commits per tick until its rings are full (two float64 rings).
TICK_RING_BYTES = 16
MB = 2**20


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
    """RMS and max (rad) of |e_l| (local trace) and |e_r| (remote trace) after ``warmup_s``.

    ``max_settled``: the max over rows at least ``settle_s`` after either station last was not
    coupled (while one side holds, the error that piles up is the hold's, not the law's);
    ``holds``: entries into HOLDING after the warm-up; ``coupled_fraction``: share of kept rows in COUPLED.
    """
    out: dict[str, Any] = {"warmup_s": warmup_s, "settle_s": settle_s, "stations": {}}
    squares: list[np.ndarray] = []
    off_times = []  # scenario times at which a station was not coupled (both stations share the origin)
    for side, mode in (("local", "mode_l"), ("remote", "mode_r")):
        tr = traces.get(side) or {}
        if mode in tr and len(tr[mode]):
            t = tr["t_scenario"] if "t_scenario" in tr else tr["t"] - tr["t"][0]
            off_times.append(np.asarray(t)[np.asarray(tr[mode]) != CouplingMode.COUPLED])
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
            not_coupled = m != CouplingMode.COUPLED
            i = np.searchsorted(off, t, side="right")  # off-coupled rows of either station up to t
            last_off = np.where(i > 0, off[np.maximum(i - 1, 0)], -np.inf)
            settled = (~not_coupled & (t - last_off >= settle_s))[keep]
            mx_settled = float(np.max(mag[settled])) if settled.any() else None
            coupled = float(np.mean(~not_coupled[keep]))
            holding = m == CouplingMode.HOLDING
            holds = int(np.sum(holding[1:] & ~holding[:-1] & keep[1:]))
        out["stations"][side] = {
            "rms": rms,
            "max": mx,
            "max_settled": mx_settled,
            "coupled_fraction": coupled,
            "holds": holds,
            "rows": int(e.shape[0]),
        }
        squares.append((e**2).ravel())
    stations = out["stations"].values()
    out["rms"] = float(np.sqrt(np.mean(np.concatenate(squares)))) if squares else None
    out["max"] = max((s["max"] for s in stations), default=None)
    out["max_settled"] = max((s["max_settled"] for s in stations if s["max_settled"] is not None), default=None)
    out["holds"] = sum(s["holds"] or 0 for s in stations)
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
    """Every figure of ``report.json``, then the verdict of :func:`evaluate`.

    ``summaries``: the daemons' ``<side>.summary.json`` (a dict with ``error`` when one is
    missing); ``traces``: their ``<side>.npz``; ``probe``: the probe's :meth:`TickStats.summary`;
    ``resources``: the per-second samples (``t``, ``<name>_rss_mb``, ``<name>_cpu``); ``models``:
    :func:`loss_models` (for the spread of the measured loss).
    """
    stations: dict[str, Any] = {}
    for side in SIDES:
        s = summaries.get(side) or {"error": f"{side} wrote no summary"}
        if "error" in s:
            stations[side] = {"error": s["error"]}
            continue
        mem = s.get("memory_mb") or {}
        ticks = s.get("ticks") or 0
        ring_mb = min(ticks + (s.get("missed_ticks") or 0), DEFAULT_CAPACITY) * TICK_RING_BYTES / MB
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
            **{k: s.get(k) for k in ("cpu_percent", "clock_offset_us", "realtime")},
        }
        rate = float((s.get("settings") or {}).get("rate_hz") or 1000.0)  # nominal tick rate
        ticked_s = (ticks + (s.get("missed_ticks") or 0)) / rate  # deadlines passed
        # up to the daemon's last tick (a daemon that died early, or the trace finalised at the end, is not growth)
        stations[side]["memory"] |= sampled_growth(
            resources, side, warmup_s=th.rss_warmup_s, end_s=min(duration_s, ticked_s), rate_hz=rate
        )
    ok = [stations[side] for side in SIDES if "error" not in stations[side]]

    def worse(*path: str) -> float | None:
        """The largest of the stations' figures at ``path`` (None if no station has it)."""
        vals = []
        for st in ok:
            v: Any = st
            for k in path:
                v = (v or {}).get(k)
            if v is not None:
                vals.append(v)
        return max(vals) if vals else None

    def egress(side: str) -> Mapping[str, Any]:
        return {} if "error" in stations[side] else stations[side].get("egress") or {}

    pct = ("p50", "p99", "p999", "max")
    measured_egress = {d: egress(snd).get("loss_rate") for d, (snd, _) in DIRECTIONS.items()}
    measured_receiver = {d: stations[rcv].get("receiver_loss") for d, (_, rcv) in DIRECTIONS.items()}
    estimate_sd = (
        {
            d: loss_estimate_sd(models.get(d) or {"kind": "none"}, egress(snd).get("pushed"))
            for d, (snd, _) in DIRECTIONS.items()
        }
        if models
        else {}
    )
    probe_fig = None
    if probe:
        probe_fig = {k: probe.get(k) for k in ("lateness_us", "ticks", "missed_ticks", "missed_fraction", "samples")}
        probe_fig["missed_fraction"] = _missed_fraction(probe)
    report: dict[str, Any] = {
        "profile": profile,
        "duration_s": duration_s,
        "combine": "top-level timing figures are the worse of the two stations (maximum per figure)",
        "lateness_us": {k: worse("lateness_us", k) for k in pct},
        "missed_ticks": worse("missed_ticks"),
        "missed_fraction": worse("missed_fraction"),
        "transport_latency_us": {k: worse("transport_latency_us", k) for k in pct},
        "added_latency_us": {k: worse("added_latency_us", k) for k in ("p50", "p99")},
        "loss": {
            "configured": dict(configured),
            "measured": {
                "egress": measured_egress,
                "receiver": measured_receiver,
                "meaning": "egress: the sender's delay line's drop fraction; receiver: lost / (received - duplicates + lost)",
            },
            "model": dict(models or {}),
            "estimate_sd": estimate_sd,
        },
        **{k: sum((st["link"].get(k) or 0) for st in ok) for k in ("reordered", "duplicates", "rejected")},
        "coordination_error_rad": coordination_error(traces, th.warmup_s),
        "memory": {
            "rss_start_mb": worse("memory", "rss_start_mb"),
            "rss_end_mb": worse("memory", "rss_end_mb"),
            "rss_growth_mb": worse("memory", "rss_growth_mb"),
            "rss_growth_net_mb": worse("memory", "rss_growth_net_mb"),
            "rss_growth_after_warmup_mb": worse("memory", "rss_growth_after_warmup_mb"),
            "rss_growth_after_warmup_net_mb": worse("memory", "rss_growth_after_warmup_net_mb"),
            "rss_growth_after_warmup_net_of_probe_mb": worse("memory", "rss_growth_after_warmup_net_of_probe_mb"),
            "rss_slope_mb_per_h": worse("memory", "rss_slope_mb_per_h"),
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
    report.update({k: verdict[k] for k in ("checks", "failures", "passed", "machine_quiet")})
    return report


def sampled_growth(
    resources: Sequence[Mapping[str, float]], side: str, *, warmup_s: float, end_s: float, rate_hz: float
) -> dict[str, float | None]:
    """RSS growth of ``side`` (MiB) from its first sample at or after ``warmup_s`` to its last before ``end_s``.

    Also the least-squares slope (MiB/h), the growth net of the tick-statistics ring pages
    committed meanwhile (16 B a tick at ``rate_hz`` up to the ring's capacity; numpy's huge pages
    make that exact only for an empty or full ring), and, as a cross-check, the growth net of the
    idle probe's own (it holds the same ring).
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
    cap = DEFAULT_CAPACITY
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

    def joined(d: Mapping[str, Any] | None, keys: Sequence[str], digits: int = 0) -> str:
        return " / ".join(_f((d or {}).get(k), digits) for k in keys)

    def missed(d: Mapping[str, Any]) -> str:
        return f"{d.get('missed_ticks')} ({_f((d.get('missed_fraction') or 0) * 100, 4)}%)"

    mem = report.get("memory") or {}
    coord = report.get("coordination_error_rad") or {}
    pct, p50_99 = ("p50", "p99", "p999", "max"), ("p50", "p99")
    link = ("received", "lost", "duplicates", "reordered", "rejected")
    rss = ("rss_start_mb", "rss_end_mb", "rss_growth_mb", "rss_growth_net_mb")
    after = ("rss_growth_after_warmup_mb", "rss_growth_after_warmup_net_mb")
    rows = [
        ("ticks", lambda s: _f(s["ticks"]), "", _f(probe.get("ticks"))),
        (
            "missed ticks (fraction)",
            lambda s: f"{s['missed_ticks']} ({s['missed_fraction']:.4%})",
            missed(report),
            missed(probe),
        ),
        (
            "tick lateness p50 / p99 / p99.9 / max (us)",
            lambda s: joined(s["lateness_us"], pct),
            joined(report.get("lateness_us"), pct),
            joined(probe.get("lateness_us"), pct),
        ),
        ("step cost p50 / p99 (us)", lambda s: joined(s["step_cost_us"], p50_99), "", ""),
        (
            "transport latency p50 / p99 / p99.9 / max (us), received",
            lambda s: joined(s["transport_latency_us"], pct),
            joined(report.get("transport_latency_us"), pct),
            "",
        ),
        (
            "added latency p50 / p99 (us)",
            lambda s: joined(s["added_latency_us"], p50_99),
            joined(report.get("added_latency_us"), p50_99),
            "",
        ),
        (
            "received / lost / dup / reordered / rejected",
            lambda s: " / ".join(str(s["link"].get(k)) for k in link),
            f"- / - / {report.get('duplicates')} / {report.get('reordered')} / {report.get('rejected')}",
            "",
        ),
        ("loss measured by this receiver", lambda s: _f(s["receiver_loss"], 4), "", ""),
        ("loss of this sender's egress line", lambda s: _f(s["egress"]["loss_rate"], 4), "", ""),
        (
            "coordination error rms / max / max settled (rad), holds",
            lambda s: "",
            f"{joined(coord, ('rms', 'max', 'max_settled'), 4)}, {coord.get('holds')}",
            "",
        ),
        (
            "RSS start / end / growth / net (MiB)",
            lambda s: " / ".join(_f(s["memory"][k], 1) for k in rss),
            f"- / - / {joined(mem, rss[2:], 1)}",
            "",
        ),
        (
            f"RSS growth after {_f(mem.get('warmup_s'), 0)} s: raw / net (MiB), slope (MiB/h)",
            lambda s: (
                f"{' / '.join(_f(s['memory'][k], 2) for k in after)} (net of probe "
                f"{_f(s['memory'].get('rss_growth_after_warmup_net_of_probe_mb'), 2)}), {_f(s['memory']['rss_slope_mb_per_h'], 1)}"
            ),
            f"{joined(mem, after, 2)}, {_f(mem.get('rss_slope_mb_per_h'), 1)}",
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

            def coordination(s: Any, c: Mapping[str, Any] = c, side: str = side) -> str:
                if s is not st.get(side):
                    return ""
                share = _f((c.get("coupled_fraction") or 0) * 100, 1)
                return f"{c['rms']:.4f} / {c['max']:.4f}, {share}%, {c.get('holds')} hold(s)"

            rows.append((f"|{key}| rms / max (rad), coupled share, holds", coordination, "", ""))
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
