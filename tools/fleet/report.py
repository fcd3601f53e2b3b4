"""The figures of a fleet run, from what :func:`teleop.tools.fleet.run.run_size` saw and the daemons'
summaries (``pair-i/<side>.summary.json``): per pair and per size (:func:`size_figures`), the sweep's
"added" figures against its one-pair size, ``report.json``, ``report.md`` and the plots against N.

Pure apart from reading the summaries and writing the report files; times are station time (s from
the agreed start), latencies us, CPU % of one core, RSS MiB.
"""

from __future__ import annotations

import json
import statistics
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from teleop.shared.side import SIDES
from teleop.tools.tables import fmt_number, markdown_table

NOISE_NOTE = (
    "Measured on a 2-core VM shared with other agents' work: the figures are noisy. Read them beside the "
    "idle probe of the same run (a process ticking at the daemons' rate that does nothing else); the "
    "'added' figures are against the same run's one-pair size."
)


def mode_intervals(changes: Sequence[Mapping[str, Any]], end: float) -> list[tuple[float, float, str]]:
    """The station's modes as (from, to, mode) over [first change, ``end``] (station time s)."""
    out = []
    for k, ch in enumerate(changes):
        t_to = changes[k + 1]["t"] if k + 1 < len(changes) else end
        out.append((float(ch["t"]), max(float(ch["t"]), float(t_to)), str(ch["new"])))
    return out


def first_after(changes: Sequence[Mapping[str, Any]], mode: str, t: float) -> float | None:
    """The station time of the first change into ``mode`` at or after ``t`` (None: none)."""
    return next((float(c["t"]) for c in changes if c["new"] == mode and float(c["t"]) >= t), None)


def station_figures(summary: Mapping[str, Any], duration: float) -> dict[str, Any]:
    """One station's figures from its summary: RTT (clock link PING/PONG), one-way transport latency,
    sequence gaps, missed ticks, coupled share, CPU, RSS."""
    changes = [c for c in summary.get("mode_changes") or [] if not str(c.get("new", "")).startswith("operator:")]
    spans = mode_intervals(changes, duration)
    coupled = sum(b - a for a, b, m in spans if m == "coupled")
    first = first_after(changes, "coupled", 0.0)
    link = summary.get("link") or {}
    ticks, missed = summary.get("ticks") or 0, summary.get("missed_ticks") or 0
    return {
        "rtt_us": ((summary.get("auth") or {}).get("clock") or {}).get("rtt_us") or {},
        "transport_latency_us": summary.get("transport_latency_us") or {},
        "received": link.get("received"),
        "lost": link.get("lost"),
        "reordered": link.get("reordered"),
        "duplicates": link.get("duplicates"),
        "rejected": link.get("rejected"),
        "ticks": ticks,
        "missed_ticks": missed,
        "missed_share": missed / (ticks + missed) if ticks + missed else None,
        "first_coupled_s": first,
        "coupled_share": coupled / duration if duration > 0 else None,
        "coupled_share_since_first": coupled / (duration - first) if first is not None and duration > first else None,
        "holds": (summary.get("coupling") or {}).get("holds"),
        "cpu_percent": summary.get("cpu_percent"),
        "rss_max_mb": (summary.get("memory_mb") or {}).get("rss_max"),
        "exit_code": summary.get("exit_code"),
        "mode_changes": changes,
    }


def recouple_times(changes: Sequence[Mapping[str, Any]], t_from: float) -> dict[str, float | None]:
    """After an outage that ended at ``t_from`` (station time s): s until samples flow again (ramping)
    and until coupled again."""
    ramp, coupled = first_after(changes, "ramping", t_from), first_after(changes, "coupled", t_from)
    return {"samples_again_s": None if ramp is None else ramp - t_from,
            "coupled_again_s": None if coupled is None else coupled - t_from}  # fmt: skip


def first_ticks(log: Path) -> list[float]:
    """The station time of each life's first tick in a daemon's log (appended to by every restart): its
    first mode line (``mode waiting`` with no earlier mode)."""
    from teleop.shared.runtime.status import parse_mode_change_line

    try:
        lines = log.read_text(errors="replace").splitlines()
    except OSError:
        return []
    return [m["t"] for m in map(parse_mode_change_line, lines) if m is not None and m["old"] is None]


