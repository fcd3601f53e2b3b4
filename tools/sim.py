"""``teleop-sim``: the two stations in lockstep on virtual time through the emulated channel.

Both stations are the daemons' own sans-I/O objects; only the clock (virtual) and the
transport (an in-memory hand-over, one tick of latency like a fast network) differ.
Writes ``trace.npz``, ``meta.json`` and paper-style PNG figures, and prints a summary.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, cast

import numpy as np
from teleop.remote_station.station import compiled_station, make_plant
from teleop.shared.config import ConfigError
from teleop.shared.core.coupling import effective_limits
from teleop.shared.core.kernel_engine import (
    ENGINES,
    hybrid_engine_supports,
    kernel_engine_supports,
    run_hybrid_engine,
    run_kernel_engine,
)
from teleop.shared.core.metrics import convergence_time, quality, settling, verdict
from teleop.shared.core.scenario import Scenario, load_scenario
from teleop.shared.core.stability import stability_report
from teleop.shared.core.trace import TraceRecorder, flat_width, local_schema, merge_views, remote_schema, rows_to_arrays
from teleop.shared.model import kernel
from teleop.shared.runtime.cli import UsageError, check_number, closed_stdout, command_parser, fail_line, writable_dir
from teleop.shared.side import SIDES

PACKAGE_VERSION = "0.1.0"
# Phases of the paper's scenario (s): free motion, contact set-point, after contact.
PHASES = (
    ("free motion", 0.0, 10.0),
    ("settled", 5.0, 10.0),
    ("contact", 10.0, 25.0),
    ("release", 25.0, float("inf")),
)


def choose_engine(scenario: Scenario, requested: str = "auto") -> tuple[str, str]:
    """(engine, why) for ``--engine requested``: ``auto`` is the kernel engine where it can run, else the
    hybrid one (not when the kernel is plain Python: slower), else the stations; ``kernel`` or
    ``hybrid`` where it cannot run is a ``ValueError`` with the reason."""
    if requested not in ENGINES:
        raise ValueError(f"unknown engine {requested!r} (known: {', '.join(ENGINES)})")
    if requested == "stations":
        return "stations", "asked for (--engine stations)"
    why = kernel_engine_supports(scenario)
    if why is None and requested != "hybrid":
        return "kernel", "asked for (--engine kernel)" if requested == "kernel" else "the kernel engine supports it"
    if requested == "kernel":
        raise ValueError(f"--engine kernel cannot run {scenario.name}: {why}")
    why_hybrid = hybrid_engine_supports(scenario)
    if why_hybrid is None and requested == "auto" and kernel.MODE == "python":
        return "stations", "the kernel runs as plain Python (no numba): the hybrid engine would be slower"
    if why_hybrid is None:
        return "hybrid", "asked for (--engine hybrid)" if requested == "hybrid" else (
            "the hybrid engine supports it (the kernel engine cannot: pymunk physics)")  # fmt: skip
    if requested == "hybrid":
        raise ValueError(f"--engine hybrid cannot run {scenario.name}: {why_hybrid}")
    return "stations", f"the kernel engine cannot run it: {why}"


def simulate(
    scenario: Scenario, *, duration: float | None = None, engine: str = "stations"
) -> tuple[dict[str, np.ndarray], float]:
    """Run the scenario; returns (merged trace arrays, real-time factor of the stepping). ``engine``:
    ``stations`` (the daemons' stations, one compiled step each a tick, the channels between them in
    Python), ``kernel``, ``hybrid`` (:mod:`teleop.shared.core.kernel_engine`,
    the same trace bit for bit) or ``auto`` (:func:`choose_engine`). Epochs are fixed (local 1, remote
    2); the ``[station]`` table is checked as the daemons check it (``ConfigError``)."""
    if scenario.station:  # an empty table is the defaults: no need to import the daemons' settings (~70 ms)
        from teleop.shared.runtime.daemon_cli import StationSettings

        StationSettings.from_config(scenario.station, "station")
    if choose_engine(scenario, engine)[0] != "stations":
        trace, factor, _ = simulate_kernel(scenario, duration=duration)
        return trace, factor
    dt = scenario.dt
    local = compiled_station(scenario, "local", epoch=1)  # the daemons' stations, one compiled step a tick
    remote = compiled_station(scenario, "remote", epoch=2)
    steps = int(round((duration if duration is not None else scenario.duration) / dt))
    rec_l, rec_r = TraceRecorder(local.schema), TraceRecorder(remote.schema)
    to_remote: Sequence[Any] = ()
    to_local: Sequence[Any] = ()
    start = time.perf_counter()
    for k in range(steps):
        t = k * dt
        step_l = local.step(t, to_local)
        step_r = remote.step(t, to_remote)
        to_remote, to_local = step_l.outbox, step_r.outbox
        rec_l.append(step_l.row)
        rec_r.append(step_r.row)
    elapsed = time.perf_counter() - start
    trace = merge_views(rec_l.arrays(), rec_r.arrays())
    factor = steps * dt / elapsed if elapsed > 0 else float("inf")
    return trace, factor


def simulate_kernel(
    scenario: Scenario, *, duration: float | None = None
) -> tuple[dict[str, np.ndarray], float, dict[str, Any]]:
    """The compiled engine's run (the hybrid one, around the remote station's own world, with pymunk
    physics) as :func:`simulate`'s (trace, factor), plus its counters per side; the rows are split by
    the stations' own schemas."""
    if scenario.remote.physics == "pymunk":
        from teleop.remote_station.world import ArmWorld

        world = make_plant(scenario)  # the remote station's own world
        assert isinstance(world, ArmWorld)
        run = run_hybrid_engine(scenario, world, duration=duration)
    else:
        run = run_kernel_engine(scenario, duration=duration)
    views = []
    for schema_for, rows in ((local_schema, run.rows_local), (remote_schema, run.rows_remote)):
        schema = schema_for(scenario.dof)
        assert flat_width(schema) == rows.shape[1], "the kernel engine's row layout differs from the station's"
        views.append(rows_to_arrays(schema, cast(Sequence[Sequence[float]], rows)))  # (steps, width) as it is
    trace = merge_views(*views)
    steps = run.rows_local.shape[0]
    factor = steps * scenario.dt / run.elapsed_s if run.elapsed_s > 0 else float("inf")
    return trace, factor, run.counters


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
    converge = convergence_time(t, gap, stop=10.0)
    contact = trace.get("f_contact")
    contact_s = peak = 0.0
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


