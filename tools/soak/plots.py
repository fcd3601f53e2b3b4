"""The soak's plots: latency.png, loss.png, coordination.png, memory.png."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from teleop.shared.core.coupling import CouplingMode
from teleop.shared.core.metrics import scenario_time
from teleop.shared.side import Side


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

    At trace decimation N a row counts as stale only when no new sample came within N ticks.
    """
    t = scenario_time(trace)
    seen = np.asarray(trace[seen_key])
    if len(t) < 2:
        return np.zeros(0), np.zeros(0)
    same = np.all(seen[1:] == seen[:-1], axis=1).astype(float)
    starts, centres = _windows(t[1:], width)
    return centres, np.add.reduceat(same, starts) / np.diff(np.append(starts, len(same)))


def _windowed(t: np.ndarray, values: np.ndarray, fn: Any) -> tuple[np.ndarray, np.ndarray]:
    """``fn.reduceat`` of ``values`` over 1 s windows: (centres, values)."""
    starts, centres = _windows(t, 1.0)
    if len(starts) == 0:
        return centres, np.zeros(0)
    return centres, fn.reduceat(values, starts)


def _ccdf_points(p: Mapping[str, Any] | None, n: int | None) -> tuple[list[float], list[float]]:
    """(value, fraction above) pairs from a {p50, p99, p999, max} summary."""
    if not p:
        return [], []
    pairs = [(float(p[k]), frac) for k, frac in (("p50", 0.5), ("p99", 0.01), ("p999", 0.001)) if p.get(k) is not None]
    if p.get("max") is not None and n:
        pairs.append((float(p["max"]), 1.0 / n))
    return [max(v, 0.01) for v, _ in pairs], [frac for _, frac in pairs]


