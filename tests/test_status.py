"""Live status: mode-change lines, status lines, the status record, and teleop-status's board."""

from __future__ import annotations

import io
import json
from typing import Any

import pytest
from teleop.local_station.station import LocalStation
from teleop.remote_station.station import RemoteStation
from teleop.shared.protocol.wire import Authenticator, seal
from teleop.shared.runtime.daemon import StationDaemon
from teleop.shared.runtime.status import (
    STATUS_FIELDS,
    Console,
    ModeChange,
    StatusBoard,
    StatusError,
    decode_status,
    encode_status,
    is_status_line,
    mode_change_line,
    parse_mode_change_line,
    parse_status_line,
    status_line,
    status_table,
)
from teleop.shared.runtime.transport.interface import status_key

SESSION = "live"


def test_mode_and_status_lines_read_back() -> None:
    ev = ModeChange(12.3456, "coupled", "holding", "timeout", 0x5C1E9A20DEADBEEF)
    line = mode_change_line("teleop-local", ev, "remote")
    assert line == ("teleop-local: mode holding (was coupled) at 12.346 s: timeout, no fresh sample within "
                    "link_timeout; remote epoch 5c1e9a20deadbeef")  # fmt: skip
    back = parse_mode_change_line(line)
    assert (
        back is not None
        and back["new"] == "holding"
        and back["old"] == "coupled"
        and back["peer_epoch"] == ev.peer_epoch
    )
    first = mode_change_line(
        "teleop-remote", ModeChange(0.0, None, "waiting", "no sample from the peer yet", None), "local"
    )
    assert parse_mode_change_line(first)["old"] is None and first.endswith("local epoch -")
    figures = {"mode": "coupled", "t": 3.04, "rate_hz": 999.7, "lateness_p99_us": 95.2, "latency_p50_us": 210.0,
               "latency_p99_us": 880.4, "loss": 0.05, "error_rad": 0.00412, "holds": 1}  # fmt: skip
    sl = status_line("teleop-local", figures)
    assert (
        sl
        == "teleop-local: status 3.0 s coupled 1000 Hz late p99 95 us net 210/880 us loss 5.00% |e| 0.0041 rad holds 1"
    )
    parsed = parse_status_line(sl)
    assert parsed is not None and parsed["mode"] == "coupled" and parsed["loss"] == pytest.approx(0.05)
    blank = status_line("teleop-local", {"mode": "waiting", "t": 0.5, "holds": 0})
    assert parse_status_line(blank)["rate_hz"] is None
    assert all(is_status_line(x) for x in (line, first, sl, "teleop-local: realtime tick SCHED_OTHER on CPU 0-1"))
    assert not is_status_line("teleop-local: cannot listen on tcp/127.0.0.1:7447: address already in use")


def record(**changes: Any) -> dict[str, Any]:
    rec = dict.fromkeys(STATUS_FIELDS) | {"v": 2, "side": "local", "session": "a", "mode": "coupled", "epoch": "00ff",
                                          "uptime_s": 1.0}  # fmt: skip
    return rec | changes


def test_status_records_are_checked_and_the_board_refuses_impostors() -> None:
    assert decode_status(encode_status(record()))["mode"] == "coupled"
    for payload, why in ((b"\xff", "not JSON"), (b"[1]", "not a JSON object"), (b"{}", "missing v"),
                         (encode_status(record(v=1)), "version"), (encode_status(record(side="x")), "side"),
                         (b"{" + b" " * 5000 + b"}", "too long")):  # fmt: skip
        with pytest.raises(StatusError, match=why):
            decode_status(payload)
    board = StatusBoard()  # no status key: every record taken unverified (its seal stripped)
    sealed = seal(encode_status(record()), Authenticator(bytes(32), "a"), status_key("a", "local"))
    assert board.offer(status_key("a", "local"), sealed, 10.0) and not board.verified
    assert not board.offer(status_key("a", "remote"), sealed, 10.0)  # a local's record on the remote's key
    assert not board.offer(status_key("a", "remote"), b"garbage" + bytes(16), 10.0)
    assert board.rejected == {"record": 1, "not": 1}
    board.set_alive(["teleop/a/local/alive", "teleop/b/remote/alive"])
    rows = board.rows(11.0)
    assert [(r["session"], r["side"], r["alive"]) for r in rows] == [("a", "local", True), ("b", "remote", True)]
    assert rows[0]["age_s"] == 1.0 and not rows[0]["stale"] and rows[1]["stale"] and rows[1]["age_s"] is None
    assert board.rows(20.0)[0]["stale"]
    assert [r["session"] for r in board.rows(11.0, session="b")] == ["b"]
    table = status_table(rows)
    assert table.splitlines()[0].startswith("SESSION") and "no status" in table and "coupled" in table


