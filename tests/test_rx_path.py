"""The receive path (issue 25): raw rings that drop the oldest and never block the transport,
budgets that shed instead of sleeping, the sample-age guard, receivers that fail out loud, and the
start-up race between the origin and the clock receiver. No processes: the in-memory hub."""

from __future__ import annotations

import math
import random
import threading
import time
from typing import Any

import pytest
from teleop.shared.config import ConfigError, load
from teleop.shared.core.safety import SafetyParams
from teleop.shared.protocol.clock import AgeGuard
from teleop.shared.protocol.handshake import SessionView, agreement_for
from teleop.shared.protocol.wire import HELLO, PONG, Authenticator, StateMsg, decode, encode_state, insecure
from teleop.shared.runtime.receivers import RxBudget, SessionLink, StampedInbox
from teleop.shared.runtime.transport.interface import ArrivalRing, clock_key, state_key
from teleop.shared.runtime.transport.memory import MemoryHub, MemoryTransport

SESSION = "rx"
AUTH = Authenticator(bytes(range(32)), SESSION)
LOCAL, REMOTE = 0, 1


def genuine(seq: int, t: float = 1.0) -> bytes:
    return encode_state(StateMsg(LOCAL, 5, seq, t, t, (0.1, 0.2), (0.0, 0.0)), AUTH)


def forged(rng: random.Random, n: int) -> list[bytes]:
    public = insecure(SESSION)
    return [encode_state(StateMsg(LOCAL, 5, rng.randrange(1, 2**40), 1.0, 1.0, (2.0, -2.0), (0.0, 0.0)), public)
            for _ in range(n)]  # fmt: skip


def wait_for(cond: Any, timeout: float = 5.0) -> bool:
    t0 = time.perf_counter()
    while not cond():
        if time.perf_counter() - t0 > timeout:
            return False
        time.sleep(0.002)
    return True


# -- the raw ring -----------------------------------------------------------------------------


def test_the_ring_keeps_the_newest_counts_exactly_and_never_waits_for_its_consumer() -> None:
    """Two delivering threads (Zenoh may use two RX threads for one key) push 20 000 each into a
    ring of 1024 nobody empties: neither ever waits, every push and every drop is counted."""
    ring = ArrivalRing("k", 1024)
    n = 20_000

    def pusher(tag: int) -> None:
        for k in range(n):
            ring.push(bytes((tag,)) + k.to_bytes(4, "little"))

    threads = [threading.Thread(target=pusher, args=(tag,)) for tag in (1, 2)]
    t0 = time.perf_counter()
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=10.0)
    assert not any(th.is_alive() for th in threads), time.perf_counter() - t0
    taken = ring.take()
    assert ring.arrived == 2 * n and ring.dropped == 2 * n - 1024 and len(taken) == 1024
    last = {p[0]: int.from_bytes(p[1:], "little") for _, p in taken}
    assert n - 1 in last.values()  # the newest of at least one pusher is there
    assert all(a[0] <= b[0] for a, b in zip(taken, taken[1:], strict=False))  # arrival order


def test_the_budget_sheds_the_oldest_of_a_batch_and_never_sleeps() -> None:
    budget = RxBudget(1000.0, burst_s=0.01)  # 10 saved up, 1000 a second
    batch = list(range(25))
    t0 = time.perf_counter()
    assert budget.admit(batch, 100.0) == list(range(15, 25)) and budget.shed == 15
    assert budget.admit([1, 2, 3], 100.0) == [] and budget.shed == 18  # nothing left this instant
    assert budget.admit([7, 8, 9], 100.0025) == [8, 9]  # 2.5 ms later: 2 tokens
    assert budget.admit(list(range(50)), 200.0) == list(range(40, 50))  # refilled to the burst only
    assert time.perf_counter() - t0 < 0.05


# -- a flood against the receiver --------------------------------------------------------------


