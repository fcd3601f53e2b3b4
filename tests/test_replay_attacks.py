"""Issue 25, items 4 and 5, over real Zenoh sessions: two runs of the pair under one key and one
session. The first (500 Hz) is recorded by a listener; into the second (1 kHz, the local driven by
an external operator) a third Zenoh session replays the first run's HELLOs and states, forges and
far-futures set-points beside a genuine signed operator, and forges status records that a
``teleop-status`` given the status key reads. One run of each for every assertion here.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from teleop.shared.core.operator_input import encode_setpoint
from teleop.shared.core.trace import load_trace
from teleop.shared.protocol.wire import Authenticator, derive_key, seal
from teleop.shared.runtime.keys import read_key_file, write_key_file
from teleop.shared.runtime.status import STATUS_FIELDS, encode_status
from teleop.shared.runtime.transport.interface import clock_key, operator_key, state_key, status_key
from teleop.shared.side import SIDES

pytestmark = [pytest.mark.serial, pytest.mark.multiprocess]

FORGED_Q = (2.5, -1.0)  # rad: where a forged set-point would pull the master
FUTURE_Q = (-1.0, 2.0)  # rad: where a signed far-future one would


def pair_run(out: Path, port: int, session: str, key: Path, duration: float, extra_local: list[str],
             extra_remote: list[str]) -> tuple[Any, Any, float, Any]:  # fmt: skip
    """Start both daemons (teleop-demo's way) under ``key``; returns (local, remote, start_at, zenoh peer)."""
    from teleop.shared.runtime.transport.settings import TransportConfig
    from teleop.shared.runtime.transport.zenoh_transport import Transport
    from teleop.tools.demo import build_parser
    from teleop.tools.pair import start_pair

    args = build_parser().parse_args(["--scenario", "paper-law2", "--duration", str(duration), "--viewer", "none",
                                      "--out", str(out), "--port", str(port), "--session", session])  # fmt: skip
    flags = ["--key-file", str(key)]
    local, remote, start_at = start_pair(args, extra_local=[*flags, *extra_local], extra_remote=[*flags, *extra_remote])
    peer = Transport(TransportConfig(connect=(f"tcp/127.0.0.1:{port}",), listen=(f"tcp/127.0.0.1:{port + 1}",),
                                     session=session))  # fmt: skip
    peer.open()
    return local, remote, start_at, peer


def finish(procs: dict[str, Any], deadline: float) -> dict[str, int]:
    from teleop.tools.pair import stop_process

    return {side: stop_process(p, deadline) for side, p in procs.items()}


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory, free_port: Any) -> dict[str, Any]:
    base = tmp_path_factory.mktemp("replay")
    key = write_key_file(base / "pair.key")
    pair_key = read_key_file(key)
    port = free_port()
    session = f"replay{port}"
    # -- run 1: 500 Hz, recorded --------------------------------------------------------------
    out1 = base / "run1"
    local, remote, start_at, peer = pair_run(out1, port, session, key, 2.0, ["--rate", "500"], ["--rate", "500"])
    try:
        subs = {(kind, side): peer.subscribe(k(session, side), capacity=100_000)
                for kind, k in (("clock", clock_key), ("state", state_key)) for side in SIDES}  # fmt: skip
        codes1 = finish({"local": local, "remote": remote}, start_at + 2.0 + 15)
        recorded = {what: sub.drain() for what, sub in subs.items()}
    finally:
        peer.close()
    # -- run 2: 1 kHz, the local driven from outside; replays, forgeries, a status console ----
    out2 = base / "run2"
    run_s = 4.0
    local, remote, start_at, peer = pair_run(out2, port, session, key, run_s, ["--operator", "zenoh"], [])
    op_auth = Authenticator(pair_key, session).derived("operator")
    wrong = Authenticator(bytes(32), session).derived("operator")
    status_file = write_key_file(base / "status.key", derive_key(derive_key(pair_key, "operator"), "status"))
    sent: dict[str, int] = {}
    genuine: list[tuple[float, float]] = []
    console: dict[str, Any] = {}
    try:
        sp_key = operator_key(session, "setpoint")
        pub_sp = peer.publisher(sp_key)
        pub_clock = {side: peer.publisher(clock_key(session, side)) for side in SIDES}
        pub_state = {side: peer.publisher(state_key(session, side)) for side in SIDES}
        pub_status = peer.publisher(status_key(session, "local"))

        def put(kind: str, pub: Any, data: bytes) -> None:
            pub.put(data)
            sent[kind] = sent.get(kind, 0) + 1

        def status_console() -> None:
            time.sleep(max(0.0, start_at + 0.8 - time.perf_counter()))
            cmd = [sys.executable, "-m", "teleop.tools.status", "--connect", f"tcp/127.0.0.1:{port}", "--session",
                   session, "--key-file", str(status_file), "--wait", "2.0", "--json"]  # fmt: skip
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
            console.update(code=done.returncode, out=done.stdout, err=done.stderr)

        thread = threading.Thread(target=status_console, daemon=True)
        thread.start()
        forged_rec = dict.fromkeys(STATUS_FIELDS) | {"v": 2, "side": "local", "session": session, "mode": "FORGED",
                                                      "epoch": "00"}  # fmt: skip
        time.sleep(max(0.0, start_at + 0.3 - time.perf_counter()))
        hellos = {side: recorded[("clock", side)] for side in SIDES}
        states = {side: recorded[("state", side)][::4] for side in SIDES}
        k = 0
        while (now := time.perf_counter()) < start_at + 3.0:  # 100 Hz: operator, forgeries, replays
            k += 1
            wall = time.time()
            q = (0.6 + 0.2 * math.sin(0.5 * (now - start_at)), 1.0)
            put("genuine", pub_sp, seal(encode_setpoint(wall, q=q, seq=k), op_auth, sp_key))
            genuine.append(q)
            put("forged_far_future", pub_sp, seal(encode_setpoint(1.7e308, q=FORGED_Q), wrong, sp_key))
            put("unsigned", pub_sp, encode_setpoint(wall + 1e-6, q=FORGED_Q))
            put("signed_far_future", pub_sp, seal(encode_setpoint(wall + 1e6, q=FUTURE_Q), op_auth, sp_key))
            if k % 5 == 0:
                put("forged_status", pub_status, seal(encode_status(forged_rec), wrong, status_key(session, "local")))
            for side in SIDES:  # the first run's messages, on the keys they came on, round and round
                if hellos[side]:
                    put(f"replayed_clock_{side}", pub_clock[side], hellos[side][k % len(hellos[side])])
                for data in states[side][(k * 5) % max(1, len(states[side])) :][:5]:
                    put(f"replayed_state_{side}", pub_state[side], data)
            time.sleep(max(0.0, 0.01 - (time.perf_counter() - now)))
        codes2 = finish({"local": local, "remote": remote}, start_at + run_s + 15)
        thread.join(timeout=30)
    finally:
        peer.close()
    summaries = {side: json.loads((out2 / f"{side}.summary.json").read_text()) for side in SIDES}
    first = {side: json.loads((out1 / f"{side}.summary.json").read_text()) for side in SIDES}
    return {"codes1": codes1, "codes2": codes2, "recorded": recorded, "sent": sent, "genuine": genuine,
            "summaries": summaries, "first": first, "console": console, "out2": out2, "start_at": start_at}  # fmt: skip