def _series(samples: Sequence[Sequence[float]], k: int) -> list[float]:
    return [float(s[k]) for s in samples]


def resource_figures(samples: Sequence[Sequence[float]]) -> dict[str, Any]:
    """CPU mean / max (% of a core) and RSS first / last / max (MiB) of one process's samples."""
    if not samples:
        return {}
    cpu, rss = _series(samples, 1), _series(samples, 2)
    return {"cpu_mean": statistics.fmean(cpu), "cpu_max": max(cpu), "rss_first_mb": rss[0], "rss_last_mb": rss[-1],
            "rss_max_mb": max(rss), "rss_growth_mb": rss[-1] - rss[0], "samples": len(samples)}  # fmt: skip


def _pick(values: Sequence[Any], how: str) -> float | None:
    xs = [float(v) for v in values if v is not None]
    if not xs:
        return None
    if how == "max":
        return max(xs)
    if how == "min":
        return min(xs)
    if how == "sum":
        return sum(xs)
    return statistics.median(xs) if how == "median" else statistics.fmean(xs)


def _refusals(summary: Mapping[str, Any]) -> dict[str, int]:
    """A station's refused messages by reason: its peer's state key, and the clock key."""
    link = summary.get("link") or {}
    clock = ((summary.get("auth") or {}).get("clock") or {}).get("rejected_by_reason") or {}
    return {"state_" + k: int(v) for k, v in (link.get("rejected_by_reason") or {}).items()} | {
        "clock_" + k: int(v) for k, v in clock.items()
    }


def isolation_figures(out: Path, victim_dir: Path) -> dict[str, Any] | None:
    """What the intruder (pair 0's key on the last pair's session) and its victims saw; ``ok``: the
    intruder never coupled nor took a state, the victims refused it (MAC) and kept their own peer only."""
    path = out / "intruder" / "remote.summary.json"
    if not path.exists():
        return None
    intruder = json.loads(path.read_text())
    changes = [str(c.get("new")) for c in intruder.get("mode_changes") or []]
    victims: dict[str, dict[str, Any]] = {}
    for side in SIDES:
        vp = victim_dir / f"{side}.summary.json"
        if vp.exists():
            v = json.loads(vp.read_text())
            link = v.get("link") or {}
            victims[str(side)] = {"refused": _refusals(v), "sessions": link.get("sessions"),
                             "new_sessions": link.get("new_sessions"), "holds": (v.get("coupling") or {}).get("holds")}  # fmt: skip
    local = victims.get("local") or {}
    mac = sum(n for k, n in (local.get("refused") or {}).items() if k.endswith("mac"))
    figures: dict[str, Any] = {
        "intruder": {"modes": sorted(set(changes)), "states_taken": (intruder.get("link") or {}).get("received"),
                     "peer_adopted": (intruder.get("auth") or {}).get("peer_adopted"), "refused": _refusals(intruder)},
        "victims": victims,
        "victim_local_mac_refusals": mac,
    }  # fmt: skip
    figures["ok"] = bool(
        "coupled" not in changes and "ramping" not in changes and not figures["intruder"]["states_taken"]
        and not figures["intruder"]["peer_adopted"] and mac > 0 and local.get("sessions") == 1
        and not local.get("new_sessions")
    )  # fmt: skip
    return figures


