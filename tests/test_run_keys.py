"""Issue 25, items 4 and 5, pure and fast: the handshake against HELLOs of an earlier run, the
per-run key, the derived keys, the sealed set-points, status records and their t window."""

from __future__ import annotations

import math

from teleop.shared.core.operator_input import OperatorInputParams, SetpointGate, encode_setpoint
from teleop.shared.model.arm import REMOTE_ARM
from teleop.shared.protocol.handshake import Handshake
from teleop.shared.protocol.wire import (
    LOCAL,
    REMOTE,
    Agreement,
    Authenticator,
    StateMsg,
    decode,
    derive_key,
    encode_hello,
    encode_state,
    new_epoch,
    screen,
    seal,
    unseal,
)
from teleop.shared.runtime.status import StatusBoard, encode_status
from teleop.shared.runtime.transport.interface import operator_key, status_key

KEY = bytes(range(32))
AUTH = Authenticator(KEY, "lab")
AGREE = Agreement(b"s" * 8, b"h" * 8, b"l" * 8, 2, 1000.0, None)
WALL0 = 1.8e9  # s, the wall clock of the second run's start


def wire(msg, auth: Authenticator = AUTH):  # type: ignore[no-untyped-def]
    out = decode(encode_hello(msg, auth), AUTH)
    return out


def handshake_pair(wall: float, agreement: Agreement = AGREE, skew: float = 2.0) -> tuple[Handshake, Handshake]:
    nb = int((wall - skew) * 1e6)
    return (Handshake(LOCAL, new_epoch(), agreement, auth=AUTH, not_before_us=nb),
            Handshake(REMOTE, new_epoch(), agreement, auth=AUTH, not_before_us=nb))  # fmt: skip


def run_handshake(a: Handshake, b: Handshake, wall: float) -> None:
    """Beacons and answers until both adopted (each HELLO through the wire under the pair key)."""
    for k in range(5):
        for src, dst in ((a, b), (b, a)):
            msg = wire(src.beacon(wall + 0.01 * k))
            reply = dst.on_hello(msg, 0.01 * k, wall + 0.01 * k)
            while reply is not None:
                back = src.on_hello(wire(reply), 0.01 * k, wall + 0.01 * k)
                reply = None if back is None else dst.on_hello(wire(back), 0.01 * k, wall + 0.01 * k)


def test_the_hello_counter_is_the_wall_clock_and_strictly_increases() -> None:
    a, _ = handshake_pair(WALL0)
    s1, s2, s3 = a.beacon(WALL0).seq, a.beacon(WALL0).seq, a.beacon(WALL0 + 1.0).seq
    assert s1 == int(WALL0 * 1e6) and s2 == s1 + 1 and s3 == int((WALL0 + 1.0) * 1e6)


def test_hellos_of_an_earlier_run_change_neither_the_agreement_nor_get_answers() -> None:
    """A run at 500 Hz recorded; its HELLOs replayed into a 1 kHz run: before v3 both stations
    refused to couple ('disagrees on rate') and answered every one."""
    from dataclasses import replace

    old_a, old_b = handshake_pair(WALL0 - 60.0, replace(AGREE, rate_hz=500.0))
    recorded = [old_b.beacon(WALL0 - 60.0 + 0.01 * k) for k in range(50)]  # the old remote's beacons
    run_handshake(old_a, old_b, WALL0 - 60.0)
    recorded += [old_b.beacon(WALL0 - 59.0)]  # one echoing the old local (a proven HELLO of that run)
    a, b = handshake_pair(WALL0)
    run_handshake(a, b, WALL0)
    assert a.peer_epoch == b.epoch and a.mismatch == ()
    replies = a.counters["replies"]
    for msg in recorded:
        assert a.on_hello(wire(msg), 1.0, WALL0 + 1.0) is None
    assert a.counters["old"] == len(recorded) and a.counters["replies"] == replies
    assert a.mismatch == () and a.peer_epoch == b.epoch and a.peer_agreement == AGREE
    # recorded within the clocks' skew of this run's start (a run that just ended): not old, but
    # they do not echo this process's nonce: no agreement effect, one answer per epoch at most
    c, d = handshake_pair(WALL0 - 59.5)  # this run started 0.5 s after those HELLOs were sent
    run_handshake(c, d, WALL0 - 59.5)
    for msg in recorded:
        c.on_hello(wire(msg), 1.0, WALL0 - 59.0)
    assert c.counters["old"] == 0 and c.counters["unproven"] >= 1 and c.mismatch == ()
    assert c.peer_epoch == d.epoch and c.counters["replies"] <= 2 + 1  # the pair's own, plus one for the old epoch


