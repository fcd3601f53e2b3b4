"""The session handshake, the agreement and the clock exchange, sans-I/O (teleop.shared.protocol.handshake).

Messages go through the real wire (encode, screen, decode under a pair key) between two
:class:`Handshake` objects, and a hostile third party replays, reflects and forges them.
"""

from __future__ import annotations

import pytest
from teleop.shared.core.scenario import load_scenario
from teleop.shared.protocol.handshake import ClockExchange, Handshake, TokenBucket, agreement_for
from teleop.shared.protocol.wire import (
    LOCAL,
    PING,
    PONG,
    REMOTE,
    Agreement,
    Authenticator,
    ClockMsg,
    HelloMsg,
    decode,
    encode_clock,
    encode_hello,
    insecure,
    new_epoch,
    screen,
)

AUTH = Authenticator(bytes(range(32)), "lab")
AGREE = Agreement(b"s" * 8, b"h" * 8, b"l" * 8, 2, 1000.0, None)


def wire(msg: HelloMsg, auth: Authenticator = AUTH) -> HelloMsg | None:
    """Through the wire as the receiver sees it: None when the receiver's screen refuses it."""
    raw = encode_hello(msg, auth)
    if screen(raw, AUTH) is not None:
        return None
    out = decode(raw, AUTH)
    assert isinstance(out, HelloMsg)
    return out


def exchange(a: Handshake, b: Handshake, t: float = 0.0, rounds: int = 4) -> list[str]:
    """a beacons; each answer goes to the other side until nobody answers. Returns the log."""
    log = []
    pending: list[tuple[Handshake, HelloMsg]] = [(b, a.beacon())]
    for _ in range(rounds * 2):
        if not pending:
            break
        to, msg = pending.pop(0)
        got = wire(msg)
        assert got is not None
        reply = to.on_hello(got, t)
        log.append(f"{'a' if to is b else 'b'}->{'b' if to is b else 'a'}")
        t += 0.001
        if reply is not None:
            pending.append((a if to is b else b, reply))
    return log


def pair(**kw: object) -> tuple[Handshake, Handshake]:
    return Handshake(LOCAL, new_epoch(), AGREE, **kw), Handshake(REMOTE, new_epoch(), AGREE, **kw)  # type: ignore[arg-type]


def test_two_stations_adopt_each_other_in_one_and_a_half_round_trips() -> None:
    a, b = pair()
    assert a.peer_epoch == b.peer_epoch == 0
    log = exchange(a, b)
    assert a.peer_epoch == b.epoch and b.peer_epoch == a.epoch
    assert log == ["a->b", "b->a", "a->b"]  # beacon, answer (a adopts b), answer (b adopts a)
    assert b.peer_adopted_us and not a.peer_adopted_us  # a learns it from b's next beacon
    assert a.counters["adopted"] == b.counters["adopted"] == 1
    # once both have adopted, beacons are answered by nobody
    assert b.on_hello(wire(a.beacon()), 1.0) is None and a.on_hello(wire(b.beacon()), 1.0) is None  # type: ignore[arg-type]
    assert a.peer_adopted_us


def test_beacons_alone_complete_the_handshake_when_answers_are_lost() -> None:
    a, b = pair()
    for k in range(3):  # answers dropped: only the periodic beacons get through
        b.on_hello(wire(a.beacon()), 0.05 * k)  # type: ignore[arg-type]
        a.on_hello(wire(b.beacon()), 0.05 * k + 0.01)  # type: ignore[arg-type]
    assert a.peer_epoch == b.epoch and b.peer_epoch == a.epoch


def test_a_hello_that_does_not_echo_our_nonce_adopts_nothing() -> None:
    """Without the pair key nothing verifies; with it (a replay), an old or wrong nonce proves nothing."""
    a, b = pair()
    forged = HelloMsg(REMOTE, new_epoch(), 1, b"x" * 16, a.epoch, b"y" * 16, True, AGREE)
    assert wire(forged, insecure("lab")) is None and wire(forged, Authenticator(bytes(32), "lab")) is None
    got = wire(forged)  # pretend it had the key but not our nonce (it never heard us)
    assert got is not None and a.on_hello(got, 0.0) is not None  # answered, but...
    assert a.peer_epoch == 0  # ...not adopted