def size_figures(run: Any) -> dict[str, Any]:
    """Everything one size's report says, from a :class:`~teleop.tools.fleet.run.SizeRun`."""
    from teleop.tools.fleet.run import pair_dir

    plan = run.plan
    pairs = []
    for i, session in enumerate(run.sessions):
        stations = {}
        for side in SIDES:
            path = pair_dir(run.out, i) / f"{side}.summary.json"
            if not path.exists():
                stations[side] = {"error": f"no summary (see {pair_dir(run.out, i) / f'{side}.log'})"}
                continue
            st = station_figures(json.loads(path.read_text()), plan.duration_s)
            st["resources"] = resource_figures(run.samples.get(f"pair-{i}-{side}", []))
            for ev in run.router_events:
                held = first_after(st["mode_changes"], "holding", ev["killed_s"]) is not None
                st["router_restart"] = recouple_times(st["mode_changes"], ev["ready_s"]) | {"held": held}
            if i == 0 and run.churn_events and side == "local":
                ticks = first_ticks(pair_dir(run.out, 0) / "remote.log")[1:]  # each restarted life's first tick
                st["churn"] = [
                    recouple_times(st["mode_changes"], ev["spawned_s"])
                    | {"first_tick_s": ticks[k] - ev["spawned_s"] if k < len(ticks) else None,
                       "coupled_after_first_tick_s": recouple_times(st["mode_changes"], ticks[k])["coupled_again_s"]
                       if k < len(ticks) else None}
                    for k, ev in enumerate(run.churn_events)
                ]  # fmt: skip
            stations[side] = st
        pairs.append({"pair": i, "session": session, "route": run.routes[i], "stations": stations})
    every = [st for p in pairs for st in p["stations"].values() if "error" not in st]
    unchurned = [st for p in pairs if not (p["pair"] == 0 and run.churn_events) for st in p["stations"].values()
                 if "error" not in st]  # fmt: skip
    probe_path = run.out / "probe.json"
    probe = json.loads(probe_path.read_text()) if probe_path.exists() else {}
    pt, pm = probe.get("ticks") or 0, probe.get("missed_ticks") or 0
    routers = {name: resource_figures(run.samples.get(f"router-{name}", [])) for name in run.endpoints}
    restart = [st["router_restart"] for st in every if st.get("router_restart", {}).get("held")]
    fleet = {
        "rtt_p50_us": _pick([st["rtt_us"].get("p50") for st in every], "median"),
        "rtt_p99_us": _pick([st["rtt_us"].get("p99") for st in every], "max"),
        "rtt_max_us": _pick([st["rtt_us"].get("max") for st in every], "max"),
        "transport_p50_us": _pick([st["transport_latency_us"].get("p50") for st in every], "median"),
        "transport_p99_us": _pick([st["transport_latency_us"].get("p99") for st in every], "max"),
        "lost": _pick([st["lost"] for st in every], "sum"),
        "missed_share_max": _pick([st["missed_share"] for st in every], "max"),
        "missed_share_mean": _pick([st["missed_share"] for st in every], "mean"),
        "coupled_share_min": _pick([st["coupled_share_since_first"] for st in every], "min"),
        "all_coupled_s": _pick([st["first_coupled_s"] for st in every], "max") if len(every) == 2 * plan.pairs
        and all(st["first_coupled_s"] is not None for st in every) else None,
        "station_cpu_mean": _pick([st["cpu_percent"] for st in every], "mean"),
        "stations_cpu_total": _pick([st["cpu_percent"] for st in every], "sum"),
        "station_rss_max_mb": _pick([st["rss_max_mb"] for st in every], "max"),
        "router_cpu_mean": _pick([r.get("cpu_mean") for r in routers.values()], "sum"),
        "router_rss_growth_mb": _pick([r.get("rss_growth_mb") for r in routers.values()], "max"),
        "recoupled_after_router_restart_s": _pick([r["coupled_again_s"] for r in restart], "max")
        if restart and all(r["coupled_again_s"] is not None for r in restart) else None,
        "samples_again_after_router_restart_s": _pick([r["samples_again_s"] for r in restart], "max"),
        "others_missed_share_max": _pick([st["missed_share"] for st in unchurned], "max"),
        "others_transport_p99_us": _pick([st["transport_latency_us"].get("p99") for st in unchurned], "max"),
    }  # fmt: skip
    return {
        "pairs_n": plan.pairs,
        "plan": vars(plan) | {},
        "endpoints": run.endpoints,
        "ready_s": run.ready_s,
        "loadavg": run.loadavg,
        "failed": run.failed,
        "exit_codes": run.exit_codes,
        "router_events": run.router_events,
        "churn_events": run.churn_events,
        "probe": {
            "missed_ticks": pm,
            "ticks": pt,
            "missed_share": pm / (pt + pm) if pt + pm else None,
            "lateness_us": probe.get("lateness_us"),
        },  # fmt: skip
        "routers": routers,
        "console": resource_figures(run.samples.get("console", [])),
        "isolation": isolation_figures(run.out, pair_dir(run.out, plan.pairs - 1)),
        "fleet": fleet,
        "pairs": pairs,
    }