@pytest.mark.parametrize("flood", [1000, 5000])
def test_a_flood_cannot_push_the_genuine_newest_sample_out(flood: int) -> None:
    """A genuine state followed by ``flood`` forged ones, all in the raw ring before the receiver
    first looks (the worst case: it was not running). With 1000 the genuine one is still in the
    ring (1024) and reaches the tick's queue; with 5000 the ring keeps the newest 1024 and the
    drop is counted, not silent: the genuine sample sent after the flood is the one taken."""
    rng = random.Random(flood)
    hub = MemoryHub()
    receiver = MemoryTransport(hub)
    receiver.open()
    sub = receiver.subscriber(state_key(SESSION, "local"), capacity=1024)
    sub.ring.push(genuine(1))
    for p in forged(rng, flood):
        sub.ring.push(p)
    sub.ring.push(genuine(2))
    inbox = StampedInbox(sub, lambda: 0.0, 256, peer_code=LOCAL,
                         session=lambda: SessionView(5, frozenset(), AUTH), dof=2)  # fmt: skip
    try:
        assert wait_for(lambda: inbox.received >= min(flood + 2, 1024))
        assert wait_for(lambda: inbox.rejected["mac"] + inbox.authenticated >= min(flood + 2, 1024))
        seqs = [m.seq for _, m in inbox.drain()]
        counts = inbox.ring_counts
        assert counts["arrived"] == flood + 2 and counts["shed"] == 0
        if flood + 2 <= 1024:
            assert seqs == [1, 2] and counts["ring_dropped"] == 0 and inbox.rejected["mac"] == flood
        else:
            assert seqs == [2] and counts["ring_dropped"] == flood + 2 - 1024
        assert inbox.failure is None
    finally:
        inbox.close()
        receiver.close()


def test_arrival_is_stamped_when_the_sample_arrives_not_when_the_receiver_takes_it() -> None:
    hub = MemoryHub()
    sender, receiver = MemoryTransport(hub), MemoryTransport(hub)
    sender.open()
    receiver.open()
    key = state_key(SESSION, "local")
    sub = receiver.subscriber(key, capacity=16)
    t_put = time.perf_counter()
    sender.publisher(key).put(genuine(7))
    time.sleep(0.2)  # the receiver starts late: the sample waited 0.2 s in the ring
    inbox = StampedInbox(sub, lambda: -t_put, 16, peer_code=LOCAL,
                         session=lambda: SessionView(5, frozenset(), AUTH))  # fmt: skip
    try:
        got: list[tuple[float, Any]] = []
        assert wait_for(lambda: bool(got.extend(inbox.drain()) or got))
        assert 0.0 <= got[0][0] < 0.05, got  # station time of its arrival, not of its dequeue (~0.2)
    finally:
        inbox.close()
        sender.close()
        receiver.close()


# -- receivers that fail -------------------------------------------------------------------------


def test_a_receiver_that_raises_stops_and_says_so() -> None:
    hub = MemoryHub()
    sender, receiver = MemoryTransport(hub), MemoryTransport(hub)
    sender.open()
    receiver.open()
    key = state_key(SESSION, "local")

    def broken() -> SessionView:
        raise RuntimeError("injected")

    inbox = StampedInbox(receiver.subscriber(key, 16), lambda: 0.0, 16, peer_code=LOCAL, session=broken)
    try:
        sender.publisher(key).put(genuine(1))
        assert wait_for(lambda: inbox.failure is not None)
        assert inbox.errors == 1 and "\n" not in (inbox.failure or "")
        assert inbox.failure == ("the state receiver (rx:teleop/rx/local/state) stopped: RuntimeError: injected; "
                                 "the station holds")  # fmt: skip
        assert inbox.drain() == [] and not inbox.lost
    finally:
        inbox.close()
        sender.close()
        receiver.close()


# -- the start-up race (issue 25, item 4) ------------------------------------------------------


class JumpingBase:
    """The daemon's ``clock_base`` with the supervisor moving the origin 1 s forward at the worst
    moment: the first read on ``thread`` after :meth:`arm` sees the old origin, every later read the
    new one."""

    def __init__(self, base: float, thread: str = "clock-rx") -> None:
        self.base = base
        self.thread = thread
        self.armed = False
        self.jumped = threading.Event()

    def arm(self) -> None:
        self.armed = True

    def __call__(self) -> float:
        if self.armed and threading.current_thread().name == self.thread:
            self.armed = False
            value, self.base = self.base, self.base - 1.0
            self.jumped.set()
            return value
        return self.base


class BeaconThatRaises:
    """A handshake whose beacon raises (a bug on the clock sender's thread, ``clock-tx``)."""

    def __init__(self, handshake: Any) -> None:
        self._hs = handshake

    def beacon(self, wall: float) -> Any:
        raise RuntimeError("injected into clock-tx")

    def __getattr__(self, name: str) -> Any:
        return getattr(self._hs, name)