def station(stations: Any, cls: Any, *, duration: float) -> tuple[StationDaemon, io.StringIO]:
    out = io.StringIO()
    d = stations.daemon(cls, duration=duration, status_every=0.5, console=Console(out, io.StringIO(), tty=False))
    return d, out


@pytest.fixture(scope="module")
def pair_then_remote_stops(memory_stations: Any) -> dict[str, Any]:
    """paper-law2 over the memory hub: the remote runs 2.2 s, the local 3.2 s (so it sees the
    remote go); a listener on the hub keeps every status record."""
    stations = memory_stations(session=SESSION)
    local, out_l = station(stations, LocalStation, duration=3.2)
    remote, out_r = station(stations, RemoteStation, duration=2.2)
    spy = stations.spy("status-listener")
    inbox = spy.subscribe(f"teleop/{SESSION}/*/status", capacity=1000)
    s_local, s_remote = stations.run(local, remote)
    records = [json.loads(p[:-16]) for p in inbox.drain()]  # each sealed (its 16-byte tag last)
    spy.close()
    return {
        "local": (local, s_local, out_l.getvalue()),
        "remote": (remote, s_remote, out_r.getvalue()),
        "records": records,
    }


@pytest.mark.serial
def test_each_mode_change_is_one_line_with_reason_and_peer_epoch(pair_then_remote_stops: dict[str, Any]) -> None:
    local, s_local, text = pair_then_remote_stops["local"]
    remote, s_remote, _ = pair_then_remote_stops["remote"]
    assert s_local["exit_code"] == 0 and s_remote["exit_code"] == 0
    changes = [c for c in (parse_mode_change_line(line) for line in text.splitlines()) if c is not None]
    modes = [c["new"] for c in changes]
    assert modes[:3] == ["waiting", "ramping", "coupled"], text
    # held when the remote went (the last change); a stall of this loaded VM may add a hold and
    # its recovery before it, each a line with its own reason
    gone = changes[-1]
    assert gone["new"] == "holding" and gone["reason"].split(",")[0] in ("peer_dead", "timeout"), text
    assert all(c["reason"].split(",")[0] in ("stall", "timeout", "peer_hold", "fresh samples", "ramp done")
               for c in changes[3:-1]), text  # fmt: skip
    assert all(c["peer_epoch"] == remote.epoch for c in changes[1:])  # the remote's epoch, read from its samples
    assert changes[0]["peer_epoch"] is None and changes[2]["reason"] == "ramp done"
    assert (
        0.5 < changes[2]["t"] < gone["t"] and 2.1 < gone["t"] < 2.5
    )  # coupled after the 0.5 s delay; held when it went
    assert [m["new"] for m in s_local["mode_changes"]] == modes  # the summary keeps them too
    status = [p for p in (parse_status_line(line) for line in text.splitlines()) if p is not None]
    assert len(status) >= 4 and {"coupled", "holding"} <= {p["mode"] for p in status}
    coupled = [p for p in status if p["mode"] == "coupled" and p["rate_hz"] is not None]
    assert coupled and all(0 < p["rate_hz"] <= 1010 for p in coupled)  # ticks run per s: never above the grid
    assert any(p["latency_p50_us"] is not None and p["error_rad"] is not None for p in coupled)


@pytest.mark.serial
def test_both_stations_publish_a_status_record_every_second(pair_then_remote_stops: dict[str, Any]) -> None:
    local, s_local, _ = pair_then_remote_stops["local"]
    remote, _, _ = pair_then_remote_stops["remote"]
    records = pair_then_remote_stops["records"]
    by_side = {side: [r for r in records if r["side"] == side] for side in ("local", "remote")}
    assert 2 <= len(by_side["local"]) <= 4 and 1 <= len(by_side["remote"]) <= 3, [(r["side"], r["t"]) for r in records]
    for side, d in (("local", local), ("remote", remote)):
        for r in by_side[side]:
            decode_status(encode_status(r))  # every field there
            assert r["session"] == SESSION and r["epoch"] == f"{d.epoch:016x}" and r["scenario"] == "paper-law2"
            assert r["dof"] == 2 and r["uptime_s"] > 0
    last = by_side["local"][-1]
    assert last["mode"] == "holding" and last["holds"] >= 1 and last["peer_epoch"] == f"{remote.epoch:016x}"
    # a record's rate is the ticks run over the second before it (none in the first record): never above the grid
    assert all(0 < r["rate_hz"] <= 1010 for r in records if r["rate_hz"] is not None)
    assert any(r["mode"] == "coupled" and r["latency_p50_us"] is not None for r in records)
    assert s_local["status_published"] == len(by_side["local"])
