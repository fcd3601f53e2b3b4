"""Issue 25's acceptance over real Zenoh: both daemons as processes, and key-less floods of 20 000
messages a second in all, from 2 and then from 4 Zenoh sessions, on the state key and on the clock
key, one after the other in ONE pair run (a module fixture: ~20 s in all). The station never couples
on a sample older than ``max_sample_age`` beyond its delay, no reflex latches, the pair couples again
after each flood (how long it took is printed, not asserted), and the summary says what was refused
and dropped. The figures of the same floods, run by run: ``python -m teleop.tools.bench.flood --matrix``."""

from __future__ import annotations

import json
import random
from pathlib import Path
from typing import Any

import pytest
from teleop.shared.core.trace import load_trace
from teleop.shared.runtime.transport.interface import clock_key, state_key
from teleop.tools.bench.flood import Flood, forged_pool, window_figures
from teleop.tools.demo import build_parser as demo_parser
from teleop.tools.pair import start_pair, stop_process

pytestmark = [pytest.mark.multiprocess, pytest.mark.serial]

TOTAL = 20_000.0
# (key, sessions, from, to): scenario time (s); 1.5 s apart, for the pair to re-arm (~0.4 s) between
FLOODS = (("state", 2, 1.5, 3.0), ("clock", 2, 4.5, 6.0), ("state", 4, 7.5, 9.0), ("clock", 4, 10.5, 12.0))
DURATION = 14.5  # s: the last flood may start up to 1.5 s late (its sessions open under load) and still re-arm


@pytest.fixture(scope="module")
def flooded(tmp_path_factory: pytest.TempPathFactory, free_port: Any) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("flood")
    port = free_port(2)
    session = f"flood{port}"
    args = demo_parser().parse_args(["--scenario", "paper-law2", "--duration", str(DURATION), "--viewer", "none",
                                     "--out", str(out), "--port", str(port), "--session", session])  # fmt: skip
    local, remote, start_at = start_pair(args)
    sent: list[int] = []
    flooded_windows: list[tuple[float, float]] = []  # scenario time (s), as flooded
    try:
        rng = random.Random(25)
        pools = {kind: forged_pool(kind, session, rng) for kind in ("state", "clock")}
        for kind, n, t0, t1 in FLOODS:  # each flood's sessions open in the gap before its window
            key = (state_key if kind == "state" else clock_key)(session, "local")
            flood = Flood(key, pools[kind], TOTAL, n, port=port, session=session)
            sent.append(flood.start(start_at + t0, start_at + t1).join())
            flooded_windows.append((flood.window[0] - start_at, flood.window[1] - start_at))  # later if it was late
        codes = {side: stop_process(p, start_at + DURATION + 20) for side, p in (("local", local), ("remote", remote))}
    finally:
        for p in (local, remote):
            if p.poll() is None:
                p.kill()
    summaries = {side: json.loads((out / f"{side}.summary.json").read_text()) for side in ("local", "remote")}
    traces = {side: load_trace(out / f"{side}.npz") for side in ("local", "remote")}
    windows = [{side: window_figures(traces[side], side, t0, t1) for side in traces} for t0, t1 in flooded_windows]
    print(json.dumps({"sent": sent, "codes": codes, "windows": windows,
                      "age_guard": summaries["remote"]["link"]["age_guard"],
                      "receivers": summaries["remote"]["link"]["receivers"]}))  # fmt: skip
    return {
        "out": Path(out),
        "sent": sent,
        "codes": codes,
        "s": summaries,
        "windows": windows,
        "flooded_windows": flooded_windows,
    }


def test_the_floods_ran_and_both_daemons_ended_cleanly(flooded: dict[str, Any]) -> None:
    for (_, n, t0, t1), sent in zip(FLOODS, flooded["sent"], strict=True):
        print(f"flood from {n} sessions: {sent / (t1 - t0):.0f} msg/s")
        assert sent >= 0.6 * TOTAL * (t1 - t0), (n, sent)  # ~20 000/s (less only if this VM starves the flooders)
    # a flood whose sessions opened late floods later, for as long; the run must still see it end and re-arm
    assert all(t1 <= DURATION - 1.0 for _, t1 in flooded["flooded_windows"]), flooded["flooded_windows"]
    assert flooded["codes"] == {"local": 0, "remote": 0}
    for side, s in flooded["s"].items():
        assert s["exit_code"] == 0 and s["failures"] == [], (side, s["failures"])


def test_no_sample_older_than_max_sample_age_beyond_its_delay_was_used(flooded: dict[str, Any]) -> None:
    for side, s in flooded["s"].items():
        guard = s["link"]["age_guard"]
        assert guard["max_sample_age_s"] == 0.1 and guard["admitted"] > 0, (side, guard)
        assert guard["max_admitted_age_ms"] <= 100.0, (side, guard)


def test_no_reflex_latched_and_nothing_forged_was_used(flooded: dict[str, Any]) -> None:
    for side, s in flooded["s"].items():
        safety = s["coupling"]["safety"]
        assert not safety["latched"] and not any(safety["trips"].values()), (side, safety)
        assert s["coupling"]["implausible"] == 0 and s["link"]["sessions"] == 1, (side, s["coupling"])


def test_the_pair_couples_again_after_every_flood(flooded: dict[str, Any]) -> None:
    for (kind, n, _, _), window in zip(FLOODS, flooded["windows"], strict=True):
        for side, w in window.items():
            print(f"{kind} x {n}: {side} coupled {w['coupled_share']:.1%} of the flood, "
                  f"coupled again {w['recoupled_after_s']} s after it")  # fmt: skip
            assert w["recoupled_after_s"] is not None, (kind, n, side, w)


def test_the_summary_says_what_was_refused_and_dropped(flooded: dict[str, Any]) -> None:
    remote = flooded["s"]["remote"]
    link = remote["link"]
    on_state = sum(sent for (kind, *_), sent in zip(FLOODS, flooded["sent"], strict=True) if kind == "state")
    on_clock = sum(flooded["sent"]) - on_state
    rx = link["receivers"]
    for key, sent in (("state", on_state), ("clock", on_clock)):
        counts = rx[key]
        assert {"arrived", "ring_dropped", "shed", "errors"} <= set(counts) and counts["errors"] == 0, counts
        assert counts["arrived"] >= 0.5 * sent, (key, counts, sent)  # the flooders' own publishers drop some
    # every forged message that arrived was refused on the MAC, or dropped by the ring or the budget,
    # counted: what is left is the genuine traffic (~1000 states, ~60 clock messages a second), and what
    # arrived after the tick's last drain (the polled ring's pending: arrived, never screened nor used)
    s = rx["state"]
    refused = link["rejected_by_reason"].get("mac", 0) + s["ring_dropped"] + s["shed"]
    assert refused + s["authenticated"] + s["pending"] == s["arrived"], (link["rejected_by_reason"], s)
    c = rx["clock"]
    clock_refused = remote["auth"]["clock"]["rejected_by_reason"].get("mac", 0) + c["ring_dropped"] + c["shed"]
    assert 0 <= c["arrived"] - clock_refused <= 100 * DURATION, (remote["auth"]["clock"], c)