def test_both_runs_ran_and_the_replayed_run_exits_0_agreeing(runs: dict[str, Any]) -> None:
    assert runs["codes1"] == {"local": 0, "remote": 0} and runs["codes2"] == {"local": 0, "remote": 0}
    rec = runs["recorded"]
    assert all(len(rec[("clock", side)]) > 20 and len(rec[("state", side)]) > 200 for side in SIDES), {
        k: len(v) for k, v in rec.items()
    }
    for side in SIDES:
        s = runs["summaries"][side]
        assert s["agreement"]["ok"] is True and s["agreement"]["mismatch"] == [] and s["failures"] == [], s["failures"]
        assert s["auth"]["handshake"]["adopted"] == 1 and s["coupling"]["mode"] == "coupled"
        assert runs["sent"][f"replayed_clock_{side}"] > 100


def test_replayed_hellos_of_the_earlier_run_change_nothing_and_get_almost_no_answer(runs: dict[str, Any]) -> None:
    for side in SIDES:
        hs = runs["summaries"][side]["auth"]["handshake"]
        # the first run's HELLOs: older than this process (dropped unanswered), or not echoing our
        # nonce (no agreement effect, one answer per epoch at most); a replay of one already seen: replayed
        ignored = hs["old"] + hs["unproven"] + hs["replayed"] + hs["stale"]
        assert ignored >= 50 and hs["old"] > 0, hs
        assert hs["replies"] <= 4 and hs["disagree"] == 0, hs  # before: 232 replies, and "disagrees on rate"
    print(json.dumps({side: runs["summaries"][side]["auth"]["handshake"] for side in SIDES}))