def _finish_axes(ax: Any, xlabel: str | None, ylabel: str, title: str | None = None, *, log: bool = False) -> None:
    """Labels, title, a grid (minor lines too on log axes) and the legend when something is labelled."""
    if xlabel:
        ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.grid(True, which="both" if log else "major", alpha=0.3)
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

    def save(fig: Any, name: str) -> None:
        fig.tight_layout()
        fig.savefig(out / name, dpi=90)
        plt.close(fig)
        written.append(name)

    st = report.get("stations", {})
    title = f"soak {report.get('profile')} ({report.get('duration_s'):g} s)"
    colours = (("local", "C0"), ("remote", "C1"))
    probe = probe_late_us if probe_late_us is not None and len(probe_late_us) else None

    # latency.png ------------------------------------------------------------------------
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.8))
    ax = axes[0]
    if probe is not None:
        x = np.sort(np.maximum(probe, 0.01))
        y = 1.0 - np.arange(len(x)) / len(x)
        step = max(1, len(x) // 20000)
        ax.loglog(x[::step], y[::step], color="grey", label="idle probe (every tick)")
    for side, color in colours:
        s = st.get(side) or {}
        xs, ys = _ccdf_points(s.get("lateness_us"), s.get("ticks"))
        if xs:
            ax.loglog(xs, ys, "o-", color=color, label=f"{side} daemon (p50, p99, p99.9, max)")
    _finish_axes(ax, "tick lateness (us)", "fraction of ticks later", "tick lateness, complementary CDF", log=True)
    ax = axes[1]
    if probe is not None:
        bins = np.logspace(-2, math.log10(max(float(np.max(probe)), 1.0)) + 0.1, 80)
        ax.hist(np.maximum(probe, 0.011), bins=bins, color="grey")
        ax.set_xscale("log")
        ax.set_yscale("log")
    _finish_axes(ax, "tick lateness (us)", "ticks", "idle probe lateness histogram", log=True)
    ax = axes[2]
    for side, color in colours:
        s = st.get(side) or {}
        n = (s.get("link") or {}).get("received")
        xs, ys = _ccdf_points(s.get("transport_latency_us"), n)
        if xs:
            ax.loglog(xs, ys, "o-", color=color, label=f"{Side(side).peer} -> {side} transport")
        xs, ys = _ccdf_points(s.get("added_latency_us"), n)
        if xs:
            label = f"{Side(side).peer} -> {side} added (release to use)"
            ax.loglog(xs, ys, "s--", color=color, alpha=0.6, label=label)
    _finish_axes(ax, "latency (us)", "fraction of messages slower", "transport latency (daemon percentiles)", log=True)
    fig.suptitle(title)
    save(fig, "latency.png")

    # loss.png ---------------------------------------------------------------------------
    fig, axes = plt.subplots(2, 1, figsize=(12, 6.5), sharex=True)
    loss = report.get("loss") or {}
    conf = loss.get("configured") or {}
    for side, seen, delay, color in (("remote", "q_l_seen", "delay_r", "C1"), ("local", "q_r_seen", "delay_l", "C0")):
        tr = traces.get(side) or {}
        direction = f"{Side(side).peer}_to_{side}"
        if seen in tr and len(tr[seen]) > 1:
            x, y = stale_fraction(tr, seen)
            axes[0].plot(x, y, color=color, lw=0.8, label=f"{direction}: rows without a new newest peer sample")
            axes[0].axhline(conf.get(direction, 0.0), color=color, ls=":", lw=1, label=f"{direction}: configured loss")
            measured = ((loss.get("measured") or {}).get("receiver") or {}).get(direction)
            if measured is not None:
                label = f"{direction}: receiver-measured loss, whole run ({measured:.4f})"
                axes[0].axhline(measured, color=color, ls="--", lw=1, label=label)
        if delay in tr and len(tr[delay]) > 1:
            d = np.nan_to_num(np.asarray(tr[delay]) * 1e3, nan=0.0)
            x, lo = _windowed(scenario_time(tr), d, np.minimum)
            _, hi = _windowed(scenario_time(tr), d, np.maximum)
            label = f"{direction}: emulated delay in use (min-max per s)"
            axes[1].fill_between(x, lo, hi, color=color, alpha=0.4, label=label)
    _finish_axes(axes[0], None, "fraction per 1 s")
    axes[0].set_title(
        "share of trace rows whose peer sample in use is unchanged (decimation "
        f"{(report.get('meta') or {}).get('trace_decimation', 1)}): loss bursts and stalls; with "
        "reordering only a new highest sequence number counts",
        fontsize=9,
    )
    _finish_axes(axes[1], "scenario time (s)", "ms")
    fig.suptitle(title)
    save(fig, "loss.png")

    # coordination.png -------------------------------------------------------------------
    fig, ax = plt.subplots(figsize=(12, 4))
    for (side, color), key, mode_key in zip(colours, ("e_l", "e_r"), ("mode_l", "mode_r"), strict=True):
        tr = traces.get(side) or {}
        if key in tr and len(tr[key]) > 1:
            x, y = _windowed(scenario_time(tr), np.max(np.abs(np.asarray(tr[key])), axis=1), np.maximum)
            ax.plot(x, y, color=color, lw=0.8, label=f"max |{key}| per 1 s")
            if tr.get(mode_key) is not None:
                holding = (np.asarray(tr[mode_key]) == CouplingMode.HOLDING).astype(float)
                hold_t, hold_on = _windowed(scenario_time(tr), holding, np.maximum)
                if hold_on.any():
                    label = f"{side} holding in this second (timeout, stall, velocity...)"
                    ax.plot(
                        hold_t[hold_on > 0], np.zeros(int((hold_on > 0).sum())), "v", color=color, ms=6, label=label
                    )
    bound = (report.get("thresholds") or {}).get("coordination_bound_rad")
    if bound:
        ax.axhline(bound, color="red", ls="--", lw=1, label=f"bound {bound:g} rad")
    warm = (report.get("coordination_error_rad") or {}).get("warmup_s")
    if warm:
        ax.axvspan(0, warm, color="grey", alpha=0.2, label="start-up (not judged)")
    _finish_axes(ax, "scenario time (s)", "rad", f"coordination error, {title}")
    save(fig, "coordination.png")

    # memory.png -------------------------------------------------------------------------
    if resources:
        fig, axes = plt.subplots(2, 1, figsize=(12, 6), sharex=True)
        t = np.array([r["t"] for r in resources])
        for name, color in (*colours, ("probe", "grey")):
            rss = np.array([r.get(f"{name}_rss_mb", np.nan) for r in resources], dtype=float)
            cpu = np.array([r.get(f"{name}_cpu", np.nan) for r in resources], dtype=float)
            if np.isfinite(rss).any():
                axes[0].plot(t, rss, color=color, label=name)
                axes[1].plot(t, cpu, color=color, lw=0.8, label=name)
        _finish_axes(axes[0], None, "RSS (MiB)", f"memory and CPU sampled every second by teleop-soak, {title}")
        axes[1].set_ylabel("CPU (% of one core)")
        axes[1].set_xlabel("time since the agreed start (s)")
        axes[1].grid(True, alpha=0.3)
        save(fig, "memory.png")
    return written
