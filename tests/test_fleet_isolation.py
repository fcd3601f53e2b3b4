"""Pairs kept apart, watched together: every key a station declares is of its own session (no
wildcard); the console takes only the status and liveliness keys of all sessions; the fleet view
puts a holding pair above a coupled one and names the router each goes through. In process (the
in-memory hub and one Zenoh session that connects nowhere): no daemon runs here (tests/test_fleet.py)."""

from __future__ import annotations

import zlib
from typing import Any

import pytest
from teleop.shared.core.operator_input import OperatorInputParams, SetpointGate
from teleop.shared.model.arm import REMOTE_ARM
from teleop.shared.protocol.wire import Agreement, Authenticator, derive_key, seal
from teleop.shared.runtime.station_transport import StationTransport
from teleop.shared.runtime.status import (
    STATUS_FIELDS,
    StatusBoard,
    encode_status,
    fleet_table,
    pair_rows,
)
from teleop.shared.runtime.transport.interface import operator_key, status_key
from teleop.shared.runtime.transport.memory import MemoryHub, MemoryTransport
from teleop.shared.runtime.transport.settings import TransportConfig
from teleop.shared.runtime.transport.zenoh_transport import Transport
from teleop.tools.status import Listener

KEY = bytes(range(32))
AGREE = Agreement(b"s" * 8, b"h" * 8, b"l" * 8, 2, 1000.0, None)


class RecordingTransport(MemoryTransport):
    """The in-memory transport, booking every key expression declared on it (what, key)."""

    def __init__(self, hub: MemoryHub) -> None:
        super().__init__(hub)
        self.declared: list[tuple[str, str]] = []

    def publisher(self, key: str, **kw: Any) -> Any:
        self.declared.append(("publisher", key))
        return super().publisher(key, **kw)

    def subscribe(self, key: str, capacity: int = 256) -> Any:
        self.declared.append(("subscribe", key))
        return super().subscribe(key, capacity)

    def subscriber(self, key: str, capacity: int = 256) -> Any:
        self.declared.append(("subscriber", key))
        return super().subscriber(key, capacity)

    def declare_token(self, key: str) -> Any:
        self.declared.append(("token", key))
        return super().declare_token(key)

    def watch_liveliness(self, key: str, **kw: Any) -> Any:
        self.declared.append(("liveliness", key))
        return super().watch_liveliness(key, **kw)


@pytest.mark.parametrize("side", ["local", "remote"])
def test_a_station_declares_only_keys_of_its_own_session(side: str) -> None:
    session = "lab-7"
    transport = RecordingTransport(MemoryHub())
    gate = None
    if side == "local":  # the local station with an external operator declares the most
        gate = SetpointGate(OperatorInputParams("zenoh"), {"remote": REMOTE_ARM, "local": REMOTE_ARM},
                            auth=Authenticator(derive_key(KEY, "operator"), session),
                            key_expr=operator_key(session, "setpoint"), q0=(1.1, 0.9))  # fmt: skip
    net = StationTransport(transport, session=session, side=side, base=lambda: 0.0, epoch=7, clock_sync_hz=20.0,
                           inbox_capacity=64, auth=Authenticator(KEY, session), agreement=AGREE, operator=gate)  # fmt: skip
    net.open()
    try:
        kinds = {what for what, _ in transport.declared}
        assert {"publisher", "subscriber", "token", "liveliness"} <= kinds, transport.declared
        for what, key in transport.declared:
            assert key.startswith(f"teleop/{session}/"), (what, key)
            assert not set(key) & set("*$?#"), (what, key)  # no wildcard: not another session's, not '**'
    finally:
        net.close()


def test_the_console_takes_status_and_liveliness_of_every_session_and_no_data() -> None:
    transport = Transport(TransportConfig(mode="peer"))  # connects nowhere, listens nowhere
    transport.open()
    try:
        listener = Listener(transport, None)
        subs = [str(s.key_expr) for s in listener._subs]
        watches = [w.key for w in listener._watches]
        assert subs == ["teleop/*/*/status"] and watches == ["teleop/*/*/alive"], (subs, watches)
    finally:
        transport.close()