def test_the_first_beacon_of_a_new_peer_is_answered_once() -> None:
    a, b = handshake_pair(WALL0)
    first = wire(b.beacon(WALL0))
    assert a.on_hello(first, 0.0, WALL0) is not None  # answered: it may be the peer's first beacon
    assert a.on_hello(wire(b.beacon(WALL0)), 0.1, WALL0 + 0.1) is None  # not again: beacons carry the echo
    assert a.counters["unproven"] == 2 and a.counters["replies"] == 1 and a.peer_agreement is None


def test_a_proven_disagreement_is_seen_by_both_through_beacons() -> None:
    from dataclasses import replace

    a = Handshake(LOCAL, new_epoch(), AGREE, auth=AUTH)
    b = Handshake(REMOTE, new_epoch(), replace(AGREE, rate_hz=500.0), auth=AUTH)
    run_handshake(a, b, WALL0)
    assert a.mismatch == b.mismatch == ("rate",) and a.peer_epoch == b.peer_epoch == 0


def test_both_stations_derive_the_same_run_key_and_another_run_fails_it() -> None:
    a, b = handshake_pair(WALL0)
    run_handshake(a, b, WALL0)
    ka, kb = a.view.run_auth, b.view.run_auth
    assert ka is not None and kb is not None
    state = encode_state(StateMsg(LOCAL, a.epoch, 7, 1.0, 1.0, (0.1, 0.2), (0.0, 0.0)), ka)
    assert screen(state, kb) is None  # the remote checks the local's state under the same key
    assert screen(state, AUTH) == "mac"  # not under the pair key
    c, d = handshake_pair(WALL0 + 10.0)  # the next run: new epochs, new nonces
    run_handshake(c, d, WALL0 + 10.0)
    assert d.view.run_auth is not None and screen(state, d.view.run_auth) == "mac"
    # the same epochs with another nonce (a replayed handshake) would give another key too
    other = AUTH.for_run((a.epoch, bytes(16)), (b.epoch, b.nonce))
    assert screen(state, other) == "mac"
    assert repr(ka) == "Authenticator(session='lab', secure=True)"


def test_derived_keys_are_one_way_and_distinct() -> None:
    op, st = derive_key(KEY, "operator"), derive_key(derive_key(KEY, "operator"), "status")
    assert len({KEY, op, st}) == 3 and AUTH.derived("operator").derived("status").tag(b"x") == Authenticator(
        st, "lab"
    ).tag(b"x")
    assert AUTH.derived("status").tag(b"x") != Authenticator(st, "lab").tag(
        b"x"
    )  # status comes through the operator key


def test_a_sealed_payload_is_bound_to_its_key_and_its_key_expression() -> None:
    auth = AUTH.derived("operator")
    k = operator_key("lab", "setpoint")
    data = seal(b'{"t":1}', auth, k)
    assert unseal(data, auth, k) == b'{"t":1}' and unseal(data, None, k) == b'{"t":1}'
    assert unseal(data, AUTH, k) is None and unseal(data, auth, operator_key("lab", "feedback")) is None
    assert unseal(data[:-1] + bytes([data[-1] ^ 1]), auth, k) is None and unseal(b"short", auth, k) is None


def gate(**kw: float) -> SetpointGate:
    params = OperatorInputParams("zenoh", **kw)  # type: ignore[arg-type]
    return SetpointGate(params, {"remote": REMOTE_ARM, "local": REMOTE_ARM}, auth=AUTH.derived("operator"),
                        key_expr=operator_key("lab", "setpoint"), q0=(1.1, 0.9))  # fmt: skip


def sp(t: float, q: tuple[float, float] = (0.5, 1.0), auth: Authenticator | None = None) -> bytes:
    return seal(encode_setpoint(t, q=q), auth or AUTH.derived("operator"), operator_key("lab", "setpoint"))


