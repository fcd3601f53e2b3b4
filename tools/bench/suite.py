# Over 600 lines on purpose: one command's stages, each a short measurement beside the idle probe,
# and the one table they fill; split, the stage list and its table would be spelled in two places.
"""``make bench``: the project's micro and macro benchmarks in one command, written to a markdown file.

    python -m teleop.tools.bench [--out docs/BENCHMARKS.md] [--quick] [--soak-report out/soak-600/report.json]

Micro (per call: the laws, the stations in lockstep, the pymunk world, the wire codec) and macro
(teleop-sim, control quality, telemetry, transport, the daemons beside an idle probe, per number of
joints, normal vs --realtime, engines and sweeps) figures: medians and tails over repeated runs, each
beside an idle probe (the VM's vCPUs stall, docs/FACTS.md). The ``## Soak`` and ``## Long runs and
notes`` sections of the output file are kept (the first is rewritten from ``--soak-report``).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import gc
import json
import re
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import Any

from teleop.shared.histogram import percentile
from teleop.shared.runtime.cli import UsageError, command_parser, fail_line, int_flag
from teleop.shared.side import SIDES
from teleop.tools.bench.report import (
    LONG_HEADING,
    SOAK_HEADING,
    existing_section,
    failed_row,
    joints_rows,
    note_table,
    realtime_rows,
    receive_rows,
    render,
)
from teleop.tools.machine import machine
from teleop.tools.tables import fmt_number

SIM_GOAL = 50.0  # the goal for teleop-sim's real-time factor with the compiled wall (incl. process start)
SIM_PYMUNK_GOAL = 25.0  # and with the pymunk world in the loop
PAPER_LAWS = ("paper-law1", "paper-law2", "paper-pdd")
#: The station-step, daemon and sweep figures per number of joints: (n, scenario).
JOINT_SCENARIOS = ((2, "paper-law2"), (3, "paper-3dof-law2"), (6, "chain-6dof-law2"))


def summarise_runs(runs: Sequence[Sequence[float]], unit: str = "us") -> dict[str, Any]:
    """Median and p99 of each run, then the median over runs; the spread of the runs' p99."""
    return _over_runs([statistics.median(r) for r in runs], [percentile(r, "p99") for r in runs],
                      len(runs[0]) if runs else 0, unit)  # fmt: skip


def _over_runs(medians: Sequence[float], p99s: Sequence[float], samples_per_run: int, unit: str) -> dict[str, Any]:
    """The median over runs of each run's median and p99, and the spread of the runs' p99."""
    return {"median": statistics.median(medians), "p99": statistics.median(p99s), "p99_range": [min(p99s), max(p99s)],
            "runs": len(p99s), "samples_per_run": samples_per_run, "unit": unit}  # fmt: skip


def _call_ns(fn: Callable[[], Any], calls: int) -> list[int]:
    """``calls`` calls of ``fn``, each timed on its own (perf_counter_ns, ns)."""
    clock = time.perf_counter_ns
    d: list[int] = []
    append = d.append
    for _ in range(calls):
        t0 = clock()
        fn()
        append(clock() - t0)
    return d


def time_calls(fn: Callable[[], Any], *, calls: int, runs: int, overhead_ns: float) -> dict[str, Any]:
    """Each call timed on its own, minus the timer-and-call overhead; us."""
    return summarise_runs([[max(0.0, (x - overhead_ns) / 1e3) for x in _call_ns(fn, calls)] for _ in range(runs)])


# -- micro benchmarks -----------------------------------------------------------------------------


def bench_laws(calls: int, runs: int, overhead_ns: float) -> dict[str, Any]:
    from teleop.shared.core.scenario import load_scenario

    q, dq, e, de, w0 = (1.0, 1.2), (0.1, -0.2), (0.05, -0.03), (0.01, 0.02), (0.2, 0.2)
    out = {}
    labels = ("FiniteTimeLaw (law 1)", "DelayedFiniteTimeLaw (law 2)", "PDdLaw (PD+d)")
    for scenario, label in zip(PAPER_LAWS, labels, strict=True):
        law = load_scenario(scenario).make_law("local")
        out[label] = time_calls(partial(law.step, q, dq, e, de, w0), calls=calls, runs=runs, overhead_ns=overhead_ns)
    return out


