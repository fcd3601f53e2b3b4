"""The markdown of ``make bench`` (:mod:`teleop.tools.bench.suite`): its tables, the machine, and the kept
sections (``## Soak`` from a soak report, ``## Long runs and notes`` by hand). Results in, text out."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from teleop.shared.side import SIDES
from teleop.tools.tables import fmt_number, markdown_table

SOAK_HEADING = "## Soak"
LONG_HEADING = "## Long runs and notes"  # kept across `make bench` like the Soak section (written by hand)


def note_table(rows: list[list[str]]) -> str:
    """The (benchmark, median, tail, note) table of the macro figures."""
    return markdown_table(["benchmark", "median", "tail", "note"], rows, align="lrrl")


def failed_row(what: str, error: Any) -> list[str]:
    """A (benchmark, median, tail, note) row of a stage that has no figures: ``error`` as its note."""
    return [what, "-", "-", str(error)]


def realtime_rows(rt: dict[str, Any]) -> list[list[str]]:
    """Table rows (benchmark, median, tail, note): normal vs --realtime, beside their probes."""
    if not rt or "modes" not in rt:
        return [failed_row("real-time scheduling, normal vs --realtime", rt.get("error", "not run"))] if rt else []
    n, r = rt["modes"].get("normal") or {}, rt["modes"].get("realtime") or {}
    what = (f"teleop-demo {rt['duration_s']:g} s x {rt['rounds']} each, alternating; worse station, median over runs; "
            f"realtime = tick SCHED_FIFO {rt['priority']}, ticks on CPUs 0 / 1, memory locked")  # fmt: skip
    rows = [
        ["tick lateness p99 (us), normal vs --realtime",
         f"{fmt_number(n.get('lateness_p99_us'), 0)} vs {fmt_number(r.get('lateness_p99_us'), 0)}",
         f"probe {fmt_number(n.get('probe_lateness_p99_us'), 0)} vs {fmt_number(r.get('probe_lateness_p99_us'), 0)}",
         f"{what}; runs {n.get('lateness_p99_each_us')} vs {r.get('lateness_p99_each_us')}"],
        ["missed ticks, normal vs --realtime", f"{fmt_number(n.get('missed_ticks'))} vs {fmt_number(r.get('missed_ticks'))}",
         f"probe {fmt_number(n.get('probe_missed_ticks'))} vs {fmt_number(r.get('probe_missed_ticks'))}",
         f"of ~{fmt_number(n.get('ticks'))} ticks a run; runs {n.get('missed_each')} vs {r.get('missed_each')}, probe "
         f"{n.get('probe_missed_each')} vs {r.get('probe_missed_each')}"],
        ["holds / transport p99 (us), normal vs --realtime", f"{fmt_number(n.get('holds'))} vs {fmt_number(r.get('holds'))}",
         f"{fmt_number(n.get('transport_p99_us'), 0)} vs {fmt_number(r.get('transport_p99_us'), 0)}",
         "worse station, median over runs"],
    ]  # fmt: skip
    for mode in ("normal", "realtime"):
        for err in (rt["modes"].get(mode) or {}).get("errors") or []:
            rows.append(failed_row(f"real-time stage, {mode} run failed", err))
    return rows


def receive_rows(rx: dict[str, Any]) -> list[list[str]]:
    """Table rows: the peer's states screened by a receiver thread vs by the tick itself, beside probes."""
    if not rx or "modes" not in rx:
        return [failed_row("receive, receiver thread vs the tick", rx.get("error", "not run"))] if rx else []
    a, b = rx["modes"].get("thread") or {}, rx["modes"].get("tick") or {}
    what = (
        f"teleop-demo {rx['duration_s']:g} s x {rx['rounds']} each, --receive thread / tick alternating; worse station"
    )

    def pair(key: str, digits: int = 0) -> str:
        return f"{fmt_number(a.get(key), digits)} vs {fmt_number(b.get(key), digits)}"

    rows = [
        ["receive thread vs tick: step cost p50 (us)", pair("step_p50_us", 1), f"p99 {pair('step_p99_us')}",
         f"{what}; the whole tick (drain, screen, step, encode, send)"],
        ["receive thread vs tick: tick lateness p99 (us)", pair("lateness_p99_us"),
         f"probe {pair('probe_lateness_p99_us')}", f"runs {a.get('lateness_p99_each_us')} vs {b.get('lateness_p99_each_us')}"],
        ["receive thread vs tick: missed ticks", pair("missed_ticks"), f"probe {pair('probe_missed_ticks')}",
         f"of ~{fmt_number(a.get('ticks'))} a run; runs {a.get('missed_each')} vs {b.get('missed_each')}"],
        ["receive thread vs tick: transport p50 (us)", pair("transport_p50_us"), f"p99 {pair('transport_p99_us')}",
         "arrival - release, clock-offset corrected, worse station"],
        ["receive thread vs tick: CPU (% of a core)", pair("cpu_percent", 1), "-", "worse station, median over runs"],
    ]  # fmt: skip
    for mode in ("thread", "tick"):
        for err in (rx["modes"].get(mode) or {}).get("errors") or []:
            rows.append(failed_row(f"receive stage, {mode} run failed", err))
    return rows


