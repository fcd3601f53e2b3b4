"""``teleop-sweep``'s outputs from results.csv: heat maps (two or three axes), line plots (one
axis), report.md, results.parquet. Seeds of a point are combined: numbers by their mean, the
verdict by the worst, booleans by "all" (docs/SWEEP.md).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from teleop.shared.core.metrics import VERDICTS
from teleop.tools.sweep.grid import law_path
from teleop.tools.sweep.run import Sweep, rerun_command
from teleop.tools.sweep.runner import METRICS

VERDICT_COLOURS = {"converged": "#2ca02c", "oscillating": "#ff7f0e", "unsettled": "#bcbd22",
                   "saturated": "#9467bd", "held": "#7f7f7f", "diverged": "#d62728"}  # fmt: skip
NOT_DRAWN = {"verdict", "law2_holds", "lemma3_holds", "pdd_holds", "window_start_s", "window_stop_s"}
BOOLEAN = {"law2_holds", "lemma3_holds", "pdd_holds"}


def _num(s: str) -> float:
    if s in ("", "None"):
        return math.nan
    if s in ("True", "False"):
        return 1.0 if s == "True" else 0.0
    return float(s)


def grid_values(sweep: Sweep, rows: Mapping[str, Mapping[str, str]], law: str, metric: str) -> np.ndarray:
    """The metric over the grid for ``law`` (shape: the axes' sizes; seeds combined; NaN where missing)."""
    shape = tuple(len(a.values) for a in sweep.axes)
    per: dict[tuple[int, ...], list[str]] = {}
    index = {a.label: {v: i for i, v in enumerate(a.values)} for a in sweep.axes}
    for pid, plaw, _, values in sweep.points():
        if plaw != law or pid not in rows:
            continue
        key = tuple(index[a.label][v] for a, v in zip(sweep.axes, values, strict=True))
        per.setdefault(key, []).append(rows[pid][metric])
    if metric == "verdict":
        out = np.full(shape, -1, dtype=int)
        for key, vs in per.items():
            out[key] = max(VERDICTS.index(v) for v in vs)
        return out
    out_f = np.full(shape, np.nan)
    for key, vs in per.items():
        nums = [_num(v) for v in vs]
        if metric in BOOLEAN:
            out_f[key] = float(all(n == 1.0 for n in nums)) if all(not math.isnan(n) for n in nums) else math.nan
        else:
            ok = [n for n in nums if not math.isnan(n)]
            out_f[key] = sum(ok) / len(ok) if ok else math.nan
    return out_f


def _edges(values: Sequence[float], log: bool) -> np.ndarray:
    v = np.asarray(values, dtype=float)
    if len(v) == 1:
        return np.array([v[0] * 0.9, v[0] * 1.1]) if log else np.array([v[0] - 0.5, v[0] + 0.5])
    w = np.log(v) if log else v
    mid = (w[1:] + w[:-1]) / 2
    e = np.concatenate([[w[0] - (mid[0] - w[0])], mid, [w[-1] + (w[-1] - mid[-1])]])
    return np.exp(e) if log else e


def _scale(ax: Any, which: str, log: bool) -> None:
    """A linear axis, or a log one ticked at 1, 2, 5 x 10^k with plain labels ("0.2", "5") and no minor
    ticks (matplotlib's default log ticks typeset each label, minor ones too, as mathtext: slow to lay out)."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullLocator

    getattr(ax, f"set_{which}scale")("log" if log else "linear")
    axis = getattr(ax, f"{which}axis")
    if log:
        axis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
        axis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))
        axis.set_minor_locator(NullLocator())


def draw_map(sweep: Sweep, rows: Mapping[str, Mapping[str, str]], metric: str, path: Path) -> Path:
    """One figure of ``metric`` over the first two axes, a panel per law (and third-axis value)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import BoundaryNorm, ListedColormap, LogNorm, Normalize
    from matplotlib.patches import Patch

    ax_x, ax_y = sweep.axes[0], sweep.axes[1]
    layers: Sequence[int | None] = range(len(sweep.axes[2].values)) if len(sweep.axes) == 3 else [None]
    panels = [(law, k) for law in sweep.laws for k in layers]  # (law, index along the third axis or None)
    cols = len(panels)
    fig, axs = plt.subplots(1, cols, figsize=(4.6 * cols + 1.2, 4.2), squeeze=False)
    xe, ye = _edges(ax_x.values, ax_x.log), _edges(ax_y.values, ax_y.log)
    grids = {law: grid_values(sweep, rows, law, metric) for law in sweep.laws}
    margins = {law: np.fmin(grid_values(sweep, rows, law, "law2_margin_local"),
                            grid_values(sweep, rows, law, "law2_margin_remote")) for law in sweep.laws}  # fmt: skip
    finite = np.concatenate([g[np.isfinite(g)].ravel() for g in grids.values()]) if metric != "verdict" else None
    vmin = vmax = None
    if finite is not None and finite.size:
        vmin, vmax = float(finite.min()), float(finite.max())
    mesh = None
    for ax, (law, k) in zip(axs[0], panels, strict=True):
        g = grids[law] if k is None else grids[law][:, :, k]
        m = margins[law] if k is None else margins[law][:, :, k]
        if metric == "verdict":
            cmap = ListedColormap([VERDICT_COLOURS[v] for v in VERDICTS]).with_extremes(bad="white")
            data = np.ma.masked_less(g.T.astype(float), 0)
            ax.pcolormesh(xe, ye, data, cmap=cmap, norm=BoundaryNorm(np.arange(len(VERDICTS) + 1) - 0.5, len(VERDICTS)))
        else:
            log = bool(vmin and vmin > 0 and vmax and vmax / vmin > 100)  # errors span decades: a log scale
            norm = LogNorm(vmin, vmax) if log else Normalize(vmin, vmax)
            mesh = ax.pcolormesh(xe, ye, np.ma.masked_invalid(g.T), cmap="viridis", norm=norm)
        if law == "law2" and np.isfinite(m).any() and len(ax_x.values) > 1 and len(ax_y.values) > 1:
            xs, ys = np.meshgrid(ax_x.values, ax_y.values, indexing="ij")
            if np.nanmin(m) < 0 < np.nanmax(m):
                ax.contour(xs, ys, m, levels=[0.0], colors="white", linewidths=2.0)
                ax.contour(xs, ys, m, levels=[0.0], colors="black", linewidths=1.0, linestyles="--")
            if np.nanmax(m) > 0:
                ax.contourf(xs, ys, m, levels=[0.0, np.inf], colors="none", hatches=["//"])
        op = sweep.operating_point(law)
        if op[0] is not None and op[1] is not None:
            ax.plot([op[0]], [op[1]], marker="*", ms=16, mec="black", mfc="white", ls="none")
        _scale(ax, "x", ax_x.log)
        _scale(ax, "y", ax_y.log)
        ax.set_xlabel(_short(ax_x.label))
        ax.set_ylabel(_short(ax_y.label))
        third = "" if k is None else f", {_short(sweep.axes[2].label)} = {sweep.axes[2].values[k]:.3g}"
        ax.set_title(f"{law}{third}", fontsize=10)
    if metric == "verdict":
        fig.legend(handles=[Patch(color=VERDICT_COLOURS[v], label=v) for v in VERDICTS], loc="center right", fontsize=8)
    elif mesh is not None:
        fig.colorbar(mesh, ax=list(axs[0]), label=metric)
    fig.suptitle(f"{metric}: {sweep.scenario_path.stem}, {sweep.duration:g} s \nstar: the scenario's point; "
                 f"dashed: the (44)-(45) boundary, hatched: they hold", fontsize=9, y=1.06)  # fmt: skip
    fig.savefig(path, dpi=90, bbox_inches="tight")
    plt.close(fig)
    return path


def draw_lines(sweep: Sweep, rows: Mapping[str, Mapping[str, str]], metrics: Sequence[str], path: Path) -> Path:
    """One axis: each metric against it (a panel per metric, a line per law)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axis = sweep.axes[0]
    n = len(metrics)
    cols = 3
    fig, axs = plt.subplots(math.ceil(n / cols), cols, figsize=(13, 2.8 * math.ceil(n / cols)), squeeze=False)
    for ax, metric in zip(axs.ravel(), metrics, strict=False):
        for law in sweep.laws:
            g = grid_values(sweep, rows, law, metric)
            ax.plot(axis.values, g.astype(float), marker="o", ms=3, label=law)
        op = sweep.operating_point(sweep.laws[0])[0]
        if op is not None:
            ax.axvline(op, color="k", ls=":", lw=1)
        _scale(ax, "x", axis.log)
        ax.set_title(metric, fontsize=9)
        ax.tick_params(labelsize=7)
    for ax in axs.ravel()[n:]:
        ax.set_visible(False)
    axs[0][0].legend(fontsize=7)
    fig.supxlabel(_short(axis.label))
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def _short(label: str) -> str:
    parts = label.split("+")
    if len(parts) == 1:
        return label
    tails = {p.split(".")[-1] for p in parts}
    return f"{parts[0].split('.')[-1]} of {len(parts)} paths" if len(tails) == 1 else f"{parts[0]} (+{len(parts) - 1})"


def drawn_metrics(sweep: Sweep, rows: Mapping[str, Mapping[str, str]]) -> list[str]:
    """The metrics worth a figure: some value on the grid."""
    drawn = [m for m in METRICS if m not in NOT_DRAWN]
    return [m for m in drawn if any(np.isfinite(grid_values(sweep, rows, law, m)).any() for law in sweep.laws)]


def write_parquet(csv_path: Path) -> Path | None:
    """results.parquet beside results.csv when pyarrow imports (None otherwise)."""
    try:
        import pyarrow.csv as pacsv
        import pyarrow.parquet as pq
    except ImportError:
        return None
    out = csv_path.with_suffix(".parquet")
    pq.write_table(pacsv.read_csv(csv_path), out)
    return out


def reading(sweep: Sweep, rows: Mapping[str, Mapping[str, str]]) -> list[str]:
    """The short reading of report.md: where (44)-(45) hold, where runs converge, how conservative."""
    lines = []
    for law in sweep.laws:
        verdicts = grid_values(sweep, rows, law, "verdict").ravel()
        holds = grid_values(sweep, rows, law, "law2_holds").ravel()
        ratio = grid_values(sweep, rows, law, "law2_ratio").ravel()
        lt = grid_values(sweep, rows, law, "lambda_T_bar").ravel()
        done = verdicts >= 0
        if not done.any():
            continue
        counts = {v: int((verdicts == i).sum()) for i, v in enumerate(VERDICTS) if (verdicts == i).any()}
        lines.append(f"**{law}**: {int(done.sum())} points: " + ", ".join(f"{n} {v}" for v, n in counts.items()) + ".")
        conv = verdicts == VERDICTS.index("converged")
        fixed = [a.label for a in sweep.axes if all(law_path(p, law) is None for p in a.paths)]
        if fixed:
            lines.append(f"- {', '.join(fixed)}: not a gain of {law}, so its runs repeat along that axis.")
        if law == "pdd":
            h = grid_values(sweep, rows, law, "pdd_holds").ravel() == 1.0
            lines.append(f"- PD+d's delay condition (4 b^2 > (T_l^2 + T_r^2) k_p^2) holds at {int(h.sum())} of "
                         f"{int(done.sum())} points; {int((h & conv).sum())} of those converged.")  # fmt: skip
            continue
        if law == "law1":
            lines.append("- Law 1 is the paper's design without delay: no delay condition to draw.")
            continue
        h = holds == 1.0
        lines.append(f"- conditions (44)-(45) hold at {int(h.sum())} of {int(done.sum())} points; "
                     f"{int((h & conv).sum())} of those converged"
                     + (f", {int((h & ~conv & done).sum())} did not converge within the judged window (the theorem bounds no time: "
                           "a longer --duration may settle them)"
                        if (h & ~conv & done).any() else "") + ".")  # fmt: skip
        if (conv & ~h).any():
            worst = np.nanmax(np.where(conv & ~h, ratio, np.nan))
            lines.append(f"- {int((conv & ~h).sum())} points converged where the conditions fail, by up to "
                         f"{worst:.1f}x (lambda k_t T_bar over kappa): the conditions are that conservative here.")  # fmt: skip
        if np.isfinite(lt).any() and law != "pdd":
            c_lt = lt[conv & np.isfinite(lt)]
            nc_lt = lt[done & ~conv & np.isfinite(lt)]
            if c_lt.size:
                lines.append(f"- converged for lambda T_bar up to {c_lt.max():.3g}"
                             + (f"; not converged from lambda T_bar = {nc_lt.min():.3g}" if nc_lt.size else "") + ".")  # fmt: skip
    return lines


def interesting_points(rows: Mapping[str, Mapping[str, str]]) -> list[str]:
    """A few ids worth re-running: the first of each verdict."""
    seen: dict[str, str] = {}
    for pid in sorted(rows):
        seen.setdefault(rows[pid]["verdict"], pid)
    return list(seen.values())[:6]


def write_report(sweep: Sweep, rows: Mapping[str, Mapping[str, str]], out: Path, meta: Mapping[str, Any]) -> list[Path]:
    """All figures and report.md in ``out``; returns the files written."""
    written: list[Path] = []
    metrics = drawn_metrics(sweep, rows)
    figs: list[tuple[str, Path]] = []
    if len(sweep.axes) >= 2:
        for m in ["verdict", *metrics]:
            figs.append((m, draw_map(sweep, rows, m, out / f"map-{m}.png")))
    else:
        figs.append(("lines", draw_lines(sweep, rows, ["verdict", *metrics], out / "lines.png")))
    written += [p for _, p in figs]
    t = dict(meta.get("timings", {}))
    if not t.get("runs") and meta.get("earlier_timings"):  # a --resume with nothing left: the last part that ran
        t = dict(meta["earlier_timings"][-1])
    md = [f"# Sweep of {sweep.scenario_path.stem}", "",
          f"{len(rows)} run(s) of {sweep.duration:g} s; laws {', '.join(sweep.laws)}; seeds {', '.join(map(str, sweep.seeds))}; "
          f"runner {meta.get('runner', {}).get('name')}; code {meta.get('version')}; wall {t.get('wall_s', 0):.1f} s"
          + (f" ({t['points_per_s']:.3g} points/s)" if t.get("points_per_s") else "") + ".", "",
          "Axes:", ""]  # fmt: skip
    for a in sweep.axes:
        md.append(f"- `{a.label}`: {', '.join(f'{v:.4g}' for v in a.values)}" + (" (geometric)" if a.log else ""))
    phys = meta.get("physics")
    if phys:
        how = " (`--physics`, for every point)" if phys.get("override") else ""
        md += ["", f"Remote physics: `{phys['remote_physics']}`{how}: {phys['note']}."]
    md += ["", "## Reading", "", *reading(sweep, rows), "",
           "The verdict is judged over the second half of free motion (columns window_start_s, window_stop_s); "
           "definitions in docs/SWEEP.md.", "", "## Figures", ""]  # fmt: skip
    for name, p in figs:
        md += [f"### {name}", "", f"![{name}]({p.name})", ""]
    md += ["## Re-run a point", "", "Each point's scenario is in `points/<id>.toml`; for example:", "", "```"]
    md += [rerun_command(pid, out, sweep.duration) + f"   # {rows[pid]['verdict']}" for pid in interesting_points(rows)]
    md += ["```", ""]
    (out / "report.md").write_text("\n".join(md))
    written.append(out / "report.md")
    return written
