"""Paper-style PNG figures from a trace: joint angles, coordination errors, torques, delays, contact.

``teleop-plot TRACE_OR_DIR`` reads a ``teleop-sim`` ``trace.npz`` or a daemon run's directory
(``local.npz`` + ``remote.npz``, or their chunk directories) and writes beside it ``joints.png``,
``errors.png`` (grey where a station holds), ``torques.png`` (a row per joint each), ``delays.png``
and ``contact.png``; a figure or series with nothing to show is left out. A few far-out samples
(an impact) are clipped, the farthest marked at the edge with its value. Time is scenario time (s).
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from teleop.shared.core.trace import load_merged  # noqa: E402
from teleop.shared.runtime.cli import UsageError, command_parser, run_command, wants_debug, writable_dir  # noqa: E402

DPI = 110
#: Quantiles of a panel's samples that bound its axis when clipping (the bulk of the data).
BULK_QUANTILES = (0.005, 0.995)
#: Clip when a sample lies further than this many bulk spans beyond the bulk.
CLIP_BEYOND_SPANS = 1.0


def time_axis(trace: Mapping[str, np.ndarray]) -> np.ndarray:
    """Scenario time (s): ``t_scenario`` of a daemon trace, else ``t`` from its first row."""
    if "t_scenario" in trace:
        return np.asarray(trace["t_scenario"])
    t = np.asarray(trace["t"])
    return t - t[0] if len(t) else t


def has_signal(values: np.ndarray | None) -> bool:
    """Whether a series has a finite, non-zero sample (an all-zero or all-NaN one shows nothing)."""
    if values is None or len(values) == 0:
        return False
    v = np.asarray(values, dtype=float)
    finite = np.isfinite(v)
    return bool(finite.any() and np.any(v[finite] != 0.0))


def bulk_limits(columns: Sequence[np.ndarray]) -> tuple[float, float] | None:
    """y-limits holding every sample but those more than ``CLIP_BEYOND_SPANS`` bulk spans beyond the
    ``BULK_QUANTILES`` bulk (padded by 5 %), or None when there is none such (matplotlib's limits)."""
    finite = [c[np.isfinite(c)] for c in columns]
    values = np.concatenate(finite) if finite else np.zeros(0)
    if len(values) < 10:
        return None
    lo, hi = np.quantile(values, BULK_QUANTILES)
    span = float(hi - lo) or max(abs(float(lo)), abs(float(hi)), 1e-9)
    near = values[(values >= lo - CLIP_BEYOND_SPANS * span) & (values <= hi + CLIP_BEYOND_SPANS * span)]
    if len(near) == len(values):
        return None
    pad = 0.05 * float(near.max() - near.min() or span)
    return float(near.min() - pad), float(near.max() + pad)


def _annotate_clipped(
    ax: Axes, t: np.ndarray, named: Sequence[tuple[str, np.ndarray, str]], limits: tuple[float, float], unit: str
) -> None:
    """Mark each series' farthest sample beyond ``limits`` at the axis edge, with its value and time."""
    lo, hi = limits
    stacked = {"top": 0, "bottom": 0}
    for name, y, color in named:
        for edge, beyond in (("bottom", lo - y), ("top", y - hi)):
            beyond = np.where(np.isfinite(beyond), beyond, -np.inf)
            i = int(np.argmax(beyond))
            if beyond[i] <= 0:
                continue
            y_edge = lo if edge == "bottom" else hi
            ax.plot([t[i]], [y_edge], "v" if edge == "bottom" else "^", color=color, ms=8, clip_on=False, zorder=5)
            offset = 12 + 14 * stacked[edge]
            stacked[edge] += 1
            peak = f"{y[i]:.0f}" if abs(y[i]) >= 100 else f"{y[i]:.3g}"  # -550, 1316, 0.0123
            ax.annotate(
                f"{name} peak {peak} {unit} at {t[i]:.2f} s (off scale)",
                xy=(t[i], y_edge), xytext=(8, offset if edge == "bottom" else -offset), textcoords="offset points",
                va="bottom" if edge == "bottom" else "top", fontsize=8, color=color,
                bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": color, "alpha": 0.85},
            )  # fmt: skip


def _panel(ax: Axes, t: np.ndarray, named: Sequence[tuple[str, np.ndarray, str, str]], ylabel: str, unit: str) -> None:
    """Plot ``(short name, values, color, legend label)`` on ``ax``; clip and annotate far-out peaks."""
    for _, y, color, label in named:
        ax.plot(t, y, label=label, lw=1, color=color)
    limits = bulk_limits([y for _, y, _, _ in named])
    if limits is not None:
        ax.set_ylim(*limits)
        _annotate_clipped(ax, t, [(n, y, c) for n, y, c, _ in named], limits, unit)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)