def test_states_recorded_in_the_earlier_run_fail_the_mac_under_the_per_run_key(runs: dict[str, Any]) -> None:
    for side, peer in (("local", "remote"), ("remote", "local")):
        link = runs["summaries"][side]["link"]
        replayed = runs["sent"][f"replayed_state_{peer}"]
        mac = link["rejected_by_reason"].get("mac", 0)
        assert replayed // 2 <= mac <= replayed, (mac, replayed, link)  # over loopback most arrive
        assert link["duplicates"] == 0 and link["suspicious"] == 0, link
    # the clock exchange too: the old PINGs and PONGs fail the MAC (the HELLOs pass it: the pair key)
    first_epochs = {runs["first"][side]["epoch"] for side in SIDES}
    assert not first_epochs & {runs["summaries"][side]["epoch"] for side in SIDES}


def test_forged_and_far_future_setpoints_never_move_the_master_nor_lock_out_the_operator(runs: dict[str, Any]) -> None:
    op = runs["summaries"]["local"]["operator"]
    sent = runs["sent"]
    by = op["rejected_by_reason"]
    assert by.get("mac", 0) >= 0.8 * (sent["forged_far_future"] + sent["unsigned"]), (by, sent)
    assert by.get("t_window", 0) >= 0.8 * sent["signed_far_future"], (by, sent)
    assert op["accepted"] >= 0.8 * sent["genuine"] and op["out_of_order"] <= 5, (op, sent)
    trace = load_trace(runs["out2"] / "local.npz")
    sp = trace["setpoint"]
    sp = sp[~np.isnan(sp[:, 0])]
    assert len(sp) > 1000
    genuine = np.array(runs["genuine"])
    near = np.min(np.linalg.norm(sp[:, None, :] - genuine[None, ::3, :], axis=2), axis=1)
    assert near.max() < 0.01, near.max()  # every set-point the master followed was the genuine operator's
    assert np.min(np.linalg.norm(sp - FORGED_Q, axis=1)) > 1.0 and np.min(np.linalg.norm(sp - FUTURE_Q, axis=1)) > 1.0
    print(json.dumps({"operator": {k: op[k] for k in ("received", "accepted", "out_of_order", "rejected_by_reason")},
                      "sent": sent}))  # fmt: skip


def test_a_forged_status_record_is_dropped_and_counted_by_teleop_status(runs: dict[str, Any]) -> None:
    console = runs["console"]
    assert console.get("code") == 0, console
    doc = json.loads(console["out"])
    assert doc["verified"] is True and doc["rejected"].get("mac", 0) >= 3, doc["rejected"]
    sides = {row["side"]: row for row in doc["stations"]}
    assert set(sides) == {"local", "remote"} and all(row.get("mode") != "FORGED" for row in sides.values()), sides
    assert all(row.get("mode") is not None for row in sides.values())  # the genuine records passed


def test_operator_zenoh_refuses_to_start_without_a_key_or_mtls() -> None:
    cmd = [sys.executable, "-m", "teleop.local_station", "--operator", "zenoh", "--insecure", "--duration", "1"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert done.returncode == 2 and len(lines) == 1, done.stderr
    assert "--operator zenoh needs the pair key" in lines[-1] and "mutual TLS" in lines[-1], lines