def record(
    session: str, side: str, mode: str, *, uptime: float, router: str = "1a2b3c4d5e6f", **kw: Any
) -> dict[str, Any]:
    rec: dict[str, Any] = dict.fromkeys(STATUS_FIELDS)
    rec |= {"v": 2, "side": side, "session": session, "epoch": f"{zlib.crc32(f'{session}/{side}'.encode()):016x}",
            "mode": mode, "t": uptime, "uptime_s": uptime, "rate_hz": 1000.0, "missed_ticks": 0, "holds": 0,
            "latency_p50_us": 200.0, "latency_p99_us": 600.0, "loss": 0.0, "scenario": "paper-law2", "dof": 2,
            "via": {"routers": [router], "connect": ["tcp/127.0.0.1:7448"]}} | kw  # fmt: skip
    return rec


def board_with(*records: dict[str, Any]) -> StatusBoard:
    """A board verifying each session's records with its own status key, fed sealed records."""
    keys = {
        s: derive_key(derive_key(bytes([i]) * 32, "operator"), "status")
        for i, s in enumerate(("a-ok", "b-held", "c-slow", "d-missed"))
    }
    board = StatusBoard(session_keys=keys)
    for rec in records:
        key = status_key(rec["session"], rec["side"])
        payload = seal(encode_status(rec), Authenticator(keys[rec["session"]], rec["session"]), key)
        assert board.offer(key, payload, 0.0)
    board.set_alive(f"teleop/{r['session']}/{r['side']}/alive" for r in records)
    # a record of a session the console has no key for is dropped and counted
    stranger = record("x-unknown", "local", "coupled", uptime=1.0)
    assert not board.offer(status_key("x-unknown", "local"), encode_status(stranger), 0.0)
    assert board.rejected == {"unknown_session": 1}
    return board


def test_the_fleet_view_puts_the_pairs_in_trouble_first_and_names_their_router() -> None:
    board = board_with(
        record("a-ok", "local", "coupled", uptime=5.0), record("a-ok", "remote", "coupled", uptime=5.0),
        record("b-held", "local", "holding", uptime=5.0, holds=1), record("b-held", "remote", "coupled", uptime=5.0),
        record("c-slow", "local", "coupled", uptime=5.0, latency_p99_us=4500.0),
        record("c-slow", "remote", "coupled", uptime=5.0),
        record("d-missed", "local", "coupled", uptime=5.0),
        record("d-missed", "remote", "coupled", uptime=5.0, missed_ticks=3, router="99aa88bb77cc"),
    )  # fmt: skip
    pairs = pair_rows(board.rows(0.5), latency_threshold_us=2000.0)
    assert [p["session"] for p in pairs] == ["b-held", "d-missed", "c-slow", "a-ok"]
    assert pairs[0]["trouble"] == ["local holding"] and pairs[-1]["trouble"] == []
    table = fleet_table(pairs).splitlines()
    assert len(table) == 5 and table[0].startswith("PAIR")  # one line per pair, not per station
    assert table[1].startswith("b-held") and "holding/coupled" in table[1] and "127.0.0.1:7448 [1a2b3c4d]" in table[1]
    assert "L 127.0.0.1:7448 [1a2b3c4d] | R 127.0.0.1:7448 [99aa88bb]" in table[2]  # sides through two routers
    assert "remote missed 3" in table[2] and "local net p99 4500 us" in table[3] and table[4].endswith("ok")


def test_a_pair_with_a_side_gone_is_in_trouble() -> None:
    board = board_with(record("a-ok", "local", "coupled", uptime=5.0), record("b-held", "local", "coupled", uptime=5.0),
                       record("b-held", "remote", "coupled", uptime=5.0))  # fmt: skip
    pairs = pair_rows(board.rows(0.5))
    assert [p["session"] for p in pairs] == ["a-ok", "b-held"] and pairs[0]["trouble"] == ["remote gone"]
