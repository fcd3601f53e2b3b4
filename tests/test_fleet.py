"""``teleop-fleet --pairs 2`` end to end, real daemons through one real router: each pair coupled,
neither touching the other (an intruder station with pair 0's key on pair 1's session, and forged
states under pair 0's key put on pair 1's state key, all refused and counted), a router SIGKILLed and
restarted after which both pairs couple again, the console naming the router, and the report.
One fleet run (~13 s) shared by every test of the module."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from teleop.shared.core.coupling import CouplingMode
from teleop.shared.protocol.wire import REMOTE, Authenticator, StateMsg, encode_state
from teleop.shared.runtime.keys import read_key_file
from teleop.shared.runtime.transport.interface import state_key
from teleop.shared.runtime.transport.settings import TransportConfig
from teleop.shared.runtime.transport.zenoh_transport import Transport

pytestmark = [pytest.mark.serial, pytest.mark.multiprocess]

DURATION, RESTART_AT, DOWN = 8.0, 4.5, 0.5
FORGED = 200  # states under pair 0's key put on pair 1's remote state key


def wait_for(check: Any, timeout: float, what: str) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if (got := check()) is not None:
            return got
        time.sleep(0.05)
    raise AssertionError(f"no {what} within {timeout:g} s")


def forge_while_running(size: Path) -> int:
    """Once pair 1 coupled: FORGED states under pair 0's key on pair 1's remote state key, through router a."""
    run = wait_for(lambda: json.loads((size / "run.json").read_text()) if (size / "run.json").exists() else None,
                   60, "run.json")  # fmt: skip
    log = size / "pair-1" / "local.log"
    wait_for(lambda: True if log.exists() and "mode coupled" in log.read_text() else None, 30, "coupled pair 1")
    session = run["sessions"][1]
    wrong = Authenticator(read_key_file(size / "pair-0" / "pair.key"), session)  # pair 0's key, pair 1's session
    transport = Transport(TransportConfig(mode="client", connect=(run["endpoints"]["a"],), session=session))
    transport.open()
    try:
        time.sleep(0.3)  # the subscription is known to the router
        pub = transport.publisher(state_key(session, "remote"))
        for seq in range(FORGED):
            t = time.perf_counter() - run["start_at"]
            pub.put(encode_state(StateMsg(REMOTE, 5, 10_000 + seq, t, t, (0.4, 0.4), (0.0, 0.0),
                                          mode=CouplingMode.COUPLED), wrong))  # fmt: skip
            time.sleep(0.002)
    finally:
        transport.close()
    return FORGED


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("fleet") / "out"
    cmd = [sys.executable, "-m", "teleop.tools.fleet", "--pairs", "2", "--duration", str(DURATION),
           "--router-restart-at", str(RESTART_AT), "--router-down", str(DOWN), "--isolation-check", "--out", str(out)]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        sent = forge_while_running(out / "pairs-2")
        text, _ = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
    report = json.loads((out / "report.json").read_text())
    return {"out": out, "code": proc.returncode, "stdout": text, "report": report, "size": report["sizes"][0],
            "sent": sent}  # fmt: skip


def summaries(fleet: dict[str, Any], i: int) -> dict[str, dict[str, Any]]:
    d = fleet["out"] / "pairs-2" / f"pair-{i}"
    return {side: json.loads((d / f"{side}.summary.json").read_text()) for side in ("local", "remote")}


def test_the_run_ends_cleanly_with_its_report(fleet: dict[str, Any]) -> None:
    assert fleet["code"] == 0, fleet["stdout"]
    out = fleet["out"]
    for name in ("report.md", "report.json", "rtt_vs_pairs.png", "missed_vs_pairs.png", "cpu_vs_pairs.png"):
        assert (out / name).stat().st_size > 0, name
    size = fleet["size"]
    assert size["failed"] is None and size["pairs_n"] == 2 and set(size["exit_codes"].values()) == {0}, size[
        "exit_codes"
    ]
    f = size["fleet"]
    assert f["rtt_p50_us"] > 0 and f["rtt_p99_us"] >= f["rtt_p50_us"] and f["transport_p99_us"] > 0, f
    assert f["all_coupled_s"] is not None and f["router_cpu_mean"] is not None, f
    assert size["probe"]["ticks"] > 0 and size["routers"]["a"]["samples"] > 5
    md = (out / "report.md").read_text()
    assert "2 pair(s), 1 router(s), stations as clients" in md and "idle probe" in md and "isolated" in md


def test_two_pairs_each_coupled_neither_touching_the_other(fleet: dict[str, Any]) -> None:
    sessions = [p["session"] for p in fleet["size"]["pairs"]]
    assert len(set(sessions)) == 2
    for i, session in enumerate(sessions):
        s = summaries(fleet, i)
        for side, summary in s.items():
            assert summary["session"] == session
            assert summary["auth"]["peer_adopted"], (i, side)
            assert any(c["new"] == "coupled" for c in summary["mode_changes"]), (i, side, summary["mode_changes"])
            # one peer, the pair's own: never another epoch, never a restart of the peer
            assert summary["link"]["sessions"] == 1 and summary["link"]["new_sessions"] == 0, (i, side, summary["link"])
            assert summary["auth"]["clock"]["rtt_us"]["n"] > 20, summary["auth"]["clock"]
        # every state taken came from its own peer: no more than the peer sent
        assert s["local"]["link"]["received"] <= s["remote"]["ticks"] + 5
        assert s["remote"]["link"]["received"] <= s["local"]["ticks"] + 5


def test_another_pairs_key_never_moves_an_arm(fleet: dict[str, Any]) -> None:
    iso = fleet["size"]["isolation"]
    assert iso is not None and iso["ok"], iso
    victim = summaries(fleet, 1)["local"]
    mac = victim["link"]["rejected_by_reason"].get("mac", 0)
    assert mac >= fleet["sent"] // 2, victim["link"]  # the forged states: refused on their MAC, counted
    assert victim["auth"]["clock"]["rejected_by_reason"].get("mac", 0) > 10  # the intruder's HELLOs
    assert iso["intruder"]["states_taken"] == 0 and "coupled" not in iso["intruder"]["modes"]
    assert summaries(fleet, 0)["local"]["link"]["rejected"] == 0  # pair 0 saw nothing of it


def test_after_a_router_restart_both_pairs_couple_again(fleet: dict[str, Any]) -> None:
    size = fleet["size"]
    (ev,) = size["router_events"]
    assert ev["killed_s"] == pytest.approx(RESTART_AT, abs=0.5) and ev["ready_s"] > ev["killed_s"] + DOWN
    for p in size["pairs"]:
        for side, st in p["stations"].items():
            changes = st["mode_changes"]
            assert any(c["new"] == "holding" and ev["killed_s"] <= c["t"] for c in changes), (p["pair"], side, changes)
            again = st["router_restart"]["coupled_again_s"]
            assert again is not None and again < DURATION - ev["ready_s"], (p["pair"], side, changes)
    assert size["fleet"]["recoupled_after_router_restart_s"] is not None


def test_the_console_shows_one_line_per_pair_with_its_router(fleet: dict[str, Any]) -> None:
    size = fleet["size"]
    endpoint = size["endpoints"]["a"].split("/", 1)[1]
    text = (fleet["out"] / "pairs-2" / "console.log").read_text()
    tables = [t for t in text.split("\n\n") if t.startswith("PAIR")]
    assert len(tables) >= 3, text[-2000:]
    sessions = [p["session"] for p in size["pairs"]]
    full = [t for t in tables if all(s in t for s in sessions)]
    assert full, tables[-1]
    lines = full[-1].splitlines()[:-1]  # the table, then the verification line
    assert len(lines) == 3 and all(f"{endpoint} [" in line for line in lines[1:]), full[-1]
    assert "verified with each session's status key" in text
    assert size["console"]["samples"] > 5