def _lateness_cells(r: dict[str, Any]) -> tuple[str, str]:
    """A daemon run's (tick lateness p99 / the idle probe's p99, ratio) cells (tools.bench.suite.bench_demo)."""
    pl = (r.get("probe") or {}).get("lateness_us") or {}
    lat = f"{fmt_number(r.get('lateness_p99_us'), 0)} / {fmt_number(pl.get('p99'), 0)} us"
    return lat, f"ratio {fmt_number(r.get('lateness_p99_ratio_to_probe'), 2)}"


def joints_rows(joints: dict[str, Any]) -> list[list[str]]:
    """The daemons at 1 kHz for n = 2, 3, 6 (tools.bench.suite.bench_joints): tick lateness p99 against the
    idle probe over the same window (goal: within 1.5x), missed ticks, the step cost."""
    rows: list[list[str]] = []
    for label, r in joints.items():
        name = f"daemons, {label} ({r.get('scenario')})"
        if "error" in r:
            rows.append(failed_row(name, r["error"]))
            continue
        costs = [(s.get("step_cost_us") or {}).get("p50") for s in (r.get("stations") or {}).values()]
        lat, ratio = _lateness_cells(r)
        note = (
            f"{r['duration_s']:g} s; missed {fmt_number(r.get('missed_ticks'))} vs probe "
            f"{fmt_number(r.get('probe_missed_ticks'))}; step cost p50 local / remote "
            f"{' / '.join(fmt_number(c, 0) for c in costs)} us"
            + (f"; exit {r['exit_code']}" if r.get("exit_code") else "")
        )
        rows.append([f"{name}: tick lateness p99 / probe p99", lat, f"{ratio} (goal <= 1.5)", note])
    return rows


def micro_table(results: dict[str, Any]) -> str:
    rows: list[list[str]] = []
    for group in ("laws", "stations", "world", "wire"):
        for name, r in (results.get(group) or {}).items():
            if isinstance(r, dict) and "median" in r:
                lo, hi = r["p99_range"]
                counts = f"{r['runs']} x {r['samples_per_run']}"
                rows.append([name, f"{r['median']:.2f}", f"{r['p99']:.2f}", f"{lo:.2f}-{hi:.2f}", counts])
    return markdown_table(["benchmark", "median (us)", "p99 (us)", "p99 over runs (us)", "runs x samples"], rows)


def _rtf_row(what: str, f: dict[str, Any], runs: int, alone: str) -> list[str]:
    """A teleop-sim real-time factor row; ``what`` has an ``{engine}`` slot."""
    goal = ""
    if f.get("goal"):
        goal = f"{'meets' if f['rtf_median'] >= f['goal'] else 'below'} the goal of >= {f['goal']:g}x; "
    walls = ", ".join(f"{w:.2f}" for w in f["wall_s"])
    note = f"{goal}{alone} {fmt_number(f['rtf_stepping_only_median'], 0)}x; wall {walls} s"
    engine = f", {f['engine']} engine" if f.get("engine") else ""
    return [what.format(engine=engine), f"{f['rtf_median']:.1f}x", f"{f['rtf_worst']:.1f}x (worst of {runs})", note]