def test_a_forged_setpoint_never_passes_and_a_far_future_one_never_locks_out() -> None:
    g = gate()
    assert g.offer(sp(WALL0, auth=AUTH), 0.0, WALL0) is None  # the pair key is not the operator key
    assert g.offer(sp(WALL0, auth=Authenticator(bytes(32), "lab").derived("operator")), 0.0, WALL0) is None
    assert g.offer(encode_setpoint(WALL0, q=(0.5, 1.0)), 0.0, WALL0) is None  # unsealed
    assert g.offer(sp(1.7e308), 0.0, WALL0) is None  # signed, but far in the future: refused, not the reference
    assert g.offer(sp(WALL0 + 5.0), 0.0, WALL0) is None and g.offer(sp(WALL0 - 5.0), 0.0, WALL0) is None
    assert g.offer(sp(WALL0 + 0.001), 0.001, WALL0 + 0.001) == (0.5, 1.0)  # the genuine operator goes on
    assert g.rejected_by_reason == {"mac": 3, "t_window": 3} and g.accepted == 1 and g.out_of_order == 0
    assert g.offer(sp(WALL0), 0.002, WALL0 + 0.002) is None and g.out_of_order == 1  # older than the last


def test_setpoints_beyond_the_rate_are_refused_before_any_inverse_kinematics() -> None:
    g = gate(max_rate=100.0)
    taken = sum(g.offer(sp(WALL0 + k * 1e-5), k * 1e-5, WALL0) is not None for k in range(1, 1001))  # 100 000/s
    assert taken <= 50 + 1 + 1 and g.rejected_by_reason["rate"] == 1000 - taken
    assert math.isclose(g.params.clock_window, 1.0)


def test_the_status_board_drops_and_counts_records_that_fail_the_status_key() -> None:
    st = derive_key(derive_key(KEY, "operator"), "status")
    rec = dict.fromkeys(("v", "side", "session", "epoch", "mode", "t", "uptime_s", "rate_hz", "lateness_p99_us",
                         "missed_ticks", "latency_p50_us", "latency_p99_us", "loss", "holds", "error_rad",
                         "scenario", "dof")) | {"v": 2, "side": "local", "session": "lab", "mode": "coupled",
                                                "epoch": "00000000000000aa", "uptime_s": 5.0}  # fmt: skip
    key = status_key("lab", "local")
    board = StatusBoard(status_key=st)
    genuine = Authenticator(st, "lab")
    assert board.offer(key, seal(encode_status(rec), genuine, key), 1.0)
    forged = seal(encode_status(rec | {"mode": "holding", "uptime_s": 6.0}), Authenticator(bytes(32), "lab"), key)
    assert not board.offer(key, forged, 2.0) and not board.offer(key, encode_status(rec) + bytes(16), 2.0)
    assert board.rejected == {"mac": 2} and board.records[("lab", "local")]["mode"] == "coupled" and board.verified
    # genuine records replayed: not newer in their epoch, or of an epoch the station has replaced
    assert not board.offer(key, seal(encode_status(rec | {"mode": "holding"}), genuine, key), 3.0)
    restarted = rec | {"epoch": "00000000000000bb", "uptime_s": 0.5, "mode": "waiting"}
    assert board.offer(key, seal(encode_status(restarted), genuine, key), 4.0)
    assert not board.offer(key, seal(encode_status(rec | {"uptime_s": 99.0}), genuine, key), 5.0)
    assert board.rejected == {"mac": 2, "replayed": 2} and board.records[("lab", "local")]["mode"] == "waiting"


def test_a_peer_whose_wall_clock_is_far_behind_is_still_adopted() -> None:
    """Its HELLOs' counters are below this process's start less the skew allowance: its first
    beacon is dropped as old, but its answer echoes this process's nonce, so it is of this run."""
    a = Handshake(LOCAL, new_epoch(), AGREE, auth=AUTH, not_before_us=int((WALL0 - 2.0) * 1e6))
    b = Handshake(REMOTE, new_epoch(), AGREE, auth=AUTH, not_before_us=int((WALL0 - 3600.0 - 2.0) * 1e6))
    behind = WALL0 - 3600.0  # b's wall clock, an hour behind a's
    for k in range(5):
        reply = b.on_hello(wire(a.beacon(WALL0 + 0.01 * k)), 0.01 * k, behind + 0.01 * k)
        while reply is not None:
            back = a.on_hello(wire(reply), 0.01 * k, WALL0 + 0.01 * k)
            reply = None if back is None else b.on_hello(wire(back), 0.01 * k, behind + 0.01 * k)
        a.on_hello(wire(b.beacon(behind + 0.01 * k)), 0.01 * k, WALL0 + 0.01 * k)
    assert a.peer_epoch == b.epoch and b.peer_epoch == a.epoch
    assert a.view.run_auth is not None and b.view.run_auth is not None
    assert a.view.run_auth.tag(b"x") == b.view.run_auth.tag(b"x")
