"""Paper-style PNG figures from a trace: joint angles, coordination errors, torques, delays, contact.

``teleop-plot TRACE_OR_DIR`` accepts a ``trace.npz`` of ``teleop-sim``, or a directory of
``teleop-demo`` / ``teleop-soak`` holding ``local.npz`` and ``remote.npz`` (or their chunk
directories from a station that was killed), and writes the figures beside it.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from shared.cli import UsageError, run_command, wants_debug, writable_dir  # noqa: E402
from shared.trace import load_trace  # noqa: E402


def _pairs(ax_row, t, series: list[tuple[str, np.ndarray]], ylabel: str) -> None:
    for j, ax in enumerate(ax_row):
        for label, value in series:
            if value is not None and value.ndim == 2:
                ax.plot(t, value[:, j], label=label, lw=1)
        ax.set_ylabel(f"{ylabel} joint {j + 1}")
        ax.grid(alpha=0.3)
    ax_row[0].legend(loc="upper right", fontsize=8)


def _single_axis(path: Path, t: np.ndarray, series: list[tuple[str, np.ndarray]], ylabel: str, title: str) -> Path:
    """One time-series figure on a single axis, written to ``path``."""
    fig, ax = plt.subplots(figsize=(9, 3.5))
    for label, value in series:
        ax.plot(t, value, label=label, lw=1)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_trace(trace: Mapping[str, np.ndarray], out: Path, *, title: str = "") -> list[Path]:
    """Write joints.png, errors.png, torques.png, delays.png, contact.png into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    t = trace["t"] - trace["t"][0] if len(trace["t"]) else trace["t"]
    g = trace.get
    files = []
    figures = [
        ("joints.png", "joint angle (rad)", [("q_l", g("q_l")), ("q_r", g("q_r"))]),
        ("errors.png", "coordination error (rad)", [("e_l", g("e_l")), ("e_r", g("e_r"))]),
        (
            "torques.png",
            "torque (N m)",
            [("tau_l", g("tau_l")), ("tau_r", g("tau_r")), ("tau_h", g("tau_h")), ("tau_e", g("tau_e"))],
        ),
    ]
    for name, ylabel, series in figures:
        fig, axes = plt.subplots(2, 1, sharex=True, figsize=(9, 5.5))
        _pairs(axes, t, [(label, v) for label, v in series if v is not None], ylabel)
        axes[-1].set_xlabel("time (s)")
        fig.suptitle(f"{title}: {ylabel}")
        fig.tight_layout()
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        files.append(out / name)
    delays = [(label, trace[key]) for key, label in (
        ("delay_l", "delay of the remote sample used by the local side"),
        ("delay_r", "delay of the local sample used by the remote side"),
    ) if key in trace]  # fmt: skip
    files.append(_single_axis(out / "delays.png", t, delays, "emulated delay (s)", f"{title}: delays"))
    if "f_contact" in trace:
        f = trace["f_contact"]
        files.append(_single_axis(out / "contact.png", t, [("F_x", f[:, 0]), ("F_y", f[:, 1])],
                                  "contact force on the end effector (N)", f"{title}: contact force (world frame)"))  # fmt: skip
    return files


def load_any(path: Path) -> dict[str, np.ndarray]:
    """A merged trace from a trace file or a demo/soak directory (local + remote views)."""
    if path.is_dir():
        if (path / "trace.npz").exists():
            return load_trace(path / "trace.npz")
        from tools.sim import merge_views

        local = load_trace(path / "local.npz")
        remote = load_trace(path / "remote.npz")
        return merge_views(local, remote)
    return load_trace(path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="teleop-plot", description=__doc__.splitlines()[0])
    parser.add_argument("trace", type=Path, help="trace.npz, or a directory of local.npz + remote.npz")
    parser.add_argument("--out", type=Path, default=None, help="output directory (default: beside the trace)")
    args = parser.parse_args(argv)

    def body() -> int:
        if not args.trace.exists():
            raise UsageError(f"{args.trace}: no such trace or directory (give a trace.npz, or a run directory with local.npz and remote.npz)")
        trace = load_any(args.trace)
        out = args.out or (args.trace if args.trace.is_dir() else args.trace.parent)
        writable_dir(out)
        for f in plot_trace(trace, out, title=args.trace.name):
            print(f)
        return 0

    return run_command("teleop-plot", body, debug=wants_debug(argv))


if __name__ == "__main__":
    raise SystemExit(main())