def bench_stations(steps: int, runs: int, overhead_ns: float, scenario: str = "paper-law2") -> dict[str, Any]:
    """One station step of ``scenario``, each side, in lockstep (as teleop-sim's stations engine): the
    daemons' compiled station (:class:`~teleop.shared.core.compiled_station.CompiledStation`, one
    ``kernel.station_step`` a tick) and, side by side in the same run, the Python reference stations
    it replaced (the old path, now the tests' reference)."""
    from teleop.local_station.station import LocalStation
    from teleop.remote_station.station import RemoteStation, compiled_station
    from teleop.shared.core.scenario import load_scenario

    sc = load_scenario(scenario)
    suffix = "" if scenario == "paper-law2" else f", {scenario} (n = {sc.local.arm.n})"
    out: dict[str, Any] = {}
    pairs = {
        "compiled": (compiled_station(sc, "local", epoch=1), compiled_station(sc, "remote", epoch=2)),
        "python": (LocalStation.from_scenario(sc, epoch=1), RemoteStation.from_scenario(sc, epoch=2)),
    }
    for kind, (local, remote) in pairs.items():
        dt = sc.dt
        clock = time.perf_counter_ns
        to_local: Any = ()
        to_remote: Any = ()
        warm = int(round(1.0 / dt))  # past the start-up hold (the paper's 0.5 s delay), untimed
        runs_l: list[list[float]] = [[] for _ in range(runs)]
        runs_r: list[list[float]] = [[] for _ in range(runs)]
        for k in range(warm + runs * steps):
            t = k * dt
            t0 = clock()
            out_l = local.step(t, to_local).outbox
            t1 = clock()
            to_local = remote.step(t, to_remote).outbox
            t2 = clock()
            to_remote = out_l
            if k >= warm:
                runs_l[(k - warm) // steps].append(max(0.0, (t1 - t0 - overhead_ns) / 1e3))
                runs_r[(k - warm) // steps].append(max(0.0, (t2 - t1 - overhead_ns) / 1e3))
        span = f"t = {warm * dt:g}-{(warm + runs * steps) * dt:g} s of {scenario}"
        name = "station step (compiled, the daemons')" if kind == "compiled" else "station step (Python reference)"
        note = span if kind == "compiled" else span + "; the path the daemons ran before, side by side"
        out[f"local {name}{suffix}"] = summarise_runs(runs_l) | {"note": note}
        out[f"remote {name} ({sc.remote.physics}){suffix}"] = summarise_runs(runs_r) | {"note": note}
    return out


def bench_world(steps: int, runs: int) -> dict[str, Any]:
    from teleop.remote_station.world import WorldParams
    from teleop.tools.bench.world import bench

    substeps = WorldParams().substeps
    per_case: dict[str, list[tuple[float, float]]] = {}
    for _ in range(runs):
        for case, median, p99, _contacts in bench(substeps, steps, 1e-3):
            per_case.setdefault(case, []).append((median, p99))
    return {f"ArmWorld.step, {case} ({substeps} substeps)": _over_runs([v[0] for v in vals], [v[1] for v in vals], steps, "us")
            for case, vals in per_case.items()}  # fmt: skip


def bench_wire(calls: int, runs: int, overhead_ns: float) -> dict[str, Any]:
    from teleop.shared.protocol.wire import Authenticator, StateMsg, decode, encode_state, screen

    auth = Authenticator(bytes(range(32)), "bench")
    msg = StateMsg(0, 0x1234_5678_9ABC_DEF0, 123456, 12.345, 12.845, (1.0, 1.2), (0.1, -0.2))
    data = encode_state(msg, auth)
    forged = data[:-16] + bytes(16)
    cases: dict[str, Callable[[], Any]] = {
        "wire encode_state (MAC)": lambda: encode_state(msg, auth),
        "wire decode (MAC, validating)": lambda: decode(data, auth),
        "wire screen, forged (MAC refused)": lambda: screen(forged, auth),
        "wire screen, garbage (length refused)": lambda: screen(b"x" * 40, auth),
    }
    return {name: time_calls(fn, calls=calls, runs=runs, overhead_ns=overhead_ns) for name, fn in cases.items()}


# -- macro benchmarks -----------------------------------------------------------------------------


def _tool(name: str, module: str) -> list[str]:
    """The console script ``name`` beside this interpreter, else ``python -m module``."""
    exe = Path(sys.executable).with_name(name)
    return [str(exe)] if exe.exists() else [sys.executable, "-m", module]


def _timed_run(cmd: list[str], timeout: float | None = None) -> tuple[subprocess.CompletedProcess[str], float]:
    """``cmd`` as a subprocess, its output captured: (the completed process, wall time s)."""
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    return proc, time.perf_counter() - t0


def _failed(what: str, proc: subprocess.CompletedProcess[str]) -> dict[str, str]:
    return {"error": f"{what} failed ({proc.returncode}): {proc.stderr.strip()[-300:]}"}


def _sim_figures(walls: list[float], inproc: list[float], engines: set[str], duration: float) -> dict[str, Any]:
    factors = sorted(duration / w for w in walls)
    return {
        "wall_s": walls,
        "rtf_median": statistics.median(factors),
        "rtf_worst": factors[0],
        "rtf_best": factors[-1],
        "rtf_stepping_only_median": statistics.median(inproc) if inproc else None,
        "engine": " / ".join(sorted(engines)),
    }


def bench_sim(runs: int) -> dict[str, Any]:
    """teleop-sim paper-law2 --no-plots as subprocesses (wall time incl. interpreter start), the pymunk
    world and a ``physics = "fast-wall"`` copy (``"fast_wall"``) interleaved, each with --engine auto."""
    from teleop.shared.core.scenario import load_scenario, resolve_scenario_path

    duration = load_scenario("paper-law2").duration
    cmd = _tool("teleop-sim", "teleop.tools.sim")
    text = resolve_scenario_path("paper-law2").read_text()
    if 'physics = "pymunk"' not in text:
        return {"error": 'scenarios/paper-law2.toml has no physics = "pymunk" line to switch to "fast-wall"'}
    timed: dict[str, tuple[list[float], list[float], set[str]]] = {p: ([], [], set()) for p in ("pymunk", "fast-wall")}
    with tempfile.TemporaryDirectory() as tmp:
        fast = Path(tmp) / "paper-law2-fast-wall.toml"
        fast.write_text(text.replace('physics = "pymunk"', 'physics = "fast-wall"', 1))
        for i in range(runs):
            for physics, scenario in (("pymunk", "paper-law2"), ("fast-wall", str(fast))):
                out = f"{tmp}/{physics}-{i}"
                proc, wall = _timed_run([*cmd, "--scenario", scenario, "--no-plots", "--out", out])
                if proc.returncode != 0:
                    return _failed(f"teleop-sim ({physics})", proc)
                meta = json.loads((Path(out) / "meta.json").read_text())
                ran = meta.get("remote_physics")
                if ran != physics:
                    return {"error": f"teleop-sim ran {ran!r}, not {physics!r}"}
                walls, inproc, engines = timed[physics]
                engines.add(str((meta.get("engine") or {}).get("name")))
                walls.append(wall)
                m = re.search(r"real-time factor\s+([0-9.]+)x", proc.stdout)
                if m:
                    inproc.append(float(m.group(1)))
    return {
        "command": " ".join([Path(cmd[0]).name, *cmd[1:]]) + " --scenario paper-law2 --no-plots",
        "scenario_s": duration,
        **_sim_figures(*timed["pymunk"], duration),
        "fast_wall": _sim_figures(*timed["fast-wall"], duration) | {"goal": SIM_GOAL},
        "goal": SIM_PYMUNK_GOAL,
        "runs": runs,
    }


def bench_control_quality() -> dict[str, Any]:
    """Chatter and settled coordination of each paper law (teleop-sim, 10 s of free motion, in-process)."""
    from teleop.shared.core.metrics import quality
    from teleop.shared.core.scenario import load_scenario
    from teleop.tools.sim import simulate

    out = {}
    for name in PAPER_LAWS:
        sc = load_scenario(name)
        q = quality(simulate(sc, duration=10.0)[0], sc)
        out[name] = {
            "chatter_max_Nm": (q["chatter"] or {}).get("max_Nm"),
            "settled_max_abs_e_rad": q["settled_max_abs_e_rad"],
        }
    return out


def bench_telemetry(seconds: float) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "teleop.tools.bench.telemetry", "--seconds", str(seconds), "--repeat", "2"]
    try:
        proc, _ = _timed_run(cmd, timeout=120)
    except subprocess.TimeoutExpired:
        return {"error": "teleop.tools.bench.telemetry timed out (120 s)"}
    if proc.returncode != 0:
        return _failed("teleop.tools.bench.telemetry", proc)
    # rows "<mode> step_p50 p99 max late_p50 p99 max ..." (modes: off and one or more sink kinds)
    rows: dict[str, list[list[float]]] = {}
    for m in re.finditer(r"^([a-z][a-z_-]*)((?:[ \t]+-?\d+(?:\.\d+)?){6})(?=\s|$)", proc.stdout, re.MULTILINE):
        rows.setdefault(m[1], []).append([float(x) for x in m[2].split()])
    out: dict[str, Any] = {"command": "python -m " + " ".join(cmd[2:]), "output": proc.stdout.strip()}
    if rows.get("off") and len(rows) > 1:

        def med(mode: str, i: int) -> float:
            return statistics.median(r[i] for r in rows[mode])

        out["step_us"] = {m: {"p50": med(m, 0), "p99": med(m, 1)} for m in rows}
        out["late_us"] = {m: {"p50": med(m, 3), "p99": med(m, 4)} for m in rows}
    return out


def bench_transport(seconds: float, port_base: int) -> dict[str, Any]:
    from teleop.tools.bench.transport import VARIANTS, measure

    errors: list[str] = []
    summary = measure(VARIANTS, 1, 1.0, errors, False, seconds=seconds, rate=1000.0, size=96, port_base=port_base)
    for v in summary["variants"].values():
        v.pop("pacing_late_us", None)
    return summary | {"errors": errors, "seconds": seconds}


#: What :func:`bench_demo` keeps of each daemon's summary.
STATION_FIGURES = (
    "lateness_us",
    "missed_ticks",
    "ticks",
    "transport_latency_us",
    "step_cost_us",
    "cpu_percent",
    "memory_mb",
)


def bench_demo(duration: float, port: int, extra: Sequence[str] = (), scenario: str = "paper-law2") -> dict[str, Any]:
    """teleop-demo of ``scenario`` (both daemons, loopback, --viewer none) beside an idle probe process."""
    from teleop.tools.demo import build_parser, run_demo
    from teleop.tools.soak.run import probe_result, start_probe

    with tempfile.TemporaryDirectory() as tmp:
        args = build_parser().parse_args(["--scenario", scenario, "--duration", str(duration), "--viewer", "none",
                                          "--out", tmp, "--port", str(port), "--session", f"bench{port}", *extra])  # fmt: skip
        probes: list[subprocess.Popen[bytes]] = []  # the probe covers the daemons' agreed window

        def probe_from(start_at: float) -> None:
            probes.append(start_probe(duration, start_at, Path(tmp) / "probe", stderr=None))

        code, summary = run_demo(args, on_start=probe_from)
        probe_summary = probe_result(probes[0], Path(tmp) / "probe", duration + 30) if probes else {}
    out: dict[str, Any] = {"exit_code": code, "duration_s": duration, "probe": probe_summary, "stations": {}}
    for side in SIDES:
        s = summary.get(side) or {}
        holds = {"holds": (s.get("coupling") or {}).get("holds")}
        out["stations"][side] = (
            {"error": s["error"]} if "error" in s else {k: s.get(k) for k in STATION_FIGURES} | holds
        )
    ok = [v for v in out["stations"].values() if "error" not in v]
    p99 = (probe_summary.get("lateness_us") or {}).get("p99")
    worst = max((v["lateness_us"]["p99"] for v in ok if v.get("lateness_us", {}).get("p99") is not None), default=None)
    out["lateness_p99_us"] = worst
    out["lateness_p99_ratio_to_probe"] = None if not p99 or worst is None else worst / p99
    out["missed_ticks"] = max((v["missed_ticks"] or 0 for v in ok), default=None)
    out["probe_missed_ticks"] = probe_summary.get("missed_ticks")
    return out


def bench_joints(duration: float, port: int) -> dict[str, Any]:
    """:func:`bench_demo` for n = 2, 3, 6 one after the other, each beside its own idle probe."""
    out: dict[str, Any] = {}
    for i, (n, scenario) in enumerate(JOINT_SCENARIOS):
        try:
            out[f"n = {n}"] = bench_demo(duration, port + 2 * i, scenario=scenario) | {"scenario": scenario}
        except Exception as exc:  # noqa: BLE001
            out[f"n = {n}"] = {"error": f"{scenario}: {exc!r}", "scenario": scenario}
    return out


def _median(values: list[Any]) -> Any:
    """The median of the values that are not None; None without any."""
    vals = [v for v in values if v is not None]
    return statistics.median(vals) if vals else None


def bench_modes(modes: dict[str, Sequence[str]], duration: float, port: int, rounds: int) -> dict[str, Any]:
    """The demo in each mode (its extra flags), alternating (``rounds`` of each), each run beside its own
    idle probe: per mode, the median over runs of the worse station's figures and the probe's."""
    runs: dict[str, list[dict[str, Any]]] = {m: [] for m in modes}
    for r in range(rounds):
        order = list(modes) if r % 2 == 0 else list(modes)[::-1]
        for i, mode in enumerate(order):
            runs[mode].append(bench_demo(duration, port + 2 * (len(modes) * r + i), modes[mode]))
    out: dict[str, Any] = {"duration_s": duration, "rounds": rounds, "modes": {}}

    def worst(x: dict[str, Any], figure: Callable[[dict[str, Any]], Any]) -> Any:
        return max(figure(st) for st in x["stations"].values())

    for mode, results in runs.items():
        ok = [x for x in results if not x.get("exit_code") and x.get("lateness_p99_us") is not None]
        ticks = _median([worst(x, lambda st: st.get("ticks") or 0) for x in ok])
        out["modes"][mode] = {
            "runs": len(results), "ok": len(ok),
            "lateness_p99_us": _median([x["lateness_p99_us"] for x in ok]),
            "lateness_p99_each_us": [round(x["lateness_p99_us"]) for x in ok],
            "missed_ticks": _median([x["missed_ticks"] for x in ok]),
            "missed_each": [x["missed_ticks"] for x in ok],
            "probe_lateness_p99_us": _median([((x.get("probe") or {}).get("lateness_us") or {}).get("p99") for x in ok]),
            "probe_missed_ticks": _median([x.get("probe_missed_ticks") for x in ok]),
            "probe_missed_each": [x.get("probe_missed_ticks") for x in ok],
            "holds": _median([worst(x, lambda st: st.get("holds") or 0) for x in ok]),
            "transport_p99_us": _median([worst(x, lambda st: (st.get("transport_latency_us") or {}).get("p99") or 0.0)
                                         for x in ok]),
            "transport_p50_us": _median([worst(x, lambda st: (st.get("transport_latency_us") or {}).get("p50") or 0.0)
                                         for x in ok]),
            "step_p50_us": _median([worst(x, lambda st: (st.get("step_cost_us") or {}).get("p50") or 0.0) for x in ok]),
            "step_p99_us": _median([worst(x, lambda st: (st.get("step_cost_us") or {}).get("p99") or 0.0) for x in ok]),
            "cpu_percent": _median([worst(x, lambda st: st.get("cpu_percent") or 0.0) for x in ok]),
            "ticks": None if ticks is None else int(ticks),
            "errors": [x.get("error") or f"exit {x.get('exit_code')}" for x in results if x not in ok],
        }  # fmt: skip
    return out


def bench_realtime(duration: float, port: int, rounds: int) -> dict[str, Any]:
    """:func:`bench_modes` at normal priority and with ``--realtime``."""
    from teleop.shared.runtime.realtime import DEFAULT_PRIORITY

    out = bench_modes({"normal": (), "realtime": ("--realtime",)}, duration, port, rounds)
    return out | {"priority": DEFAULT_PRIORITY}


def bench_receive(duration: float, port: int, rounds: int) -> dict[str, Any]:
    """:func:`bench_modes` with the peer's states screened by a receiver thread and by the tick itself."""
    return bench_modes({"thread": ("--receive", "thread"), "tick": ("--receive", "tick")}, duration, port, rounds)


# -- engines and sweeps (the kernel engine, teleop-sweep's kernel runner) ------------------------

SWEEP_HEADING = "## Engines and sweeps"
SWEEP_GOAL = "20x20 grid of paper-law2 (35 s each) < 60 s on 2 cores including compilation; teleop-sim >= 50x"
DELAY_AXIS = "channel.local_to_remote.delay.offset,channel.remote_to_local.delay.offset"


def bench_engines(runs: int) -> dict[str, Any]:
    """paper-law2 with the fast wall, 35 s, in this process: the stations and the kernel engine
    alternating, ``runs`` times each (real-time factor of the stepping, as teleop-sim prints it)."""
    import tomllib

    from teleop.shared.core.scenario import parse_scenario, resolve_scenario_path
    from teleop.shared.model import kernel
    from teleop.tools.sim import simulate

    path = resolve_scenario_path("paper-law2")
    doc = tomllib.loads(path.read_text())
    doc["remote"]["physics"] = "fast-wall"
    sc = parse_scenario(doc, path=str(path))
    kernel.warm_engine()
    factors: dict[str, list[float]] = {"stations": [], "kernel": []}
    for _ in range(runs):
        for engine in factors:
            factors[engine].append(simulate(sc, engine=engine)[1])
    out: dict[str, Any] = {e: {"rtf_median": statistics.median(f), "rtf_each": f} for e, f in factors.items()}
    out["ratio"] = out["kernel"]["rtf_median"] / out["stations"]["rtf_median"]
    out["scenario_s"] = sc.duration
    return out


def _sweep_cli(args: list[str]) -> dict[str, Any]:
    """One ``teleop-sweep`` as a subprocess: wall time including interpreter start, imports, the
    numba cache load (or compile) and the report; the sweep's own timings from meta.json."""
    with tempfile.TemporaryDirectory() as tmp:
        proc, wall = _timed_run([*_tool("teleop-sweep", "teleop.tools.sweep"), *args, "--out", f"{tmp}/s"])
        if proc.returncode != 0:
            return _failed("teleop-sweep", proc)
        meta = json.loads((Path(tmp) / "s" / "meta.json").read_text())
    t = meta.get("timings", {})
    runs = t.get("runs") or 0
    return {"argv": args, "wall_s": wall, "runs": runs, "points_per_s": runs / wall if wall > 0 else None,
            "run_wall_s": t.get("wall_s"), "point_median_s": t.get("point_median_s"),
            "runner": meta.get("runner", {}).get("name")}  # fmt: skip


def bench_sweep(grid: int, scaling_points: int, jobs: int = 2) -> dict[str, Any]:
    """teleop-sweep paper-law2 --physics fast-wall over a ``grid`` x ``grid`` (lambda, delay offset)
    map of 35 s runs on ``jobs`` processes, beside an idle probe; then the n-joint scaling: a
    ``scaling_points``-point lambda line of 20 s runs for n = 2, 3, 6."""
    import os

    from teleop.shared.runtime.pacing import idle_probe

    probe = idle_probe(2.0)
    load = os.getloadavg()
    out: dict[str, Any] = {"probe": probe, "loadavg_1min": load[0], "jobs": jobs, "grid": grid}
    out["map"] = _sweep_cli(["--scenario", "paper-law2", "--physics", "fast-wall", "--vary",
                             f"gains.law2.lam=1:48:{grid}", "--vary", f"{DELAY_AXIS}=0.1:4:{grid}", "--log",
                             "--jobs", str(jobs)])  # fmt: skip
    scaling = {}
    for n, name in JOINT_SCENARIOS:
        r = _sweep_cli(["--scenario", name, "--physics", "fast-wall", "--vary", f"gains.law2.lam=1:20:{scaling_points}",
                        "--duration", "20", "--jobs", str(jobs), "--no-plots"])  # fmt: skip
        r["n"] = n
        if r.get("point_median_s"):
            r["us_per_tick"] = r["point_median_s"] / 20_000 * 1e6
        scaling[name] = r
    out["scaling"] = scaling
    return out


def sweep_markdown(engines: dict[str, Any], sweep: dict[str, Any]) -> str:
    """The section's markdown: the engines side by side, the map's wall time, the n scaling."""
    rows: list[list[Any]] = []
    if "error" in engines:
        rows.append(failed_row("engines", engines["error"]))
    else:
        for e in ("stations", "kernel"):
            each = ", ".join(f"{v:.0f}" for v in engines[e]["rtf_each"])
            rows.append([f"teleop-sim paper-law2 fast-wall 35 s, {e} engine", f"{engines[e]['rtf_median']:.0f}x",
                         "-", f"real-time factor of the run, median of {each}"])  # fmt: skip
        rows.append(["  kernel / stations", f"{engines['ratio']:.1f}x", "-", "same minutes of the machine"])
    if "error" in sweep:
        rows.append(failed_row("sweep", sweep["error"]))
    else:
        probe = sweep["probe"]
        lat = (probe.get("lateness_us") or {}).get("p99")
        rows.append(["idle probe before the sweeps", fmt_number(lat, 0) + " us p99", str(probe.get("missed_ticks")),
                     f"lateness, missed ticks; load average {sweep['loadavg_1min']:.2f}"])  # fmt: skip
        m = sweep["map"]
        g = sweep["grid"]
        if "error" in m:
            rows.append(failed_row(f"teleop-sweep {g}x{g}", m["error"]))
        else:
            rows.append([f"teleop-sweep paper-law2 --physics fast-wall {g}x{g} (35 s each), {sweep['jobs']} jobs",
                         f"{m['wall_s']:.1f} s", f"{m['points_per_s']:.2f} points/s",
                         f"runner {m['runner']}; whole command (start, cache load, runs, figures); runs alone "
                         f"{fmt_number(m['run_wall_s'])} s, {fmt_number(m['point_median_s'], 3)} s a point"])  # fmt: skip
        for name, r in sweep["scaling"].items():
            if "error" in r:
                rows.append(failed_row(f"  n scaling {name}", r["error"]))
                continue
            rows.append([f"  n = {r['n']}: {name}, {r['runs']} x 20 s", f"{r['points_per_s']:.2f} points/s",
                         f"{fmt_number(r.get('us_per_tick'))} us/tick", f"a point {fmt_number(r['point_median_s'], 3)} s "
                         "(both stations, metrics included)"])  # fmt: skip
    return "\n".join([SWEEP_HEADING, "", f"Goal: {SWEEP_GOAL}.", "", note_table(rows), "", "This section alone: "
                      "`python -m teleop.tools.bench --only sweep [--sweep-grid N]` (the map is 20 x 20 by default, "
                      "the issue's figure).", ""])  # fmt: skip


def run_sweep_section(quick: bool, grid: int | None) -> str:
    """Both stages of the section and its markdown."""
    engines = bench_engines(1 if quick else 3)
    sweep = bench_sweep(grid or (4 if quick else 20), 4 if quick else 8)
    return sweep_markdown(engines, sweep)


def build_parser() -> argparse.ArgumentParser:
    p = command_parser(
        "python -m teleop.tools.bench",
        "The project's micro and macro benchmarks in one command (make bench), written to a markdown file: "
        "medians and tails, ratios side by side in one run, an idle probe beside the timings.",
        [
            "python -m teleop.tools.bench --out docs/BENCHMARKS.md",
            "python -m teleop.tools.bench --quick --out out/bench.md",
        ],
    )
    p.add_argument("--out", default="docs/BENCHMARKS.md", help="markdown file to write (default docs/BENCHMARKS.md)")
    p.add_argument("--quick", action="store_true", help="fewer and shorter runs (a smoke test, ~1 min)")
    p.add_argument(
        "--soak-report",
        default=None,
        metavar="JSON",
        help="write the Soak section from this teleop-soak report.json (default: keep the file's section)",
    )
    p.add_argument("--port", type=int, default=17480, help="first TCP port for the transport and demo runs")
    p.add_argument("--json", default=None, metavar="FILE", help="also write every figure as JSON (default: none)")
    p.add_argument(
        "--only",
        default=None,
        metavar="STAGE",
        choices=("realtime", "receive", "sweep", "joints", "ros2"),
        help="run only this stage (realtime, receive, sweep, joints, ros2) and print its rows; --out is then not written (default: every "
        "stage)",
    )
    p.add_argument("--sweep-grid", default=None, metavar="N", help="the sweep section's map is N x N, 1-100 "
                   "(default 20, the issue's figure; 4 with --quick)")  # fmt: skip
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.sweep_grid is not None:
        try:
            args.sweep_grid = int_flag(args.sweep_grid, "--sweep-grid", low=1, high=100)
        except UsageError as exc:
            fail_line("python -m teleop.tools.bench", str(exc))
            return 2
    command = "python -m teleop.tools.bench " + " ".join(sys.argv[1:] if argv is None else argv)
    t_start = time.perf_counter()
    date = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    quick = args.quick
    runs = 3 if quick else 5
    demo_s = 5.0 if quick else 10.0
    out_path = Path(args.out)
    soak: str | None
    if args.soak_report:
        from teleop.tools.soak.report import soak_section

        soak = soak_section(json.loads(Path(args.soak_report).read_text()))
    else:
        soak = existing_section(out_path, SOAK_HEADING)

    from teleop.shared.runtime.pacing import idle_probe

    def stage(name: str) -> None:
        print(f"[{time.perf_counter() - t_start:5.0f} s] {name} ...", file=sys.stderr, flush=True)

    results: dict[str, Any] = {"machine": machine()}

    def guarded(key: str, name: str, fn: Callable[..., dict[str, Any]], *a: Any) -> None:
        """A stage whose failure is reported in the table, not fatal to the others."""
        stage(name)
        try:
            results[key] = fn(*a)
        except Exception as exc:  # noqa: BLE001
            print(f"  {fn.__name__} failed: {exc!r}", file=sys.stderr)
            results[key] = {"error": f"{fn.__name__} failed: {exc!r}"}

    def write_json() -> None:
        if args.json:
            Path(args.json).write_text(json.dumps(results, indent=2, default=str))

    realtime = ("realtime", "real-time scheduling (normal vs --realtime)", bench_realtime, demo_s, args.port + 20,
                1 if quick else 2)  # fmt: skip
    joints = ("joints", "daemons per number of joints", bench_joints, demo_s, args.port + 30)
    receive = ("receive", "the peer's states screened by a thread vs the tick", bench_receive, demo_s, args.port + 70,
               1 if quick else 2)  # fmt: skip
    from teleop.tools.bench.ros2 import bench_ros2, ros2_rows

    ros2 = (
        "ros2",
        "daemons with --ros2 at 100 Hz vs off",
        bench_ros2,
        demo_s,
        args.port + 50,
        1 if quick else 2,
        bench_demo,
    )
    if args.only in ("realtime", "receive", "joints", "ros2"):
        chosen: tuple[Any, ...] = {"realtime": realtime, "receive": receive, "joints": joints, "ros2": ros2}[args.only]
        guarded(*chosen)
        to_rows = {"realtime": realtime_rows, "receive": receive_rows, "joints": joints_rows, "ros2": ros2_rows}[
            args.only
        ]
        rows = to_rows(results[args.only])
        print(note_table(rows))
        write_json()
        return 0
    if args.only == "sweep":
        stage("engines and sweeps")
        print(run_sweep_section(quick, args.sweep_grid))
        return 0
    stage("idle probe")
    results["probe_before"] = idle_probe(2.0 if quick else 5.0)
    gc.collect()
    gc.freeze()
    overhead = float(statistics.median(_call_ns(lambda: None, 20000)))
    results["overhead_ns"] = overhead
    stage("laws")
    results["laws"] = bench_laws(5000 if quick else 20000, runs, overhead)
    stage("stations")
    results["stations"] = bench_stations(2000 if quick else 4000, runs, overhead)
    for _, scenario in JOINT_SCENARIOS[1:]:
        results["stations"] |= bench_stations(1000 if quick else 2000, runs, overhead, scenario)
    stage("world")
    results["world"] = bench_world(5000 if quick else 10000, runs)
    stage("wire")
    results["wire"] = bench_wire(5000 if quick else 20000, runs, overhead)
    gc.unfreeze()
    guarded("sim", "teleop-sim", bench_sim, 2 if quick else 3)
    guarded("control", "control quality", bench_control_quality)
    guarded("telemetry", "telemetry", bench_telemetry, 2.0 if quick else 3.0)
    guarded("transport", "transport", bench_transport, 2.0 if quick else 4.0, args.port)
    guarded("demo", "demo", bench_demo, demo_s, args.port + 10)
    guarded(*joints)
    guarded(*realtime)
    guarded(*receive)
    guarded(*ros2)
    stage("engines and sweeps")
    try:
        sweep_text = run_sweep_section(quick, args.sweep_grid)
    except Exception as exc:  # noqa: BLE001 - reported, not fatal to the other sections
        sweep_text = f"{SWEEP_HEADING}\n\nfailed: {exc!r}\n"
    elapsed = time.perf_counter() - t_start
    long_section = existing_section(out_path, LONG_HEADING)
    text = render(results, command=command, date=date, elapsed_s=elapsed, soak_section=soak, long_section=long_section)
    text = text.rstrip("\n") + "\n\n" + sweep_text
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(text)
    write_json()
    print(text)
    print(f"wrote {out_path}" + (f" and {args.json}" if args.json else "") + f" ({elapsed:.0f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
