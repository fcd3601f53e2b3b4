"""``teleop-sim``: the two stations in lockstep on virtual time through the emulated channel.

Both stations are the daemons' own sans-I/O objects; only the clock (virtual) and the
transport (an in-memory hand-over, one tick of latency like a fast network) differ.
Writes ``trace.npz``, ``meta.json`` and paper-style PNG figures, and prints a summary.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from local_station.station import LocalStation
from remote_station.station import RemoteStation
from shared.cli import UsageError, check_number, fail_line, writable_dir
from shared.config import ConfigError
from shared.coupling import effective_limits
from shared.scenario import Scenario, load_scenario
from shared.trace import TraceRecorder

PACKAGE_VERSION = "0.1.0"
# Phases of the paper's scenario (s): free motion, contact set-point, after contact.
PHASES = (
    ("free motion", 0.0, 10.0),
    ("settled", 5.0, 10.0),
    ("contact", 10.0, 25.0),
    ("release", 25.0, float("inf")),
)


def simulate(scenario: Scenario, *, duration: float | None = None) -> tuple[dict[str, np.ndarray], float]:
    """Run the scenario; returns (merged trace arrays, real-time factor of the stepping).

    The local epoch is 1 and the remote 2 (fixed, so a run is a pure function of the
    scenario and its seed).
    """
    dt = scenario.dt
    local = LocalStation.from_scenario(scenario, epoch=1)
    remote = RemoteStation.from_scenario(scenario, epoch=2)
    steps = int(round((duration if duration is not None else scenario.duration) / dt))
    rec_l, rec_r = TraceRecorder(local.schema), TraceRecorder(remote.schema)
    to_remote: Sequence[Any] = ()
    to_local: Sequence[Any] = ()
    start = time.perf_counter()
    for k in range(steps):
        t = k * dt
        tick_l = local.step(t, to_local)
        tick_r = remote.step(t, to_remote)
        to_remote, to_local = tick_l.outbox, tick_r.outbox
        rec_l.append(tick_l.row)
        rec_r.append(tick_r.row)
    elapsed = time.perf_counter() - start
    trace = merge_views(rec_l.arrays(), rec_r.arrays())
    factor = steps * dt / elapsed if elapsed > 0 else float("inf")
    return trace, factor


def merge_views(local: Mapping[str, np.ndarray], remote: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """One trace from the two stations' views (same ``t``); remote values are resampled to
    local times by linear interpolation when the grids differ (real-time runs)."""
    out = dict(local)
    t_l, t_r = local["t"], remote["t"]
    same = len(t_l) == len(t_r) and np.array_equal(t_l, t_r)
    for key, value in remote.items():
        if key == "t":
            continue
        if same:
            out[key] = value
        elif len(t_r) == 0:
            out[key] = np.full((len(t_l),) + value.shape[1:], np.nan)
        elif value.ndim == 1:
            out[key] = np.interp(t_l, t_r, value)
        else:
            out[key] = np.stack([np.interp(t_l, t_r, value[:, j]) for j in range(value.shape[1])], axis=1)
    out["tau_h"] = out.get("tau_h", np.zeros((len(t_l), 2)))
    return out


def phase_summary(trace: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """Largest coordination error per phase and the time |q_l - q_r| first stays below 1e-2 rad."""
    t = trace["t"]
    gap = np.abs(trace["q_l"] - trace["q_r"]).max(axis=1)
    e_l = np.abs(trace["e_l"]).max(axis=1)
    e_r = np.abs(trace["e_r"]).max(axis=1)
    phases = {}
    for name, start, stop in PHASES:
        mask = (t >= start) & (t < stop)
        if mask.any():
            phases[name] = {
                "max_abs_q_l_minus_q_r": float(gap[mask].max()),
                "max_abs_e_l": float(e_l[mask].max()),
                "max_abs_e_r": float(e_r[mask].max()),
            }
    free = t < 10.0
    below = gap[free] < 1e-2
    converge = None
    if below.any() and below[-1]:
        # first index after which it stays below
        last_above = np.nonzero(~below)[0]
        converge = float(t[free][last_above[-1] + 1]) if len(last_above) else float(t[0])
    contact = trace.get("f_contact")
    contact_s = 0.0
    peak = 0.0
    if contact is not None and len(t) > 1:
        mag = np.hypot(contact[:, 0], contact[:, 1])
        contact_s = float((mag > 1.0).sum() * (t[1] - t[0]))
        peak = float(mag.max())
    return {
        "phases": phases,
        "converge_below_1e-2_s": converge,
        "contact_time_above_1N_s": contact_s,
        "peak_contact_force_N": peak,
        "finite": bool(
            all(np.isfinite(v).all() for k, v in trace.items() if k not in ("setpoint", "delay_l", "delay_r"))
        ),
    }


def print_summary(name: str, summary: Mapping[str, Any], factor: float) -> None:
    print(f"scenario {name}: real-time factor {factor:.0f}x")
    print(f"  {'phase':<12} {'max|q_l-q_r|':>13} {'max|e_l|':>10} {'max|e_r|':>10}  (rad)")
    for phase, row in summary["phases"].items():
        print(
            f"  {phase:<12} {row['max_abs_q_l_minus_q_r']:>13.4f} {row['max_abs_e_l']:>10.4f} {row['max_abs_e_r']:>10.4f}"
        )
    conv = summary["converge_below_1e-2_s"]
    print(
        f"  |q_l - q_r| stays below 1e-2 rad from t = {conv:.3f} s"
        if conv is not None
        else "  |q_l - q_r| does not settle below 1e-2 rad in free motion"
    )
    print(
        f"  contact above 1 N for {summary['contact_time_above_1N_s']:.2f} s, peak {summary['peak_contact_force_N']:.1f} N"
    )


COMPARE = ("paper-law1", "paper-law2", "paper-pdd")


def compare(out: Path) -> dict[str, Any]:
    """Run the three paper scenarios and set their phase figures side by side (PD+d vs the finite-time laws)."""
    rows: dict[str, Any] = {}
    for name in COMPARE:
        trace, factor = simulate(load_scenario(name))
        summary = phase_summary(trace)
        contact = (trace["t"] >= 10.0) & (trace["t"] < 25.0)
        summary["mean_abs_tau_h_contact_Nm"] = float(np.abs(trace["tau_h"][contact]).mean()) if contact.any() else None
        summary["realtime_factor"] = factor
        rows[name] = summary
    out.mkdir(parents=True, exist_ok=True)
    (out / "compare.json").write_text(json.dumps(rows, indent=2))
    print(f"{'':14} {'converge<1e-2 (s)':>18} {'5-10 s max|dq|':>15} {'contact max|dq|':>16} {'release max|dq|':>16} {'contact >1N (s)':>16}")
    for name, row in rows.items():
        ph = row["phases"]
        conv = row["converge_below_1e-2_s"]
        cells = [f"{conv:.2f}" if conv is not None else "never"] + [
            f"{ph[p]['max_abs_q_l_minus_q_r']:.4f}" if p in ph else "-" for p in ("settled", "contact", "release")
        ]
        print(f"{name:14} {cells[0]:>18} {cells[1]:>15} {cells[2]:>16} {cells[3]:>16} {row['contact_time_above_1N_s']:>16.2f}")
    print("(|dq| = |q_l - q_r|, rad; PD+d needs no model but coordinates more loosely under load and in contact)")
    print(f"wrote {out / 'compare.json'} (every figure of the three runs)")
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="teleop-sim", description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="paper-law2", help="scenario name (scenarios/NAME.toml) or path")
    parser.add_argument("--out", default="out/sim", help="output directory")
    parser.add_argument("--duration", type=float, default=None, help="override the scenario's duration (s)")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    parser.add_argument("--compare", action="store_true", help="run the three paper scenarios and compare them")
    args = parser.parse_args(argv)
    try:
        if args.duration is not None:
            check_number(args.duration, "--duration", low=0.0, low_open=True)
        writable_dir(args.out)
    except UsageError as exc:
        fail_line("teleop-sim", str(exc))
        return 2
    if args.compare:
        compare(Path(args.out))
        return 0
    try:
        scenario = load_scenario(args.scenario)
    except ConfigError as exc:
        print(f"teleop-sim: bad scenario: {exc}", file=sys.stderr)
        return 2
    trace, factor = simulate(scenario, duration=args.duration)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / "trace.npz", **trace)  # type: ignore[arg-type]
    summary = phase_summary(trace)
    meta = {
        "scenario": scenario.name,
        "scenario_path": scenario.path,
        "law": scenario.law,
        "seed": scenario.seed,
        "dt": scenario.dt,
        "duration": float(trace["t"][-1] + scenario.dt) if len(trace["t"]) else 0.0,
        "version": PACKAGE_VERSION,
        "remote_physics": scenario.remote_physics,
        "realtime_factor": factor,
        "safety": effective_limits(scenario),
        "summary": summary,
    }
    (out / "meta.json").write_text(json.dumps(meta, indent=2))
    figures = []
    if not args.no_plots:
        from tools.plot import plot_trace

        figures = plot_trace(trace, out, title=f"{scenario.name} ({scenario.law})")
    print_summary(scenario.name, summary, factor)
    print(f"  wrote {out}/trace.npz, meta.json" + "".join(f", {f.name}" for f in figures))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