def added_figures(sizes: Sequence[dict[str, Any]]) -> None:
    """Each size's ``added`` figures against the same run's one-pair size of its variant and repeat (in place;
    none without one)."""

    def same(a: Mapping[str, Any], b: Mapping[str, Any]) -> bool:
        return all(a["plan"].get(k) == b["plan"].get(k) for k in ("variant", "repeat"))

    for s in sizes:
        one = next((o for o in sizes if o["pairs_n"] == 1 and not o["plan"].get("churn_every_s") and same(o, s)), None)
        if one is None:
            continue
        base, f = one["fleet"], s["fleet"]

        def diff(key: str, f: Mapping[str, Any] = f, base: Mapping[str, Any] = base) -> float | None:
            a, b = f.get(key), base.get(key)
            return None if a is None or b is None else a - b

        per_pair = diff("router_cpu_mean")
        s["added"] = {"rtt_p50_us": diff("rtt_p50_us"), "rtt_p99_us": diff("rtt_p99_us"),
                      "transport_p99_us": diff("transport_p99_us"), "missed_share_max": diff("missed_share_max"),
                      "router_cpu_per_added_pair": None if per_pair is None or s["pairs_n"] == 1
                      else per_pair / (s["pairs_n"] - 1)}  # fmt: skip


def _us(v: Any) -> str:
    return fmt_number(None if v is None else float(v), 0)


def _pct(v: Any, digits: int = 2) -> str:
    return "-" if v is None else f"{100.0 * float(v):.{digits}f}%"


def _s(v: Any) -> str:
    return fmt_number(None if v is None else float(v), 2)


def size_label(s: Mapping[str, Any]) -> str:
    plan = s["plan"]
    churn = f", churn every {plan['churn_every_s']:g} s" if plan.get("churn_every_s") else ""
    ll = ", router on the low-latency runtime" if plan.get("low_latency_router") else ""
    rep = f" (repeat {plan['repeat'] + 1})" if plan.get("repeat") else ""
    return (f"{s['pairs_n']} pair(s), {plan['routers']} router(s), stations as {plan['station_mode']}s, "
            f"{plan['rate_hz']:g} Hz{ll}{churn}{rep}")  # fmt: skip


AB_FIGURES = (("RTT p50 (us)", "rtt_p50_us", 1.0, 0), ("RTT p99 (us)", "rtt_p99_us", 1.0, 0),
              ("transport p99 (us)", "transport_p99_us", 1.0, 0), ("missed max (%)", "missed_share_max", 100.0, 2),
              ("router CPU (%)", "router_cpu_mean", 1.0, 0), ("re-coupled after restart (s)",
              "recoupled_after_router_restart_s", 1.0, 2))  # fmt: skip


def ab_table(sizes: Sequence[Mapping[str, Any]]) -> str | None:
    """The variants side by side per size: the median over repeats of each figure (None: one variant)."""
    cells: dict[tuple[int, str], list[Mapping[str, Any]]] = {}
    for s in sizes:
        if not s["plan"].get("churn_every_s"):
            cells.setdefault((s["pairs_n"], s["plan"].get("variant", "base")), []).append(s)
    variants = list(dict.fromkeys(v for _, v in cells))
    if len(variants) < 2:
        return None
    rows = []
    for n in sorted({n for n, _ in cells}):
        for label, key, scale, digits in AB_FIGURES:
            row: list[Any] = [n, label]
            for v in variants:
                got = [float(x["fleet"][key]) * scale for x in cells.get((n, v), []) if x["fleet"].get(key) is not None]
                row.append("-" if not got else " / ".join(f"{g:.{digits}f}" for g in got)
                           + (f" (median {statistics.median(got):.{digits}f})" if len(got) > 1 else ""))  # fmt: skip
            rows.append(row)
        rows.append([n, "probe missed (%), every run", *[" / ".join(f"{100.0 * (x['probe']['missed_share'] or 0.0):.2f}"
                     for x in cells.get((n, v), [])) for v in variants]])  # fmt: skip
    return markdown_table(["N", "figure", *variants], rows)