def hold_spans(t: np.ndarray, holding: np.ndarray, *, merge_gap: float = 0.05) -> list[tuple[float, float]]:
    """(start, stop) times (s) of the runs where ``holding`` is true; runs less than
    ``merge_gap`` seconds apart are joined (a flickering hold is one span)."""
    h = np.asarray(holding, dtype=bool)
    if len(h) == 0 or not h.any():
        return []
    edges = np.diff(np.concatenate([[0], h.astype(np.int8), [0]]))
    starts, stops = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0] - 1
    spans: list[tuple[float, float]] = []
    for a, b in zip(t[starts], t[stops], strict=True):
        if spans and a - spans[-1][1] <= merge_gap:
            spans[-1] = (spans[-1][0], float(b))
        else:
            spans.append((float(a), float(b)))
    return spans


def _shade_holds(axes: Sequence[Axes], t: np.ndarray, trace: Mapping[str, np.ndarray]) -> None:
    """Grey spans where either station holds (link timeout, stall, velocity limit...): the
    coupling is off there, which is why an error drops to zero or jumps."""
    from teleop.shared.core.coupling import CouplingMode

    holding = np.zeros(len(t), dtype=bool)
    for key in ("mode_l", "mode_r"):
        if key in trace and len(trace[key]) == len(t):
            holding |= np.asarray(trace[key]) == CouplingMode.HOLDING
    for ax in axes:
        for i, (a, b) in enumerate(hold_spans(t, holding)):
            ax.axvspan(a, max(b, a + 0.01), color="0.6", alpha=0.3, lw=0,
                       label="a station holds (coupling off)" if i == 0 else None)  # fmt: skip


def _figure(rows: int, height: float) -> tuple[Figure, list[Axes]]:
    fig, axes = plt.subplots(rows, 1, sharex=True, figsize=(10, height), layout="constrained", squeeze=False)
    return fig, list(axes[:, 0])


def _finish(fig: Figure, axes: Sequence[Axes], title: str) -> None:
    axes[-1].set_xlabel("time (s)")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=min(len(labels), 4), fontsize=8, frameon=False)
    fig.suptitle(title)


# (file, what it shows, joint symbol, unit, [(trace key, legend label)])
JOINT_FIGURES = (
    ("joints.png", "joint angles", "q", "rad", [("q_l", "q_l master (local)"), ("q_r", "q_r remote arm")]),
    ("errors.png", "coordination errors", "e", "rad", [("e_l", "e_l local station"), ("e_r", "e_r remote station")]),
    ("torques.png", "torques", "\N{GREEK SMALL LETTER TAU}", "N m", [
        ("tau_l", "tau_l local control"), ("tau_r", "tau_r remote control"),
        ("tau_h", "tau_h operator on the master"), ("tau_e", "tau_e environment (wall) on the remote"),
    ]),
)  # fmt: skip


DELAY_LABELS = {
    "delay_l": "delay_l: remote sample used by the local station",
    "delay_r": "delay_r: local sample used by the remote station",
}


def joint_figure_height(joints: int) -> float:
    """Height (inches) of a per-joint figure of ``joints`` rows: 5.5 for two, ~2.2 a row more."""
    return 1.1 + 2.2 * joints


