"""The verdict of a soak: its report's figures against the :class:`~teleop.tools.soak.thresholds.Thresholds` (pure)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from teleop.shared.side import SIDES
from teleop.tools.soak.thresholds import DIRECTIONS, Thresholds


def evaluate(report: Mapping[str, Any], th: Thresholds) -> dict[str, Any]:
    """Judge a report's figures against ``th``. Pure: reads ``report``, returns the verdict.

    Returns:
        ``{"checks": [{name, status (pass | fail | skipped), value, limit, note}, ...],
        "failures": [str, ...], "passed": bool, "machine_quiet": bool | None}``.
        A figure that is missing (None) fails its check, except where the check is skipped.
    """
    checks: list[dict[str, Any]] = []

    def check(name: str, status: str | bool, value: Any, limit: Any, note: str) -> None:
        if not isinstance(status, str):  # a comparison (numpy's bool too)
            status = "pass" if status else "fail"
        checks.append({"name": name, "status": status, "value": value, "limit": limit, "note": note})

    probe = report.get("probe") or {}
    probe_p99 = (probe.get("lateness_us") or {}).get("p99")
    quiet = None if probe_p99 is None else probe_p99 <= th.quiet_probe_p99_us

    # daemons running at all
    failed = (report.get("meta") or {}).get("failed")
    if failed:
        check(f"daemon.{failed['daemon']}", "fail", None, None, failed["reason"])
    for side, code in (report.get("exit_codes") or {}).items():
        if code != 0:
            check(f"daemon.{side}", "fail", code, 0, f"{side} daemon exited with code {code} (see {side}.log)")
    for side in SIDES:
        if (report.get("stations") or {}).get(side, {}).get("error"):
            check(f"daemon.{side}", "fail", None, None, report["stations"][side]["error"])

    # tick lateness p99 vs the probe
    late_p99 = (report.get("lateness_us") or {}).get("p99")
    if probe_p99 is None or late_p99 is None:
        check("lateness_p99", "fail", late_p99, None, "no probe or no daemon lateness figure")
    else:
        limit = th.lateness_p99_ratio * probe_p99
        how = f"{th.lateness_p99_ratio:g} x probe p99 {probe_p99:.0f} us"
        if quiet and th.quiet_lateness_p99_us > limit:
            limit = th.quiet_lateness_p99_us
            how = f"{th.quiet_lateness_p99_us:g} us (probe p99 {probe_p99:.0f} <= {th.quiet_probe_p99_us:g} us: quiet machine)"
        note = f"tick lateness p99 {late_p99:.0f} us (worse station) vs limit {how}"
        check("lateness_p99", late_p99 <= limit, late_p99, limit, note)

    # missed ticks vs the probe
    missed = report.get("missed_fraction")
    probe_missed = probe.get("missed_fraction")
    if missed is None or probe_missed is None:
        check("missed_ticks", "fail", missed, None, "no missed-tick figure from the daemons or the probe")
    else:
        limit = probe_missed + th.missed_excess_fraction
        note = f"missed fraction {missed:.4%} (worse station) vs probe {probe_missed:.4%} + {th.missed_excess_fraction:.2%}"
        check("missed_ticks", missed <= limit, missed, limit, note)

    # loss: receiver-measured vs configured, per direction
    loss = report.get("loss") or {}
    for direction in DIRECTIONS:
        conf = (loss.get("configured") or {}).get(direction)
        meas = ((loss.get("measured") or {}).get("receiver") or {}).get(direction)
        if conf is None or meas is None:
            check(f"loss.{direction}", "fail", meas, conf, f"{direction}: no loss figure")
            continue
        err = abs(meas - conf)
        sd = (loss.get("estimate_sd") or {}).get(direction)
        sd_note = "" if sd is None else f"; sd of the estimate ~{sd:.4f}"
        note = (
            f"{direction}: receiver-measured {meas:.4f} vs configured {conf:.4f} "
            f"(|diff| {err:.4f} <= {th.loss_abs_error:g}{sd_note})"
        )
        check(f"loss.{direction}", err <= th.loss_abs_error, meas, conf, note)

    # transport latency p99: only judged on a quiet machine
    tl = (report.get("transport_latency_us") or {}).get("p99")
    if tl is None:
        check("transport_latency_p99", "fail", None, th.transport_p99_us, "no transport latency figure")
    elif quiet:
        note = f"transport latency p99 {tl:.0f} us (worse direction), machine quiet (probe p99 {probe_p99:.0f} us)"
        check("transport_latency_p99", tl <= th.transport_p99_us, tl, th.transport_p99_us, note)
    else:
        why = "no probe" if probe_p99 is None else f"probe p99 {probe_p99:.0f} us > {th.quiet_probe_p99_us:g} us"
        note = f"transport latency p99 {tl:.0f} us reported, not judged: machine not quiet ({why})"
        check("transport_latency_p99", "skipped", tl, th.transport_p99_us, note)

    # memory growth: judged for runs of at least rss_min_duration_s
    duration = float(report.get("duration_s") or 0.0)
    mem = report.get("memory") or {}
    growth = mem.get("rss_growth_after_warmup_net_mb")
    what = f"after the first {th.rss_warmup_s:g} s, net of the tick-statistics rings"
    if growth is None:  # no per-second samples: the daemons' own start and end figures
        growth = mem.get("rss_growth_net_mb")
        what = "daemon start to end, net of the tick-statistics rings"
    if growth is None:
        check("rss_growth", "fail", None, th.rss_growth_mb, "no memory figure")
    elif duration < th.rss_min_duration_s:
        note = (
            f"RSS growth {growth:.1f} MiB ({what}) reported, not judged: run of {duration:g} s < "
            f"{th.rss_min_duration_s:g} s"
        )
        check("rss_growth", "skipped", growth, th.rss_growth_mb, note)
    else:
        note = f"RSS growth {growth:.2f} MiB (worse station, {what}) < {th.rss_growth_mb:g} MiB"
        check("rss_growth", growth < th.rss_growth_mb, growth, th.rss_growth_mb, note)

    # coordination error
    profile = str(report.get("profile", ""))
    coord = report.get("coordination_error_rad") or {}
    ce, ce_all = coord.get("max_settled", coord.get("max")), coord.get("max")
    bound = th.coordination_bound(profile)
    if ce is None:
        check("coordination_error_max", "fail", None, bound, "no coordination error (traces missing?)")
    else:
        extra = ""
        if "max_settled" in coord:
            extra = (
                f" (while coupled, {coord.get('settle_s', 2.0):g} s clear of holds; over all rows {ce_all:.3f} rad, "
                f"{coord.get('holds', 0)} hold(s))"
            )
        note = f"max |e| {ce:.3f} rad after {th.warmup_s:g} s{extra} vs bound {bound:g} rad for profile {profile!r}"
        check("coordination_error_max", ce <= bound, ce, bound, note)

    failures = [f"{c['name']}: {c['note']}" for c in checks if c["status"] == "fail"]
    return {"checks": checks, "failures": failures, "passed": not failures, "machine_quiet": quiet}