def render_markdown(doc: Mapping[str, Any]) -> str:
    """``report.md``: the sizes side by side, then each size's pairs, restarts and churn."""
    sizes = doc["sizes"]
    lines = [
        "# teleop-fleet report",
        "",
        f"Command: `{doc['command']}`  ",
        f"Machine: {doc['machine']}  ",
        f"Started {doc['started']}, load average (1/5/15 min) {doc['loadavg']} at the start",
        "",
        NOISE_NOTE,
        "",
        "## Sizes",
        "",
    ]
    head = ["run", "RTT p50 / p99 / max (us)", "transport p50 / p99 (us)", "lost", "missed max (probe)",
            "coupled min", "all coupled (s)", "router CPU %", "stations CPU % (each)", "router restart: coupled again (s)",
            "added RTT p50 / p99 (us)"]  # fmt: skip
    rows = []
    for s in sizes:
        f, a = s["fleet"], s.get("added") or {}
        rows.append([
            size_label(s),
            f"{_us(f['rtt_p50_us'])} / {_us(f['rtt_p99_us'])} / {_us(f['rtt_max_us'])}",
            f"{_us(f['transport_p50_us'])} / {_us(f['transport_p99_us'])}",
            fmt_number(f["lost"], 0),
            f"{_pct(f['missed_share_max'])} ({_pct(s['probe']['missed_share'])})",
            _pct(f["coupled_share_min"], 1),
            _s(f["all_coupled_s"]),
            fmt_number(f["router_cpu_mean"], 0),
            f"{fmt_number(f['stations_cpu_total'], 0)} ({fmt_number(f['station_cpu_mean'], 0)})",
            _s(f["recoupled_after_router_restart_s"]),
            f"{_us(a.get('rtt_p50_us'))} / {_us(a.get('rtt_p99_us'))}" if a else "-",
        ])  # fmt: skip
    lines += [markdown_table(head, rows), ""]
    lines += [
        "RTT: the clock link's PING/PONG round trip (the peer's turnaround excluded), p50 the median over "
        "stations, p99 and max the worst station's. Transport: the one-way latency each station books for the "
        "peer's states (p99: the worst station's). Missed: the worst station's share of missed ticks, the idle "
        "probe's beside it. Coupled: the least share of time coupled from a station's first coupling (the "
        "router restart's outage included). All coupled: station time from the agreed start until the last "
        "station coupled. Router CPU: mean over the run (sum of the routers), % of one core.",
        "",
    ]
    if (ab := ab_table(sizes)) is not None:
        lines += ["## A/B: one change at a time", "",
                  "Each variant changes one thing against `base` (the command's own settings); the sizes and variants "
                  "ran interleaved, each figure once per repeat (in run order).", "", ab, ""]  # fmt: skip
    for s in sizes:
        lines += [f"## {size_label(s)}", ""]
        if s.get("failed"):
            lines += [f"**FAILED**: {s['failed']}", ""]
        load = s.get("loadavg") or {}
        lines += [f"Load average (1/5/15 min) {load.get('start')} at the start, {load.get('end')} at the end."]
        lines += [f"Daemons ready {_s(s['ready_s'])} s after the first was started; routers "
                  f"{', '.join(f'{k} at {v}' for k, v in s['endpoints'].items())}.", ""]  # fmt: skip
        head = ["pair", "side", "via", "RTT p50/p99/max (us)", "transport p50/p99 (us)", "received / lost / reord / dup",
                "missed ticks", "coupled at (s)", "coupled share", "holds", "CPU %", "RSS MiB", "after router restart: samples / coupled (s)"]  # fmt: skip
        rows = []
        for p in s["pairs"]:
            for side, st in p["stations"].items():
                if "error" in st:
                    rows.append([p["pair"], side, p["route"][side], st["error"], *[""] * 9])
                    continue
                r, t, rr = st["rtt_us"], st["transport_latency_us"], st.get("router_restart") or {}
                rows.append([
                    f"{p['pair']} ({p['session']})", side, p["route"][side],
                    f"{_us(r.get('p50'))}/{_us(r.get('p99'))}/{_us(r.get('max'))}",
                    f"{_us(t.get('p50'))}/{_us(t.get('p99'))}",
                    " / ".join(fmt_number(st[k], 0) for k in ("received", "lost", "reordered", "duplicates")),
                    f"{st['missed_ticks']} ({_pct(st['missed_share'])})", _s(st["first_coupled_s"]),
                    _pct(st["coupled_share_since_first"], 1), fmt_number(st["holds"], 0),
                    fmt_number(st["cpu_percent"], 0), fmt_number(st["rss_max_mb"], 0),
                    f"{_s(rr.get('samples_again_s'))} / {_s(rr.get('coupled_again_s'))}" if rr else "-",
                ])  # fmt: skip
        lines += [markdown_table(head, rows), ""]
        res = [[f"router {k}", fmt_number(v.get("cpu_mean"), 0), fmt_number(v.get("cpu_max"), 0),
                fmt_number(v.get("rss_first_mb"), 1), fmt_number(v.get("rss_last_mb"), 1)] for k, v in s["routers"].items()]  # fmt: skip
        if s["console"]:
            c = s["console"]
            res.append(["console (teleop-status --watch --fleet)", fmt_number(c.get("cpu_mean"), 0),
                        fmt_number(c.get("cpu_max"), 0), fmt_number(c.get("rss_first_mb"), 1), fmt_number(c.get("rss_last_mb"), 1)])  # fmt: skip
        lines += [markdown_table(["process", "CPU % mean", "CPU % max", "RSS first (MiB)", "RSS last (MiB)"], res), ""]
        pl = s["probe"].get("lateness_us") or {}
        lines += [f"Idle probe: {s['probe']['missed_ticks']} missed of {s['probe']['ticks']} ticks "
                  f"({_pct(s['probe']['missed_share'])}), lateness p99 {_us(pl.get('p99'))} us.", ""]  # fmt: skip
        held = [st for p in s["pairs"] for st in p["stations"].values() if (st.get("router_restart") or {}).get("held")]
        for ev in s["router_events"]:
            if not held:
                lines += [f"Router a SIGKILLed at {ev['killed_s']:.2f} s, started again at {ev['spawned_s']:.2f} s: no "
                          "station held (their data does not go through it).", ""]  # fmt: skip
                continue
            lines += [f"Router a SIGKILLed at {ev['killed_s']:.2f} s, started again at {ev['spawned_s']:.2f} s, "
                      f"listening at {ev['ready_s']:.2f} s; {len(held)} station(s) held, each coupled again "
                      f"{_s(s['fleet']['recoupled_after_router_restart_s'])} s later (samples flowing again after "
                      f"{_s(s['fleet']['samples_again_after_router_restart_s'])} s).", ""]  # fmt: skip
        if iso := s.get("isolation"):
            intr = iso["intruder"]
            lines += [f"Isolation: an intruder (a remote with pair 0's key on pair {s['pairs_n'] - 1}'s session) took "
                      f"{fmt_number(intr['states_taken'], 0)} state(s), adopted a peer: {intr['peer_adopted']}, its modes "
                      f"{', '.join(intr['modes'])}; it refused {intr['refused']}. Pair {s['pairs_n'] - 1}'s local refused "
                      f"{iso['victim_local_mac_refusals']} of its messages (MAC) and kept "
                      f"{(iso['victims'].get('local') or {}).get('sessions')} peer session: "
                      f"{'isolated' if iso['ok'] else '**NOT ISOLATED**'}.", ""]  # fmt: skip
        if s["churn_events"]:
            local = s["pairs"][0]["stations"].get("local") or {}
            again = [c.get("coupled_again_s") for c in local.get("churn", [])]
            after_tick = [c.get("coupled_after_first_tick_s") for c in local.get("churn", [])]
            lines += [f"Churn: pair 0's remote SIGKILLed and restarted {len(s['churn_events'])} time(s); pair 0 coupled "
                      f"again {', '.join(_s(a) for a in again)} s after each restart was spawned (its start-up included), "
                      f"{', '.join(_s(a) for a in after_tick)} s after the restarted station's first tick. "
                      f"The other pairs: missed ticks max {_pct(s['fleet']['others_missed_share_max'])}, transport p99 "
                      f"{_us(s['fleet']['others_transport_p99_us'])} us.", ""]  # fmt: skip
    if doc.get("churn_compare"):
        c = doc["churn_compare"]
        lines += ["## Churn against no churn", "", markdown_table(
            ["figure", "no churn", "churn", "bound"],
            [["other pairs' missed ticks (max)", _pct(c["missed_base"]), _pct(c["missed_churn"]), "+0.5 pp"],
             ["other pairs' transport p99 (us)", _us(c["p99_base"]), _us(c["p99_churn"]), "+1000 us"],
             ["churned pair coupled again after the restart was spawned (s, max)", "-", _s(c["recouple_max_s"]), "2 s"],
             ["... after the restarted station's first tick (s, max)", "-", _s(c["recouple_after_first_tick_max_s"]), "2 s"],
             ["router RSS growth (MiB)", _s(c["router_rss_base"]), _s(c["router_rss_churn"]), "5 MB"],
             ["console RSS growth (MiB)", _s(c["console_rss_base"]), _s(c["console_rss_churn"]), "5 MB"]]), ""]  # fmt: skip
    if doc.get("plots"):
        lines += ["## Plots", "", *[f"![{p}]({p})" for p in doc["plots"]], ""]
    return "\n".join(lines)