def build_figures(trace: Mapping[str, np.ndarray], *, title: str = "") -> list[tuple[str, Figure]]:
    """The figures of a merged trace as (file name, open figure); the caller saves and closes them."""
    t = time_axis(trace)
    prefix = f"{title}: " if title else ""
    out: list[tuple[str, Figure]] = []
    for name, what, symbol, unit, keys in JOINT_FIGURES:
        series = [(k, label, np.asarray(trace[k])) for k, label in keys if k in trace and has_signal(trace[k])]
        series = [(k, label, v) for k, label, v in series if v.ndim == 2]  # (N, n): a column per joint
        if not series:
            continue
        joints = max(v.shape[1] for _, _, v in series)
        fig, axes = _figure(joints, joint_figure_height(joints))
        for j, ax in enumerate(axes):
            named = [
                (f"{k}{j + 1}", v[:, j], f"C{i}", label) for i, (k, label, v) in enumerate(series) if j < v.shape[1]
            ]
            _panel(ax, t, named, f"{symbol}{j + 1} ({unit})", unit)
        if name == "errors.png":
            _shade_holds(axes, t, trace)
        _finish(fig, axes, prefix + what)
        out.append((name, fig))
    # one-panel figures: (file, what it shows, y label, unit, [(name and legend label, values)])
    singles: list[tuple[str, str, str, str, list[tuple[str, np.ndarray]]]] = []
    delays = [(k, np.asarray(trace[k])) for k in ("delay_l", "delay_r") if k in trace and has_signal(trace[k])]
    if delays:
        singles.append(("delays.png", "delay of the peer sample in use", "emulated delay (s)", "s", delays))
    if "f_contact" in trace and has_signal(trace["f_contact"]):
        f = np.asarray(trace["f_contact"])
        what = "contact force on the remote end effector (world frame)"
        singles.append(("contact.png", what, "contact force (N)", "N", [("F_x", f[:, 0]), ("F_y", f[:, 1])]))
    for name, what, ylabel, unit, columns in singles:
        fig, axes = _figure(1, 3.5)
        named = [(k, v, f"C{i}", DELAY_LABELS.get(k, k)) for i, (k, v) in enumerate(columns)]
        _panel(axes[0], t, named, ylabel, unit)
        _finish(fig, axes, prefix + what)
        out.append((name, fig))
    return out


def plot_trace(trace: Mapping[str, np.ndarray], out: Path, *, title: str = "") -> list[Path]:
    """Write the figures of :func:`build_figures` into ``out`` and remove those left out (no stale
    PNG of an earlier run); returns their paths."""
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for name, fig in build_figures(trace, title=title):
        fig.savefig(out / name, dpi=DPI)
        plt.close(fig)
        files.append(out / name)
    for name in {"joints.png", "errors.png", "torques.png", "delays.png", "contact.png"} - {f.name for f in files}:
        (out / name).unlink(missing_ok=True)
    return files


def run_title(path: Path) -> str:
    """``NAME (LAW)`` of the scenario a run used (its meta.json / summary.json / report.json),
    else the file's or directory's name."""
    from teleop.shared.config import ConfigError
    from teleop.shared.core.scenario import load_scenario
    from teleop.tools.replay import scenario_name

    name, source = scenario_name(path, None)
    if source == "default":
        return path.stem if path.is_file() else path.resolve().name
    try:
        scenario = load_scenario(name)
    except ConfigError:
        return Path(name).stem
    return f"{scenario.name} ({scenario.law})"


def plot_run(path: Path, out: Path | None = None) -> list[Path]:
    """The figures of a run (a trace file or a sim / demo / soak directory), titled with its
    scenario, written to ``out`` (default: beside the trace); returns their paths."""
    trace = load_merged(path)
    target = out or (path if path.is_dir() else path.parent)
    return plot_trace(trace, target, title=run_title(path))


def build_parser() -> argparse.ArgumentParser:
    parser = command_parser(
        "teleop-plot",
        "Paper-style PNG figures from a trace: joint angles, coordination errors, torques, delays, contact. "
        "Reads a trace.npz of teleop-sim, or a directory of a daemon run (local.npz and remote.npz).",
        ["teleop-plot out/sim/trace.npz", "teleop-plot out/demo --out out/figures"],
    )
    parser.add_argument("trace", type=Path, help="trace.npz, or a directory of local.npz + remote.npz")
    parser.add_argument("--out", type=Path, help="output directory (default: beside the trace)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> int:
        if not args.trace.exists():
            raise UsageError(
                f"{args.trace}: no such trace or directory (give a trace.npz, or a run directory with local.npz and remote.npz)"
            )
        out = args.out or (args.trace if args.trace.is_dir() else args.trace.parent)
        writable_dir(out)
        try:
            files = plot_run(args.trace, out)
        except (OSError, ValueError, KeyError) as exc:
            raise UsageError(f"{args.trace}: cannot read a trace ({exc})") from exc
        for f in files:
            print(f)
        return 0

    return run_command("teleop-plot", body, debug=wants_debug(argv))


if __name__ == "__main__":
    raise SystemExit(main())