def test_replayed_hellos_are_dropped_unanswered_and_never_take_the_session() -> None:
    a, b = pair()
    captured: list[HelloMsg] = []
    msg = a.beacon()
    captured.append(msg)
    reply = b.on_hello(wire(msg), 0.0)  # type: ignore[arg-type]
    assert reply is not None
    captured.append(reply)
    back = a.on_hello(wire(reply), 0.001)  # type: ignore[arg-type]
    assert back is not None and b.on_hello(wire(back), 0.002) is None  # type: ignore[arg-type]
    for old in captured * 50:  # an attacker replays everything it captured
        to = b if old.side == LOCAL else a
        assert to.on_hello(wire(old), 0.01) is None  # type: ignore[arg-type]
    assert a.counters["replayed"] + b.counters["replayed"] == 100
    assert a.peer_epoch == b.epoch and b.peer_epoch == a.epoch and a.counters["adopted"] == 1


def test_a_restarted_peer_takes_over_only_by_redoing_the_handshake() -> None:
    a, b = pair()
    exchange(a, b)
    old_b = b
    old_hellos = [wire(old_b.beacon()) for _ in range(3)]
    b2 = Handshake(REMOTE, new_epoch(), AGREE)  # the remote restarted: new epoch, new nonce
    exchange(b2, a)  # b2 beacons first (it knows nobody)
    assert a.peer_epoch == b2.epoch and b2.peer_epoch == a.epoch
    assert a.view.stale == frozenset({old_b.epoch}) and a.counters["replaced"] == 1
    for h in old_hellos:  # the old incarnation (or its replays) can never come back
        assert a.on_hello(h, 1.0) is None  # type: ignore[arg-type]
    assert a.counters["stale"] == 3 and a.peer_epoch == b2.epoch


@pytest.mark.parametrize(("field", "value", "name"), [
    ("law", b"L" * 8, "law"), ("rate_hz", 500.0, "rate"), ("dof", 3, "dof"), ("scenario", b"S" * 8, "scenario"),
    ("time_origin", 12.5, "time_origin"), ("scenario_hash", b"H" * 8, "scenario_hash"),
])  # fmt: skip
def test_a_peer_that_disagrees_is_refused_by_both_and_the_field_is_named(field: str, value: object, name: str) -> None:
    from dataclasses import replace

    a = Handshake(LOCAL, new_epoch(), AGREE)
    b = Handshake(REMOTE, new_epoch(), replace(AGREE, **{field: value}))
    for k in range(5):
        exchange(a, b, t=0.1 * k)
        exchange(b, a, t=0.1 * k + 0.05)
    assert a.peer_epoch == 0 and b.peer_epoch == 0
    assert a.mismatch == b.mismatch == (name,)
    assert a.counters["disagree"] > 0 and b.counters["disagree"] > 0


def test_answers_are_rate_limited_per_epoch_and_overall() -> None:
    a = Handshake(LOCAL, new_epoch(), AGREE, reply_interval_s=0.005, reply_rate_hz=100.0, reply_burst=5)
    answered = 0
    for k in range(1000):  # a key holder sending fresh HELLOs 1000 times in 0.1 s, 10 epochs, none echoing us
        m = HelloMsg(REMOTE, 1000 + k % 10, k + 1, b"n" * 16, 0, bytes(16), False, AGREE)
        answered += a.on_hello(m, k * 1e-4) is not None
    assert answered == 5 and a.counters["rate_limited"] == 5  # once per epoch at most, within the burst
    assert a.counters["unproven"] == 1000 and a.mismatch == () and a.peer_agreement is None
    b = Handshake(LOCAL, new_epoch(), AGREE, reply_interval_s=0.005, reply_rate_hz=100.0, reply_burst=5)
    answered = 0
    for k in range(1000):  # proven but never "adopted": answered every 5 ms at most, within the bucket
        m = HelloMsg(REMOTE, 1000, k + 1, b"n" * 16, b.epoch, b.nonce, False, AGREE)
        answered += b.on_hello(m, k * 1e-4) is not None
    assert answered <= 5 + 100 * 0.1 + 1 and b.counters["rate_limited"] == 1000 - answered