def churn_compare(base: Mapping[str, Any], churn: Mapping[str, Any]) -> dict[str, Any]:
    """The churn run's figures against the same size without churn."""
    local = churn["pairs"][0]["stations"].get("local") or {}
    again = [c.get("coupled_again_s") for c in local.get("churn", [])]
    after_tick = [c.get("coupled_after_first_tick_s") for c in local.get("churn", [])]
    bf, cf = base["fleet"], churn["fleet"]
    return {"missed_base": bf["others_missed_share_max"], "missed_churn": cf["others_missed_share_max"],
            "p99_base": bf["others_transport_p99_us"], "p99_churn": cf["others_transport_p99_us"],
            "recouple_max_s": _pick(again, "max") if again and None not in again else None, "recouple_s": again,
            "recouple_after_first_tick_max_s": _pick(after_tick, "max") if after_tick and None not in after_tick else None,
            "router_rss_base": bf["router_rss_growth_mb"], "router_rss_churn": cf["router_rss_growth_mb"],
            "console_rss_base": base["console"].get("rss_growth_mb"),
            "console_rss_churn": churn["console"].get("rss_growth_mb")}  # fmt: skip


def write_plots(sizes: Sequence[Mapping[str, Any]], out: Path) -> list[str]:
    """RTT, missed ticks and CPU against N (one line per configuration): the PNG names written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict[str, list[Mapping[str, Any]]] = {}
    for s in sizes:
        p = s["plan"]
        name = (f"{p['routers']} router(s), {p['station_mode']}" + (", low-latency" if p.get("low_latency_router") else "")
                + (", churn" if p.get("churn_every_s") else "") + (f", r{p['repeat']}" if p.get("repeat") else ""))  # fmt: skip
        groups.setdefault(name, []).append(s)
    specs = [
        ("rtt_vs_pairs.png", "clock-link RTT (us)", [("p50", "rtt_p50_us", 1.0), ("p99", "rtt_p99_us", 1.0)]),
        ("missed_vs_pairs.png", "missed ticks (% of deadlines)", [("worst station", "missed_share_max", 100.0)]),
        ("cpu_vs_pairs.png", "CPU (% of one core)", [("routers", "router_cpu_mean", 1.0),
                                                     ("all stations", "stations_cpu_total", 1.0)]),
    ]  # fmt: skip
    written = []
    for name, ylabel, lines in specs:
        fig, ax = plt.subplots(figsize=(6, 4))
        for group, members in groups.items():
            members = sorted(members, key=lambda s: s["pairs_n"])
            n = [s["pairs_n"] for s in members]
            for label, key, scale in lines:
                y = [float("nan") if s["fleet"][key] is None else float(s["fleet"][key]) * scale for s in members]
                ax.plot(n, y, marker="o", label=f"{label}, {group}")
        if name == "missed_vs_pairs.png":
            for group, members in groups.items():
                members = sorted(members, key=lambda s: s["pairs_n"])
                y = [100.0 * (s["probe"]["missed_share"] or 0.0) for s in members]
                ax.plot([s["pairs_n"] for s in members], y, linestyle="--", marker="x", label=f"idle probe, {group}")
        ax.set_xlabel("pairs (N)")
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / name, dpi=100)
        plt.close(fig)
        written.append(name)
    return written