def run_report(scenario: Scenario, trace: Mapping[str, np.ndarray]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(quality figures, stability section) of a run (:mod:`teleop.shared.core.metrics`, :mod:`teleop.shared.core.stability`)."""
    report = stability_report(scenario)
    if scenario.law == "law1":
        report["finite_time"] = settling(trace, scenario)
    return quality(trace, scenario), report


def _vec(v: Any, digits: int = 3) -> str:
    return "-" if v is None else " / ".join(f"{x:.{digits}g}" for x in v)


def quality_lines(q: Mapping[str, Any]) -> list[str]:
    """The quality figures as printed lines (one figure a line, units given)."""
    ch = q.get("chatter") or {}
    cpe = q.get("contact_position_error") or {}
    ft = q.get("force_tracking") or {}
    damping = q.get("free_space_damping_Nms_per_rad")
    lines = [
        f"chatter (torque - {ch.get('smoothing_samples', '-')}-sample centred mean, RMS, {_vec(ch.get('window_s'), 2)} s): "
        f"tau_l {_vec(ch.get('tau_l_Nm'), 2)}, tau_r {_vec(ch.get('tau_r_Nm'), 2)} N m",
        f"settled max |e| (5-10 s): {_vec([q['settled_max_abs_e_rad']] if q.get('settled_max_abs_e_rad') is not None else None)} rad; "
        f"max |e| stays below 1e-2 rad from t = {_vec([q['converge_below_1e-2_s']] if q.get('converge_below_1e-2_s') is not None else None)} s",
        f"free-space apparent damping felt by the operator: {'-' if damping is None else f'{damping:.1f}'} N m s/rad",
        f"contact position error max_j |q_l - q_r|: mean {_vec([cpe['mean_rad']] if cpe else None)}, max {_vec([cpe['max_rad']] if cpe else None)} rad",
        f"force tracking RMS (tau_h - reflected tau_e) per joint: {_vec(ft.get('rms_Nm'))} N m",
    ]
    if "passivity_diss_over_in" in q:
        lines.append(
            "passivity layer: duty " + ", ".join(f"{s} {q[f'passivity_duty_{s}']:.1%}" for s in ("l", "r")
                                               if f"passivity_duty_{s}" in q)
            + f"; E_diss / E_in {q['passivity_diss_over_in']}; largest energy generated max(-W, 0): "
            + ", ".join(f"{s} {q[f'passivity_generated_max_J_{s}']:.3g} J" for s in ("l", "r")
                        if f"passivity_generated_max_J_{s}" in q)
        )  # fmt: skip
    for p in q.get("pulse_felt") or []:
        lines.append(
            f"torque felt from the pulse at {_vec(p['window_s'], 3)} s (peak change of tau_h): {_vec(p['peak_change_Nm'])} N m"
        )
    for sp in q.get("setpoint_errors") or []:
        lines.append(f"set-point error at t = {sp['at_s']:.1f} s (set-point from {sp['from_s']:g} s): {_vec(sp['error_rad'])} rad, "
                     f"tau_h {_vec(sp['tau_h_Nm'])} N m")  # fmt: skip
    return lines


def stability_lines(st: Mapping[str, Any]) -> list[str]:
    """The stability section as printed lines: the running law's conditions or bound."""
    lines = []
    if st["law"] == "law2":
        c = st["law2_conditions"]
        for side in SIDES:
            r = c[side]
            verdict_text = (
                "holds"
                if r["holds"]
                else (f"VIOLATED ({r['ratio']:.1f}x)" if r["ratio"] is not None else "VIOLATED (kappa <= 0)")
            )
            lines.append(f"(44)-(45) {side}: kappa = k_t - k_d T_dil/2 = {r['kappa']:.3g} vs lambda k_t T_bar = {r['bound']:.3g} "
                         f"(T_dil {r['T_dil']:.3g}, T_bar {r['T_bar']:.3g} s): {verdict_text}")  # fmt: skip
        if not c["holds"]:
            lines.append(
                "this scenario violates conditions (44)-(45) of Theorem 2: it runs, but the theorem does not cover it"
            )
    if st.get("pdd_condition"):
        p = st["pdd_condition"]
        lines.append(f"PD+d delay condition 4 b^2 = {p['lhs']:.0f} > (T_l^2 + T_r^2) k_p^2 = {p['rhs']:.0f}: "
                     f"{'holds' if p['holds'] else 'VIOLATED'}")  # fmt: skip
    ft = st.get("finite_time")
    if ft:
        meas = ft["measured_settling_s"]
        lines.append(f"Lemma 3 bound {ft['finite_time_bound_s']:.2f} s (sliding {ft['sliding_stage_s']:.2f} + error "
                     f"{ft['error_stage_s']:.2f}) from the state at engagement t = {ft['engaged_at_s']:.3f} s; measured "
                     f"settling below {ft['tolerance_rad']:g} rad: {'never' if meas is None else f'{meas:.3f} s'}: "
                     f"{'holds' if ft['bound_holds'] else 'NOT within the bound'}")  # fmt: skip
        if st.get("delay_free") is False:
            lines.append("Law 1 assumes no delay: this scenario has one, so Theorem 1 does not cover it")
    return lines


COMPARE = ("paper-law1", "paper-law2", "paper-pdd")


def _at(values: Any, j: int) -> float | None:
    return values[j] if values is not None and j < len(values) else None


def compare_rows(joints: int) -> list[tuple[str, Any]]:
    """The rows of :func:`compare_table`: (label, figure of a run's quality), a per-joint figure a row
    for each of joints 1 ... ``joints``."""

    def ft(q: Mapping[str, Any], j: int) -> float | None:
        return _at((q.get("force_tracking") or {}).get("rms_Nm"), j)

    def pulse(q: Mapping[str, Any], j: int) -> float | None:
        return _at((q.get("pulse_felt") or [{}])[0].get("peak_change_Nm"), j)

    def phase(q: Mapping[str, Any], k: int) -> float | None:
        sps = q.get("setpoint_errors") or []
        return max(sps[k]["error_rad"]) if len(sps) > k else None

    return [
        ("time to converge, max|e| < 1e-2 (s)", lambda q: q.get("converge_below_1e-2_s")),
        ("settled max|e|, 5-10 s (rad)", lambda q: q.get("settled_max_abs_e_rad")),
        ("chatter, worst joint RMS (N m)", lambda q: (q.get("chatter") or {}).get("max_Nm")),
        ("free-space damping felt (N m s/rad)", lambda q: q.get("free_space_damping_Nms_per_rad")),
        ("contact position error, mean (rad)", lambda q: (q.get("contact_position_error") or {}).get("mean_rad")),
        ("contact time above 1 N (s)", lambda q: q.get("contact_time_s")),
        *((f"force tracking RMS joint {j + 1} (N m)", lambda q, j=j: ft(q, j)) for j in range(joints)),
        *((f"pulse felt, peak joint {j + 1} (N m)", lambda q, j=j: pulse(q, j)) for j in range(joints)),
        ("set-point error end of contact phase (rad)", lambda q: phase(q, 0)),
        ("set-point error end of release phase (rad)", lambda q: phase(q, 1)),
    ]


def compare_table(rows: Mapping[str, Any]) -> str:
    """The quality figures of several runs side by side (one metric a row, a per-joint one a row
    per joint of the run with the most)."""
    names = list(rows)
    joints = max((int(rows[n]["quality"].get("joints", 2)) for n in names), default=2)
    lines = [f"{'':44}" + "".join(f"{n:>14}" for n in names)]
    for label, get in compare_rows(joints):
        cells = ["-" if (v := get(rows[n]["quality"])) is None else f"{v:.4g}" for n in names]
        lines.append(f"{label:44}" + "".join(f"{c:>14}" for c in cells))
    return "\n".join(lines)


def compare(out: Path) -> dict[str, Any]:
    """Run the three paper scenarios and set their figures side by side (PD+d vs the finite-time laws)."""
    rows: dict[str, Any] = {}
    for name in COMPARE:
        scenario = load_scenario(name)
        trace, factor = simulate(scenario)
        summary = phase_summary(trace)
        contact = (trace["t"] >= 10.0) & (trace["t"] < 25.0)
        summary["mean_abs_tau_h_contact_Nm"] = float(np.abs(trace["tau_h"][contact]).mean()) if contact.any() else None
        summary["realtime_factor"] = factor
        summary["quality"], summary["stability"] = run_report(scenario, trace)
        rows[name] = summary
    out.mkdir(parents=True, exist_ok=True)
    (out / "compare.json").write_text(json.dumps(rows, indent=2))
    print(compare_table(rows))
    print("(|e| = max over joints and sides of |e_l|, |e_r|; definitions in docs/PAPER.md)")
    print(f"wrote {out / 'compare.json'} (every figure of the three runs)")
    return rows


def build_parser() -> argparse.ArgumentParser:
    parser = command_parser(
        "teleop-sim",
        "The two stations in lockstep on virtual time through the emulated channel: no processes, no "
        "network, the same trace on every run. Writes trace.npz, meta.json and the paper-style figures.",
        ["teleop-sim --scenario paper-law1 --out out/sim", "teleop-sim --compare --out out/compare"],
    )
    parser.add_argument("--scenario", default="paper-law2", help="scenario name (scenarios/NAME.toml) or path")
    parser.add_argument("--out", default="out/sim", help="output directory")
    parser.add_argument("--duration", type=float, help="override the scenario's duration (s; default: the scenario's)")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    parser.add_argument(
        "--rate", metavar="HZ", help="tick rate, 20-10000 Hz: the scenario's dt becomes 1 / HZ, as in the daemons' "
        "--rate (default: the scenario's dt, 1 ms in the shipped ones)",
    )  # fmt: skip
    parser.add_argument(
        "--engine", default="auto", choices=ENGINES, help="stations: the two stations stepped in Python; kernel: the "
        "whole run in one compiled call (not with pymunk physics); hybrid: the stations compiled, one call a tick, "
        "the pymunk world stepped in Python between (pymunk physics only); both give the stations' trace bit for "
        "bit; auto (default): kernel, else hybrid, else stations",
    )  # fmt: skip
    parser.add_argument(
        "--compare", action="store_true", help="run the three paper scenarios and compare them (writes compare.json)"
    )
    return parser


def _available_memory() -> int:
    """Bytes of memory available now: Linux's MemAvailable, else psutil's (~30 ms to import)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    import psutil

    return int(psutil.virtual_memory().available)


def check_trace_fits(scenario: Scenario, duration: float | None) -> None:
    """UsageError naming --duration unless the run is a tick or more and its trace (float64 rows of
    both stations, held in memory) fits in half the memory available now."""
    seconds = scenario.duration if duration is None else duration
    if seconds < scenario.dt:
        raise UsageError(f"--duration {seconds:g} is shorter than one tick (dt = {scenario.dt:g} s)")
    n = scenario.dof
    width = len(local_schema(n)) + len(remote_schema(n))
    need = int(round(seconds / scenario.dt)) * width * 8
    free = _available_memory()
    if need > free // 2:
        raise UsageError(f"--duration {seconds:g}: the trace would need {need / 2**30:.1f} GiB of memory "
                         f"({free / 2**30:.1f} GiB available); run it shorter (the daemons stream theirs to disk)")  # fmt: skip


def with_rate(scenario: Scenario, text: str) -> Scenario:
    """The scenario ticking at ``--rate`` ``text`` (Hz): dt = 1 / rate, the rate checked as the daemons
    check it (:func:`~teleop.shared.runtime.daemon_cli.rate_flag`), the dt as a scenario's is."""
    from teleop.shared.runtime.daemon_cli import rate_flag

    rate = rate_flag(text)
    spec = next(f for f in dataclasses.fields(Scenario) if f.name == "dt").metadata["spec"]
    if spec.le is not None and 1.0 / rate > spec.le:
        raise UsageError(f"--rate must be >= {1.0 / spec.le:g} Hz in teleop-sim (a scenario's dt is at most "
                         f"{spec.le:g} s), got {rate:g}")  # fmt: skip
    return dataclasses.replace(scenario, dt=1.0 / rate)


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except BrokenPipeError:  # teleop-sim ... | head: the run is done, its files written
        return closed_stdout()


def _main(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.duration is not None:
            check_number(args.duration, "--duration", low=0.0, low_open=True, high=7 * 24 * 3600)
        writable_dir(args.out)
    except UsageError as exc:
        fail_line("teleop-sim", str(exc))
        return 2
    if args.compare:
        compare(Path(args.out))
        return 0
    try:
        scenario = load_scenario(args.scenario)
        if args.rate is not None:
            scenario = with_rate(scenario, args.rate)
        engine, why = choose_engine(scenario, args.engine)
        check_trace_fits(scenario, args.duration)
    except ConfigError as exc:
        print(f"teleop-sim: bad scenario: {exc}", file=sys.stderr)
        return 2
    except (ValueError, UsageError) as exc:  # --engine kernel or hybrid where it cannot run; a run too long or short
        fail_line("teleop-sim", str(exc))
        return 2
    try:  # a ValueError while it steps is a bug, not a usage error: its traceback is kept
        trace, factor = simulate(scenario, duration=args.duration, engine=engine)  # checks [station] before it steps
    except ConfigError as exc:
        print(f"teleop-sim: bad scenario: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / "trace.npz", **trace)  # type: ignore[arg-type]
    summary = phase_summary(trace)
    meta: dict[str, Any] = {
        "scenario": scenario.name,
        "scenario_path": scenario.path,
        "law": scenario.law,
        "seed": scenario.seed,
        "dt": scenario.dt,
        "duration": float(trace["t"][-1] + scenario.dt) if len(trace["t"]) else 0.0,
        "version": PACKAGE_VERSION,
        "remote_physics": scenario.remote.physics,
        "realtime_factor": factor,
        "engine": {"name": engine, "why": why},
        "safety": effective_limits(scenario),
        "summary": summary,
    }
    meta["summary"]["quality"], meta["stability"] = run_report(scenario, trace)
    (out / "meta.json").write_text(json.dumps(meta, indent=2))
    figures = []
    if not args.no_plots:
        from teleop.tools.plot import plot_trace

        figures = plot_trace(trace, out, title=f"{scenario.name} ({scenario.law})")
    print_summary(scenario.name, summary, factor)
    print(f"  engine: {engine} ({why})")
    for line in stability_lines(meta["stability"]) + quality_lines(summary["quality"]):
        print(f"  {line}")
    print(f"  {verdict(summary['quality'])[1]}")
    print(f"  wrote {out}/trace.npz, meta.json" + "".join(f", {f.name}" for f in figures))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