def macro_table(results: dict[str, Any]) -> str:
    rows: list[list[str]] = []
    sim = results.get("sim") or {}
    if "error" in sim:
        rows.append(failed_row("teleop-sim paper-law2, real-time factor", sim["error"]))
    elif sim:
        what = "teleop-sim paper-law2 (35 s, pymunk{engine}), real-time factor incl. process start"
        rows.append(_rtf_row(what, sim, sim["runs"], "stepping alone (in-process)"))
        if sim.get("fast_wall"):
            what = '  the same with physics = "fast-wall" (compiled wall{engine}; same runs, interleaved)'
            rows.append(_rtf_row(what, sim["fast_wall"], sim["runs"], "stepping alone"))
    cq = results.get("control") or {}
    if "error" in cq:
        rows.append(failed_row("control quality of the paper laws", cq["error"]))
    for name, r in cq.items() if "error" not in cq else ():
        what = f"{name}: chatter, worst joint (N m RMS of torque - its 11-sample centred mean)"
        note = "settled free motion 5-10 s, teleop-sim; goal < 0.5 N m on every joint"
        settled = f"settled max |e| {r['settled_max_abs_e_rad']:.2g} rad"
        rows.append([what, fmt_number(r["chatter_max_Nm"], 4), settled, note])
    tel = results.get("telemetry") or {}
    if "skipped" in tel or "error" in tel:
        rows.append(failed_row("telemetry overhead (rerun sink)", tel.get("skipped") or tel.get("error")))
    elif "step_us" in tel:
        s, la = tel["step_us"], tel["late_us"]
        for mode in (m for m in s if m != "off"):
            note = f"tick lateness p99 {la[mode]['p99']:.0f} vs {la['off']['p99']:.0f} us; `{tel['command']}` (output below)"
            p50, p99 = (f"{s[mode][q]:.1f} vs {s['off'][q]:.1f}" for q in ("p50", "p99"))
            rows.append([f"telemetry sink `{mode}`: local step + sink.append vs off (us)", p50, f"{p99} (p99)", note])
    elif tel:
        rows.append(failed_row("telemetry overhead (rerun sink)", "see the output below"))
    tr = results.get("transport") or {}
    if "error" in tr:
        rows.append(failed_row("loopback round trip, udp vs zenoh", tr["error"]))
    variants = tr.get("variants") or {}
    for name, v in variants.items():
        r = v["rtt_us"]
        ratio = (tr.get("ratio_to_udp") or {}).get(name)
        note = f"x{ratio['p50']} / x{ratio['p99']} of raw UDP (p50 / p99)" if ratio else "baseline"
        what = f"loopback round trip at 1 kHz, {name} (us)"
        rows.append(
            [what, fmt_number(r["p50"]), f"{fmt_number(r['p99'])} (p99)", f"{note}; {v['sent']} sent, {v['lost']} lost"]
        )
    if variants and not (variants.get("udp") or {}).get("rtt_us"):
        rows.append(failed_row("loopback round trip, udp", "the UDP variant failed"))
    rows += [failed_row("transport variant failed", err) for err in tr.get("errors") or []]
    demo = results.get("demo") or {}
    if "error" in demo:
        rows.append(failed_row("teleop-demo beside an idle probe", demo["error"]))
    elif demo:
        p50 = fmt_number(((demo.get("probe") or {}).get("lateness_us") or {}).get("p50"), 1)
        note = f"worse station vs an idle probe process over the same window; probe p50 {p50} us"
        what = f"teleop-demo {demo['duration_s']:g} s: daemon tick lateness p99 / probe p99"
        rows.append([what, *_lateness_cells(demo), note])
        missed = [fmt_number(demo.get("missed_ticks")), f"{fmt_number(demo.get('probe_missed_ticks'))} (probe)"]
        rows.append(
            [
                "teleop-demo: missed ticks, worse station vs probe",
                *missed,
                f"of ~{int(demo['duration_s'] * 1000)} ticks",
            ]
        )
        for side in SIDES:
            tl = ((demo.get("stations") or {}).get(side) or {}).get("transport_latency_us") or {}
            if tl:
                what = f"teleop-demo: transport latency {side.peer} -> {side} (us)"
                tail = f"{fmt_number(tl.get('p99'), 0)} (p99)"
                rows.append([what, fmt_number(tl.get("p50"), 0), tail, "arrival - release, clock-offset corrected"])
        if demo.get("exit_code"):
            rows.append(["teleop-demo exit code", str(demo["exit_code"]), "-", "a daemon failed"])
    rows += joints_rows(results.get("joints") or {})
    rows += realtime_rows(results.get("realtime") or {})
    rows += receive_rows(results.get("receive") or {})
    from teleop.tools.bench.ros2 import ros2_rows

    rows += ros2_rows(results.get("ros2") or {})
    return note_table(rows)