def test_a_clock_sender_that_raises_stops_and_says_so() -> None:
    """``clock-tx`` dying would freeze the offset the age guard relies on: it is a failure like a
    receiver's (one line in ``failure``, so the daemon holds and exits 1), not a silent traceback."""
    from teleop.shared.core.scenario import load_scenario

    hub = MemoryHub()
    t = MemoryTransport(hub)
    t.open()
    agreement = agreement_for(load_scenario("paper-law2"), rate_hz=1000.0, time_origin=None)
    link = SessionLink(t.publisher(clock_key(SESSION, "local")), t.subscriber(clock_key(SESSION, "remote"), 64),
                       "local", lambda: 0.0, epoch=0x1, rate_hz=200.0, auth=AUTH, agreement=agreement)  # fmt: skip
    try:
        link.handshake = BeaconThatRaises(link.handshake)  # type: ignore[assignment]
        assert wait_for(lambda: link.failure is not None)
        assert link.failure is not None and "\n" not in link.failure
        assert link.failure.startswith("the clock sender (clock-tx) stopped: RuntimeError: injected"), link.failure
        assert not link._tx.is_alive()
    finally:
        link.close()
        t.close()


class MoveOriginWhileAnswering:
    """The remote's handshake, seen through a proxy: the clock receiver reads ``peer_epoch`` right
    after stamping a PING's arrival and right before reading the clock for its answer, so the
    proxy moves the origin (1 s forward) exactly there: between the two reads main made of one
    PING (run against main's ``SessionLink`` this kills ``clock-rx``: ``ValueError: time: t2
    -0.48 not finite in [0, 1e+09] s``)."""

    def __init__(self, handshake: Any, base: list[float]) -> None:
        object.__setattr__(self, "_hs", handshake)
        object.__setattr__(self, "_base", base)
        object.__setattr__(self, "armed", False)
        object.__setattr__(self, "moved", threading.Event())

    def __getattr__(self, name: str) -> Any:
        if name == "peer_epoch" and self.armed and threading.current_thread().name == "clock-rx":
            object.__setattr__(self, "armed", False)
            self._base[0] -= 1.0
            self.moved.set()
        return getattr(self._hs, name)


def test_the_origin_moving_between_two_clock_reads_kills_no_receiver() -> None:
    """A PING arrives 0.5 s after the remote's origin and the origin moves 1 s forward while it is
    answered: on main the answer's t2 came out at -0.5 s, ``encode_clock`` raised ValueError and the
    clock receiver died silently (3 of 19 runs). Now both times come from one snapshot: the PONG goes
    out with t2 >= t1 >= 0, the receiver lives on, and nothing is counted as a failure."""
    hub = MemoryHub()
    local_t, remote_t, spy = MemoryTransport(hub), MemoryTransport(hub), MemoryTransport(hub)
    for t in (local_t, remote_t, spy):
        t.open()
    from teleop.shared.core.scenario import load_scenario

    agreement = agreement_for(load_scenario("paper-law2"), rate_hz=1000.0, time_origin=None)
    now = time.perf_counter()
    remote_base = [0.5 - now]  # remote station time ~0.5 s now
    pongs = spy.subscriber(clock_key(SESSION, "remote"), 4096)

    def link(transport: MemoryTransport, side: str, peer: str, base: Any, epoch: int) -> SessionLink:
        return SessionLink(transport.publisher(clock_key(SESSION, side)),
                           transport.subscriber(clock_key(SESSION, peer), 1024), side, base, epoch=epoch,
                           rate_hz=50.0, auth=AUTH, agreement=agreement)  # fmt: skip

    local = link(local_t, "local", "remote", lambda: 5.0 - now, 0x1111)
    remote = link(remote_t, "remote", "local", lambda: remote_base[0], 0x2222)
    proxy = MoveOriginWhileAnswering(remote.handshake, remote_base)
    try:
        assert wait_for(lambda: local.session().peer_epoch == 0x2222 and remote.session().peer_epoch == 0x1111)
        pongs.ring.take()
        remote.handshake = proxy
        object.__setattr__(proxy, "armed", True)
        assert proxy.moved.wait(5.0)
        time.sleep(0.1)
        assert remote.failure is None and local.failure is None, remote.failure
        assert remote._thread.is_alive()
        run_auth = remote.session().run_auth  # PINGs and PONGs go under the per-run key
        assert run_auth is not None
        answered = [decode(p, run_auth) for _, p in pongs.ring.take() if p[5] != HELLO]
        answered = [m for m in answered if getattr(m, "kind", None) == PONG]
        assert len(answered) == 1 and 0.0 <= answered[0].t1 <= answered[0].t2, answered
    finally:
        for part in (local, remote):
            part.close()
        for t in (local_t, remote_t, spy):
            t.close()