def test_agreement_of_the_paper_scenarios() -> None:
    law1, law2 = load_scenario("paper-law1"), load_scenario("paper-law2")
    a = agreement_for(law2, rate_hz=1000.0, time_origin=None)
    assert a == agreement_for(load_scenario("paper-law2"), rate_hz=1000.0, time_origin=None)
    assert set(a.mismatch(agreement_for(law1, rate_hz=1000.0, time_origin=None))) >= {
        "scenario",
        "scenario_hash",
        "law",
    }
    assert a.mismatch(agreement_for(law2, rate_hz=500.0, time_origin=None)) == ["rate"]
    assert a.mismatch(agreement_for(law2, rate_hz=1000.0, time_origin=3.0)) == ["time_origin"]


def test_token_bucket() -> None:
    b = TokenBucket(10.0, 2)
    assert [b.take(0.0) for _ in range(3)] == [True, True, False]
    assert b.take(0.1) and not b.take(0.1)
    with pytest.raises(ValueError):
        TokenBucket(0.0, 1)


# -- the clock exchange -------------------------------------------------------------------------


def clock_pair() -> tuple[ClockExchange, ClockExchange]:
    return ClockExchange(LOCAL, 11), ClockExchange(REMOTE, 22)


def test_a_pong_is_used_once_and_only_for_a_ping_of_ours() -> None:
    a, b = clock_pair()
    ping = a.ping(1.0)
    pong = b.answer(ping, peer_epoch=11, t1=5.0, t2=5.001)
    assert pong is not None and (pong.epoch, pong.seq, pong.t0) == (11, ping.seq, 1.0)
    assert a.on_pong(pong) and not a.on_pong(pong)  # a replay matches nothing any more
    forged = [
        ClockMsg(PONG, REMOTE, 11, ping.seq + 5, 1.0, 9.0, 9.0),  # no such PING
        ClockMsg(PONG, REMOTE, 99, 1, 1.0, 9.0, 9.0),  # another asker's epoch
        ClockMsg(PONG, LOCAL, 11, 1, 1.0, 9.0, 9.0),  # our own PONG reflected
    ]
    p2 = a.ping(2.0)
    forged.append(ClockMsg(PONG, REMOTE, 11, p2.seq, 2.5, 9.0, 9.0))  # right seq, wrong t0
    assert not any(a.on_pong(m) for m in forged)
    assert a.counters["matched"] == 1 and a.counters["unmatched"] == 4 and a.counters["side"] == 1


def test_pings_are_answered_only_for_the_adopted_peer_once_each_within_budget() -> None:
    a, b = clock_pair()
    assert b.answer(a.ping(1.0), peer_epoch=0, t1=1.0, t2=1.0) is None  # no session yet
    assert b.answer(a.ping(1.1), peer_epoch=12345, t1=1.1, t2=1.1) is None  # not the adopted epoch
    p = a.ping(1.2)
    assert b.answer(p, peer_epoch=11, t1=1.2, t2=1.2) is not None
    assert b.answer(p, peer_epoch=11, t1=1.3, t2=1.3) is None  # replayed
    assert b.answer(ClockMsg(PING, REMOTE, 11, 99, 1.0, 0.0, 0.0), peer_epoch=11, t1=1.4, t2=1.4) is None  # reflected
    assert b.counters["unpaired"] == 2 and b.counters["replayed"] == 1 and b.counters["side"] == 1
    flood = sum(b.answer(ClockMsg(PING, LOCAL, 11, 1000 + k, 1.0, 0.0, 0.0), 11, 2.0 + k * 1e-5, 2.0) is not None
                for k in range(10_000))  # fmt: skip
    assert flood <= 10 + 100 * 0.1 + 1 and b.counters["rate_limited"] >= 9900


def test_clock_messages_survive_the_wire_and_a_forged_one_does_not() -> None:
    a, b = clock_pair()
    ping = decode(encode_clock(a.ping(1.0), AUTH), AUTH)
    assert isinstance(ping, ClockMsg)
    pong = b.answer(ping, 11, 3.0, 3.0)
    assert pong is not None
    raw = encode_clock(pong, AUTH)
    assert screen(raw, AUTH) is None and screen(encode_clock(pong, insecure("lab")), AUTH) == "mac"
