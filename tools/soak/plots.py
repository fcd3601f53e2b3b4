"""The soak's plots: latency.png, loss.png, coordination.png, memory.png."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from teleop.shared.core.coupling import CouplingMode
from teleop.shared.side import Side
from teleop.tools.soak.report import _windowed, stale_fraction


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
            ax.loglog(xs, ys, "o-", color=color, label=f"{Side(side).peer} -> {side} transport")
        xs, ys = _ccdf_points(s.get("added_latency_us"), n)
        if xs:
            ax.loglog(
                xs, ys, "s--", color=color, alpha=0.6, label=f"{Side(side).peer} -> {side} added (release to use)"
            )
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
        direction = f"{Side(side).peer}_to_{side}"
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
                off = np.asarray(mode) == CouplingMode.HOLDING
                hold_t, hold_on = _windowed(t, off.astype(float), 1.0, np.maximum)
                if hold_on.any():
                    ax.plot(
                        hold_t[hold_on > 0],
                        np.zeros(int((hold_on > 0).sum())),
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