def test_a_pong_whose_ping_went_out_under_another_origin_is_not_used() -> None:
    """Our own origin moving between a PING and its PONG would mix two clocks in one offset sample
    (an offset off by the move for the whole window): such a PONG is counted, not used."""
    hub = MemoryHub()
    a_t, b_t = MemoryTransport(hub), MemoryTransport(hub)
    a_t.open()
    b_t.open()
    from teleop.shared.core.scenario import load_scenario

    agreement = agreement_for(load_scenario("paper-law2"), rate_hz=1000.0, time_origin=None)
    now = time.perf_counter()
    base = JumpingBase(2.0 - now, thread="clock-tx")  # a PING out under the old origin, its PONG back under the new
    a = SessionLink(a_t.publisher(clock_key(SESSION, "local")), a_t.subscriber(clock_key(SESSION, "remote"), 64),
                    "local", base, epoch=0x1, rate_hz=50.0, auth=AUTH, agreement=agreement)  # fmt: skip
    b = SessionLink(b_t.publisher(clock_key(SESSION, "remote")), b_t.subscriber(clock_key(SESSION, "local"), 64),
                    "remote", lambda: 1.0 - now, epoch=0x2, rate_hz=50.0, auth=AUTH, agreement=agreement)  # fmt: skip
    try:
        assert wait_for(lambda: a.samples >= 2)
        est = a.estimate()
        assert est is not None and abs(est[0] + 1.0) < 0.01  # b's clock is 1 s behind a's
        base.arm()
        assert wait_for(lambda: a.origin_moved >= 1 or a.samples > 50)
        assert a.origin_moved == 1 and a.failure is None
    finally:
        a.close()
        b.close()
        a_t.close()
        b_t.close()


def test_a_restarted_peer_with_another_clock_replaces_the_offset_estimate() -> None:
    """The age guard corrects by the offset: the old peer's samples must not outlive it (a new
    epoch, a new clock), else a restarted peer's states are aged by the old peer's offset."""
    hub = MemoryHub()
    a_t, b_t, c_t = MemoryTransport(hub), MemoryTransport(hub), MemoryTransport(hub)
    for t in (a_t, b_t, c_t):
        t.open()
    from teleop.shared.core.scenario import load_scenario

    agreement = agreement_for(load_scenario("paper-law2"), rate_hz=1000.0, time_origin=None)
    now = time.perf_counter()

    def link(transport: MemoryTransport, side: str, peer: str, base: float, epoch: int) -> SessionLink:
        return SessionLink(transport.publisher(clock_key(SESSION, side)), transport.subscriber(clock_key(SESSION, peer), 64),
                           side, lambda: base, epoch=epoch, rate_hz=50.0, auth=AUTH, agreement=agreement)  # fmt: skip

    a = link(a_t, "local", "remote", 2.0 - now, 0x1)
    b = link(b_t, "remote", "local", 1.0 - now, 0x2)  # 1 s behind a
    c = None
    try:
        assert wait_for(lambda: a.samples >= 3)
        est = a.estimate()
        assert est is not None and abs(est[0] + 1.0) < 0.01
        b.close()
        c = link(c_t, "remote", "local", 12.0 - now, 0x3)  # the restarted remote: 10 s ahead of a
        assert wait_for(lambda: a.session().peer_epoch == 0x3)
        est = a.estimate()  # the old peer's samples are gone: nothing yet, or the new peer's
        assert est is None or abs(est[0] - 10.0) < 0.01, est
        assert wait_for(lambda: a.estimate() is not None and abs(a.estimate()[0] - 10.0) < 0.01)  # type: ignore[index]
    finally:
        for part in (a, b, c):
            if part is not None:
                part.close()
        for t in (a_t, b_t, c_t):
            t.close()


# -- the sample-age guard ------------------------------------------------------------------------


def test_the_age_guard_counts_the_age_beyond_the_emulated_delay_on_the_offset_corrected_clock() -> None:
    g = AgeGuard(0.1)
    assert not g.admit(10.0, 9.99, 9.99, None) and g.no_offset == 1  # no offset yet: never coupled on
    # offset = peer - own = +2 s: a state released at peer time 12.0 left at own time 10.0
    assert g.admit(10.05, 11.5, 12.0, 2.0)  # 0.5 s of emulated delay, 50 ms of transport: fresh
    assert not g.admit(10.2, 12.0, 12.0, 2.0)  # 0.2 s old on arrival: refused
    assert not g.admit(10.0, 12.0, 12.0, math.nan) and g.too_old_at_arrival == 2
    assert g.admit(9.99, 12.0, 12.0, 2.0)  # arrived "before" release: clock noise, taken
    assert not g.admit(9.0, 12.0, 12.0, 2.0) and g.from_the_future == 1  # 1 s before: the offset is wrong
    s = g.stats()
    assert s["admitted"] == 2 and s["max_admitted_age_ms"] == pytest.approx(50.0)
    assert s["max_admitted_total_age_ms"] == pytest.approx(550.0) and s["max_refused_age_ms"] == pytest.approx(200.0)


