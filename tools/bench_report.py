"""The markdown of ``make bench`` (:mod:`teleop.tools.bench`): the figures' tables and
the machine, and the sections of the old file kept as they were (``## Soak``, written from a
soak report, and ``## Long runs and notes``, written by hand). Pure: results in, text out.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from teleop.shared.side import SIDES
from teleop.tools.tables import fmt_number, markdown_table

SOAK_HEADING = "## Soak"
LONG_HEADING = "## Long runs and notes"  # kept across `make bench` like the Soak section (written by hand)


def realtime_rows(rt: dict[str, Any]) -> list[list[str]]:
    """Table rows (benchmark, median, tail, note): normal vs --realtime, beside their probes."""
    if not rt or "modes" not in rt:
        return [["real-time scheduling, normal vs --realtime", "-", "-", str(rt.get("error", "not run"))]] if rt else []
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
            rows.append([f"real-time stage, {mode} run failed", "-", "-", str(err)])
    return rows


def joints_rows(joints: dict[str, Any]) -> list[list[str]]:
    """The daemons at 1 kHz for n = 2, 3, 6 (tools.bench.bench_joints): tick lateness p99 against the
    idle probe over the same window (goal: within 1.5x), missed ticks, the step cost."""
    rows: list[list[str]] = []
    for label, r in joints.items():
        name = f"daemons, {label} ({r.get('scenario')})"
        if "error" in r:
            rows.append([name, "-", "-", str(r["error"])])
            continue
        pl = (r.get("probe") or {}).get("lateness_us") or {}
        costs = [(s.get("step_cost_us") or {}).get("p50") for s in (r.get("stations") or {}).values()]
        cost = " / ".join(fmt_number(c, 0) for c in costs)
        rows.append(
            [
                f"{name}: tick lateness p99 / probe p99",
                f"{fmt_number(r.get('lateness_p99_us'), 0)} / {fmt_number(pl.get('p99'), 0)} us",
                f"ratio {fmt_number(r.get('lateness_p99_ratio_to_probe'), 2)} (goal <= 1.5)",
                f"{r['duration_s']:g} s; missed {fmt_number(r.get('missed_ticks'))} vs probe "
                f"{fmt_number(r.get('probe_missed_ticks'))}; step cost p50 local / remote {cost} us"
                + (f"; exit {r['exit_code']}" if r.get("exit_code") else ""),
            ]
        )
    return rows


def micro_table(results: dict[str, Any]) -> str:
    rows: list[list[str]] = []
    for group in ("laws", "stations", "world", "wire"):
        for name, r in (results.get(group) or {}).items():
            if not isinstance(r, dict) or "median" not in r:
                continue
            lo, hi = r["p99_range"]
            rows.append(
                [
                    name,
                    f"{r['median']:.2f}",
                    f"{r['p99']:.2f}",
                    f"{lo:.2f}-{hi:.2f}",
                    f"{r['runs']} x {r['samples_per_run']}",
                ]
            )
    return markdown_table(["benchmark", "median (us)", "p99 (us)", "p99 over runs (us)", "runs x samples"], rows)


def macro_table(results: dict[str, Any]) -> str:
    rows: list[list[str]] = []
    sim = results.get("sim") or {}
    if "error" in sim:
        rows.append(["teleop-sim paper-law2, real-time factor", "-", "-", sim["error"]])
    elif sim:
        verdict = "meets" if sim["rtf_median"] >= sim["goal"] else "below"
        engine = f", {sim['engine']} engine" if sim.get("engine") else ""
        rows.append(
            [
                f"teleop-sim paper-law2 (35 s, pymunk{engine}), real-time factor incl. process start",
                f"{sim['rtf_median']:.1f}x",
                f"{sim['rtf_worst']:.1f}x (worst of {sim['runs']})",
                f"{verdict} the goal of >= {sim['goal']:g}x; stepping alone (in-process) "
                f"{fmt_number(sim['rtf_stepping_only_median'], 0)}x; wall {', '.join(f'{w:.2f}' for w in sim['wall_s'])} s",
            ]
        )
        fw = sim.get("fast_wall")
        if fw:
            fw_engine = f", {fw['engine']} engine" if fw.get("engine") else ""
            fw_goal = (f"{'meets' if fw['rtf_median'] >= fw['goal'] else 'below'} the goal of >= {fw['goal']:g}x; "
                       if fw.get("goal") else "")  # fmt: skip
            rows.append(
                [
                    f'  the same with physics = "fast-wall" (compiled wall{fw_engine}; same runs, interleaved)',
                    f"{fw['rtf_median']:.1f}x",
                    f"{fw['rtf_worst']:.1f}x (worst of {sim['runs']})",
                    f"{fw_goal}stepping alone {fmt_number(fw['rtf_stepping_only_median'], 0)}x; "
                    f"wall {', '.join(f'{w:.2f}' for w in fw['wall_s'])} s",
                ]
            )
    cq = results.get("control") or {}
    if "error" in cq:
        rows.append(["control quality of the paper laws", "-", "-", cq["error"]])
    for name, r in cq.items() if "error" not in cq else ():
        rows.append(
            [
                f"{name}: chatter, worst joint (N m RMS of torque - its 11-sample centred mean)",
                fmt_number(r["chatter_max_Nm"], 4),
                f"settled max |e| {r['settled_max_abs_e_rad']:.2g} rad",
                "settled free motion 5-10 s, teleop-sim; goal < 0.5 N m on every joint",
            ]
        )
    tel = results.get("telemetry") or {}
    if "skipped" in tel or "error" in tel:
        rows.append(["telemetry overhead (rerun sink)", "-", "-", str(tel.get("skipped") or tel.get("error"))])
    elif "step_us" in tel:
        s, la = tel["step_us"], tel["late_us"]
        for mode in (m for m in s if m != "off"):
            rows.append(
                [
                    f"telemetry sink `{mode}`: local step + sink.append vs off (us)",
                    f"{s[mode]['p50']:.1f} vs {s['off']['p50']:.1f}",
                    f"{s[mode]['p99']:.1f} vs {s['off']['p99']:.1f} (p99)",
                    f"tick lateness p99 {la[mode]['p99']:.0f} vs {la['off']['p99']:.0f} us; `{tel['command']}` (output below)",
                ]
            )
    elif tel:
        rows.append(["telemetry overhead (rerun sink)", "-", "-", "see the output below"])
    tr = results.get("transport") or {}
    if "error" in tr:
        rows.append(["loopback round trip, udp vs zenoh", "-", "-", tr["error"]])
    variants = tr.get("variants") or {}
    udp = (variants.get("udp") or {}).get("rtt_us") or {}
    for name, v in variants.items():
        r = v["rtt_us"]
        ratio = (tr.get("ratio_to_udp") or {}).get(name)
        note = f"x{ratio['p50']} / x{ratio['p99']} of raw UDP (p50 / p99)" if ratio else "baseline"
        rows.append(
            [
                f"loopback round trip at 1 kHz, {name} (us)",
                fmt_number(r["p50"]),
                f"{fmt_number(r['p99'])} (p99)",
                f"{note}; {v['sent']} sent, {v['lost']} lost",
            ]
        )
    if variants and not udp:
        rows.append(["loopback round trip, udp", "-", "-", "the UDP variant failed"])
    for err in tr.get("errors") or []:
        rows.append(["transport variant failed", "-", "-", str(err)])
    demo = results.get("demo") or {}
    if "error" in demo:
        rows.append(["teleop-demo beside an idle probe", "-", "-", demo["error"]])
    elif demo:
        probe = demo.get("probe") or {}
        pl = probe.get("lateness_us") or {}
        ratio = demo.get("lateness_p99_ratio_to_probe")
        rows.append(
            [
                f"teleop-demo {demo['duration_s']:g} s: daemon tick lateness p99 / probe p99",
                f"{fmt_number(demo.get('lateness_p99_us'), 0)} / {fmt_number(pl.get('p99'), 0)} us",
                f"ratio {fmt_number(ratio, 2)}",
                f"worse station vs an idle probe process over the same window; probe p50 {fmt_number(pl.get('p50'), 1)} us",
            ]
        )
        rows.append(
            [
                "teleop-demo: missed ticks, worse station vs probe",
                fmt_number(demo.get("missed_ticks")),
                f"{fmt_number(demo.get('probe_missed_ticks'))} (probe)",
                f"of ~{int(demo['duration_s'] * 1000)} ticks",
            ]
        )
        for side, peer in ((s, s.peer) for s in SIDES):
            s = (demo.get("stations") or {}).get(side) or {}
            tl = s.get("transport_latency_us") or {}
            if tl:
                rows.append(
                    [
                        f"teleop-demo: transport latency {peer} -> {side} (us)",
                        fmt_number(tl.get("p50"), 0),
                        f"{fmt_number(tl.get('p99'), 0)} (p99)",
                        "arrival - release, clock-offset corrected",
                    ]
                )
        if demo.get("exit_code"):
            rows.append(["teleop-demo exit code", str(demo["exit_code"]), "-", "a daemon failed"])
    rows += joints_rows(results.get("joints") or {})
    rows += realtime_rows(results.get("realtime") or {})
    return markdown_table(["benchmark", "median", "tail", "note"], rows, align="lrrl")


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
    lines = [
        "# Benchmarks",
        "",
        f"Generated by `make bench` (`{command}`) on {date}, {elapsed_s:.0f} s in all.",
        "",
        f"- machine: {m['cpu']}, {m['cores']} cores, {m['kernel']}; load average at the start {m['loadavg']}",
        f"- Python {m['python']}; {pk}; the kernel {m.get('kernel_mode', '?')} (docs/ARCHITECTURE.md), Python's "
        f"bytecode cache {'on' if m.get('bytecode_cache', True) else 'off (PYTHONDONTWRITEBYTECODE: ~0.15 s a process start)'}",
        f"- idle probe (5 s sleep-spin at 1 kHz, before the micro benchmarks): lateness p50 {fmt_number(pl.get('p50'))} us, "
        f"p99 {fmt_number(pl.get('p99'))} us, max {fmt_number(pl.get('max'))} us, missed {probe.get('missed_ticks')} ticks",
        "",
        "The vCPUs of this VM stall now and then (docs/FACTS.md): read every tail beside the idle probe. "
        "Micro figures are per call, timed one call at a time with `perf_counter_ns` "
        f"(timer and call overhead {results.get('overhead_ns', 0):.0f} ns subtracted); median = the median over "
        "runs of each run's median, p99 likewise.",
        "",
        "## Micro",
        "",
        micro_table(results),
        "",
        "## Macro",
        "",
        macro_table(results),
        "",
    ]
    tel = results.get("telemetry") or {}
    if tel.get("output"):
        lines += ["### Telemetry overhead (teleop.tools.bench_telemetry output)", "", "```", tel["output"], "```", ""]
    tr = results.get("transport") or {}
    if tr.get("variants"):
        lines += [
            "### Transport (teleop.tools.bench_transport, same run)",
            "",
            f"Round trip over loopback, two processes per variant, {tr.get('seconds', 0):g} s each at 1 kHz, 96 B. "
            "zenoh = the project's Transport with the default runtime (as the daemons run it); zenoh-lowlat = with "
            "the merged runtime (ZENOH_RUNTIME).",
            "",
            markdown_table(
                ["variant", "n", "lost", "p50", "p99", "p99.9", "max (us)"],
                [
                    [
                        name,
                        v["rtt_us"]["n"],
                        v["lost"],
                        *(fmt_number(v["rtt_us"][k]) for k in ("p50", "p99", "p999", "max")),
                    ]
                    for name, v in tr["variants"].items()
                ],
            ),
            "",
        ]
    lines += [
        SOAK_HEADING,
        "",
        soak_section.strip()
        if soak_section
        else "No soak recorded yet: run `teleop-soak --duration 600 --profile jitter-loss --out out/soak-600`, then "
        "`python -m teleop.tools.bench --soak-report out/soak-600/report.json`.",
        "",
    ]
    if long_section:
        lines += [LONG_HEADING, "", long_section.strip(), ""]
    return "\n".join(lines)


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


def existing_soak_section(path: Path) -> str | None:
    return existing_section(path, SOAK_HEADING)


def soak_section_from_report(path: Path) -> str:
    from teleop.tools.soak.report import soak_section

    report = json.loads(path.read_text())
    return soak_section(report)