def render(
    results: dict[str, Any],
    *,
    command: str,
    date: str,
    elapsed_s: float,
    soak_section: str | None,
    long_section: str | None = None,
) -> str:
    m = results["machine"]
    pk = ", ".join(f"{k} {v}" for k, v in m["packages"].items())
    probe = results.get("probe_before") or {}
    pl = probe.get("lateness_us") or {}
    cache = "on" if m.get("bytecode_cache", True) else "off (PYTHONDONTWRITEBYTECODE: ~0.15 s a process start)"
    machine = [
        f"- machine: {m['cpu']}, {m['cores']} cores, {m['kernel']}; load average at the start {m['loadavg']}",
        f"- Python {m['python']}; {pk}; the kernel {m.get('kernel_mode', '?')} (docs/ARCHITECTURE.md), Python's "
        f"bytecode cache {cache}",
        f"- idle probe (5 s sleep-spin at 1 kHz, before the micro benchmarks): lateness p50 {fmt_number(pl.get('p50'))} us, "
        f"p99 {fmt_number(pl.get('p99'))} us, max {fmt_number(pl.get('max'))} us, missed {probe.get('missed_ticks')} ticks",
    ]
    blocks = [
        "# Benchmarks",
        f"Generated by `make bench` (`{command}`) on {date}, {elapsed_s:.0f} s in all.",
        "\n".join(machine),
        "The vCPUs of this VM stall now and then (docs/FACTS.md): read every tail beside the idle probe. "
        "Micro figures are per call, timed one call at a time with `perf_counter_ns` "
        f"(timer and call overhead {results.get('overhead_ns', 0):.0f} ns subtracted); median = the median over "
        "runs of each run's median, p99 likewise.",
        *("## Micro", micro_table(results), "## Macro", macro_table(results)),
    ]
    tel = results.get("telemetry") or {}
    if tel.get("output"):
        blocks += ["### Telemetry overhead (teleop.tools.bench.telemetry output)", f"```\n{tel['output']}\n```"]
    tr = results.get("transport") or {}
    if tr.get("variants"):
        cols = ("p50", "p99", "p999", "max")
        rtt = [
            [name, v["rtt_us"]["n"], v["lost"], *(fmt_number(v["rtt_us"][k]) for k in cols)]
            for name, v in tr["variants"].items()
        ]
        blocks += [
            "### Transport (teleop.tools.bench.transport, same run)",
            f"Round trip over loopback, two processes per variant, {tr.get('seconds', 0):g} s each at 1 kHz, 96 B. "
            "zenoh = the project's Transport with the default runtime (as the daemons run it); zenoh-lowlat = with "
            "the merged runtime (ZENOH_RUNTIME).",
            markdown_table(["variant", "n", "lost", "p50", "p99", "p99.9", "max (us)"], rtt),
        ]
    blocks += [
        SOAK_HEADING,
        soak_section.strip()
        if soak_section
        else "No soak recorded yet: run `teleop-soak --duration 600 --profile jitter-loss --out out/soak-600`, then "
        "`python -m teleop.tools.bench --soak-report out/soak-600/report.json`.",
    ]
    if long_section:
        blocks += [LONG_HEADING, long_section.strip()]
    return "\n\n".join(blocks) + "\n"


def existing_section(path: Path, heading: str) -> str | None:
    """The body of the ``heading`` section of an existing file (to the next ``## `` heading or the end)."""
    if not path.exists():
        return None
    text = path.read_text()
    i = text.find("\n" + heading + "\n")
    if i < 0:
        return None
    body = text[i + len(heading) + 2 :]
    j = body.find("\n## ")
    return body[:j] if j >= 0 else body