@pytest.mark.parametrize(("value", "why"), [(0.0, ">= 0.001"), (-0.1, ">= 0.001"), (1e6, "<= 10"), ("x", "number")])
def test_max_sample_age_refuses_nonsense_in_one_line_naming_the_field(value: Any, why: str) -> None:
    with pytest.raises(ConfigError) as info:
        load(SafetyParams, {"max_sample_age": value}, "station.safety")
    text = str(info.value)
    assert text.startswith("station.safety.max_sample_age") and "\n" not in text, text
    assert load(SafetyParams, {}, "station.safety").max_sample_age == 0.1


@pytest.mark.serial
def test_a_receive_loop_made_to_raise_holds_both_stations_and_exits_1_with_one_line(
    tmp_path: Any, memory_stations: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The remote's state receiver raises on its 300th state: it stops, the remote takes and
    publishes nothing more (holds), its daemon stops with exit 1 and one line naming the receiver,
    and the local, hearing nothing, holds (watchdog / the token gone)."""
    from teleop.local_station.station import LocalStation
    from teleop.remote_station.station import RemoteStation

    seen = {"n": 0}
    accept = StampedInbox._accept

    def faulty(self: StampedInbox, payload: bytes, t: float, base: float) -> Any:
        if self._peer_code == LOCAL:  # the remote's inbox
            seen["n"] += 1
            if seen["n"] == 300:
                raise ZeroDivisionError("injected")
        return accept(self, payload, t, base)

    monkeypatch.setattr(StampedInbox, "_accept", faulty)
    stations = memory_stations(session="rxfail", lead_s=0.5)
    local, remote = (stations.daemon(cls, duration=2.0, out=str(tmp_path), chunk_s=0.25)
                     for cls in (LocalStation, RemoteStation))  # fmt: skip
    s_local, s_remote = stations.run(local, remote)
    assert s_remote["exit_code"] == 1 and s_remote["exit_reason"] == "receiver stopped", s_remote["exit_reason"]
    assert s_remote["failures"] == [
        "the state receiver (rx:teleop/rxfail/local/state, polled by the tick thread) stopped: ZeroDivisionError: "
        "injected; the station holds"
    ]
    assert s_remote["link"]["receivers"]["state"]["errors"] == 1
    assert s_local["coupling"]["mode"] == "holding" and s_local["coupling"]["holds"] >= 1, s_local["coupling"]
    print({"local_holds": s_local["coupling"]["hold_reasons"], "remote_ticks": s_remote["ticks"]})


def test_a_polled_inbox_screens_on_drain_and_fails_and_loses_as_a_thread_would() -> None:
    """``[station] receive = "tick"`` (the default): no thread; each drain screens what the raw ring
    holds, on the caller's thread. A raising screen stops it with one line; a subscription that ends
    under it is a loss; a genuine state passes."""
    hub = MemoryHub()
    sender, receiver = MemoryTransport(hub), MemoryTransport(hub)
    sender.open()
    receiver.open()
    key = state_key(SESSION, "local")

    def broken() -> SessionView:
        raise RuntimeError("injected")

    inbox = StampedInbox(receiver.subscriber(key, 16), lambda: 0.0, 16, peer_code=LOCAL, session=broken, polled=True)
    try:
        sender.publisher(key).put(genuine(1))
        assert inbox.failure is None and inbox.native_id is None  # nothing screened before the drain
        assert inbox.drain() == [] and inbox.errors == 1
        assert inbox.failure == ("the state receiver (rx:teleop/rx/local/state, polled by the tick thread) stopped: "
                                 "RuntimeError: injected; the station holds")  # fmt: skip
    finally:
        inbox.close()
    lost = StampedInbox(receiver.subscriber(key, 16), lambda: 0.0, 16, peer_code=LOCAL, session=broken, polled=True)
    lost._sub.close()  # the subscription ends under it (not by close())
    assert lost.drain() == [] and lost.lost and lost.failure is None
    sender.close()
    receiver.close()
